"""The `lapcam` command-line program: one subcommand per pipeline stage.

Each stage module provides ``add_arguments(parser)`` and ``run(args)``; ``run`` returns the exit
status. Errors derived from :class:`LapcamError` are printed as one line, exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import time

from lapcam.models.errors import LapcamError

# (subcommand, module, one-line help). The order is the order of the pipeline.
STAGES = [
    ("make-creep-data", "lapcam.pipeline.stages.make_creep_data",
     "generate the bundled creep data set (seeded) from Table I"),
    ("ingest", "lapcam.pipeline.stages.ingest",
     "validate raw creep CSV files and store them in HDF5"),
    ("fit", "lapcam.pipeline.stages.fit",
     "fit 1- to 4-element Voigt chains (Eq. 1) to the creep tests of each load"),
    ("export-fmus", "lapcam.pipeline.stages.export_fmus",
     "export the component models and the composed plant as FMI 3.0 FMUs"),
    ("interaction", "lapcam.pipeline.stages.interaction",
     "the paper's rig experiments (Fig. 4): linear motion, normal force, pan, creep"),
    ("fe", "lapcam.pipeline.stages.fe",
     "finite-element study (Section IV): continuum reference against the bed and Eqs. 2-4"),
    ("design", "lapcam.pipeline.stages.design",
     "design the contact-force controller (PI, margins, settling) on linearised plants"),
    ("cosim", "lapcam.pipeline.stages.cosim",
     "co-simulate a system of FMUs and discrete blocks (experiments/systems/*.yaml)"),
    ("export-ssp", "lapcam.pipeline.stages.export_ssp",
     "write system files as SSP 1.0 archives (.ssp) with their FMUs"),
    ("closed-loop", "lapcam.pipeline.stages.closed_loop",
     "run every closed-loop scenario with the controller and with D held (open loop)"),
    ("estimate", "lapcam.pipeline.stages.estimate",
     "virtual patients: tissue estimation at insertion, controller retuned and judged"),
    ("sweep", "lapcam.pipeline.stages.sweep",
     "virtual-patient cohort sweep of the closed loop on dask.distributed"),
    ("report", "lapcam.pipeline.stages.report", "the tuning report: one self-contained HTML page"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lapcam",
        description="Tissue, capsule and magnet models of a magnetically anchored laparoscopic "
                    "capsule camera, and the pipeline that tunes its force controller.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="STAGE", required=True)
    for name, module_name, help_text in STAGES:
        module = importlib.import_module(module_name)
        stage = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(stage)
        stage.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    started = time.perf_counter()
    try:
        status = int(args._run(args) or 0)
    except LapcamError as exc:
        print(f"lapcam {args.command}: error: {exc}", file=sys.stderr)
        return 2
    # The stage time, on every run: `make run` (dvc repro) shows one line per stage.
    print(f"lapcam {args.command}: finished in {time.perf_counter() - started:.1f} s "
          f"(exit status {status})", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
