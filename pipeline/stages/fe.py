"""Stage ``lapcam fe``: the open finite-element study (docs/models.md 2.7) against the bed and the
paper's closed form (docs/models.md 2.8).

``lapcam fe --out results/fe [--fit-table results/fit/parameters.csv] [--only GROUP ...]
[--interaction results/interaction/summary.csv] [--params params.yaml]``

Run groups (``--only``; default all): ``creep`` (the specimen creep test at every load row),
``linear_speed`` (Fig. 4a: 5 N at 10-100 mm/s), ``normal_force`` (Fig. 4b: 1-5 N at 50 mm/s),
``thickness`` (2 N at 50 mm/s on the study's wall thicknesses), ``indentation`` (the capsule
pressed at rest by each of ``fe.indentation_forces_N`` for ``fe.indentation_duration_s``, project's
reading), ``verification`` (Hertz, mesh, time-step and domain-length checks). Fig. 4 runs are made under both readings of eta
(experiments ``linear_speed``/``normal_force`` with the project's reading: the fitted file if
given, else Table I; ``*_tau_s``: Table I with eta read as tau). A group's rows replace that
group's rows in the output files; the other groups' rows are kept.

Every capsule and indentation run is repeated with the reduced layer model
(models/tissue_layer.py on the grid ``fe.layer_grid``, run as the FE was:
models/tissue_layer_fe.py), in ``fe.layer_workers`` processes beside the FE (0: in the stage's
process after it); the bed's depth at rest is its quasi-static creep (models/rig.py).

Outputs in ``--out`` (all through atomic_write, as one unit: every file this run writes is new,
or, after a failure on the way such as a full disk, every one as it was):
    summary.csv          the bed's summary columns plus wall_thickness_mm, one row per run
                         (settled values; creep: the specimen's compression at the test's end)
    runs.csv             per run: settle time, settled flag, drift, penetration, wall time
    verification.csv     check, quantity, fe, reference, relative_error
    comparison.csv       per capsule run (Fig. 4 under both readings, wall thickness) and per
                         indentation run and sample time (``time_s``): FE, bed, closed-form
                         and layer-model depth and forces, the ratios to the FE
    layer.csv            the layer model's settled values per capsule run (the columns
                         comparison.csv takes from it)
    indentation.csv      per indentation run, every FE sample: FE, layer and bed depth
    calibration.csv      the bed's stiffness factor fitted to the FE, per reading
    closed_form_choices.csv  each alternative reading of Eqs. 2-4 against the decided one
    timeseries.h5        /<experiment>/<run>/time_s and the recorded signals (unit attributes)
    fig4a.png, fig4b.png, thickness.png, creep.png, indentation.png
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import sys
import time
from contextlib import ExitStack, contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, LapcamError, ParameterError
from lapcam.models.fe.comparison import (
    COMPARISON_COLUMNS,
    calibration_rows,
    comparison_rows,
)
from lapcam.models.fe.config import EXPERIMENT_GROUP, GROUPS, FEConfig, check_group
from lapcam.models.fe.experiments import (
    RUN_COLUMNS,
    SUMMARY_COLUMNS,
    VERIFICATION_COLUMNS,
    capsule_runs,
    creep_group,
    indentation_run_row,
    indentation_runs,
    indentation_sample_times,
    indentation_summary_row,
    load_chains,
    needed_loads,
    run_capsules,
    run_indentation,
    run_row,
    summary_row,
    tissue_flags,
    verification_group,
)
from lapcam.models.parameters import warn_extrapolated
from lapcam.pipeline.config import add_fit_table_argument
from lapcam.pipeline.cost import (
    ALLOW_LONG_OPTION,
    RECORD_LIMIT_BYTES,
    add_allow_long_argument,
    check_work,
)
from lapcam.pipeline.files import (
    all_or_nothing,
    atomic_write,
    add_timings_argument,
    check_output_folder,
    check_timings_folder,
    pending,
    read_timings,
    save_png,
    write_csv_rows,
    write_timings,
)

log = logging.getLogger(__name__)

LAYER_COLUMNS = ("experiment", "normal_force_N", "speed_m_per_s", "wall_thickness_mm", "grid",
                 "model_depth_mm", "model_horizontal_force_N", "model_pressure_drag_N",
                 "model_friction_N", "model_normal_force_N", "speed_ramp_s",
                 "chain_elements_left_out")

INDENTATION_COLUMNS = ("experiment", "normal_force_N", "time_s", "fe_depth_mm",
                       "model_depth_mm", "model_over_fe_depth", "bed_depth_mm",
                       "tissue_extrapolated", "tissue_from_load_N")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="results folder")
    add_timings_argument(parser, "fe")
    add_fit_table_argument(parser, "a fit's parameters.csv for the project's reading of eta "
                                   "(default: Table I)")
    parser.add_argument("--only", nargs="+", default=None, metavar="GROUP",
                        help=f"run groups, any of {', '.join(GROUPS)} (default: all)")
    parser.add_argument("--interaction", type=Path,
                        default=Path("results/interaction/summary.csv"),
                        help="the bed's interaction summary (figures and report; optional)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="parameter file; its `fe:` section")
    add_allow_long_argument(parser, "start a study whose mesh and steps make more than 1000 "
                                    "times the default's work, or whose strip matrices take "
                                    "more than 4 GiB (refused otherwise, with the estimate)")


def check_study_cost(args, config: FEConfig, runs) -> None:
    """Refuse, before any kernel is built, a study whose discretisation makes the capsule runs
    more than a thousand times the defaults' work (strip nodes^2 x steps, :func:`run_cost`) or
    whose largest strip matrix would not fit in memory (:data:`RECORD_LIMIT_BYTES`), unless
    ``--allow-long-run``."""
    from lapcam.models.fe.study import run_cost
    if not runs:
        return
    allow = getattr(args, "allow_long_run", False)
    disc, default = config.discretisation(), FEConfig().discretisation()
    costs = [run_cost(r, disc) for r in runs]
    check_work(f"{args.params}: fe.h_surface_m = {disc.h_surface_m:g} m, fe.travel_step_m = "
               f"{disc.travel_step_m:g} m, fe.dt_first_s = {disc.dt_first_s:g} s, "
               f"fe.dt_max_s = {disc.dt_max_s:g} s", "strip nodes^2 x steps in the capsule runs",
               sum(w for w, _ in costs), sum(run_cost(r, default)[0] for r in runs),
               "whose study takes 3-6 min", allow,
               advice="coarsen the mesh or the steps")
    need = max(b for _, b in costs)
    if need > RECORD_LIMIT_BYTES and not allow:
        raise ParameterError(f"{args.params}: fe.h_surface_m = {disc.h_surface_m:g} m: a capsule "
                             f"run's surface strip matrix takes {need / 2**30:.3g} GiB of memory, "
                             f"more than the {RECORD_LIMIT_BYTES / 2**30:g} GiB limit; give a "
                             f"larger fe.h_surface_m, or {ALLOW_LONG_OPTION} to start it anyway")


def parse_groups(only) -> tuple[str, ...]:
    if only is None:
        return GROUPS
    bad = [g for g in only if g not in GROUPS]
    if bad:
        import difflib
        hints = {g: difflib.get_close_matches(g, GROUPS, 1) for g in bad}
        raise ParameterError(f"--only: unknown run group(s) {bad}"
                             + "".join(f" ({g!r}: did you mean {h[0]!r}?)"
                                       for g, h in hints.items() if h)
                             + f"; expected some of {list(GROUPS)}")
    return tuple(g for g in GROUPS if g in only)


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def merge(old: list[dict], new: list[dict], group_of, groups) -> list[dict]:
    """Old rows of other groups, then the new ones, in group order (stable within a group)."""
    kept = [r for r in old if group_of(r) not in groups]
    merged = kept + new
    order = {g: i for i, g in enumerate(GROUPS)}
    return sorted(merged, key=lambda r: order.get(group_of(r), len(GROUPS)))


def write_timeseries(path: Path, items, replace_experiments) -> None:
    """Merge: experiments in ``replace_experiments`` are rewritten, others copied over."""
    import h5py

    def write(tmp):
        with h5py.File(tmp, "w", track_order=True) as out:
            if path.exists():
                with h5py.File(path, "r") as old:
                    for name in old:
                        if name not in replace_experiments:
                            old.copy(old[name], out, name=name)
            for experiment, label, series, attrs in items:
                g = out.require_group(experiment).create_group(label, track_order=True)
                for k, v in attrs.items():
                    g.attrs[k] = v
                for k, v in series.items():
                    if k.startswith("_"):
                        continue
                    ds = g.create_dataset(k, data=np.asarray(v), track_times=False)
                    ds.attrs["unit"] = _unit(k)
    atomic_write(path, write)


def _unit(name: str) -> str:
    from lapcam.models.fe.study import RECORDED_UNITS
    return RECORDED_UNITS.get(name, "m" if name.endswith("_m") else "s" if name.endswith("_s")
                              else "1")


def _savefig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt
    try:
        atomic_write(path, lambda tmp: save_png(fig, tmp, dpi=110))
    finally:
        plt.close(fig)


def plot_fig4(path: Path, h5path: Path, experiments, comparison, title, label_of) -> None:
    """Horizontal force against time, FE solid; the bed's steady value dashed, same colour."""
    import h5py
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(experiments), figsize=(6.0 * len(experiments), 4.0),
                             squeeze=False)
    with h5py.File(h5path, "r") as h5:
        for ax, exp in zip(axes[0], experiments):
            if exp not in h5:
                ax.set_visible(False)
                continue
            labels = sorted(h5[exp], key=lambda k: (h5[exp][k].attrs["normal_force_N"],
                                                    h5[exp][k].attrs["speed_m_per_s"],
                                                    h5[exp][k].attrs["thickness_m"]))
            for label in labels:
                g = h5[exp][label]
                t, fx = g["time_s"][()], g["F_x_N"][()]
                # the nodal contact edges jump from node to node (about 1 % of F_x): the
                # running mean over 1 mm of travel, as the settle criterion uses, is drawn
                moving = t > g.attrs["indentation_s"]
                steps = max(1, int(round(0.001 / (g.attrs["travel_m"] / max(moving.sum(), 1)))))
                smooth = fx.copy()
                if moving.sum() > steps:
                    kernel = np.ones(steps) / steps
                    m = np.convolve(fx[moving], kernel, mode="valid")
                    smooth = np.concatenate([fx[~moving], m])
                    t = np.concatenate([t[~moving], t[moving][steps - 1:]])
                line, = ax.plot(t, smooth, lw=1.1, label=label_of(g.attrs))
                bed = [c for c in comparison if c["experiment"] == exp
                       and abs(float(c["normal_force_N"]) - g.attrs["normal_force_N"]) < 1e-9
                       and abs(float(c["speed_m_per_s"]) - g.attrs["speed_m_per_s"]) < 1e-12]
                if bed:
                    t = g["time_s"][()]
                    ax.hlines(float(bed[0]["bed_horizontal_force_N"]), g.attrs["indentation_s"],
                              t[-1], colors=line.get_color(), linestyles="--", lw=0.9)
                    rig_fx = float(bed[0].get("bed_rig_horizontal_force_N", "nan") or "nan")
                    if math.isfinite(rig_fx):
                        ax.plot([t[-1]], [rig_fx], "o", mfc="none", color=line.get_color(),
                                ms=5)
            has_bed = any(c["experiment"] == exp for c in comparison)
            ax.set_title(f"{exp}: FE (solid, 1 mm running mean)"
                         + (", bed steady (dashed),\nbed rig run's end (circle)" if has_bed
                            else "\n(the bed has no wall thickness)"), fontsize=8)
            ax.set_xlabel("time [s]")
            ax.set_ylabel("horizontal force [N]")
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _savefig(fig, path)


