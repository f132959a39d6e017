"""Stage `lapcam fit`: Voigt chains (Eq. 1) of 1 to 4 elements fitted per load, with their figures.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, FitError
from lapcam.pipeline.config import add_params_argument, load_section
from lapcam.pipeline.cost import add_allow_long_argument, check_work
from lapcam.pipeline.creep.fit import (
    SCREEN_S_PER_SET,
    FitConfig,
    FitResult,
    fit_store,
    metrics_dict,
    parameters_frame,
    quality_problems,
)
from lapcam.pipeline.files import (
    add_timings_argument,
    all_or_nothing,
    atomic_write,
    check_timings_folder,
    save_png,
    write_advice,
    write_timings,
)

log = logging.getLogger(__name__)


def plot_creep_fit(result: FitResult, n_elements: int, path):
    """The paper's Fig. 2a: mean creep of the tests (band: range over tests) and fitted curves.

    Left: linear time, as in the paper; right: the same on a logarithmic time axis, where the
    fast elements (tau of tens of ms) are visible.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2), dpi=110)
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(result.loads)))
    for colour, (load, lf) in zip(colours, result.loads.items()):
        t, mean, low, high = lf.data.mean_curve()
        fit = lf.fits[n_elements]
        positive = t > 0
        for ax, tt, keep in ((axes[0], np.linspace(0, lf.data.duration_s, 800), slice(None)),
                             (axes[1], np.geomspace(t[positive][0], lf.data.duration_s, 400),
                              positive)):
            ax.fill_between(t[keep], low[keep] * 1e3, high[keep] * 1e3, color=colour,
                            alpha=0.15, lw=0)
            ax.plot(t[keep], mean[keep] * 1e3, color=colour, lw=0.8, alpha=0.6)
            ax.plot(tt, fit.predict_m(tt) * 1e3, color="k", lw=1.0, ls="--")
        axes[0].plot([], [], color=colour, lw=2, label=f"{load:g} N")
    axes[1].set_xscale("log")
    for ax in axes:
        ax.set_xlabel("time [s]")
        ax.set_ylabel("displacement [mm]")
        ax.grid(alpha=0.3)
    axes[0].plot([], [], color="k", ls="--", lw=1.0, label=f"{n_elements}-element fit")
    axes[0].legend(title="load (mean of tests)", fontsize=8)
    fig.suptitle(f"Creep tests (line: mean, band: range over tests) and fitted {n_elements}-element "
                 "Voigt chains, Eq. (1)", fontsize=10)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def plot_residuals(result: FitResult, n_elements: int, path):
    """Residual (mean of the tests minus fitted curve) per load, in mm, with a running mean."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(result.loads)
    fig, axes = plt.subplots(n, 1, figsize=(8, 1.4 * n + 1), dpi=110, sharex=True, squeeze=False)
    for ax, (load, lf) in zip(axes[:, 0], result.loads.items()):
        t, mean, _, _ = lf.data.mean_curve()
        resid_mm = (mean - lf.fits[n_elements].predict_m(t)) * 1e3
        ax.plot(t, resid_mm, lw=0.5, color="tab:blue", alpha=0.6)
        window = max(1, len(t) // 60)
        if window > 1:
            running = np.convolve(resid_mm, np.ones(window) / window, mode="valid")
            ax.plot(t[window // 2: window // 2 + running.size], running, color="tab:red", lw=1.2)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel(f"{load:g} N\n[mm]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].set_title(f"Residuals of the {n_elements}-element fits: mean of the tests minus "
                         "fitted Eq. (1) (red: running mean)", fontsize=9)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def write_outputs(result: FitResult, out_dir: str | Path, poor_fit_kept: list[str] = ()) -> None:
    """parameters.csv, metrics.json, creep_fit.png, residuals.png in out_dir (each atomic).

    Every output is rendered in memory before the first is written, so that a failure on the
    way (a figure that cannot be drawn) leaves the previous outputs as they were, never a mix.
    ``poor_fit_kept``: the quality-gate problems the user chose to keep (``--allow-poor-fit``);
    metrics.json lists them, so that a kept poor fit is never presented as a good one.
    """
    out_dir = Path(out_dir)
    n_plot = max(next(iter(result.loads.values())).fits)
    metrics = metrics_dict(result, n_plot)
    if poor_fit_kept:
        metrics["poor_fit_kept"] = list(poor_fit_kept)
    figures = {}
    for name, plot in (("creep_fit.png", plot_creep_fit), ("residuals.png", plot_residuals)):
        buffer = io.BytesIO()
        plot(result, n_plot, buffer)
        figures[name] = buffer.getvalue()
    contents = {"parameters.csv": parameters_frame(result).to_csv(index=False,
                                                                   float_format="%.10g"),
                "metrics.json": json.dumps(metrics, indent=2) + "\n", **figures}
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        with all_or_nothing():       # a disk full at the third file leaves the four old ones
            for name, content in contents.items():
                atomic_write(out_dir / name, lambda tmp, c=content: (
                    Path(tmp).write_bytes(c) if isinstance(c, bytes) else
                    Path(tmp).write_text(c, newline="")))
    except OSError as exc:
        advice = write_advice(exc, "expected a writable folder")
        raise DataError(f"cannot write the fit's outputs ({exc.strerror or exc}); {advice}",
                        file=exc.filename or out_dir) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path,
                        help="HDF5 creep store written by `lapcam ingest`")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder (created): parameters.csv, metrics.json, "
                             "creep_fit.png, residuals.png")
    parser.add_argument("--allow-poor-fit", action="store_true",
                        help="keep a fit that fails the quality gate (deviation from the data "
                             "above fit.max_deviation_pct_of_final, a record shorter than "
                             "fit.min_duration_s, no creep above the noise) with a warning "
                             "instead of stopping")
    add_timings_argument(parser, "fit")
    add_allow_long_argument(parser)
    add_params_argument(parser, "fit")


def run(args: argparse.Namespace) -> int:
    config = load_section(args.params, "fit", FitConfig)
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise DataError("exists and is not a folder; expected the fit's output folder (or a "
                        "path that does not exist yet)", file=args.out)
    check_timings_folder(args.timings)
    check_work(f"{args.params}: fit.n_tau_starts = {config.n_tau_starts}, fit.max_elements = "
               f"{config.max_elements}", "sets of retardation times to screen per load",
               config.screened_sets(), FitConfig().screened_sets(),
               "whose fit of the 7 bundled loads takes 2.5-8 s", args.allow_long_run,
               seconds_per_unit=SCREEN_S_PER_SET)
    log.info("fitting 1..%d-element Voigt chains (Eq. 1) to %s", config.max_elements, args.data)
    result = fit_store(args.data, config)
    problems = quality_problems(result, config)
    if problems and not getattr(args, "allow_poor_fit", False):
        raise FitError(f"{args.data}: the fit does not explain the data: {'; '.join(problems)} "
                       "(--allow-poor-fit keeps it)")
    for problem in problems:
        log.warning("%s: poor fit kept (--allow-poor-fit): %s", args.data, problem)
    write_outputs(result, args.out, problems)
    n = config.max_elements
    for load, lf in result.loads.items():
        fit = lf.fits[n]
        for note in fit.notes:
            log.info("load %g N, %d elements: %s", load, n, note)
    timings = write_timings(args.timings, "fit", {"fit_time_s": result.fit_time_s})
    log.info("fitted %d loads in %.2f s%s; wrote %s", len(result.loads), result.fit_time_s,
             f" ({timings})" if timings else "", args.out)
    return 0

