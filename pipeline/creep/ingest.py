"""Stage `ingest`: validate raw creep CSV files and store the tests in HDF5.

Raw format (docs/models.md 3): CSV files, comma-separated, header line
``time_s,displacement_mm,load_N,specimen,repeat`` (any column order), one row per sample.
Any number of files in a folder (``*.csv``, read in sorted order) and any number of tests per
file. A *test* is a contiguous block of rows with the same (specimen, repeat): a constant
load ``load_N`` [N] held on one specimen from t = 0 while the displacement ``displacement_mm``
[mm] creeps (Eq. 1). The store (:mod:`lapcam.pipeline.creep.store`) holds SI units:
displacement in m.

Every check below stops with a :class:`DataError` that names the file, the row (the line number
in the CSV file, header = line 1) and the column, says what was expected, and writes nothing:

- files: unreadable (permissions, a broken symbolic link, a folder or pipe named ``*.csv``:
  never skipped), not UTF-8 (the line of the first bad byte), UTF-16, zero bytes, header only;
  a folder without CSV files; a ``--raw`` folder that does not exist;
- columns: missing, extra (a probable typo is named with the column it should be renamed to;
  a unit suffix other than the format's, such as ``time_ms``, is named as a unit to convert),
  duplicated, empty header fields, not comma-separated; rows with another number of fields
  than the header (also when every row has it: a decimal comma or another separator is named
  as such);
- values: non-numeric (also True/False), empty, NaN or infinite; ``repeat`` not a whole number
  from 0 to ``MAX_REPEAT``; empty ``specimen`` or one containing "/";
- each test: at least 2 samples; time strictly increasing; first time within
  ``TIME_START_TOLERANCE_INTERVALS`` median sample intervals of 0; load > 0 and constant
  within ``LOAD_TOLERANCE_REL`` of the test's first load value;
- tests: the same (specimen, repeat, load) twice, in one file or two (both places are named).

Files are ``*.csv`` in any case of the extension. The fallback to the bundled data set
(:func:`choose_raw_folder`) happens only for an existing folder without any ``*.csv`` entry,
and is logged at WARNING level.

Blank lines at the end of a file are ignored (a blank line inside is an empty-cell error).
A test's stored load is the median of its ``load_N`` values; its ``source_file`` is the file
name and ``source_first_row`` the line of its first sample.

Records that cannot be a creep test as written are errors too, with the evidence:

- a clock jump: an interval between two samples more than ``CLOCK_JUMP_FACTOR`` times the
  median of the intervals around it (a logger's clock set forward, two records joined; a
  gradually slower sampling, as in logarithmic logging, is not a jump);
- a test that does not start near zero displacement: its first displacement more than
  ``START_DISPLACEMENT_FRACTION`` of its largest (an absolute position, not the displacement
  from the load step; Eq. (1) starts at 0).

Values that look like the wrong unit by orders of magnitude are warnings with the evidence
(:class:`UnitWarning`), not errors, since a real test may lie outside the typical range:

- displacement (:class:`DisplacementUnitWarning`): max |displacement| of a file below
  ``METRES_BELOW_MM`` (metres?), or its 90th percentile above ``MICROMETRES_ABOVE_MM``
  (micrometres?); a single value above it in a file whose bulk is plausible is an error
  naming its row (a typo, not a unit);
- time (:class:`TimeUnitWarning`): a test longer than ``MILLISECONDS_LONGER_THAN_S`` sampled
  less often than every ``MILLISECONDS_INTERVAL_S`` (a record in ms under ``time_s``: a 20 s
  test at 150 frames/s reads as 5.6 h at one sample every 6.7 s);
- load (:class:`LoadUnitWarning`): a load above ``MILLINEWTONS_ABOVE_N`` (mN under ``load_N``)
  or below ``KILONEWTONS_BELOW_N`` (kN).
"""

from __future__ import annotations

import csv
import difflib
import io
import logging
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from lapcam.models.errors import ROW_NOTE, DataError, csv_line
from lapcam.pipeline.creep.raw_format import RAW_COLUMNS
from lapcam.pipeline.creep.store import CreepTest, write_store

