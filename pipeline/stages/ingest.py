"""Stage `lapcam ingest`: raw creep CSV files validated into the HDF5 store.
"""

from __future__ import annotations

import argparse
import logging
import warnings
from pathlib import Path

from lapcam.pipeline.creep.ingest import (
    UnitWarning,
    choose_raw_folder,
    ingest,
)

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--raw", required=True, type=Path,
                        help="folder of raw creep CSV files (time_s, displacement_mm, load_N, "
                             "specimen, repeat)")
    parser.add_argument("--out", required=True, type=Path, help="HDF5 store to write")
    parser.add_argument("--bundled", type=Path, default=None,
                        help="folder of the bundled data set, read instead of --raw when --raw "
                             "holds no CSV file (the user has no data of their own)")


def run(args: argparse.Namespace) -> int:
    args.raw = choose_raw_folder(args.raw, getattr(args, "bundled", None))
    # Unit warnings become log lines (one per file), also when a later file stops the ingest.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UnitWarning)
        try:
            summary = ingest(args.raw, args.out)
        finally:
            for w in caught:
                if issubclass(w.category, UnitWarning):
                    log.warning("%s", w.message)
                else:
                    warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    loads = ", ".join(f"{load:g} N x {n}" for load, n in summary.tests_per_load.items())
    print(f"ingest: {summary.n_files} files, {summary.n_tests} tests, {summary.n_samples} "
          f"samples; tests per load: {loads} -> {args.out}")
    return 0

