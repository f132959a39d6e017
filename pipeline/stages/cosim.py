"""The ``lapcam cosim SYSTEM_OR_EXPERIMENT_FILE --out DIR`` stage.

Runs a system file (:mod:`lapcam.pipeline.cosim.system_file`; YAML, or SSP 1.0 ``.ssp``/``.ssd``:
:mod:`lapcam.pipeline.cosim.ssp`) through the co-simulation
master with a progress bar, writes every recorded signal to ``DIR/cosim.h5`` (``time_s`` first, units as
attributes) and the figure ``DIR/signals.png``. Recorded: the names given with ``--record``, else
the file's ``record:`` list, else every connected signal, external input and block signal and
every output of every FMU.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from lapcam.pipeline.config import fraction, positive_float
from lapcam.pipeline.cosim import System
from lapcam.pipeline.cosim import run as run_system
from lapcam.pipeline.cosim.block_types import ALLOW_OPTION, types_text
from lapcam.pipeline.cost import RECORD_LIMIT_BYTES, add_allow_long_argument
from lapcam.pipeline.files import all_or_nothing, check_output_folder


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("system", type=Path, metavar="SYSTEM_OR_EXPERIMENT_FILE",
                        help="system or experiment YAML file (experiments/systems/*.yaml), or an "
                             "SSP 1.0 .ssp archive or .ssd file")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--stop-time", type=positive_float, default=None,
                        help="end time [s] (default: the file's run.stop_time_s)")
    parser.add_argument("--output-interval", type=positive_float, default=None,
                        help="recording interval [s] (default: run.output_interval_s or 0.01)")
    parser.add_argument("--rtol", type=fraction, default=None,
                        help="relative tolerance (default: run.rtol or 1e-6)")
    parser.add_argument("--record", type=record_names, default=None, metavar="NAME[,NAME...]",
                        help="the signals to record (default: the file's record list, else "
                             "the connected signals and every FMU output)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_allow_long_argument(parser, f"start a run whose recording takes more than "
                                    f"{RECORD_LIMIT_BYTES / 2**30:g} GiB of memory, or whose "
                                    "blocks sample more than 1000 times as often as a 10 ms "
                                    "controller (refused otherwise, with the estimate)")
    parser.add_argument(ALLOW_OPTION, action="store_true",
                        help="let the file name blocks by a Python import path (module:Class), "
                             "importing and running that code; without it only the registered "
                             "block types are built (" + types_text() + ")")


def record_names(text: str) -> list[str]:
    """``--record a,b`` -> ["a", "b"]; an empty name is a usage error."""
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected NAME[,NAME...], got {text!r}")
    return names


def run(args: argparse.Namespace) -> int:
    from lapcam.models.errors import ParameterError
    check_output_folder(args.out)
    system = System.from_yaml(args.system, allow_python_blocks=args.allow_python_blocks)
    settings = system.run_settings
    stop = args.stop_time if args.stop_time is not None else settings.get("stop_time_s")
    if stop is None:
        raise ParameterError(f"{args.system}: no run.stop_time_s in the file; give --stop-time")
    # an option given wins over the file, the file over the defaults; a 0 is a value (and
    # rejected by the option's type), not "not given"
    interval = args.output_interval if args.output_interval is not None \
        else settings.get("output_interval_s", 0.01)
    rtol = args.rtol if args.rtol is not None else settings.get("rtol", 1e-6)
    result = run_system(system, stop, output_interval_s=interval, rtol=rtol,
                        record=args.record, record_fmu_outputs=True,
                        progress=not args.no_progress,
                        max_record_bytes=math.inf if args.allow_long_run else RECORD_LIMIT_BYTES,
                        allow_long_run=args.allow_long_run)
    with all_or_nothing():           # both new files or both previous ones
        h5 = result.to_hdf5(args.out / "cosim.h5")
        png = result.plot(args.out / "signals.png")
    s = result.stats
    print(f"{h5}: {len(result.signals)} signals, {len(result.time_s)} samples; {png}; "
          f"{stop:g} s simulated in {s['wall_time_s']:.2f} s ({s['states']} states, "
          f"{s['steps']} steps, {s['jacobians']} Jacobians, {s['restarts']} restarts)")
    return 0