log = logging.getLogger(__name__)


NUMERIC_COLUMNS = ("time_s", "displacement_mm", "load_N", "repeat")


#: The first time of a test must lie within this many median sample intervals of 0.
TIME_START_TOLERANCE_INTERVALS = 2.0


#: The load within a test must stay within this fraction of the test's first load value.
LOAD_TOLERANCE_REL = 0.01


#: Largest repeat number (a whole number stored as a 64-bit integer; far above any real count).
MAX_REPEAT = 10**9


#: Unit plausibility (Section II: 0.5-6 N on 20 mm specimens gives about 0.05-10 mm of creep).
METRES_BELOW_MM = 0.01


MICROMETRES_ABOVE_MM = 50.0


TYPICAL_RANGE = "typical 0.05-10 mm"


#: Time plausibility: creep tests of abdominal tissue under a capsule's load last seconds to
#: minutes (Section II: 20 s at 150 frames/s); one longer than an hour and sampled less often
#: than once a second is most likely a record in milliseconds.
MILLISECONDS_LONGER_THAN_S = 3600.0


MILLISECONDS_INTERVAL_S = 1.0


#: Load plausibility: the capsule presses the wall with 0.5-6 N (damage limit 5 N, Section II);
#: 50 N on a 20 mm specimen is beyond any tissue test of this kind, 10 mN below its load cell.
MILLINEWTONS_ABOVE_N = 50.0


KILONEWTONS_BELOW_N = 0.01


#: An interval this many times the median of the (up to 10) intervals around it is a clock jump.
CLOCK_JUMP_FACTOR = 50.0


#: A test whose first displacement is more than this fraction of its largest does not start
#: at the load step's zero (the bundled tests start within 17 %: one 0.025 mm count at 0.5 N).
START_DISPLACEMENT_FRACTION = 0.5


_EXPECTED = ", ".join(RAW_COLUMNS)


class UnitWarning(UserWarning):
    """A column whose values suggest another unit than the format's (module docstring)."""


class DisplacementUnitWarning(UnitWarning):
    """Displacements whose magnitude suggests metres or micrometres where mm are expected."""


class TimeUnitWarning(UnitWarning):
    """Times whose span and sampling suggest milliseconds where seconds are expected."""


class LoadUnitWarning(UnitWarning):
    """Loads whose magnitude suggests mN or kN where N are expected."""


@dataclass(frozen=True)
class IngestSummary:
    """What an ingest read: counts, loads and samples (printed by the stage)."""

    n_files: int
    n_tests: int
    n_samples: int
    loads_N: tuple[float, ...]
    tests_per_load: dict[float, int]


