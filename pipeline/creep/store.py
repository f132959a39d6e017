"""The HDF5 store of validated creep tests: the interface between `ingest` and `fit`.

Layout (format ``lapcam-creep/1``)::

    /                      attrs: format, n_tests
    /tests/<test_id>/      attrs: load_N, specimen, repeat, source_file, source_first_row
        time_s             float64 [n], attr unit = "s"
        displacement_m     float64 [n], attr unit = "m"  (SI inside; the raw CSV is in mm)
    /summary               compound table, one row per test: test_id, load_N, specimen, repeat,
                           n_samples, duration_s, final_displacement_m, source_file

Files are written atomically (a temporary file beside the target, then renamed), so a failed
ingest never leaves a half-written store.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from lapcam.models.errors import DataError
from lapcam.pipeline.files import atomic_write, write_advice

FORMAT = "lapcam-creep/1"


@dataclass(frozen=True)
class CreepTest:
    """One creep test: a constant load held on one specimen, displacement sampled over time."""

    load_N: float
    specimen: str
    repeat: int
    time_s: np.ndarray
    displacement_m: np.ndarray
    source_file: str = ""
    source_first_row: int = 0

    @property
    def test_id(self) -> str:
        load = f"{self.load_N:g}".replace(".", "p")
        return f"load_{load}N__specimen_{self.specimen}__repeat_{self.repeat}"


def write_store(path: str | Path, tests: list[CreepTest]) -> None:
    """Write ``tests`` to an HDF5 store at ``path`` atomically (see module docstring)."""
    def write(tmp):
        with h5py.File(tmp, "w", track_order=True) as h5:
            h5.attrs["format"] = FORMAT
            h5.attrs["n_tests"] = len(tests)
            group = h5.create_group("tests", track_order=True)
            for test in tests:
                g = group.create_group(test.test_id, track_order=True)
                g.attrs.update(load_N=float(test.load_N), specimen=str(test.specimen),
                               repeat=int(test.repeat), source_file=str(test.source_file),
                               source_first_row=int(test.source_first_row))
                g.create_dataset("time_s", data=np.asarray(test.time_s, float), track_times=False).attrs["unit"] = "s"
                g.create_dataset("displacement_m",
                                 data=np.asarray(test.displacement_m, float), track_times=False).attrs["unit"] = "m"
            summary = np.array(
                [(t.test_id, t.load_N, str(t.specimen), t.repeat, len(t.time_s),
                  float(t.time_s[-1] - t.time_s[0]), float(t.displacement_m[-1]), str(t.source_file))
                 for t in tests],
                dtype=[("test_id", h5py.string_dtype()), ("load_N", "f8"),
                       ("specimen", h5py.string_dtype()), ("repeat", "i8"), ("n_samples", "i8"),
                       ("duration_s", "f8"), ("final_displacement_m", "f8"),
                       ("source_file", h5py.string_dtype())])
            ds = h5.create_dataset("summary", data=summary, track_times=False)
            ds.attrs["units"] = "load_N: N, duration_s: s, final_displacement_m: m"

    try:
        atomic_write(path, write)
    except OSError as exc:
        advice = write_advice(exc, "expected a writable file path (its previous content, if "
                                   "any, is kept)")
        raise DataError(f"cannot write the creep store ({exc.strerror or exc}); {advice}",
                        file=path) from None


def _check_test(path: Path, test_id: str, test: CreepTest) -> CreepTest:
    """A stored test as `fit` needs it, or a DataError naming the store and the test."""
    def bad(what):
        return DataError(f"test {test_id}: {what}; the store is not as `lapcam ingest` writes "
                         "it: run `lapcam ingest` again", file=path)
    t, d = test.time_s, test.displacement_m
    if t.ndim != 1 or d.shape != t.shape or t.size < 2:
        raise bad(f"time_s {t.shape} and displacement_m {d.shape}: expected two 1-D arrays "
                  "of the same length >= 2")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(d))):
        raise bad("non-finite (NaN or infinite) time or displacement; expected finite numbers")
    if np.any(np.diff(t) <= 0):
        raise bad("time not strictly increasing")
    if not (math.isfinite(test.load_N) and test.load_N > 0):
        raise bad(f"load_N {test.load_N}: expected a positive force in N")
    return test


def read_store(path: str | Path) -> list[CreepTest]:
    """Read every test of an HDF5 store written by :func:`write_store`, ordered by load.

    A missing, unreadable or corrupt store, or one whose content is not what ``write_store``
    writes (NaN, unsorted time, no load), is a :class:`DataError` naming it."""
    path = Path(path)
    if not path.exists():
        raise DataError("no such creep store; run `lapcam ingest` first", file=path)
    try:
        with h5py.File(path, "r") as h5:
            if h5.attrs.get("format") != FORMAT:
                raise DataError(f"not a lapcam creep store (format attribute "
                                f"{h5.attrs.get('format')!r}, expected {FORMAT!r})", file=path)
            tests = []
            for test_id, g in h5["tests"].items():
                test = CreepTest(load_N=float(g.attrs["load_N"]),
                                 specimen=str(g.attrs["specimen"]), repeat=int(g.attrs["repeat"]),
                                 time_s=np.asarray(g["time_s"][()], float),
                                 displacement_m=np.asarray(g["displacement_m"][()], float),
                                 source_file=str(g.attrs["source_file"]),
                                 source_first_row=int(g.attrs["source_first_row"]))
                tests.append(_check_test(path, test_id, test))
    except (OSError, KeyError, ValueError, TypeError, AttributeError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise DataError(f"not a readable creep store ({reason}); expected the HDF5 file "
                        "`lapcam ingest` writes: run it again", file=path) from None
    return sorted(tests, key=lambda t: (t.load_N, t.specimen, t.repeat))
