"""The `lapcam` command-line program: one subcommand per pipeline stage.

A subcommand that runs a stage of ``dvc.yaml`` has that stage's name, hyphens for underscores
(``lapcam bundled-data`` runs the stage ``bundled_data``, ``lapcam closed-loop`` the stage
``closed_loop``); ``cosim``, ``export-ssp`` and ``sweep`` are commands outside the pipeline.
Another name of a stage (:data:`OTHER_NAMES`) runs it, with a one-line notice naming the name
to write.

Each stage module provides ``add_arguments(parser)`` and ``run(args)``; ``run`` returns the exit
status. Errors derived from :class:`LapcamError`, and operating-system errors on the files
the user named (a folder where a file is expected and the reverse, no permission), are
printed as one line with exit status 2. Ctrl-C ends any stage with one line and exit status
130, SIGTERM (what a scheduler, a CI runner or a supervisor sends) the same way with exit
status 143: files are written atomically (no temporary file is left, a previous output stays
whole), worker processes are stopped, and what a stage documents as kept on interruption
(the closed-loop summary of the finished runs, the sweep's result files) stays.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import threading
import time

from lapcam.models.errors import LapcamError
from lapcam.pipeline.files import NO_SPACE_ADVICE, no_space

# (subcommand, module, one-line help). The order is the order of the pipeline.
STAGES = [
    ("bundled-data", "lapcam.pipeline.stages.make_creep_data",
     "generate the bundled creep data set (seeded) from Table I"),
    ("ingest", "lapcam.pipeline.stages.ingest",
     "validate raw creep CSV files and store them in HDF5"),
    ("fit", "lapcam.pipeline.stages.fit",
     "fit 1- to 4-element Voigt chains (Eq. 1) to the creep tests of each load"),
    ("fmus", "lapcam.pipeline.stages.export_fmus",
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
    ("estimation", "lapcam.pipeline.stages.estimate",
     "virtual patients: tissue estimation at insertion, controller retuned and judged"),
    ("sweep", "lapcam.pipeline.stages.sweep",
     "virtual-patient cohort sweep of the closed loop on dask.distributed"),
    ("report", "lapcam.pipeline.stages.report", "the tuning report: one self-contained HTML page"),
]

#: Other names of stages, still read (scripts written with them keep working) -> the subcommand.
OTHER_NAMES = {"make-creep-data": "bundled-data", "export-fmus": "fmus", "estimate": "estimation"}


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread where Ctrl-C raises KeyboardInterrupt: every
    ``finally`` and every ``except BaseException`` clean-up written for Ctrl-C (atomic writes,
    FMU work folders, worker pools) runs for it too."""


def _raise_terminated(_signum, _frame):
    raise Terminated()


class _Parser(argparse.ArgumentParser):
    """argparse, with a bad option as one line (``lapcam STAGE: error: ...``, exit status 2)
    instead of the usage block; ``lapcam STAGE -h`` shows the usage."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} -h)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every stage; with ``only`` (a subcommand), only that stage's module is
    imported and its options known, the others listed with their one-line help: a stage's run
    does not pay for importing every other stage's libraries (seconds per ``dvc repro`` stage)."""
    parser = _Parser(
        prog="lapcam",
        description="Tissue, capsule and magnet models of a magnetically anchored laparoscopic "
                    "capsule camera, and the pipeline that tunes its force controller.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="STAGE", required=True)
    for name, module_name, help_text in STAGES:
        stage = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or name == only:
            module = importlib.import_module(module_name)
            module.add_arguments(stage)
            stage.set_defaults(_run=module.run)
    return parser


def _subcommand(argv: list[str]) -> str | None:
    """The stage named on the command line (the first word that is not an option), if any."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in {name for name, _, _ in STAGES} else None


def stage_names(argv: list[str]) -> list[str]:
    """``argv`` with another name of a stage (:data:`OTHER_NAMES`) as the subcommand replaced
    by the stage's name, and a one-line notice saying so."""
    index = next((i for i, a in enumerate(argv) if not a.startswith("-")), None)
    if index is None or argv[index] not in OTHER_NAMES:
        return argv
    name = OTHER_NAMES[argv[index]]
    print(f"lapcam: notice: 'lapcam {argv[index]}' is read as 'lapcam {name}' (the name of "
          f"the stage); write that", file=sys.stderr, flush=True)
    return argv[:index] + [name] + argv[index + 1:]


def main(argv: list[str] | None = None) -> int:
    argv = stage_names(sys.argv[1:] if argv is None else list(argv))
    args = build_parser(_subcommand(argv)).parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    started = time.perf_counter()
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        status = int(args._run(args) or 0)
    except LapcamError as exc:
        print(f"lapcam {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"lapcam {args.command}: error: {_os_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        how, status = ("terminated (SIGTERM)", 143) if isinstance(exc, Terminated) else (
            "interrupted (Ctrl-C)", 130)
        print(f"lapcam {args.command}: {how} after "
              f"{time.perf_counter() - started:.1f} s; no file is half-written, previous "
              f"outputs are whole", file=sys.stderr, flush=True)
        return status
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)
    # The stage time, on every run: `make run` (dvc repro) shows one line per stage.
    print(f"lapcam {args.command}: finished in {time.perf_counter() - started:.1f} s "
          f"(exit status {status})", flush=True)
    return status


def _os_error(exc: OSError) -> str:
    """One line for an operating-system error: the path(s) and what the system said, with
    what would be right for the common cases."""
    paths = " -> ".join(str(p) for p in (exc.filename, exc.filename2) if p is not None)
    hint = {IsADirectoryError: "; a file was expected there, not a folder",
            NotADirectoryError: "; a folder was expected there (a file of that name exists)",
            FileExistsError: "; a folder was expected there (a file of that name exists)",
            PermissionError: "; check the permissions"}.get(type(exc), "")
    if no_space(exc):
        hint = f"; {NO_SPACE_ADVICE}"
    return f"{paths + ': ' if paths else ''}{exc.strerror or exc}{hint}"


if __name__ == "__main__":
    sys.exit(main())
