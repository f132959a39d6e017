"""Stage ``lapcam closed-loop``: the force controller against the open-loop alternative.

Every scenario file in ``experiments/closed_loop/`` (except ``system.yaml``) is a
co-simulation experiment (``lapcam.pipeline.cosim``: Plant.fmu, the FlexiForce block and the
:class:`lapcam.pipeline.controller.ForceControlLoop` block). Each runs twice: ``closed`` (as
written) and ``open`` (the loop block's ``hold_gap``: D held at its start value, no interlock,
no stop of the motion plan).

The stage runs every scenario x mode on a pool of ``closed_loop.workers`` processes (spawned,
one BLAS thread each, longest scenarios first), prints each run's wall time and the total, and
writes ONE ``summary.csv`` (every scenario x {closed, open}, rewritten after each finished run
so an interrupted stage keeps what ran), ``<scenario>_<mode>.h5`` and ``<scenario>.png``. A run
that fails (the master raising) is reported and the stage exits with an error after the
others have finished. For every closed run it prints whether the acceptance holds: no fall, no
overload, at most ``max_outside_band_fraction`` (2 %) of the time outside [F_min, F_max].

Scenarios (``experiments/closed_loop/``): the thickness scenarios are set so that the held
stator fails (the issue's own check that a scenario is not too easy): the wall thinning by
10 mm over 0.5 s (thickness_step, tissue_soft, tissue_stiff) overloads it, and the traverses
into the thickest wall (20 -> 46 mm) lose the capsule (the pull no longer carries the
weight beyond H = 44.6 mm at D = 16 mm).

Initial state: the plant starts at rest (``lapcam.models.plant.rest_state``) for the
scenario's own start: the wall thickness at t = 0, the loop's initial gap ``D0_m`` and the
tissue parameters the scenario sets (``start_values`` of ``tissue.E1..4``/``tissue.eta1..4``),
so a stiffer tissue or a thinner wall does not begin with a jump.

Metrics (``summary.csv``, one row per run; the contact force is the plant's F_c, the truth,
not the sensor's reading)::

    min_Fc_N, max_Fc_N          extremes of F_c
    time_outside_band_s         time with F_c outside [F_min, F_max] (output grid)
    fall                        F_c below fall_force_N (contact lost: the pull no longer carries
                                the weight) or decoupled
    overload                    F_c above F_max
    decoupled                   |x_s - x| above the decoupling offset at any time
    settling_s                  time after which |F_c - F_final| <= tolerance (F_final: median
                                of the last 0.5 s); inf if it never settles
    rms_error_N                 RMS of F_c - set point
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from lapcam.pipeline.config import load_section
from lapcam.pipeline.files import atomic_write, write_metrics_json
from lapcam.models.errors import DataError, LapcamError, ParameterError

log = logging.getLogger(__name__)

SUMMARY_COLUMNS = ["scenario", "mode", "duration_s", "min_Fc_N", "max_Fc_N",
                   "time_outside_band_s", "fall", "overload", "decoupled", "settling_s",
                   "rms_error_N"]


@dataclass(frozen=True)
class ClosedLoopConfig:
    """The ``closed_loop:`` section of params.yaml (SI). ``workers``: processes running the
    scenarios in parallel (1: in this process); ``max_outside_band_fraction``: the closed
    loop's acceptance bound on time outside [F_min, F_max] (issue 5: 2 %), reported per run."""

    set_point_N: float = 2.0
    F_min_N: float = 0.5
    F_max_N: float = 5.0
    fall_force_N: float = 0.01
    decoupling_offset_m: float = 0.010
    settling_tolerance_N: float = 0.1
    loop_block: str = "loop"
    workers: int = 2
    max_outside_band_fraction: float = 0.02

    def __post_init__(self):
        if not (isinstance(self.workers, int) and not isinstance(self.workers, bool)
                and self.workers >= 1):
            raise ParameterError(f"closed_loop.workers must be an integer >= 1, got "
                                 f"{self.workers!r}")
        for name in ("F_min_N", "F_max_N", "set_point_N", "settling_tolerance_N",
                     "decoupling_offset_m", "max_outside_band_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ParameterError(f"closed_loop.{name} must be a finite number > 0, got "
                                     f"{v!r}")
        if not self.F_min_N < self.set_point_N < self.F_max_N:
            raise ParameterError(f"closed_loop: need F_min_N < set_point_N < F_max_N, got "
                                 f"{self.F_min_N}, {self.set_point_N}, {self.F_max_N}")