def plot_creep(path: Path, h5path: Path) -> None:
    import h5py
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    with h5py.File(h5path, "r") as h5:
        if "creep" in h5:
            for label in h5["creep"]:
                g = h5["creep"][label]
                line, = ax.plot(g["time_s"][()], 1e3 * g["displacement_m"][()], lw=1.2,
                                label=f"{g.attrs['normal_force_N']:g} N")
                ax.plot(g["time_s"][()], 1e3 * g["eq1_displacement_m"][()], "k:", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("specimen compression [mm]")
    ax.set_title("Specimen creep test, FE (uniaxial stress; solid) and Eq. (1) (dotted)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    _savefig(fig, path)


def plot_indentation(path: Path, rows: list[dict], grid: str) -> None:
    """Depth against time at rest, one colour per force: FE solid, layer model dashed, bed
    dotted (left, log time); the layer model over the FE (right)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax, axr) = plt.subplots(1, 2, figsize=(11.0, 4.0))
    forces = sorted({float(r["normal_force_N"]) for r in rows})
    for F in forces:
        sel = sorted((r for r in rows if float(r["normal_force_N"]) == F),
                     key=lambda r: float(r["time_s"]))
        t = np.array([float(r["time_s"]) for r in sel])

        def col(key):
            return np.array([float(r[key]) if r[key] not in ("", None) else np.nan
                             for r in sel])
        line, = ax.plot(t, col("fe_depth_mm"), lw=1.3, label=f"{F:g} N")
        ax.plot(t, col("model_depth_mm"), "--", lw=1.0, color=line.get_color())
        ax.plot(t, col("bed_depth_mm"), ":", lw=1.0, color=line.get_color())
        axr.plot(t, col("model_over_fe_depth"), lw=1.1, color=line.get_color(), label=f"{F:g} N")
    ax.set_xscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("depth [mm]")
    ax.set_title("Pressed at rest: FE (solid), layer model (dashed), bed (dotted)", fontsize=9)
    axr.set_xscale("log")
    axr.set_xlabel("time [s]")
    axr.set_ylabel("layer model depth / FE depth [1]")
    axr.set_title(f"layer model ({grid} grid) over the FE, every FE sample", fontsize=9)
    for a in (ax, axr):
        a.grid(alpha=0.3, which="both")
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.tight_layout()
    _savefig(fig, path)


class LayerRuns:
    """The layer model on the FE's runs (models/tissue_layer_fe.layer_job), in ``workers``
    processes started at once so that they run beside the FE, or (0) in this process when the
    results are asked for. Runs that differ only in their experiment's name (the wall-thickness
    run on the Fig. 4 wall and its Fig. 4(b) twin) are computed once. One worker process runs
    its jobs in order, so it builds the grid's kernels once."""

    def __init__(self, jobs, grid: str, workers: int):
        from lapcam.models.tissue_layer_fe import layer_job
        self.jobs, self.grid, self.pool, self.futures = list(jobs), grid, None, []
        self.unique, self.index = [], []
        seen = {}
        for run_, times in self.jobs:
            key = (replace(run_, experiment=""), None if times is None else tuple(times))
            if key not in seen:
                seen[key] = len(self.unique)
                self.unique.append((run_, times))
            self.index.append(seen[key])
        self._stack = ExitStack()
        if workers > 0 and self.unique:
            from lapcam.pipeline.parallel import process_pool      # single-threaded workers
            self.pool = self._stack.enter_context(process_pool(workers))
            self.futures = [self.pool.submit(layer_job, run_, grid, times)
                            for run_, times in self.unique]

    def results(self) -> list[dict]:
        """One result per job, in the jobs' order (a twin's copy carries its own experiment)."""
        from lapcam.models.tissue_layer_fe import layer_job
        t0 = time.perf_counter()
        done = []
        try:
            for k, (run_, times) in enumerate(self.unique):
                res = self.futures[k].result() if self.pool else layer_job(run_, self.grid,
                                                                             times)
                done.append(res)
                if res["chain_elements_left_out"]:
                    log.warning("layer model on %s/%s: chain element(s) %s left out (outside "
                                "the tissue model's parameter range, negligible compliance; "
                                "models/tissue_layer_fe.model_chain)", run_.experiment,
                                run_.label, res["chain_elements_left_out"])
                log.info("layer model (%s grid) %s/%s: %s; %.1f s", self.grid, run_.experiment,
                         run_.label, (f"depth {res['model_depth_mm']:.4f} mm, F_x "
                                      f"{res['model_horizontal_force_N']:.4f} N")
                         + (f" (speed ramp {1e3 * res['speed_ramp_s']:g} ms after a CVODES "
                            f"failure)" if res["speed_ramp_s"] > 0.011 else "")
                         if times is None else f"depth at {res['time_s'][-1]:g} s "
                                               f"{1e3 * res['depth_m'][-1]:.4f} mm",
                         res["wall_s"])
        except BaseException:
            self.abort()
            raise
        self.close()
        if self.pool is not None:
            log.info("layer model: waited %.1f s for the worker after the FE",
                     time.perf_counter() - t0)
        out = []
        for (run_, _), i in zip(self.jobs, self.index):
            twin = self.unique[i][0] is not run_
            out.append(dict(done[i], experiment=run_.experiment, wall_s=0.0) if twin
                       else done[i])
        return out

    def close(self) -> None:
        """Wait for the workers and end them (their jobs are done once results() returned)."""
        self._stack.close()

    def abort(self) -> None:
        """On an error (or an interrupt): stop the workers at once, pending jobs cancelled."""
        stack, self._stack = self._stack, ExitStack()
        stack.__exit__(*sys.exc_info())


def indentation_rows(run_, series, model, chains) -> list[dict]:
    """indentation.csv's rows of one run: every FE sample after t = 0 with the layer model at
    the same instants (``model`` None: not run, empty) and the bed's quasi-static creep (rigid
    contact, no inertia)."""
    from lapcam.models.rig import quasi_static_creep
    from lapcam.models.tissue import TissueParams
    t = series["time_s"]
    if model is None:                                  # fe.layer_grid: none
        model = {"time_s": t, "depth_m": np.full(len(t), np.nan)}
    if not np.array_equal(model["time_s"], t):
        raise LapcamError(f"fe indentation/{run_.label}: the layer model's samples are not the "
                          f"FE's")
    bed = quasi_static_creep(TissueParams(chain=run_.chain, radius_m=run_.radius_m,
                                          length_m=run_.length_m), run_.normal_force_N, t)
    flags = tissue_flags(run_.experiment, run_.normal_force_N, chains)
    rows = []
    for k in range(1, len(t)):
        fe_mm, model_mm = 1e3 * float(series["delta_m"][k]), 1e3 * float(model["depth_m"][k])
        rows.append({"experiment": run_.experiment, "normal_force_N": run_.normal_force_N,
                     "time_s": float(t[k]), "fe_depth_mm": fe_mm, "model_depth_mm": model_mm,
                     "model_over_fe_depth": model_mm / fe_mm, "bed_depth_mm": 1e3 * float(bed[k]),
                     **flags})
    return rows


@contextmanager
def single_threaded_blas():
    """OpenBLAS (numpy's and scipy's scipy-openblas, already loaded) on one thread while the
    stage runs, its thread count restored afterwards. The FE's per-step algebra is small dense
    products and solves (a contact of 40-90 nodes): on the 2-core machine, with the layer
    model's worker on the other core, two BLAS threads made the 4 N and 6 N indentation runs
    28-37 s each against 2.2-3.3 s at 0.5-2 N; one thread: a 2 s press at 4 N in 0.22 s against
    1.73 s (cProfile, the same machine). The libraries are found in the process's memory map
    (Linux); elsewhere this does nothing."""
    import ctypes
    setters = []
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({line.split()[-1] for line in fh if "openblas" in line.lower()
                            and line.split()[-1].endswith(".so")})
    except OSError:
        paths = []
    for path in paths:
        lib = ctypes.CDLL(path)
        for base in ("scipy_openblas_%s_num_threads64_", "scipy_openblas_%s_num_threads",
                     "openblas_%s_num_threads"):
            get, put = getattr(lib, base % "get", None), getattr(lib, base % "set", None)
            if get is not None and put is not None:
                setters.append((put, int(get())))
                put(1)
                break
    try:
        yield
    finally:
        for put, n in setters:
            put(n)


def run(args: argparse.Namespace) -> int:
    from lapcam.pipeline.config import load_section
    logging.getLogger("skfem").setLevel(logging.WARNING)     # one line per assembly otherwise
    from lapcam.models.fe.study import KernelCache
    started = time.perf_counter()
    config = load_section(args.params, "fe", FEConfig)
    check_output_folder(args.out)
    check_timings_folder(args.timings)
    groups = parse_groups(args.only)
    if args.fit_table is not None and not Path(args.fit_table).exists():
        raise DataError("parameter file not found; run `lapcam fit` first or leave out "
                        "--fit-table", file=args.fit_table)
    chains = load_chains(args.fit_table, config)
    runs = capsule_runs(config, chains, groups)      # validates every run before computing
    rests = indentation_runs(config, chains) if "indentation" in groups else []
    check_study_cost(args, config, runs)
    warn_extrapolated(log, "FE runs", needed_loads(runs + rests, groups), chains["kNs_per_m"])
    out = Path(args.out)
    kernels = KernelCache()
    disc = config.discretisation()
    layer = LayerRuns([] if config.layer_grid == "none" else
                      [(r, None) for r in runs]
                      + [(r, indentation_sample_times(r, disc)) for r in rests],
                      config.layer_grid, config.layer_workers)
    try:
        with single_threaded_blas():
            return _run(args, config, groups, chains, runs, rests, out, kernels, layer,
                        started)
    except BaseException:
        layer.abort()
        raise
    finally:
        layer.close()


def _run(args, config, groups, chains, runs, rests, out, kernels, layer, started) -> int:
    summary_new, checks_new, runs_new, h5_items = [], [], [], []
    if "creep" in groups:
        s, c, series = creep_group(config, chains)
        summary_new += s
        checks_new += c
        h5_items += [(e, lab, ser, {k: v for k, v in attrs.items() if k != "wall_s"})
                     for e, lab, ser, attrs in series]           # times: the timing file
        runs_new += [{"experiment": e, "run": lab, "eta_reading": attrs["eta_reading"],
                      "steps": len(ser["time_s"]) - 1, "wall_s": attrs["wall_s"]}
                     for e, lab, ser, attrs in series]
        worst = max(abs(r["relative_error"]) for r in c)
        log.info("creep: %d loads x 2 readings, largest deviation from Eq. (1) %.3f %%",
                 len(c) // 4, 100 * worst)
    for run_, series, steady, wall in run_capsules(runs, config, kernels):
        summary_new.append(summary_row(run_, steady))
        runs_new.append(run_row(run_, series, steady, wall))
        h5_items.append((run_.experiment, run_.label, series,
                         {"normal_force_N": run_.normal_force_N,
                          "speed_m_per_s": run_.speed_m_per_s,
                          "indentation_s": run_.indentation_s, "travel_m": run_.travel_m,
                          "thickness_m": run_.thickness_m, "eta_reading": run_.eta_reading,
                          "E_N_per_m": np.array(run_.chain.stiffness_N_per_m),
                          "eta_Ns_per_m": np.array(run_.chain.viscosity_Ns_per_m)}))
    fe_rests = []
    for run_ in rests:
        series, wall = run_indentation(run_, config, kernels)
        fe_rests.append((run_, series))
        summary_new.append(indentation_summary_row(run_, series))
        runs_new.append(indentation_run_row(run_, series, wall))
        h5_items.append((run_.experiment, run_.label, series,
                         {"normal_force_N": run_.normal_force_N, "speed_m_per_s": 0.0,
                          "indentation_s": run_.indentation_s, "travel_m": 0.0,
                          "thickness_m": run_.thickness_m, "eta_reading": run_.eta_reading,
                          "E_N_per_m": np.array(run_.chain.stiffness_N_per_m),
                          "eta_Ns_per_m": np.array(run_.chain.viscosity_Ns_per_m)}))
        log.info("%s/%s: depth %.4f mm at %g s; %.1f s wall", run_.experiment, run_.label,
                 1e3 * series["delta_m"][-1], series["time_s"][-1], wall)
    if "verification" in groups:
        c, r = verification_group(config, chains, kernels)
        checks_new += c
        runs_new += r
    # the layer model's runs (beside the FE in worker processes: ready, or waited for here)
    t_layer = time.perf_counter()
    layer_results = layer.results()
    layer_wait_s = time.perf_counter() - t_layer
    layer_new = [r for r in layer_results if "time_s" not in r]
    models = layer_results[len(layer_new):] or [None] * len(fe_rests)     # none: not run
    indentation_new = []
    for (run_, series), model in zip(fe_rests, models):
        indentation_new += indentation_rows(run_, series, model, chains)
    # merge with the other groups' rows and write
    summary = merge(read_rows(out / "summary.csv"), summary_new,
                    lambda r: EXPERIMENT_GROUP.get(r["experiment"], "?"), groups)
    runs_rows = merge(read_rows(out / "runs.csv"), runs_new,
                      lambda r: EXPERIMENT_GROUP.get(r["experiment"].replace("_tau_s", ""),
                                                     "verification"), groups)
    checks = merge(read_rows(out / "verification.csv"), checks_new,
                   lambda r: check_group(r["check"]), groups)
    rig = read_rows(Path(args.interaction)) if args.interaction is not None else []
    if not rig:
        log.warning("no bed rig summary at %s: comparison.csv without the rig columns",
                    args.interaction)
    for r in summary:        # every row, kept ones too: the flags follow the current table
        r.update(tissue_flags(r["experiment"], r["normal_force_N"], chains))
    layer_rows = merge(read_rows(out / "layer.csv"), layer_new,
                       lambda r: EXPERIMENT_GROUP.get(r["experiment"], "?"), groups)
    rest_rows = indentation_new if "indentation" in groups else \
        read_rows(out / "indentation.csv")
    for r in rest_rows:      # kept rows too: the flags follow the current table
        r.update(tissue_flags(r["experiment"], r["normal_force_N"], chains))
    comparison, choice_rows, _ = comparison_rows(summary, config, chains, rig, layer_rows,
                                                 rest_rows)
    calibration = calibration_rows(comparison, config, chains) if comparison else []
    # wall times go to the timing file (--timings; results/timings/fe.json in the pipeline),
    # not into a tracked output
    walls = (read_timings(args.timings, "fe") or {}).get("runs_s", {})
    for r in runs_new:
        walls[f"{r['experiment']}/{r['run']}"] = float(r.pop("wall_s"))
    for (run_, _), res in zip(layer.jobs, layer_results):
        walls[f"layer/{run_.experiment}/{run_.label}"] = float(res["wall_s"])
    for r in runs_rows:
        r.pop("wall_s", None)
    _write_outputs(out, groups, config, h5_items, summary=summary, runs=runs_rows,
                   verification=checks, comparison=comparison, layer=layer_rows,
                   indentation=rest_rows, calibration=calibration, choices=choice_rows)
    write_timings(args.timings, "fe", {"runs_s": walls, "kernels_s": kernels.build_s,
                              "layer_wait_s": layer_wait_s,
                              "stage_s": time.perf_counter() - started})
    print(f"lapcam fe: groups {', '.join(groups)}: {len(runs)} capsule runs, {len(rests)} "
          f"indentation runs, each repeated with the layer model ({config.layer_grid} grid); "
          f"kernels {kernels.build_s:.1f} s; waited {layer_wait_s:.1f} s for the layer model; "
          f"wrote {out / 'summary.csv'}, verification.csv, comparison.csv, layer.csv, "
          f"timeseries.h5 and figures in {time.perf_counter() - started:.1f} s")
    return 0


def _write_outputs(out: Path, groups, config, h5_items, *, summary, runs, verification,
                   comparison, layer, indentation, calibration, choices) -> None:
    """Every output file of the run, as one unit: all new, or after a failure on the way (a
    full disk) all as they were. The figures read the merged timeseries.h5 from its temporary
    file (files.pending): it is not in place before the unit is."""
    with all_or_nothing():
        write_csv_rows(out / "summary.csv", summary, SUMMARY_COLUMNS)
        write_csv_rows(out / "runs.csv", runs, RUN_COLUMNS)
        write_csv_rows(out / "verification.csv", verification, VERIFICATION_COLUMNS)
        write_csv_rows(out / "comparison.csv", comparison, COMPARISON_COLUMNS)
        write_csv_rows(out / "layer.csv", layer, LAYER_COLUMNS)
        if indentation:
            write_csv_rows(out / "indentation.csv", indentation, INDENTATION_COLUMNS)
        if calibration:
            write_csv_rows(out / "calibration.csv", calibration, tuple(calibration[0]))
        if choices:
            write_csv_rows(out / "closed_form_choices.csv", choices, tuple(choices[0]))
        replaced = {e for e, group in EXPERIMENT_GROUP.items() if group in groups}
        if "creep" in groups:
            replaced.add("creep_tau_s")
        write_timeseries(out / "timeseries.h5", h5_items, replaced)
        h5 = pending(out / "timeseries.h5")
        plot_fig4(out / "fig4a.png", h5, ("linear_speed", "linear_speed_tau_s"), comparison,
                  "Fig. 4(a) layout: 5 N, 10-100 mm/s; left: eta in kN s/m, right: eta read "
                  "as tau", lambda a: f"v = {1e3 * a['speed_m_per_s']:g} mm/s")
        plot_fig4(out / "fig4b.png", h5, ("normal_force", "normal_force_tau_s"), comparison,
                  "Fig. 4(b) layout: 50 mm/s, 1-5 N; left: eta in kN s/m, right: eta read "
                  "as tau", lambda a: f"F_n = {a['normal_force_N']:g} N")
        plot_fig4(out / "thickness.png", h5, ("thickness",), [],
                  "Wall thickness: 2 N at 50 mm/s",
                  lambda a: f"H = {1e3 * a['thickness_m']:g} mm")
        plot_creep(out / "creep.png", h5)
        if indentation:
            plot_indentation(out / "indentation.png", indentation, config.layer_grid)