def _read_text(path: Path) -> str:
    """The text of a raw CSV file (UTF-8, an optional byte-order mark), or a DataError naming it."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"cannot be read ({exc.strerror or exc}); expected a readable CSV file",
                        file=path) from None
    if data[:2] in (b"\xff\xfe", b"\xfe\xff") or (b"\x00" in data[:200]):
        raise DataError("UTF-16 (or binary) content; expected a CSV text file in UTF-8: save it "
                        f"as 'CSV UTF-8' {ROW_NOTE}", file=path, row=1)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise DataError(f"byte 0x{data[exc.start]:02x} is not UTF-8 text (Latin-1 or Windows "
                        f"encoding?); expected a CSV file in UTF-8: save it as 'CSV UTF-8' "
                        f"{ROW_NOTE}", file=path, row=line) from None
    # Old Mac (CR) and Windows (CR LF) line ends: one line end for the csv module and pandas.
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    if "\x00" in text:
        line = text[:text.index("\x00")].count("\n") + 1
        raise DataError(f"a NUL character (binary content); expected CSV text {ROW_NOTE}",
                        file=path, row=line)
    return text


def _csv_rows(path: Path, text: str):
    """(first line, fields) of every row (a quoted field may span lines); a row the csv module
    cannot read is a DataError."""
    # skipinitialspace as pandas reads the file: a quoted field may follow ", ".
    reader = csv.reader(io.StringIO(text), skipinitialspace=True)
    while True:
        start = reader.line_num + 1
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise DataError(f"not readable as CSV ({exc}); expected comma-separated fields "
                            f"{ROW_NOTE}", file=path, row=start) from None
        yield start, row


#: Units of the raw columns as their names write them (``time_s``: name time, unit s).
_COLUMN_UNITS = {"time": "s", "displacement": "mm", "load": "N"}


_UNIT_SUFFIX = re.compile(r"^\s*([A-Za-z]+)\s*(?:_|\[|\(|/|\s)\s*([A-Za-z\u00b5]+)\s*[\])]?\s*$")


def _unit_mismatch(name: str) -> str | None:
    """A message when ``name`` is a raw column written with another unit or spelling
    (``time_ms``, ``displacement [um]``, ``Load (N)``), else None."""
    match = _UNIT_SUFFIX.match(name)
    if not match or match.group(1).lower() not in _COLUMN_UNITS:
        return None
    quantity, unit = match.group(1).lower(), match.group(2)
    expected = f"{quantity}_{_COLUMN_UNITS[quantity]}"
    if unit.lower() == _COLUMN_UNITS[quantity].lower():
        return f"column '{name}': rename it to '{expected}' (expected columns: {_EXPECTED})"
    return (f"column '{name}' is {quantity} in '{unit}'; expected {quantity} in "
            f"{_COLUMN_UNITS[quantity]} in a column '{expected}': convert the values to "
            f"{_COLUMN_UNITS[quantity]} and rename the column")


def _check_header(path: Path, text: str) -> list[str]:
    header = next((row for _, row in _csv_rows(path, text)), None)
    names = [name.strip() for name in header] if header else []
    if names and names[0].lower().startswith("sep="):
        raise DataError(f"line 1 '{','.join(names)}' is a spreadsheet's separator line; "
                        f"expected the header '{','.join(RAW_COLUMNS)}': remove the line "
                        f"{ROW_NOTE}", file=path, row=1)
    if not any(names):
        raise DataError(f"line 1 is empty; expected the header '{','.join(RAW_COLUMNS)}' "
                        f"{ROW_NOTE}", file=path, row=1)
    if len(names) == 1 and any(sep in names[0] for sep in ";\t"):
        raise DataError(f"header '{names[0]}' is not comma-separated; expected the columns "
                        f"{_EXPECTED} separated by ',' {ROW_NOTE}", file=path, row=1)
    seen = set()
    for position, name in enumerate(names, start=1):
        if name == "":
            raise DataError(f"header field {position} is empty (a trailing or doubled comma?); "
                            f"expected the columns {_EXPECTED} {ROW_NOTE}", file=path, row=1)
        if name in seen:
            raise DataError(f"column '{name}' appears twice in the header; expected each of "
                            f"{_EXPECTED} once {ROW_NOTE}", file=path, row=1, column=name)
        seen.add(name)
    missing = [c for c in RAW_COLUMNS if c not in seen]
    extra = [c for c in names if c not in RAW_COLUMNS]
    for name in extra:
        unit = _unit_mismatch(name)
        if unit:
            raise DataError(f"{unit} {ROW_NOTE}", file=path, row=1, column=name)
        close = difflib.get_close_matches(name, missing, n=1, cutoff=0.6) \
            or difflib.get_close_matches(name, RAW_COLUMNS, n=1, cutoff=0.6)
        if close:
            raise DataError(f"unexpected column '{name}': probably a typo for '{close[0]}'; "
                            f"rename it to '{close[0]}' (expected columns: {_EXPECTED}) "
                            f"{ROW_NOTE}", file=path, row=1, column=name)
    if extra:
        raise DataError(f"unexpected column '{extra[0]}'; expected exactly the columns "
                        f"{_EXPECTED}: remove it {ROW_NOTE}", file=path, row=1, column=extra[0])
    if missing:
        raise DataError(f"missing column '{missing[0]}'; expected the columns {_EXPECTED} "
                        f"{ROW_NOTE}", file=path, row=1, column=missing[0])
    return names


def _numeric(frame: pd.DataFrame, column: str, path: Path) -> np.ndarray:
    values = frame[column]
    if not pd.api.types.is_numeric_dtype(values) or pd.api.types.is_bool_dtype(values):
        # (pandas reads a column of only True/False as booleans: not numbers here)
        converted = pd.to_numeric(values.astype(str).str.strip(), errors="coerce")
        bad = np.flatnonzero(converted.isna().to_numpy())
        if bad.size:
            raw = str(values.iloc[bad[0]]).strip()
            what = "empty cell" if raw == "" else (
                f"NaN value '{raw}'" if raw.lower() in ("nan", "na", "n/a", "null", "none")
                else f"non-numeric value '{raw}'")
            raise DataError(f"{what}; expected a number {ROW_NOTE}", file=path,
                            row=csv_line(bad[0]), column=column)
        values = converted
    array = values.to_numpy(dtype=float)
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise DataError(f"value {array[bad[0]]} is not finite; expected a number {ROW_NOTE}",
                        file=path, row=csv_line(bad[0]), column=column)
    return array


_NUMBER_PART = re.compile(r"^\s*[-+]?\d+\s*$")


def _check_field_counts(path: Path, text: str, n_columns: int) -> None:
    """Every non-blank data row has as many fields as the header (blank lines are left to the
    empty-cell check). More fields where two neighbours look like the two halves of a number
    is a decimal comma; one field holding ';' or a tab is another separator."""
    for line, row in _csv_rows(path, text):
        if line == 1 or not row or len(row) == n_columns:
            continue
        if any("\n" in cell for cell in row):
            hint = "a '\"' opened in this row is not closed: its field runs on over lines"
        elif len(row) > n_columns and any(_NUMBER_PART.match(a) and re.match(r"^\d+", b)
                                        for a, b in zip(row, row[1:])):
            hint = "a decimal comma? write decimals with '.', separate fields with ','"
        elif any(sep in cell for cell in row for sep in ";\t"):
            hint = "fields separated by ';' or a tab? separate them with ','"
        else:
            hint = "a missing or extra field, a decimal comma or another separator?"
        raise DataError(f"{len(row)} fields, expected {n_columns} ({_EXPECTED}; {hint}) "
                        f"{ROW_NOTE}", file=path, row=line)


def _read_frame(path: Path, text: str) -> pd.DataFrame:
    try:
        # index_col=False: a row with one field too many is an error, never a silent index.
        frame = pd.read_csv(io.StringIO(text), skipinitialspace=True, index_col=False,
                            skip_blank_lines=False, na_filter=False, dtype={"specimen": str})
    except (pd.errors.ParserError, ValueError) as exc:
        raise DataError(f"not a readable CSV file: {str(exc).strip()}".replace("\n", " "),
                        file=path) from None
    frame.columns = [str(c).strip() for c in frame.columns]
    # Editors often leave blank lines at the end of a file: drop those (and only those).
    n_keep = len(frame)
    while n_keep and all(str(v).strip() == "" for v in frame.iloc[n_keep - 1]):
        n_keep -= 1
    return frame.iloc[:n_keep]


def read_raw_file(path: str | Path) -> list[CreepTest]:
    """Validate one raw CSV file and return its tests (displacement in m); see module docstring."""
    path = Path(path)
    text = _read_text(path)
    if not text:
        raise DataError(f"empty file (0 bytes); expected a header line '{','.join(RAW_COLUMNS)}' "
                        f"and data rows {ROW_NOTE}", file=path, row=1)
    names = _check_header(path, text)
    _check_field_counts(path, text, len(names))
    frame = _read_frame(path, text)
    if len(frame) == 0:
        raise DataError(f"the file has a header but no data rows; expected rows of "
                        f"{_EXPECTED} from line 2 {ROW_NOTE}", file=path, row=2)
    cols = {c: _numeric(frame, c, path) for c in NUMERIC_COLUMNS}
    codes, names = pd.factorize(frame["specimen"].astype(str))
    specimen = np.array([name.strip() for name in names], dtype=object)[codes]
    # (a line break or other control character in a name is an unclosed quote, mostly)
    for index in np.flatnonzero((specimen == "") | np.array(["/" in s or not s.isprintable()
                                                              for s in specimen])):
        raise DataError(f"specimen name {specimen[index]!r}: expected a non-empty name without "
                        f"'/', line breaks or control characters (an unclosed '\"'?) (e.g. S1) "
                        f"{ROW_NOTE}", file=path, row=csv_line(index), column="specimen")
    repeat = cols["repeat"]
    bad = np.flatnonzero((repeat != np.round(repeat)) | (repeat < 0) | (repeat > MAX_REPEAT))
    if bad.size:
        raise DataError(f"repeat {repeat[bad[0]]:g}: expected a whole number from 0 to "
                        f"{MAX_REPEAT} {ROW_NOTE}",
                        file=path, row=csv_line(bad[0]), column="repeat")
    repeat = repeat.astype(np.int64)
    time, disp_mm, load = cols["time_s"], cols["displacement_mm"], cols["load_N"]
    bad = np.flatnonzero(load <= 0)
    if bad.size:
        raise DataError(f"load {load[bad[0]]:g} N: expected a positive force in N {ROW_NOTE}",
                        file=path, row=csv_line(bad[0]), column="load_N")

    change = np.ones(len(frame), bool)
    change[1:] = (specimen[1:] != specimen[:-1]) | (repeat[1:] != repeat[:-1])
    starts = np.flatnonzero(change)
    stops = np.append(starts[1:], len(frame))
    tests = []
    for a, b in zip(starts, stops):
        name = f"test (specimen {specimen[a]}, repeat {repeat[a]}, lines {csv_line(a)}-{csv_line(b - 1)})"
        if b - a < 2:
            raise DataError(f"{name} has 1 sample; expected at least 2 {ROW_NOTE}",
                            file=path, row=csv_line(a), column="time_s")
        t = time[a:b]
        dt = np.diff(t)
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            j = a + bad[0] + 1
            raise DataError(f"time {time[j]:g} s is not greater than the previous row's "
                            f"{time[j - 1]:g} s; expected time strictly increasing within the "
                            f"{name} (a new test needs its own specimen or repeat) {ROW_NOTE}",
                            file=path, row=csv_line(j), column="time_s")
        interval = float(np.median(dt))
        tolerance = TIME_START_TOLERANCE_INTERVALS * interval
        if abs(t[0]) > tolerance:
            raise DataError(f"{name} starts at t = {t[0]:g} s; expected the load step at t = 0 "
                            f"(first time within {TIME_START_TOLERANCE_INTERVALS:g} sample "
                            f"intervals = {tolerance:.3g} s of 0) {ROW_NOTE}",
                            file=path, row=csv_line(a), column="time_s")
        _check_clock(path, name, t, a)
        _check_start_displacement(path, name, disp_mm[a:b], a)
        _check_time_units(path, name, t)
        F = load[a:b]
        bad = np.flatnonzero(np.abs(F - F[0]) > LOAD_TOLERANCE_REL * F[0])
        if bad.size:
            j = a + bad[0]
            raise DataError(f"load {load[j]:g} N differs from the {name}'s first load "
                            f"{F[0]:g} N; expected a constant load within "
                            f"{LOAD_TOLERANCE_REL:.0%} ({LOAD_TOLERANCE_REL * F[0]:.3g} N) "
                            f"{ROW_NOTE}", file=path, row=csv_line(j), column="load_N")
        tests.append(CreepTest(load_N=float(np.median(F)), specimen=str(specimen[a]),
                               repeat=int(repeat[a]), time_s=t.copy(),
                               displacement_m=disp_mm[a:b] * 1e-3, source_file=path.name,
                               source_first_row=csv_line(a)))
    _check_units(path, disp_mm)
    _check_load_units(path, load)
    return tests


def _check_clock(path: Path, name: str, t: np.ndarray, first: int) -> None:
    """A jump of the clock inside a test (module docstring): a DataError with the evidence."""
    dt = np.diff(t)
    if dt.size < 3:
        return
    for k in np.flatnonzero(dt > CLOCK_JUMP_FACTOR * np.min(dt)):   # few candidates, if any
        around = np.concatenate([dt[max(0, k - 5):k], dt[k + 1:k + 6]])
        typical = float(np.median(around))
        if dt[k] > CLOCK_JUMP_FACTOR * typical:
            raise DataError(
                f"time jumps from {t[k]:g} s to {t[k + 1]:g} s ({dt[k]:.4g} s between two "
                f"samples, {dt[k] / typical:.0f} times the {typical:.4g} s between the samples "
                f"around them) in the {name}: a clock jump or two records joined? expected one "
                f"continuous record per test (more than {CLOCK_JUMP_FACTOR:g} times the "
                f"intervals around is a jump) {ROW_NOTE}",
                file=path, row=csv_line(first + k + 1), column="time_s")


def _check_start_displacement(path: Path, name: str, disp_mm: np.ndarray, first: int) -> None:
    """A test must start near zero displacement (module docstring)."""
    peak = float(np.max(np.abs(disp_mm)))
    if peak > 0 and abs(disp_mm[0]) > START_DISPLACEMENT_FRACTION * peak:
        raise DataError(
            f"the {name} starts at displacement {disp_mm[0]:g} mm, {abs(disp_mm[0]) / peak:.0%} "
            f"of its largest {peak:g} mm; expected the displacement from the load step (0 at "
            f"t = 0, at most {START_DISPLACEMENT_FRACTION:.0%} of the largest): an absolute "
            f"position? subtract the test's first value {ROW_NOTE}",
            file=path, row=csv_line(first), column="displacement_mm")


def _check_time_units(path: Path, name: str, t: np.ndarray) -> None:
    span = float(t[-1] - t[0])
    interval = float(np.median(np.diff(t)))
    if span > MILLISECONDS_LONGER_THAN_S and interval > MILLISECONDS_INTERVAL_S:
        warnings.warn(
            f"{path}: the {name} lasts {span:.4g} s ({span / 3600:.2g} h) with a sample every "
            f"{interval:.4g} s: looks like milliseconds; expected time in s (divide by 1000); "
            f"creep tests of this kind last seconds to minutes", TimeUnitWarning, stacklevel=4)


def _check_load_units(path: Path, load: np.ndarray) -> None:
    peak, low = float(np.max(load)), float(np.min(load))
    if peak > MILLINEWTONS_ABOVE_N:
        message = (f"load {peak:g} in file {path}: looks like mN; expected N, typical 0.5-6 N "
                   f"(divide by 1000)")
    elif low < KILONEWTONS_BELOW_N:
        message = (f"load {low:g} in file {path}: looks like kN; expected N, typical 0.5-6 N "
                   f"(multiply by 1000)")
    else:
        return
    warnings.warn(message, LoadUnitWarning, stacklevel=3)


def _check_units(path: Path, disp_mm: np.ndarray) -> None:
    """The file's displacement unit, judged on the bulk of its values (the 90th percentile of
    |displacement|, a sample of the file: a creep curve's is near its final value), so that one
    absurd value is named as itself, with its row, and not taken for a file in micrometres."""
    magnitude = np.abs(disp_mm)
    peak = float(np.max(magnitude))
    bulk = float(np.percentile(magnitude, 90, method="lower"))
    if peak > MICROMETRES_ABOVE_MM and bulk <= MICROMETRES_ABOVE_MM:
        i = int(np.argmax(magnitude))
        raise DataError(f"displacement {disp_mm[i]:g} mm, while 90% of the file's values are "
                        f"at most {bulk:.3g} mm; expected a creep displacement ({TYPICAL_RANGE}"
                        f", at most {MICROMETRES_ABOVE_MM:g} mm): a typo or a logger glitch? "
                        f"{ROW_NOTE}", file=path, row=csv_line(i), column="displacement_mm")
    if peak == 0.0:
        message = (f"every displacement_mm value in file {path} is 0: no creep recorded? "
                   f"expected mm, {TYPICAL_RANGE}")
    elif peak < METRES_BELOW_MM:
        message = (f"max |displacement| {peak:.3g} in file {path}: looks like metres; "
                   f"expected mm, {TYPICAL_RANGE} (multiply by 1000)")
    elif peak > MICROMETRES_ABOVE_MM:
        message = (f"max |displacement| {peak:.3g} in file {path}: looks like micrometres; "
                   f"expected mm, {TYPICAL_RANGE} (divide by 1000)")
    else:
        return
    warnings.warn(message, DisplacementUnitWarning, stacklevel=3)


def _csv_entries(raw_dir: Path) -> list[Path]:
    """The entries of ``raw_dir`` named ``*.csv`` (any case of the extension), sorted; an
    entry that is not a readable regular file is an error naming it (never skipped)."""
    try:
        entries = sorted(p for p in raw_dir.iterdir() if p.suffix.lower() == ".csv")
    except OSError as exc:
        raise DataError(f"cannot list this folder ({exc.strerror or exc}); expected a readable "
                        "folder of raw creep CSV files", file=raw_dir) from None
    for path in entries:
        if path.is_symlink() and not path.exists():
            raise DataError(f"broken symbolic link (to {os.readlink(path)}, which does not "
                            "exist); expected a CSV file: fix or remove the link", file=path)
        if path.is_dir():
            raise DataError("a folder named like a CSV file; expected a CSV file: rename or "
                            "move it", file=path)
        if not path.is_file():
            raise DataError("not a regular file (a device, pipe or socket); expected a CSV "
                            "file", file=path)
    return entries


def read_raw_folder(raw_dir: str | Path) -> tuple[list[CreepTest], int]:
    """Validate every ``*.csv`` in ``raw_dir`` (sorted); returns (tests, number of files)."""
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        what = "not a folder" if raw_dir.exists() else "no such folder"
        raise DataError(f"{what}; expected a folder of raw creep CSV files", file=raw_dir)
    files = _csv_entries(raw_dir)
    if not files:
        others = sorted(p.name for p in raw_dir.iterdir())[:5]
        raise DataError(f"no *.csv files in this folder (it holds {others or 'nothing'}); "
                        f"expected CSV files with the columns {_EXPECTED}", file=raw_dir)
    tests, first_seen = [], {}
    for path in files:
        for test in read_raw_file(path):
            where = (path, test.source_first_row)
            if test.test_id in first_seen:
                other_path, other_row = first_seen[test.test_id]
                raise DataError(
                    f"duplicated test (specimen {test.specimen}, repeat {test.repeat}, load "
                    f"{test.load_N:g} N): the same test already starts at line {other_row} of "
                    f"{other_path}; expected each (specimen, repeat, load) once: renumber the "
                    f"repeat or remove one copy {ROW_NOTE}",
                    file=path, row=test.source_first_row, column="repeat")
            first_seen[test.test_id] = where
            tests.append(test)
    return tests, len(files)


def ingest(raw_dir: str | Path, out: str | Path) -> IngestSummary:
    """Validate ``raw_dir`` and write the HDF5 store ``out`` (nothing is written on an error)."""
    tests, n_files = read_raw_folder(raw_dir)
    write_store(out, tests)
    per_load: dict[float, int] = {}
    for test in tests:
        per_load[test.load_N] = per_load.get(test.load_N, 0) + 1
    return IngestSummary(n_files=n_files, n_tests=len(tests),
                         n_samples=sum(len(t.time_s) for t in tests),
                         loads_N=tuple(sorted(per_load)),
                         tests_per_load=dict(sorted(per_load.items())))


def choose_raw_folder(raw: Path, bundled: Path | None) -> Path:
    """The folder to ingest: ``raw``, or ``bundled`` when ``raw`` is a folder without any
    ``*.csv`` entry (the documented fallback of the DVC pipeline: the user has no data of
    their own yet), said at WARNING level. A missing ``raw`` is not a fallback: it is an
    error (by :func:`read_raw_folder`), as is any unreadable ``*.csv`` entry in it."""
    if bundled is None or not raw.is_dir() or _csv_entries(raw):
        return raw
    others = sorted(p.name for p in raw.iterdir())
    log.warning("no *.csv file in %s (it holds %s): using the bundled data set %s instead; "
                "put your creep CSV files in %s to fit your own data", raw,
                ", ".join(others[:5]) + (" ..." if len(others) > 5 else "") or "nothing",
                bundled, raw)
    return bundled
