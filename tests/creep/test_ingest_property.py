"""Property: whatever is done to a valid raw creep CSV, `lapcam ingest` ends in one of two ways.

Random mutations of a small valid file (rows deleted, swapped, duplicated; columns deleted,
swapped, duplicated, renamed; separators, decimal marks, encodings, byte-order mark, blank
lines changed; NaN, text and huge numbers injected) are fed through the command line. Each run
ends either

- with exit status 0 and a store equal to what the *hand-cleaned* file gives: the same table
  written plainly (',' between fields, '.' as decimal mark, UTF-8), whose stored values are
  also checked against the table's cells read with Python's float(); or
- with exit status 2, a one-line message naming the file, the previous store byte-identical
  and no other file in its folder,

and never with another exception. When the mutations leave the file's meaning untouched
(columns reordered, byte-order mark, blank lines at the end, Latin-1 of ASCII text, spaces
after the commas) the outcome must be exactly that of the hand-cleaned file.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from lapcam.models.errors import DataError
from lapcam.pipeline import cli
from lapcam.pipeline.creep.ingest import DisplacementUnitWarning, ingest, read_raw_folder
from lapcam.pipeline.creep.raw_format import RAW_COLUMNS
from lapcam.pipeline.creep.store import CreepTest, read_store, write_store

N_PER_TEST = 10  # two tests of 10 samples: small, so that 500 examples run in seconds


def base_table() -> tuple[list[str], list[list[str]]]:
    """(header, rows of cells) of a valid file: specimen S1, repeats 1 and 2, load 2 N."""
    rows = []
    for repeat, scale in ((1, 1.0), (2, 1.1)):
        for k in range(N_PER_TEST):
            t = k / 150.0
            rows.append([f"{t:.6f}", f"{scale * (1 - np.exp(-t / 0.02)):.6f}", "2.0", "S1",
                         str(repeat)])
    return list(RAW_COLUMNS), rows


def render(header, rows, *, sep=",", decimal=".", encoding="utf-8", space="", blank_lines=0,
           header_sep=None) -> bytes:
    """The bytes of a CSV file of the table, written the way the options say."""
    def line(cells, delimiter):
        buffer = io.StringIO()
        csv.writer(buffer, delimiter=delimiter, lineterminator="").writerow(cells)
        if not space:
            return buffer.getvalue()
        # A space after each separator (not inside a quoted field): rewrite field by field.
        quoted = []
        for cell in cells:
            one = io.StringIO()
            csv.writer(one, delimiter=delimiter, lineterminator="").writerow([cell])
            quoted.append(one.getvalue())
        return (delimiter + space).join(quoted)

    def number_cell(cell):
        return cell.replace(".", decimal) if decimal != "." and _is_number(cell) else cell

    lines = [line(header, header_sep or sep)]
    lines += [line([number_cell(c) for c in row], sep) for row in rows]
    text = "\n".join(lines) + "\n" + "\n" * blank_lines
    return text.encode(encoding)


def _is_number(cell: str) -> bool:
    try:
        float(cell)
        return True
    except ValueError:
        return False


# ---- mutations of the table (each changes what the file says) --------------------------------
INJECTED = ["0.5", "2.0", "2", "S2", "3", "nan", "NaN", "inf", "-inf", "1e400", "1e308", "-1e308", "9" * 40, "abc", "", "True",
            "0.5mm", "1,5", "1;5", "\u00e9", "-1", "0", "1e-300", "S 1", "S,2", '"S3"']
RENAMED = ["time_ms", "Time_s", "time (s)", "displacement_m", "displacement [um]", "displacment_mm",
           "load_mN", "Load_N", "specimen_id", "rep", "repeat "]


@st.composite
def table_mutation(draw, n_rows, n_cols):
    # (a changed cell is the most varied mutation: drawn as often as all the others together)
    kind = draw(st.sampled_from(["delete_row", "swap_rows", "duplicate_row", "delete_column",
                                 "swap_columns", "duplicate_column", "rename_column"]
                                + ["set_cell"] * 7))
    row = st.integers(0, max(n_rows - 1, 0))
    col = st.integers(0, max(n_cols - 1, 0))
    if kind in ("delete_row", "duplicate_row"):
        return kind, draw(row)
    if kind == "swap_rows":
        return kind, (draw(row), draw(row))
    if kind == "set_cell":
        return kind, (draw(row), draw(col), draw(st.sampled_from(INJECTED)))
    if kind == "swap_columns":
        return kind, (draw(col), draw(col))
    if kind == "rename_column":
        return kind, (draw(col), draw(st.sampled_from(RENAMED)))
    return kind, draw(col)


def apply(header, rows, mutation):
    header, rows = list(header), [list(r) for r in rows]
    kind, arg = mutation
    if not rows or not header:
        return header, rows
    if kind == "delete_row":
        del rows[arg % len(rows)]
    elif kind == "duplicate_row":
        i = arg % len(rows)
        rows.insert(i + 1, list(rows[i]))
    elif kind == "swap_rows":
        i, j = (a % len(rows) for a in arg)
        rows[i], rows[j] = rows[j], rows[i]
    elif kind == "set_cell":
        i, c, value = arg
        rows[i % len(rows)][c % len(header)] = value
    elif kind == "delete_column":
        c = arg % len(header)
        del header[c]
        for r in rows:
            del r[c]
    elif kind == "swap_columns":
        i, j = (a % len(header) for a in arg)
        header[i], header[j] = header[j], header[i]
        for r in rows:
            r[i], r[j] = r[j], r[i]
    elif kind == "duplicate_column":
        c = arg % len(header)
        header.append(header[c])
        for r in rows:
            r.append(r[c])
    elif kind == "rename_column":
        c, name = arg
        header[c % len(header)] = name
    return header, rows


# ---- how the table is written (the options of render) -----------------------------------------
# Half of the examples are written in ways the format accepts (so that the accepted outcomes
# are checked often), half in any way.
RENDERINGS = st.one_of(
    st.fixed_dictionaries({
        "encoding": st.sampled_from(["utf-8", "utf-8-sig", "latin-1"]),
        "space": st.sampled_from(["", " "]),
        "blank_lines": st.integers(0, 2),
    }),
    st.fixed_dictionaries({
        "sep": st.sampled_from([",", ";", "\t"]),
        "decimal": st.sampled_from([".", ","]),
        "encoding": st.sampled_from(["utf-8", "utf-8-sig", "latin-1", "utf-16"]),
        "space": st.sampled_from(["", " "]),
        "blank_lines": st.integers(0, 2),
        "header_sep": st.sampled_from([None, ";"]),
    }))


def benign(header, rows, rendering) -> bool:
    """Written in a way the format accepts: the outcome must be that of the plain file."""
    ascii_only = all(c.isascii() for c in header) and all(c.isascii() for r in rows for c in r)
    return (rendering.get("sep", ",") == "," and rendering.get("decimal", ".") == "."
            and rendering.get("header_sep") is None
            and (rendering["encoding"] in ("utf-8", "utf-8-sig")
                 or (rendering["encoding"] == "latin-1" and ascii_only)))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def as_tuples(tests: list[CreepTest]) -> list[tuple]:
    return [(t.load_N, t.specimen, t.repeat, t.source_file, t.source_first_row,
             np.asarray(t.time_s).tolist(), np.asarray(t.displacement_m).tolist())
            for t in sorted(tests, key=lambda t: (t.load_N, t.specimen, t.repeat))]


def stored(path: Path) -> list[tuple]:
    return as_tuples(read_store(path))


def hand_cleaned_outcome(header, rows, folder: Path):
    """The tests the plainly written table gives (the validation of the ingest, without the
    store, which the command-line run checks), or the DataError it gives."""
    raw = folder / "clean"
    raw.mkdir()
    (raw / "a.csv").write_bytes(render(header, rows))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DisplacementUnitWarning)
        try:
            return as_tuples(read_raw_folder(raw)[0])
        except DataError as exc:
            return exc


def check_against_cells(header, rows, tests: list[tuple]) -> None:
    """Independent of ingest: each stored test is the rows of its (specimen, repeat), in file
    order, with time and displacement (mm -> m) as float() reads the cells, and meets the
    documented format (finite numbers, time strictly increasing from about 0, a positive
    constant load, a whole repeat number)."""
    col = {name.strip(): i for i, name in enumerate(header)}
    assert sum(len(t[5]) for t in tests) == len(rows)          # every row in exactly one test
    for load, specimen, repeat, _, first_row, time_s, disp_m in tests:
        assert np.all(np.isfinite(time_s)) and np.all(np.isfinite(disp_m))
        assert np.all(np.diff(time_s) > 0) and len(time_s) >= 2
        assert abs(time_s[0]) <= 2 * np.median(np.diff(time_s))
        assert math.isfinite(load) and load > 0 and isinstance(repeat, int) and repeat >= 0
        block = rows[first_row - 2: first_row - 2 + len(time_s)]
        assert all(r[col["specimen"]].strip() == specimen for r in block)
        assert all(float(r[col["repeat"]]) == repeat for r in block)
        np.testing.assert_allclose(time_s, [float(r[col["time_s"]]) for r in block],
                                   rtol=1e-15, atol=0)
        np.testing.assert_allclose(disp_m, [float(r[col["displacement_mm"]]) * 1e-3
                                            for r in block], rtol=1e-15, atol=0)
        assert load > 0


PREVIOUS = [CreepTest(load_N=1.0, specimen="OLD", repeat=7, time_s=np.array([0.0, 1.0]),
                      displacement_m=np.array([0.0, 1e-3]), source_file="old.csv",
                      source_first_row=2)]


@pytest.fixture(scope="module")
def previous_store(tmp_path_factory) -> Path:
    """A store from an earlier ingest, which a failed ingest must leave as it was."""
    path = tmp_path_factory.mktemp("previous") / "creep.h5"
    write_store(path, PREVIOUS)
    return path


@pytest.fixture(scope="module")
def cached_parser():
    """The command-line parser, built once: cli.main builds it per call, which would be most
    of the time of an example; parsing and running are unchanged."""
    parser = cli.build_parser("ingest")
    original = cli.build_parser
    cli.build_parser = lambda only=None: parser
    yield
    cli.build_parser = original


@settings(max_examples=500, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(data=st.data(), rendering=RENDERINGS)
def test_any_mutation_gives_the_hand_cleaned_store_or_one_line_error(data, rendering, capsys,
                                                                    previous_store,
                                                                    cached_parser):
    header, rows = base_table()
    for _ in range(data.draw(st.integers(0, 3), label="n_mutations")):
        mutation = data.draw(table_mutation(len(rows), len(header)), label="mutation")
        header, rows = apply(header, rows, mutation)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        raw, out = folder / "raw", folder / "store" / "creep.h5"
        raw.mkdir()
        out.parent.mkdir()
        shutil.copyfile(previous_store, out)
        previous_hash = sha256(out)
        content = render(header, rows, **rendering)
        (raw / "a.csv").write_bytes(content)
        capsys.readouterr()
        status = cli.main(["ingest", "--raw", str(raw), "--out", str(out)])
        err = capsys.readouterr().err.strip().splitlines()
        assert sorted(p.name for p in out.parent.iterdir()) == ["creep.h5"]  # no temporary file
        is_benign = benign(header, rows, rendering)
        event(f"exit {status}" + (" (benign writing)" if is_benign else ""))
        # (an error on a file written in an unaccepted way needs no comparison: saves time)
        expected = hand_cleaned_outcome(header, rows, folder) if status == 0 or is_benign \
            else None
        if status == 0:
            assert not isinstance(expected, DataError), (
                f"accepted a file whose hand-cleaned form is an error: {expected}")
            assert stored(out) == expected
            check_against_cells(header, rows, expected)
        else:
            assert status == 2
            errors = [e for e in err if e.startswith("lapcam ingest: error: ")]
            assert len(errors) == 1 and "a.csv" in errors[0], err
            assert sha256(out) == previous_hash
        if is_benign:
            assert (status == 0) == (not isinstance(expected, DataError)), (
                f"status {status} but the hand-cleaned file gives {expected!r}: {err}")


def test_the_unmutated_file_is_accepted_in_every_benign_writing(tmp_path):
    """The property's starting point is valid, and each accepted writing stores it unchanged."""
    header, rows = base_table()
    reference = None
    for i, options in enumerate([{}, {"encoding": "utf-8-sig"}, {"encoding": "latin-1"},
                                 {"space": " "}, {"blank_lines": 2}]):
        raw = tmp_path / f"raw{i}"
        raw.mkdir()
        (raw / "a.csv").write_bytes(render(header, rows, **options))
        ingest(raw, tmp_path / f"s{i}.h5")
        tests = stored(tmp_path / f"s{i}.h5")
        assert len(tests) == 2
        check_against_cells(header, rows, tests)
        reference = reference or tests
        assert tests == reference
