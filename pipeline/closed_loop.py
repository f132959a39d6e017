"""Stage ``lapcam closed-loop``: the force controller against the open-loop alternative.

Every scenario file in ``experiments/closed_loop/`` (except ``system.yaml``) is a
co-simulation experiment (``lapcam.pipeline.cosim``: Plant.fmu, the FlexiForce block and the
:class:`lapcam.pipeline.controller.ForceControlLoop` block). Each runs twice: ``closed`` (as
written) and ``open`` (the loop block's ``hold_gap``: D held at its start value, no interlock,
no stop of the motion plan).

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

from lapcam.models.parameters import VoigtChain
from lapcam.pipeline.config import load_section
from lapcam.pipeline.files import atomic_write
from lapcam.pipeline.errors import DataError

log = logging.getLogger(__name__)

SUMMARY_COLUMNS = ["scenario", "mode", "duration_s", "min_Fc_N", "max_Fc_N",
                   "time_outside_band_s", "fall", "overload", "decoupled", "settling_s",
                   "rms_error_N"]


@dataclass(frozen=True)
class ClosedLoopConfig:
    """The ``closed_loop:`` section of params.yaml (SI)."""

    set_point_N: float = 2.0
    F_min_N: float = 0.5
    F_max_N: float = 5.0
    fall_force_N: float = 0.01
    decoupling_offset_m: float = 0.010
    settling_tolerance_N: float = 0.1
    loop_block: str = "loop"


def _initial_rest_states(system, loop_name: str) -> dict:
    """State start values of the plant at rest for the scenario's start (module docstring)."""
    from lapcam.pipeline.controller_design import PlantCase
    loop = next((b for b in system.blocks if b.name == loop_name), None)
    if loop is None:
        raise DataError(f"scenario has no block named {loop_name!r}", file=system.source)
    sv = system.start_values
    base = PlantCase.build().params.tissue.chain
    E = tuple(float(sv.get(f"tissue.E{i}", base.stiffness_N_per_m[i - 1])) for i in range(1, 5))
    eta = tuple(float(sv.get(f"tissue.eta{i}", base.viscosity_Ns_per_m[i - 1]))
                for i in range(1, 5))
    case = PlantCase.build(VoigtChain(E, eta))
    H0 = float(system.inputs["plant.H"](0.0)) if "plant.H" in system.inputs \
        else float(sv.get("plant.H", 0.026))
    D0 = loop.arm.D0
    rest = case.rest(D0, H0)
    if rest is None:
        raise DataError(f"no rest state at D = {D0 * 1e3:.1f} mm, H = {H0 * 1e3:.1f} mm: the "
                        f"capsule would fall at the start", file=system.source)
    return {v.name: float(x) for v, x in zip(case.plant.states, rest[0])}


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
                        help="output folder: summary.csv, <scenario>_<mode>.h5, <scenario>.png")
    parser.add_argument("--only", nargs="*", default=None, help="scenario names to run")
    parser.add_argument("--modes", nargs="+", default=["closed", "open"],
                        choices=["closed", "open"], help="which runs (default: both)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="parameter file; its `closed_loop:` section")


def run_stage(args: argparse.Namespace) -> int:
    config = load_section(args.params, "closed_loop", ClosedLoopConfig)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for path in scenario_files(args.scenarios):
        if args.only and path.stem not in args.only:
            continue
        runs = {}
        for mode in args.modes:
            res, row = run_scenario(path, mode, config)
            res.to_hdf5(args.out / f"{path.stem}_{mode}.h5")
            runs[mode] = res
            rows.append(row)
            log.info("%-22s %-6s min %.3f max %.3f N, outside %.3f s, fall %s, overload %s, "
                     "decoupled %s, settling %.2f s, rms %.3f N (%.1f s wall)", row["scenario"],
                     mode, row["min_Fc_N"], row["max_Fc_N"], row["time_outside_band_s"],
                     row["fall"], row["overload"], row["decoupled"], row["settling_s"],
                     row["rms_error_N"], res.stats.get("wall_time_s", math.nan))
        plot_run(runs, path.stem, config, args.out / f"{path.stem}.png")
        write_summary(rows, args.out / "summary.csv")      # after every scenario: partial runs count
    return 0


run = run_stage