def _fmu_tissue_starts(system) -> dict:
    """The tissue parameters the scenario's FMU carries (``tissue.E1..4``, ``tissue.eta1..4``
    start values: Table I, or the fit when the FMUs were exported with ``--parameters``), so
    the rest state is computed for the tissue the FMU will simulate. Falls back to the plant's
    default tissue if no FMU declares them."""
    from lapcam.models.plant import default_plant_tissue
    chain = default_plant_tissue().chain
    out = {f"tissue.E{i}": chain.stiffness_N_per_m[i - 1] for i in range(1, 5)}
    out.update({f"tissue.eta{i}": chain.viscosity_Ns_per_m[i - 1] for i in range(1, 5)})
    for path in system.fmus.values():
        key = str(Path(path).resolve())
        if key not in _FMU_STARTS:
            from fmpy import read_model_description
            md = read_model_description(key)
            _FMU_STARTS[key] = {v.name: float(v.start) for v in md.modelVariables
                                if v.name in out and v.start is not None}
        found = _FMU_STARTS[key]
        if len(found) == len(out):
            return dict(found)
    return out


def _initial_rest_states(system, loop_name: str) -> dict:
    """State start values of the plant at rest for the scenario's start (module docstring)."""
    loop = next((b for b in system.blocks if b.name == loop_name), None)
    if loop is None:
        raise DataError(f"scenario has no block named {loop_name!r}", file=system.source)
    sv = system.start_values
    base = _fmu_tissue_starts(system)
    E = tuple(float(sv.get(f"tissue.E{i}", base[f"tissue.E{i}"])) for i in range(1, 5))
    eta = tuple(float(sv.get(f"tissue.eta{i}", base[f"tissue.eta{i}"])) for i in range(1, 5))
    H0 = float(system.inputs["plant.H"](0.0)) if "plant.H" in system.inputs \
        else float(sv.get("plant.H", 0.026))
    D0 = loop.arm.D0
    key = (E, eta, D0, H0)
    if key not in _REST_CACHE:
        x = plant_rest_state(E, eta, D0, H0)
        if x is None:
            raise DataError(f"no rest state at D = {D0 * 1e3:.1f} mm, H = {H0 * 1e3:.1f} mm: "
                            f"the capsule would fall at the start", file=system.source)
        plant = _CASE_CACHE["plant"].plant
        _REST_CACHE[key] = {v.name: float(xi) for v, xi in zip(plant.states, x)}
    return dict(_REST_CACHE[key])


def plant_rest_state(E, eta, D0_m: float, H0_m: float):
    """The plant's rest state (state vector) on a tissue chain (E1..4 [N/m], eta1..4 [N s/m])
    at gap D0 and wall H0, or None if the capsule falls.

    The tissue's E and eta are run-time parameters of the plant (symbols, as in its FMU), so
    one plant build per process serves every tissue: the rest state is solved with the
    tissue's values in p, the same equations as on a plant built with that chain (whose p0
    holds them; tests/test_sweep.py compares the two). Saves the plant build (~0.8 s) per
    patient of a sweep."""
    from lapcam.models.plant import rest_state
    from lapcam.pipeline.controller_design import PlantCase
    if "plant" not in _CASE_CACHE:
        _CASE_CACHE["plant"] = PlantCase.build()
    case = _CASE_CACHE["plant"]
    p = case.plant.p0()
    for i in range(4):
        p[case.plant.index("parameters", f"tissue.E{i + 1}")] = float(E[i])
        p[case.plant.index("parameters", f"tissue.eta{i + 1}")] = float(eta[i])
    return rest_state(case.plant, case.tissue, case.magnet, u=case.inputs(D0_m, H0_m), p=p)


# per process: one plant build for every tissue (see above); the closed and open runs of a
# scenario, and scenarios sharing a tissue and start, share the rest state (a worker runs many
# scenarios)
_CASE_CACHE: dict = {}
_REST_CACHE: dict = {}
_FMU_STARTS: dict = {}


def run_scenario(path: Path, mode: str, config: ClosedLoopConfig, progress: bool = False):
    """One run of a scenario file in ``mode`` "closed" or "open"; returns (CosimResult, row)."""
    from lapcam.pipeline.cosim import System, run
    system = System.from_yaml(path)
    loop = next((b for b in system.blocks if b.name == config.loop_block), None)
    if loop is None:
        raise DataError(f"no block named {config.loop_block!r}", file=str(path))
    loop.hold_gap = mode == "open"
    system.start_values.update(_initial_rest_states(system, config.loop_block))
    settings = system.run_settings
    stop = float(settings.get("stop_time_s", 2.0))
    result = run(system, stop, output_interval_s=float(settings.get("output_interval_s", 0.01)),
                 rtol=float(settings.get("rtol", 1e-6)), progress=progress)
    return result, summarise(path.stem, mode, result, config)


