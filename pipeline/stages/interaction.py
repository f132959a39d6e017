"""Stage `lapcam interaction`: the paper's rig experiments (Fig. 4) on the Tissue FMU, checked against the steady bed.

The outputs (summary.csv, steady_check.csv, timeseries.h5, a figure per experiment and, when
``--fmus`` has no Rig.fmu, fmus/Rig.fmu with a link to Tissue.fmu) are one unit
(:func:`~lapcam.pipeline.files.all_or_nothing`). The runs need Rig.fmu before the unit is
written, so it is exported into a temporary folder first and copied into ``--out`` with the
rest.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import tempfile
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, ParameterError
from lapcam.models.rig import build_rig, quasi_static_creep, static_depth_m
from lapcam.models.tissue import TissueParams
from lapcam.pipeline.config import add_params_argument, fraction, positive_int
from lapcam.pipeline.files import (
    all_or_nothing,
    atomic_symlink,
    atomic_write,
    check_output_folder,
    save_png,
    write_csv_rows,
)
from lapcam.pipeline.scenarios.interaction import (
    RECORDED,
    SUMMARY_COLUMNS,
    InteractionConfig,
    Run,
    check_rows,
    experiment_files,
    load_experiment,
    simulate_all,
    summary_row,
)

log = logging.getLogger(__name__)


def write_timeseries(path: Path, results: list[tuple[Run, dict]], backend: str) -> Path:
    """``/<experiment>/<run>/time_s`` first, then every signal; ``unit`` attributes."""
    import h5py

    def write(tmp):
        with h5py.File(tmp, "w", track_order=True) as h5:
            h5.attrs["backend"] = backend
            for run, series in results:
                g = h5.require_group(run.experiment).create_group(run.label, track_order=True)
                g.attrs.update(normal_force_N=run.normal_force_N, speed_m_per_s=run.speed_m_per_s,
                               omega_rad_per_s=run.omega_rad_per_s, motion=run.motion,
                               indentation_s=run.indentation_s, motion_s=run.motion_s,
                               eta_reading=run.eta_reading,
                               E_N_per_m=np.array(run.chain.stiffness_N_per_m),
                               eta_Ns_per_m=np.array(run.chain.viscosity_Ns_per_m))
                g.create_dataset("time_s", data=series["time_s"], track_times=False).attrs["unit"] = "s"
                for name, unit in RECORDED.items():
                    g.create_dataset(name, data=series[name], track_times=False).attrs["unit"] = unit
    atomic_write(path, write)
    return path


def plot_experiment(path: Path, runs_results: list[tuple[Run, dict]]) -> Path:
    """Fig. 4(a)/(b) layout: one line per run against time (force, torque or depth)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    run0 = runs_results[0][0]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    if run0.motion == "creep":
        for run, s in runs_results:
            line, = ax.plot(s["time_s"], 1e3 * s["rig.delta"], lw=1.2,
                            label=f"{run.normal_force_N:g} N")
            params = TissueParams(chain=run.chain)
            t = s["time_s"]
            ax.plot(t, 1e3 * quasi_static_creep(params, run.normal_force_N, t), "k:", lw=0.8)
            d_static = static_depth_m(params, run.normal_force_N)
            J = run.chain.creep_m(1.0, t) / run.chain.static_compliance_m_per_N
            ax.plot(t, 1e3 * d_static * J, "--", color=line.get_color(), lw=0.7, alpha=0.7)
        ax.set_ylabel("indentation delta [mm]")
        ax.set_title(f"{run0.experiment}: rig (solid), quasi-static rigid-contact reference "
                     f"(dotted),\nEq. 1 scaled to the static depth (dashed)", fontsize=9)
    else:
        key, unit, scale = ("tissue.T", "torque [mN m]", 1e3) if run0.motion == "pan" else \
            ("tissue.F_x", "horizontal force [N]", 1.0)
        for run, s in runs_results:
            label = (f"omega = {run.omega_rad_per_s:.3g} rad/s" if run.motion == "pan" else
                     f"v = {run.speed_m_per_s * 1e3:g} mm/s, F_n = {run.normal_force_N:g} N")
            ax.plot(s["time_s"], scale * s[key], lw=1.2, label=label)
        ax.axvline(run0.indentation_s, color="0.6", lw=0.6, ls=":")
        ax.set_ylabel(unit)
        ax.set_title(f"{run0.experiment} (eta read as {run0.eta_reading}); the first "
                     f"{run0.indentation_s:g} s is indentation only", fontsize=9)
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: save_png(fig, tmp, dpi=110))
    finally:
        plt.close(fig)
    return path


def tissue_fmu(fmus_dir: Path) -> Path:
    """``fmus_dir/Tissue.fmu``, or a DataError naming it and the stage that makes it."""
    tissue = fmus_dir / "Tissue.fmu"
    if not tissue.exists():
        raise DataError(f"Tissue.fmu not found; run `lapcam fmus --out {fmus_dir}`",
                        file=tissue)
    return tissue


