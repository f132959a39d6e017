"""runs.h5 and runs.csv: the table of every run, rewritten atomically while results arrive.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from lapcam.models.errors import DataError
from lapcam.pipeline.files import atomic_write
from lapcam.pipeline.sweep.config import BOOL_COLUMNS


def _csv_frame(rows: list[dict]) -> pd.DataFrame:
    frame = pd.DataFrame(rows)
    for c in BOOL_COLUMNS:
        if c in frame:
            frame[c] = frame[c].map(lambda b: "" if b is None else ("true" if b else "false"))
    return frame


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


#: unit attribute of a runs.h5 column from its name's suffix (longest suffix first)
_UNIT_SUFFIXES = (("_m_per_Ns", "m/(N s)"), ("_m_per_N", "m/N"), ("_m_per_s", "m/s"),
                  ("_N_per_m", "N/m"), ("_Ns_per_m", "N s/m"), ("_pct", "%"), ("_N", "N"),
                  ("_m", "m"), ("_s", "s"))


def _column_unit(name: str) -> str:
    for suffix, unit in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return ""


def write_runs_table(path: str | Path, rows: list[dict], *, n_planned: int,
                     complete: bool) -> None:
    """``runs.h5``: one row per finished run, as runs.csv, in HDF5 (h5py), written atomically.

    Group ``runs``: one 1-D dataset per column, in row order, with attributes ``unit`` (from
    the column name's suffix: ``_m``, ``_N``, ``_s``, ``_m_per_N`` ...; "" for counts, flags,
    text) and ``kind`` (``float``, ``int``, ``bool`` stored as 1.0/0.0 with NaN for "not
    applicable", ``text``). File attributes: ``n_rows``, ``n_planned``, ``complete`` (False
    while the sweep is still running). :func:`read_runs_table` reads it back."""
    import h5py
    frame = pd.DataFrame(rows)

    def kind_of(values) -> str:
        present = [v for v in values if v is not None and not (isinstance(v, float)
                                                                and math.isnan(v))]
        if present and all(isinstance(v, (bool, np.bool_)) for v in present):
            return "bool"
        if all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))
               for v in present) and len(present) == len(values) and present:
            return "int"
        if all(isinstance(v, (int, float, np.integer, np.floating))
               and not isinstance(v, (bool, np.bool_)) for v in present):
            return "float"
        return "text"

    def write(tmp):
        with h5py.File(tmp, "w", track_order=True) as f:
            f.attrs["n_rows"], f.attrs["n_planned"] = len(frame), int(n_planned)
            f.attrs["complete"] = bool(complete)
            f.attrs["description"] = ("lapcam sweep: one row per finished run (runs.csv in "
                                      "HDF5); SI units, see each column's 'unit'")
            g = f.create_group("runs", track_order=True)
            g.attrs["columns"] = [str(c) for c in frame.columns]   # HDF5 lists names sorted
            for c in frame.columns:
                values = list(frame[c])
                kind = kind_of(values)
                if kind == "text":
                    data = np.array(["" if v is None or (isinstance(v, float) and math.isnan(v))
                                     else str(v) for v in values], dtype=object)
                    ds = g.create_dataset(c, data=data, dtype=h5py.string_dtype(), track_times=False)
                elif kind == "int":
                    ds = g.create_dataset(c, data=np.array(values, dtype=np.int64), track_times=False)
                else:
                    data = np.array([math.nan if v is None else float(v) for v in values],
                                    dtype=np.float64)
                    ds = g.create_dataset(c, data=data, track_times=False)
                ds.attrs["unit"], ds.attrs["kind"] = _column_unit(c), kind
    atomic_write(Path(path), write)


def read_runs_table(path: str | Path) -> pd.DataFrame:
    """The rows of a ``runs.h5`` (:func:`write_runs_table`); flags as True/False/None."""
    import h5py
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DataError(f"not a readable runs table ({exc})", file=path) from exc
    with f:
        if "runs" not in f:
            raise DataError("no group 'runs': not a lapcam sweep table", file=path)
        columns = {}
        g = f["runs"]
        for c in g.attrs.get("columns", sorted(g)):
            ds = g[c]
            kind = ds.attrs.get("kind", "float")
            if kind == "text":
                columns[c] = [v.decode() if isinstance(v, bytes) else v for v in ds[()]]
            elif kind == "bool":
                columns[c] = [None if math.isnan(v) else bool(v) for v in ds[()]]
            else:
                columns[c] = ds[()]
        return pd.DataFrame(columns)


class _RunsTable:
    """runs.h5 kept up to date while results arrive: rewritten (atomically) when a row arrived
    and ``interval_s`` passed since the last write; :meth:`flush` writes what is pending."""

    def __init__(self, path: Path, rows: dict, n_planned: int, interval_s: float):
        import time
        self.path, self.rows, self.n_planned, self.interval_s = path, dict(rows), n_planned, \
            interval_s
        self._clock, self._last, self._pending, self.writes = time.monotonic, -math.inf, \
            False, 0

    def add(self, key: str, row: dict) -> None:
        self.rows[key] = row
        self._pending = True
        if self._clock() - self._last >= self.interval_s:
            self.flush()

    def flush(self) -> None:
        if self._pending:
            write_runs_table(self.path, list(self.rows.values()), n_planned=self.n_planned,
                             complete=False)
            self._last, self._pending = self._clock(), False
            self.writes += 1

