"""Stage `lapcam sweep`: a virtual-patient cohort through the closed loop on dask.distributed.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from lapcam.models.errors import LapcamError, ParameterError
from lapcam.pipeline.config import add_params_argument, load_section, positive_int
from lapcam.pipeline.files import check_output_folder
from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
from lapcam.pipeline.cost import add_allow_long_argument
from lapcam.pipeline.sweep.cohort import load_cohort
from lapcam.pipeline.sweep.config import FIGURE, SweepConfig
from lapcam.pipeline.sweep.execute import run_sweep

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cohort", type=Path, help="cohort file (experiments/cohort.yaml)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder: runs/, controllers/, runs.csv, summary.csv/json, "
                             f"{FIGURE}")
    parser.add_argument("--scheduler", default=None,
                        help="address of a running `dask scheduler` (tcp://host:8786); "
                             "default: a local cluster")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="local cluster size (default: params.yaml sweep.workers)")
    add_params_argument(parser, "sweep", "closed_loop", "design", "estimation")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_allow_long_argument(parser)


def run_stage(args: argparse.Namespace) -> int:
    check_output_folder(args.out)
    config = load_section(args.params, "sweep", SweepConfig)
    closed_loop = ClosedLoopConfig.from_params(args.params)
    if args.workers is not None and args.workers < 1:
        raise ParameterError(f"--workers must be >= 1, got {args.workers}")
    cohort = load_cohort(args.cohort, allow_long_run=args.allow_long_run)
    estimation_config = design_config = None
    if "retuned" in cohort.controllers:
        from lapcam.pipeline.control.design_config import DesignConfig
        from lapcam.pipeline.estimation.config import EstimationConfig
        estimation_config = load_section(args.params, "estimation", EstimationConfig)
        design_config = load_section(args.params, "design", DesignConfig)
    if not getattr(args, "verbose", False):
        for name in ("distributed", "tornado"):
            logging.getLogger(name).setLevel(logging.WARNING)
    res = run_sweep(cohort, args.out, config=config, closed_loop=closed_loop,
                    estimation_config=estimation_config, design_config=design_config,
                    scheduler=args.scheduler,
                    workers=args.workers, progress=not args.no_progress)
    log.info("%d runs planned, %d already finished, %d run now, %d failed (%.1f s wall)",
             res.n_planned, res.n_skipped, res.n_run, res.n_failed, res.wall_time_s)
    if res.n_failed:
        raise LapcamError(f"{res.n_failed} runs failed (first: {res.failures[0][0]}: "
                          f"{res.failures[0][1]}); rerun to retry only those")
    return 0


run = run_stage