def summarise(scenario: str, mode: str, result, config: ClosedLoopConfig) -> dict:
    t = np.asarray(result.time_s)
    F = np.asarray(result["plant.F_c"])
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2] if len(t) > 1 else 0.0))
    outside = (F < config.F_min_N) | (F > config.F_max_N)
    offset = np.abs(np.asarray(result[f"{config.loop_block}.x_s"]) - np.asarray(result["plant.x"]))
    decoupled = bool(np.any(offset > config.decoupling_offset_m))
    final = float(np.median(F[t >= t[-1] - 0.5]))
    bad = np.nonzero(np.abs(F - final) > config.settling_tolerance_N)[0]
    settling = 0.0 if bad.size == 0 else (math.inf if bad[-1] == len(t) - 1 else float(t[bad[-1] + 1]))
    return {"scenario": scenario, "mode": mode, "duration_s": float(t[-1] - t[0]),
            "min_Fc_N": float(np.min(F)), "max_Fc_N": float(np.max(F)),
            "time_outside_band_s": float(np.sum(dt[outside])),
            "fall": bool(np.min(F) < config.fall_force_N or decoupled),
            "overload": bool(np.max(F) > config.F_max_N), "decoupled": decoupled,
            "settling_s": settling,
            "rms_error_N": float(np.sqrt(np.mean((F - config.set_point_N) ** 2)))}


def scenario_files(folder: Path) -> list[Path]:
    files = sorted(p for p in Path(folder).glob("*.yaml") if p.name != "system.yaml")
    if not files:
        raise DataError("no scenario files (*.yaml besides system.yaml)", file=str(folder))
    return files


def write_summary(rows: list[dict], path: Path) -> None:
    frame = pd.DataFrame(rows, columns=SUMMARY_COLUMNS)
    for c in ("fall", "overload", "decoupled"):
        frame[c] = frame[c].map(lambda b: "true" if b else "false")
    atomic_write(path, lambda tmp: frame.to_csv(tmp, index=False, float_format="%.6g"))
    # The same table for `dvc metrics show/diff` (DVC reads JSON, not CSV).
    write_metrics_json(Path(path).with_suffix(".json"), rows, ["scenario", "mode"],
                       SUMMARY_COLUMNS[2:])


