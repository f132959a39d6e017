"""The ``lapcam cosim SYSTEM_OR_EXPERIMENT_FILE --out DIR`` stage.

Runs a system file (:mod:`lapcam.pipeline.cosim.system_file`; YAML, or SSP 1.0 ``.ssp``/``.ssd``:
:mod:`lapcam.pipeline.cosim.ssp`) through the co-simulation
master with a progress bar, writes every recorded signal to ``DIR/cosim.h5`` (``time_s`` first, units as
attributes) and the figure ``DIR/signals.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lapcam.pipeline.cosim import System
from lapcam.pipeline.cosim import run as run_system


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("system", type=Path, metavar="SYSTEM_OR_EXPERIMENT_FILE",
                        help="system or experiment YAML file (experiments/systems/*.yaml), or an "
                             "SSP 1.0 .ssp archive or .ssd file")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--stop-time", type=float, default=None,
                        help="end time [s] (default: the file's run.stop_time_s)")
    parser.add_argument("--output-interval", type=float, default=None,
                        help="recording interval [s] (default: run.output_interval_s or 0.01)")
    parser.add_argument("--rtol", type=float, default=None,
                        help="relative tolerance (default: run.rtol or 1e-6)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from lapcam.models.errors import ParameterError
    system = System.from_yaml(args.system)
    settings = system.run_settings
    stop = args.stop_time if args.stop_time is not None else settings.get("stop_time_s")
    if stop is None:
        raise ParameterError(f"{args.system}: no run.stop_time_s in the file; give --stop-time")
    result = run_system(system, float(stop),
                        output_interval_s=float(args.output_interval or
                                                settings.get("output_interval_s", 0.01)),
                        rtol=float(args.rtol or settings.get("rtol", 1e-6)),
                        progress=not args.no_progress)
    h5 = result.to_hdf5(args.out / "cosim.h5")
    png = result.plot(args.out / "signals.png")
    s = result.stats
    print(f"{h5}: {len(result.signals)} signals, {len(result.time_s)} samples; {png}; "
          f"{stop:g} s simulated in {s['wall_time_s']:.2f} s ({s['states']} states, "
          f"{s['steps']} steps, {s['jacobians']} Jacobians, {s['restarts']} restarts)")
    return 0
