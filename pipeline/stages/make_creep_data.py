"""Stage `lapcam bundled-data`: the bundled creep data set, seeded, from Table I.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lapcam.models.errors import DataError, ParameterError
from lapcam.pipeline.config import add_params_argument, load_section
from lapcam.pipeline.creep.synthetic import (
    CreepDataConfig,
    bundled_creep_frame,
    write_raw_folder,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path,
                        help="folder for the raw CSV files (one per specimen and load)")
    add_params_argument(parser, "make_creep_data")


def run(args: argparse.Namespace) -> int:
    config = load_section(args.params, "make_creep_data", CreepDataConfig)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise DataError("exists and is not a folder; expected a folder for the raw creep CSV "
                        "files (or a path that does not exist yet)", file=out)
    try:
        frame = bundled_creep_frame(config)
    except ParameterError as exc:
        raise ParameterError(f"{args.params}: section 'make_creep_data': {exc}") from None
    try:
        written = write_raw_folder(frame, out)
    except OSError as exc:
        raise DataError(f"cannot write the raw creep CSV files ({exc.strerror or exc})",
                        file=exc.filename or out) from None
    for path, n_tests, n_rows in written:
        print(f"wrote {path} ({n_tests} tests, {n_rows} rows)")
    names = {path.name for path, _, _ in written}
    stale = sorted(p.name for p in Path(args.out).glob("*.csv") if p.name not in names)
    if stale:
        print(f"note: {args.out} also holds {len(stale)} CSV file(s) this run did not write "
              f"(ingest reads them too): {', '.join(stale[:5])}{' ...' if len(stale) > 5 else ''}")
    n_tests = sum(w[1] for w in written)
    print(f"bundled-data: {len(written)} files, {n_tests} tests, "
          f"{frame['load_N'].nunique()} loads, {len(frame)} samples, seed {config.seed} "
          f"-> {args.out}")
    return 0