def plot_run(runs: dict, scenario: str, config: ClosedLoopConfig, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), dpi=100, sharex=True)
    for mode, label, c in (("closed", "closed loop", "tab:blue"), ("open", "D held (open)", "tab:red")):
        if mode not in runs:
            continue
        res = runs[mode]
        a.plot(res.time_s, res["plant.F_c"], color=c, lw=1, label=label)
        b.plot(res.time_s, np.asarray(res[f"{config.loop_block}.D"]) * 1e3, color=c, lw=1)
    a.axhspan(config.F_min_N, config.F_max_N, color="g", alpha=0.08)
    a.axhline(config.set_point_N, color="k", lw=0.5, ls=":")
    a.set_ylabel("F_c [N]")
    b.set_ylabel("D [mm]")
    b.set_xlabel("time [s]")
    a.legend(fontsize=8)
    a.set_title(f"{scenario}: contact force, band [F_min, F_max]", fontsize=9)
    for ax in (a, b):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenarios", type=Path, default=Path("experiments/closed_loop"),
                        help="folder of scenario files (default: experiments/closed_loop)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder: summary.csv (every scenario x mode), "
                             "<scenario>_<mode>.h5, <scenario>.png")
    parser.add_argument("--only", nargs="*", default=None, help="scenario names to run")
    parser.add_argument("--modes", nargs="+", default=["closed", "open"],
                        choices=["closed", "open"], help="which runs (default: both)")
    parser.add_argument("--workers", type=int, default=None,
                        help="parallel processes (default: params.yaml closed_loop.workers)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="parameter file; its `closed_loop:` section")


def load_trace(path: Path):
    """A run's HDF5 file (``CosimResult.to_hdf5`` layout) back as a CosimResult."""
    import h5py
    from lapcam.pipeline.cosim import CosimResult
    with h5py.File(path, "r") as f:
        t = np.asarray(f["time_s"])
        signals = {k: np.asarray(f[k]) for k in f.keys() if k != "time_s"}
        units = {k: str(f[k].attrs.get("unit", "")) for k in signals}
    return CosimResult(t, signals, units)


def _run_one(path: str, mode: str, config: ClosedLoopConfig, out_dir: str) -> dict:
    """One run in a worker process: simulate, write ``<scenario>_<mode>.h5``, return the row
    and the wall times (the whole run, and the master's integration alone)."""
    import time
    t0 = time.perf_counter()
    res, row = run_scenario(Path(path), mode, config)
    res.to_hdf5(Path(out_dir) / f"{Path(path).stem}_{mode}.h5")
    return {"row": row, "wall_s": time.perf_counter() - t0,
            "master_wall_s": float(res.stats.get("wall_time_s", math.nan))}


def _estimated_cost(path: Path) -> float:
    """Simulated time of a scenario (longest first balances the pool)."""
    from lapcam.pipeline.cosim import System
    try:
        return float(System.from_yaml(path).run_settings.get("stop_time_s", 2.0))
    except LapcamError:
        return 0.0


def _ordered(rows: list[dict]) -> list[dict]:
    order = {"closed": 0, "open": 1}
    return sorted(rows, key=lambda r: (r["scenario"], order.get(r["mode"], 2)))


def run_all(files: list[Path], modes, config: ClosedLoopConfig, out_dir: Path,
            workers: int, report=print) -> tuple[list[dict], list[str]]:
    """Every file x mode, on ``workers`` processes (spawned, one BLAS thread each); the
    summary is rewritten after every finished run, so an interrupted stage keeps what ran.
    Returns (rows in scenario/mode order, failures as text)."""
    import os
    import time
    from concurrent.futures import as_completed
    from lapcam.pipeline.parallel import process_pool
    tasks = sorted(((p, m) for p in files for m in modes),
                   key=lambda pm: -_estimated_cost(pm[0]))
    rows, failures = [], []
    start = time.perf_counter()

    def done(path, mode, out):
        rows.append(out["row"])
        r = out["row"]
        report(f"{r['scenario']:<18} {mode:<6} {out['wall_s']:6.1f} s wall (master "
               f"{out['master_wall_s']:.1f} s): F_c {r['min_Fc_N']:.3f}..{r['max_Fc_N']:.3f} N, "
               f"outside band {r['time_outside_band_s']:.2f} s, fall {r['fall']}, overload "
               f"{r['overload']}, decoupled {r['decoupled']}")
        write_summary(_ordered(rows), out_dir / "summary.csv")

    if workers <= 1:
        for path, mode in tasks:
            try:
                done(path, mode, _run_one(str(path), mode, config, str(out_dir)))
            except LapcamError as exc:
                failures.append(f"{path.stem} {mode}: {exc}")
                report(f"{path.stem:<18} {mode:<6} FAILED: {exc}")
    else:
        with process_pool(workers) as pool:
            futures = {pool.submit(_run_one, str(p), m, config, str(out_dir)): (p, m)
                       for p, m in tasks}
            for fut in as_completed(futures):
                path, mode = futures[fut]
                try:
                    done(path, mode, fut.result())
                except LapcamError as exc:
                    failures.append(f"{path.stem} {mode}: {exc}")
                    report(f"{path.stem:<18} {mode:<6} FAILED: {exc}")
    report(f"closed-loop: {len(rows)} runs on {workers} worker(s) in "
           f"{time.perf_counter() - start:.1f} s wall")
    return _ordered(rows), failures


def run_stage(args: argparse.Namespace) -> int:
    config = load_section(args.params, "closed_loop", ClosedLoopConfig)
    workers = config.workers if args.workers is None else int(args.workers)
    if workers < 1:
        raise ParameterError(f"--workers must be >= 1, got {workers}")
    args.out.mkdir(parents=True, exist_ok=True)
    files = [p for p in scenario_files(args.scenarios) if not args.only or p.stem in args.only]
    if args.only:
        unknown = sorted(set(args.only) - {p.stem for p in files})
        if unknown:
            raise DataError(f"no scenario file(s) named {unknown}", file=str(args.scenarios))
    rows, failures = run_all(files, args.modes, config, args.out, workers)
    for path in files:
        runs = {m: load_trace(args.out / f"{path.stem}_{m}.h5") for m in args.modes
                if (args.out / f"{path.stem}_{m}.h5").is_file()}
        if runs:
            plot_run(runs, path.stem, config, args.out / f"{path.stem}.png")
    limit = config.max_outside_band_fraction
    for r in rows:
        if r["mode"] == "closed":
            frac = r["time_outside_band_s"] / r["duration_s"]
            ok = not r["fall"] and not r["overload"] and frac <= limit
            print(f"  {r['scenario']:<18} closed loop: {'meets' if ok else 'FAILS'} no fall / "
                  f"no overload / <= {100 * limit:g} % outside the band ({100 * frac:.2f} %)")
    if failures:
        raise LapcamError(f"{len(failures)} run(s) failed (the summary holds the others): "
                          + "; ".join(failures))
    return 0


run = run_stage