@contextmanager
def rig_fmus(fmus_dir: Path):
    """The folder holding Rig.fmu and Tissue.fmu for the runs: ``fmus_dir`` if it has a
    Rig.fmu, else a temporary folder (removed afterwards) where Rig.fmu is exported (2 states, a
    second or two) beside a link to ``fmus_dir``'s Tissue.fmu. Yields (folder, exported or
    None)."""
    if (fmus_dir / "Rig.fmu").exists():
        yield fmus_dir, None
        return
    tissue = tissue_fmu(fmus_dir)   # checked before anything is exported or written
    from lapcam.fmus.export import export_fmu
    with tempfile.TemporaryDirectory(prefix="lapcam-rig-fmu-") as tmp:
        log.info("Rig.fmu not in %s: exporting it", fmus_dir)
        rig = export_fmu(build_rig(), tmp)
        (Path(tmp) / "Tissue.fmu").symlink_to(tissue.resolve())
        yield Path(tmp), rig


def keep_rig_fmu(rig: Path, fmus_dir: Path, out_dir: Path) -> Path:
    """``rig`` (the exported Rig.fmu) into ``out_dir/fmus`` beside a relative link to
    ``fmus_dir``'s Tissue.fmu (no host path in the output), through the atomic writers: part
    of the stage's unit. Returns the folder."""
    local = out_dir / "fmus"
    atomic_write(local / "Rig.fmu", lambda tmp: shutil.copyfile(rig, tmp))
    tissue = tissue_fmu(fmus_dir)
    atomic_symlink(local / "Tissue.fmu", os.path.relpath(tissue.resolve(), local.resolve()))
    return local


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="results folder")
    parser.add_argument("--fmus", type=Path, default=Path("fmus"),
                        help="folder with Tissue.fmu (and Rig.fmu; exported if missing)")
    parser.add_argument("--experiments", type=Path, nargs="+",
                        default=[Path("experiments/interaction")],
                        help="experiment files or folders of *.yaml (default: "
                             "experiments/interaction)")
    parser.add_argument("--backend", choices=("master", "native"), default="master",
                        help="co-simulation master on the FMUs (default) or CasADi-native "
                             "integration of the composed model")
    parser.add_argument("--rtol", type=fraction, default=None,
                        help="master's relative tolerance (default: params.yaml "
                             "interaction.rtol)")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="parallel processes (default: params.yaml interaction.workers)")
    add_params_argument(parser, "interaction")


def run(args: argparse.Namespace) -> int:
    from lapcam.pipeline.config import load_section
    config = load_section(args.params, "interaction", InteractionConfig)
    rtol = config.rtol if args.rtol is None else args.rtol
    workers = config.workers if args.workers is None else args.workers
    if not 0 < rtol < 1:
        raise ParameterError(f"--rtol must be in (0, 1), got {rtol}")
    if workers < 1:
        raise ParameterError(f"--workers must be >= 1, got {workers}")
    runs = [r for f in experiment_files(args.experiments) for r in load_experiment(f)]
    out = check_output_folder(Path(args.out))
    if args.backend == "master":
        tissue_fmu(Path(args.fmus))
    out.mkdir(parents=True, exist_ok=True)
    results, summary, checks = [], [], []
    started = time.perf_counter()
    native_rtol = min(rtol, config.native_rtol)
    by_experiment: dict[str, list] = {}
    fmus = rig_fmus(Path(args.fmus)) if args.backend == "master" else nullcontext((None, None))
    with fmus as (fmus_dir, rig):
        all_series = simulate_all(runs, args.backend, fmus_dir, rtol, native_rtol, workers)
        for run_, series in zip(runs, all_series):
            row = summary_row(run_, series)
            results.append((run_, series))
            summary.append(row)
            checks += check_rows(run_, row, series)
        for run_, series in results:
            by_experiment.setdefault(run_.experiment, []).append((run_, series))
        # every file of this run new, or every one as it was (a full disk half-way)
        with all_or_nothing():
            write_csv_rows(out / "summary.csv", summary, SUMMARY_COLUMNS)
            write_csv_rows(out / "steady_check.csv", checks,
                           ("experiment", "run", "quantity", "simulated", "reference",
                            "relative_deviation", "relative_drift_last_10pct"))
            write_timeseries(out / "timeseries.h5", results, args.backend)
            for name, items in by_experiment.items():
                plot_experiment(out / f"{name}.png", items)
            if rig is not None:
                keep_rig_fmu(rig, Path(args.fmus), out)
    # static_depth_m is the end point of a creep that a finite run has not reached: reported,
    # not counted as a deviation
    worst = max((abs(c["relative_deviation"]) for c in checks
                 if c["quantity"] != "static_depth_m"), default=0.0)
    print(f"{len(runs)} runs ({args.backend}, {workers} worker(s)) in "
          f"{time.perf_counter() - started:.1f} s; "
          f"largest deviation from the independent references {worst:.2%}; wrote "
          f"{out / 'summary.csv'}, {out / 'steady_check.csv'}, {out / 'timeseries.h5'}, "
          f"{', '.join(f'{n}.png' for n in by_experiment)}")
    return 0

