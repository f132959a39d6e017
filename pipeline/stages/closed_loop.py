"""Stage `lapcam closed-loop`: every closed-loop scenario with the controller and with D held.

The runs' files (``<scenario>_<mode>.h5``, summary.csv/json, ``<scenario>.png``) are one unit
(:func:`~lapcam.pipeline.files.all_or_nothing`), written by this process once the runs have
ended: the workers return their results, since a worker's writes would not be held back with
the others. A full disk half-way leaves the folder as it was; an interrupt (Ctrl-C, SIGTERM)
writes the finished runs' traces with the summary of those runs, as one unit, and no figure.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd
from lapcam.models.errors import DataError, LapcamError, ParameterError
from lapcam.pipeline.config import add_params_argument, positive_int
from lapcam.pipeline.cosim.block_types import ALLOW_OPTION
from lapcam.pipeline.files import (
    all_or_nothing,
    atomic_write,
    add_timings_argument,
    check_output_folder,
    check_timings_folder,
    save_png,
    write_metrics_json,
    write_timings,
)
from lapcam.pipeline.scenarios.closed_loop import (
    SUMMARY_COLUMNS,
    ClosedLoopConfig,
    run_scenario,
    scenario_files,
)

log = logging.getLogger(__name__)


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
        atomic_write(path, lambda tmp: save_png(fig, tmp))
    finally:
        plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenarios", type=Path, default=Path("experiments/closed_loop"),
                        help="folder of scenario files (default: experiments/closed_loop)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder: summary.csv (every scenario x mode), "
                             "<scenario>_<mode>.h5, <scenario>.png")
    parser.add_argument("--only", nargs="*", default=None, help="scenario names to run")
    parser.add_argument("--merge", action="store_true",
                        help="with --only or a subset of --modes into a folder whose summary "
                             "holds other runs: replace only the chosen rows and keep the "
                             "others (without it that is an error: the summary would describe "
                             "the chosen runs only)")
    parser.add_argument("--modes", nargs="+", default=["closed", "open"],
                        choices=["closed", "open"], help="which runs (default: both)")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="parallel processes (default: params.yaml closed_loop.workers)")
    add_timings_argument(parser, "closed_loop")
    parser.add_argument(ALLOW_OPTION, action="store_true",
                        help="let scenario files name blocks by a Python import path "
                             "(module:Class), importing and running that code; without it only "
                             "the registered block types are built")
    add_params_argument(parser, "closed_loop", "design")


def _run_one(path: str, mode: str, config: ClosedLoopConfig,
             allow_python_blocks: bool = False) -> dict:
    """One run in a worker process: simulate, return the result (the parent writes it with
    the stage's other files), the row and the wall times (the whole run, and the master's
    integration alone)."""
    import time
    t0 = time.perf_counter()
    res, row = run_scenario(Path(path), mode, config, allow_python_blocks=allow_python_blocks)
    return {"row": row, "result": res, "wall_s": time.perf_counter() - t0,
            "master_wall_s": float(res.stats.get("wall_time_s", math.nan))}


def _estimated_cost(path: Path) -> float:
    """Simulated time of a scenario (longest first balances the pool); read from the file's
    ``run:``, nothing built (a bad file fails in its run, with its message)."""
    from lapcam.pipeline.cosim.system_file import merged_document
    try:
        run = merged_document(path).get("run") or {}
        return float(run.get("stop_time_s", 2.0))
    except (LapcamError, TypeError, ValueError):
        return 0.0


def _ordered(rows: list[dict]) -> list[dict]:
    order = {"closed": 0, "open": 1}
    return sorted(rows, key=lambda r: (r["scenario"], order.get(r["mode"], 2)))


def previous_rows(path: Path) -> list[dict]:
    """The rows of an existing summary.csv (none when there is no such file)."""
    if not path.is_file():
        return []
    try:
        frame = pd.read_csv(path)
    except (ValueError, OSError) as exc:
        raise DataError(f"cannot read the previous summary ({exc})", file=str(path)) from None
    if list(frame.columns) != SUMMARY_COLUMNS:
        raise DataError(f"not a closed-loop summary (columns {list(frame.columns)})",
                        file=str(path))
    return frame.to_dict("records")


def kept_rows(previous: list[dict], planned: set, merge: bool, out_dir: Path,
              selection: bool = True) -> list[dict]:
    """The previous summary's rows that stay beside this run's: none for a run of every
    scenario and mode (``selection`` False: it replaces the whole summary); with ``merge``
    the rows not rerun now. A selection (``--only``, a subset of ``--modes``) into a folder
    whose summary holds other runs is an error without ``merge``: the summary (and ``dvc
    metrics``, the report) would describe the chosen runs only."""
    others = sorted({f"{r['scenario']} {r['mode']}" for r in previous
                     if (r["scenario"], r["mode"]) not in planned})
    if not others or not selection:
        return []
    if not merge:
        raise ParameterError(
            f"{out_dir / 'summary.csv'} holds {len(others)} other run(s) ({', '.join(others[:4])}"
            f"{', ...' if len(others) > 4 else ''}) that this selection would drop from the "
            f"summary; give --merge to replace only the chosen rows, or another --out")
    return [r for r in previous if (r["scenario"], r["mode"]) not in planned]


def run_all(files: list[Path], modes, config: ClosedLoopConfig, out_dir: Path,
            workers: int, report=print, timings: dict | None = None,
            kept: list[dict] = (), allow_python_blocks: bool = False,
            figures: bool = False) -> tuple[list[dict], list[str]]:
    """Every file x mode, on ``workers`` processes (spawned, one BLAS thread each), then the
    traces, the summary and (``figures``) a figure per scenario written as one unit (module
    docstring); on an interrupt the finished runs' traces and their summary are written, so an
    interrupted stage keeps what ran. Returns (rows in scenario/mode order, failures as text);
    ``timings`` (a dict, if given) receives the wall times, ``{"runs": {"<scenario> <mode>":
    {...}}, "total_wall_s": ...}`` (they go to the stage's timing file, not to its outputs);
    ``kept``: rows of earlier runs that the summary keeps beside these (:func:`kept_rows`);
    ``allow_python_blocks``: the user's opt-in to blocks named by a Python import path
    (``--allow-python-blocks``)."""
    import time
    from concurrent.futures import as_completed

    from lapcam.pipeline.parallel import process_pool
    tasks = sorted(((p, m) for p in files for m in modes),
                   key=lambda pm: -_estimated_cost(pm[0]))
    rows, failures, results = [], [], {}
    start = time.perf_counter()

    def done(path, mode, out):
        rows.append(out["row"])
        results[(path.stem, mode)] = out["result"]
        r = out["row"]
        if timings is not None:
            timings.setdefault("runs", {})[f"{r['scenario']} {mode}"] = {
                "wall_s": out["wall_s"], "master_wall_s": out["master_wall_s"]}
        report(f"{r['scenario']:<18} {mode:<6} {out['wall_s']:6.1f} s wall (master "
               f"{out['master_wall_s']:.1f} s): F_c {r['min_Fc_N']:.3f}..{r['max_Fc_N']:.3f} N, "
               f"outside band {r['time_outside_band_s']:.2f} s, fall {r['fall']}, overload "
               f"{r['overload']}, decoupled {r['decoupled']}")

    try:
        if workers <= 1:
            for path, mode in tasks:
                try:
                    done(path, mode, _run_one(str(path), mode, config, allow_python_blocks))
                except LapcamError as exc:
                    failures.append(f"{path.stem} {mode}: {exc}")
                    report(f"{path.stem:<18} {mode:<6} FAILED: {exc}")
        else:
            with process_pool(workers) as pool:
                futures = {pool.submit(_run_one, str(p), m, config, allow_python_blocks): (p, m)
                           for p, m in tasks}
                for fut in as_completed(futures):
                    path, mode = futures[fut]
                    try:
                        done(path, mode, fut.result())
                    except LapcamError as exc:
                        failures.append(f"{path.stem} {mode}: {exc}")
                        report(f"{path.stem:<18} {mode:<6} FAILED: {exc}")
        write_outputs(out_dir, rows, results, config, kept,
                      [p.stem for p in files] if figures else ())
    except KeyboardInterrupt:
        # also an interrupt while the whole unit was written (it left nothing): what ran stays
        try:
            write_outputs(out_dir, rows, results, config, kept)
        except OSError as exc:       # the interrupt is what the user is told about
            log.warning("the finished runs were not kept: %s", exc)
        raise
    total = time.perf_counter() - start
    if timings is not None:
        timings.update(total_wall_s=total, workers=workers)
    report(f"closed-loop: {len(rows)} runs on {workers} worker(s) in {total:.1f} s wall")
    return _ordered(rows), failures


def write_outputs(out_dir: Path, rows: list[dict], results: dict, config: ClosedLoopConfig,
                  kept: list[dict] = (), figures=()) -> None:
    """The traces of ``results`` ({(scenario, mode): result}), the summary of ``kept`` and
    ``rows`` and the figures of the scenarios ``figures``, as one unit; nothing when no run
    finished."""
    if not rows:
        return
    with all_or_nothing():
        for (scenario, mode), res in sorted(results.items()):
            res.to_hdf5(Path(out_dir) / f"{scenario}_{mode}.h5")
        write_summary(_ordered(list(kept) + rows), Path(out_dir) / "summary.csv")
        for scenario in figures:
            runs = {m: results[(scenario, m)] for m in ("closed", "open")
                    if (scenario, m) in results}
            if runs:
                plot_run(runs, scenario, config, Path(out_dir) / f"{scenario}.png")


def run_stage(args: argparse.Namespace) -> int:
    check_output_folder(args.out)
    check_timings_folder(args.timings)
    config = ClosedLoopConfig.from_params(args.params)
    workers = config.workers if args.workers is None else int(args.workers)
    if workers < 1:
        raise ParameterError(f"--workers must be >= 1, got {workers}")
    every = scenario_files(args.scenarios)
    files = [p for p in every if not args.only or p.stem in args.only]
    if args.only:
        unknown = sorted(set(args.only) - {p.stem for p in files})
        if unknown:
            from lapcam.models.errors import unknown_name
            raise DataError(unknown_name("scenario", unknown[0], [p.stem for p in every])
                            + " (--only names scenario files by their stem)",
                            file=str(args.scenarios))
    planned = {(p.stem, m) for p in files for m in args.modes}
    selection = bool(args.only) or set(args.modes) != {"closed", "open"}
    kept = kept_rows(previous_rows(args.out / "summary.csv"), planned, args.merge, args.out,
                     selection)
    args.out.mkdir(parents=True, exist_ok=True)
    timings: dict = {}
    rows, failures = run_all(files, args.modes, config, args.out, workers, timings=timings,
                             kept=kept, allow_python_blocks=args.allow_python_blocks,
                             figures=True)
    write_timings(args.timings, "closed_loop", timings)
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

