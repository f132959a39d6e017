"""Stage ingest: every kind of bad raw input is a DataError naming file, row and column, and
nothing is written; good input round-trips through the HDF5 store in SI units."""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import pytest
from lapcam.models.errors import DataError
from lapcam.models.parameters import table1
from lapcam.pipeline.creep.ingest import (
    DisplacementUnitWarning,
    LoadUnitWarning,
    TimeUnitWarning,
    UnitWarning,
    ingest,
)
from lapcam.pipeline.creep.store import CreepTest, read_store, write_store
from lapcam.pipeline.creep.synthetic import generate_creep_frame, write_raw_folder
from lapcam.pipeline.stages import ingest as ingest_stage

HEADER = "time_s,displacement_mm,load_N,specimen,repeat"
N_ROWS = 16  # samples per test in the hand-made files: 0.1 s at 150 frames/s


def test_rows(specimen="S1", repeat=1, load=2.0, t0=0.0, scale=1.0, n=N_ROWS):
    """CSV data lines of one plausible test: creep of about 1 mm, 150 frames/s."""
    t = t0 + np.arange(n) / 150.0
    d = scale * (1.0 - np.exp(-t / 0.05))
    return [f"{ti:.6f},{di:.6f},{load:g},{specimen},{repeat}" for ti, di in zip(t, d)]


test_rows.__test__ = False  # a helper, not a test


def write(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def two_tests():
    """Header + S1 repeat 1 (lines 2-17) + S1 repeat 2 (lines 18-33)."""
    return [HEADER] + test_rows(repeat=1) + test_rows(repeat=2)


def replace_cell(lines, line_number, column, value):
    """Set one cell; line_number is the 1-based line in the file (header = 1)."""
    lines = list(lines)
    cells = lines[line_number - 1].split(",")
    cells[HEADER.split(",").index(column)] = value
    lines[line_number - 1] = ",".join(cells)
    return lines


# Each case: builds files in a folder, and the (file name, row, column, text) the error must name.
def case_typo(d):
    write(d / "a.csv", [HEADER.replace("displacement_mm", "displacment_mm")] + test_rows())
    return "a.csv", 1, "displacment_mm", "rename it to 'displacement_mm'"


def case_missing_column(d):
    write(d / "a.csv", ["time_s,displacement_mm,specimen,repeat"]
          + [",".join(r.split(",")[i] for i in (0, 1, 3, 4)) for r in test_rows()])
    return "a.csv", 1, "load_N", "missing column 'load_N'"


def case_extra_column(d):
    write(d / "a.csv", [HEADER + ",temperature_C"] + [r + ",37" for r in test_rows()])
    return "a.csv", 1, "temperature_C", "unexpected column 'temperature_C'"


def case_duplicated_column(d):
    write(d / "a.csv", [HEADER + ",load_N"] + [r + ",2" for r in test_rows()])
    return "a.csv", 1, "load_N", "appears twice"


def case_non_numeric(d):
    write(d / "a.csv", replace_cell(two_tests(), 7, "displacement_mm", "0.5mm"))
    return "a.csv", 7, "displacement_mm", "non-numeric value '0.5mm'; expected a number"


def case_empty_cell(d):
    write(d / "a.csv", replace_cell(two_tests(), 20, "time_s", ""))
    return "a.csv", 20, "time_s", "empty cell; expected a number"


def case_nan(d):
    write(d / "a.csv", replace_cell(two_tests(), 11, "load_N", "NaN"))
    return "a.csv", 11, "load_N", "NaN value 'NaN'"


def case_blank_line_inside(d):
    lines = two_tests()
    write(d / "a.csv", lines[:9] + [""] + lines[9:])
    return "a.csv", 10, "time_s", "empty cell"


def case_wrong_field_count(d):
    write(d / "a.csv", replace_cell(two_tests(), 5, "displacement_mm", "0,31"))  # decimal comma
    return "a.csv", 5, None, "6 fields, expected 5"


def case_time_not_increasing(d):
    lines = two_tests()
    lines[24 - 1], lines[25 - 1] = lines[25 - 1], lines[24 - 1]  # swap two samples of repeat 2
    write(d / "a.csv", lines)
    return "a.csv", 25, "time_s", "expected time strictly increasing"


def case_time_not_starting_at_zero(d):
    write(d / "a.csv", [HEADER] + test_rows(repeat=1) + test_rows(repeat=2, t0=1.0))
    return "a.csv", 18, "time_s", "within 2 sample intervals = 0.0133 s of 0"


def case_clock_jump(d):
    """The clock of repeat 2 set forward by an hour from its 8th sample (line 25) on."""
    lines = two_tests()
    for line in range(25, 34):
        t = float(lines[line - 1].split(",")[0]) + 3600.0
        lines = replace_cell(lines, line, "time_s", f"{t:.6f}")
    write(d / "a.csv", lines)
    return "a.csv", 25, "time_s", "time jumps from 0.04 s to 3600.05 s"


def case_displacement_not_zeroed(d):
    """Repeat 2 written as the indenter's absolute position (12 mm + the creep)."""
    rows = [r.split(",") for r in test_rows(repeat=2)]
    rows = [",".join([r[0], f"{float(r[1]) + 12.0:.6f}", *r[2:]]) for r in rows]
    write(d / "a.csv", [HEADER] + test_rows(repeat=1) + rows)
    return "a.csv", 18, "displacement_mm", "starts at displacement 12 mm, 93% of its largest"


def case_absurd_displacement_outlier(d):
    """One cell typed 1000 times too large: named with its row, not taken for micrometres."""
    write(d / "a.csv", replace_cell(two_tests(), 12, "displacement_mm", "860"))
    return "a.csv", 12, "displacement_mm", "displacement 860 mm, while 90% of the file's values"


def case_load_not_constant(d):
    write(d / "a.csv", replace_cell(two_tests(), 9, "load_N", "2.05"))
    return "a.csv", 9, "load_N", "expected a constant load within 1% (0.02 N)"


def case_load_not_positive(d):
    write(d / "a.csv", [HEADER] + test_rows(repeat=1) + test_rows(repeat=2, load=-2.0))
    return "a.csv", 18, "load_N", "expected a positive force"


def case_repeat_not_whole(d):
    write(d / "a.csv", [HEADER] + test_rows(repeat=1) + test_rows(repeat=1.5))
    return "a.csv", 18, "repeat", "expected a whole number"


def case_specimen_with_slash(d):
    write(d / "a.csv", [HEADER] + test_rows(specimen="pig1/S1"))
    return "a.csv", 2, "specimen", "without '/'"


def case_duplicate_in_same_file(d):
    # S1 r1, S1 r2, S1 r1 again (same load): the third block repeats the first.
    write(d / "a.csv", two_tests() + test_rows(repeat=1))
    return "a.csv", 34, "repeat", "already starts at line 2 of"


def case_duplicate_in_other_file(d):
    write(d / "a.csv", two_tests())
    write(d / "b.csv", [HEADER] + test_rows(repeat=3) + test_rows(repeat=2))
    return "b.csv", 18, "repeat", "a.csv"


def case_zero_bytes(d):
    write(d / "a.csv", two_tests())
    (d / "b.csv").write_bytes(b"")
    return "b.csv", 1, None, "empty file (0 bytes)"


def case_header_only(d):
    write(d / "a.csv", [HEADER])
    return "a.csv", 2, None, "header but no data rows"


def case_semicolons(d):
    write(d / "a.csv", [HEADER.replace(",", ";")] + [r.replace(",", ";") for r in test_rows()])
    return "a.csv", 1, None, "not comma-separated"


def case_trailing_comma_in_header(d):
    write(d / "a.csv", [HEADER + ","] + [r + "," for r in test_rows()])
    return "a.csv", 1, None, "header field 6 is empty"


def case_infinite(d):
    write(d / "a.csv", replace_cell(two_tests(), 30, "displacement_mm", "inf"))
    return "a.csv", 30, "displacement_mm", "is not finite"


def case_single_sample_test(d):
    write(d / "a.csv", two_tests() + test_rows(repeat=3, n=1))
    return "a.csv", 34, "time_s", "has 1 sample; expected at least 2"


def case_decimal_comma_in_every_row(d):
    # Every row has the same (wrong) number of fields: the header count is what is expected.
    write(d / "a.csv", [HEADER] + [r.replace(".", ",") for r in test_rows()])
    return "a.csv", 2, None, "7 fields, expected 5"


def case_decimal_comma_one_column_every_row(d):
    # One field too many in every row: never an index column read silently.
    rows = [",".join([c[0], c[1].replace(".", ","), *c[2:]]) for c in
            (r.split(",") for r in test_rows())]
    write(d / "a.csv", [HEADER] + rows)
    return "a.csv", 2, None, "a decimal comma? write decimals with '.'"


def case_semicolon_rows_under_comma_header(d):
    write(d / "a.csv", [HEADER] + [r.replace(",", ";") for r in test_rows()])
    return "a.csv", 2, None, "1 fields, expected 5 (time_s, displacement_mm, load_N, specimen, " \
        "repeat; fields separated by ';' or a tab?"


def case_latin1_bytes(d):
    lines = two_tests()
    data = ("\n".join(lines[:6]) + "\n").encode() + lines[6].replace("S1", "S\u00e9").encode(
        "latin-1") + ("\n" + "\n".join(lines[7:]) + "\n").encode()
    (d / "a.csv").write_bytes(data)
    return "a.csv", 7, None, "byte 0xe9 is not UTF-8 text"


def case_utf16(d):
    (d / "a.csv").write_bytes("\n".join(two_tests()).encode("utf-16"))
    return "a.csv", 1, None, "UTF-16"


def case_unit_suffix_ms(d):
    write(d / "a.csv", [HEADER.replace("time_s", "time_ms")] + test_rows())
    return "a.csv", 1, "time_ms", "is time in 'ms'; expected time in s in a column 'time_s'"


def case_unit_suffix_um(d):
    write(d / "a.csv", [HEADER.replace("displacement_mm", "displacement_um")] + test_rows())
    return "a.csv", 1, "displacement_um", "convert the values to mm"


def case_unit_in_brackets(d):
    write(d / "a.csv", [HEADER.replace("load_N", "load [N]")] + test_rows())
    return "a.csv", 1, "load [N]", "rename it to 'load_N'"


def case_repeat_too_large(d):
    write(d / "a.csv", [HEADER] + test_rows(repeat=1) + test_rows(repeat="1e300"))
    return "a.csv", 18, "repeat", "expected a whole number from 0 to 1000000000"


def case_boolean_column(d):
    write(d / "a.csv", [HEADER] + [",".join([*r.split(",")[:4], "True"]) for r in test_rows()])
    return "a.csv", 2, "repeat", "non-numeric value 'True'"


def case_duplicated_time(d):
    lines = two_tests()
    write(d / "a.csv", lines[:8] + [lines[7]] + lines[8:])  # line 8 twice
    return "a.csv", 9, "time_s", "is not greater than the previous row's"


def case_negative_time(d):
    write(d / "a.csv", [HEADER] + test_rows(t0=-1.0))
    return "a.csv", 2, "time_s", "expected the load step at t = 0"


def case_zero_load(d):
    write(d / "a.csv", [HEADER] + test_rows(load=0.0))
    return "a.csv", 2, "load_N", "expected a positive force"


def case_only_blank_lines(d):
    (d / "a.csv").write_text("\n\n")
    return "a.csv", 1, None, "line 1 is empty"


def case_unclosed_quote(d):
    lines = two_tests()
    lines[4] = lines[4].replace(",S1,", ',"S1,')           # the quote runs on to the end
    write(d / "a.csv", lines)
    return "a.csv", 5, None, "a '\"' opened in this row is not closed"


def case_spreadsheet_separator_line(d):
    write(d / "a.csv", ["sep=,"] + two_tests())
    return "a.csv", 1, None, "a spreadsheet's separator line"


def case_field_too_large_for_csv(d):
    write(d / "a.csv", two_tests() + ["1" * 200_000 + ",0.5,2,S1,3"])
    return "a.csv", 34, None, "not readable as CSV (field larger than field limit"


CASES = [case_unclosed_quote, case_spreadsheet_separator_line, case_field_too_large_for_csv,
         case_decimal_comma_in_every_row, case_decimal_comma_one_column_every_row,
         case_semicolon_rows_under_comma_header, case_latin1_bytes, case_utf16,
         case_unit_suffix_ms, case_unit_suffix_um, case_unit_in_brackets, case_repeat_too_large,
         case_boolean_column, case_duplicated_time, case_negative_time, case_zero_load,
         case_only_blank_lines,
         case_infinite, case_single_sample_test, case_trailing_comma_in_header, case_typo, case_missing_column, case_extra_column,
         case_duplicated_column,
         case_non_numeric, case_empty_cell, case_nan, case_blank_line_inside,
         case_wrong_field_count, case_time_not_increasing, case_time_not_starting_at_zero,
         case_load_not_constant, case_load_not_positive, case_repeat_not_whole,
         case_specimen_with_slash, case_duplicate_in_same_file, case_duplicate_in_other_file,
         case_zero_bytes, case_header_only, case_semicolons, case_clock_jump,
         case_displacement_not_zeroed, case_absurd_displacement_outlier]


@pytest.mark.parametrize("make_case", CASES, ids=[c.__name__[5:] for c in CASES])
def test_bad_input_names_file_row_column_and_writes_nothing(tmp_path, make_case):
    raw = tmp_path / "raw"
    raw.mkdir()
    name, row, column, text = make_case(raw)
    out = tmp_path / "out" / "creep.h5"
    out.parent.mkdir()
    write_store(out, [CreepTest(load_N=1.0, specimen="OLD", repeat=1, time_s=np.array([0.0, 1.0]),
                                displacement_m=np.array([0.0, 1e-3]))])   # an earlier ingest's
    before = sha256(out)
    with pytest.raises(DataError) as info:
        ingest(raw, out)
    error, message = info.value, str(info.value)
    assert error.file.name == name and name in message
    assert error.row == row and f"row {row}" in message
    assert "header = line 1" in message
    assert error.column == column
    if column is not None:
        assert f"column '{column}'" in message
    assert text in message
    assert "\n" not in message
    assert sha256(out) == before                                       # the earlier store intact
    assert [p.name for p in out.parent.iterdir()] == ["creep.h5"]      # no temporary file


def test_folder_without_csv_files(tmp_path):
    (tmp_path / "notes.txt").write_text("creep tests to come\n")
    with pytest.raises(DataError, match=r"no \*\.csv files") as info:
        ingest(tmp_path, tmp_path / "creep.h5")
    assert info.value.file == tmp_path
    assert not (tmp_path / "creep.h5").exists()


def test_missing_folder(tmp_path):
    with pytest.raises(DataError, match="no such folder"):
        ingest(tmp_path / "nowhere", tmp_path / "creep.h5")


@pytest.mark.parametrize("scale, looks_like", [(1e-3, "metres"), (1e3, "micrometres")])
def test_displacement_in_wrong_unit_is_a_warning_with_evidence(tmp_path, scale, looks_like):
    raw = tmp_path / "raw"
    raw.mkdir()
    write(raw / "good.csv", [HEADER] + test_rows(specimen="S1"))
    write(raw / "odd.csv", [HEADER] + test_rows(specimen="S2", scale=scale))  # peak ~ scale * 0.86
    with pytest.warns(DisplacementUnitWarning) as record:
        ingest(raw, tmp_path / "creep.h5")
    messages = [str(w.message) for w in record if w.category is DisplacementUnitWarning]
    assert len(messages) == 1  # only the odd file
    assert f"looks like {looks_like}" in messages[0] and "odd.csv" in messages[0]
    assert f"max |displacement| {scale * (1 - np.exp(-15 / 150 / 0.05)):.3g}" in messages[0]
    assert "expected mm" in messages[0]
    assert len(read_store(tmp_path / "creep.h5")) == 2  # a warning, not an error


def test_time_in_milliseconds_is_a_warning_with_evidence(tmp_path):
    """A 20 s test at 150 frames/s written in ms under time_s reads as 5.6 h every 6.7 s."""
    t_ms = np.arange(3001) / 150.0 * 1e3
    d = 1.0 - np.exp(-t_ms / 1e3 / 5.0)
    write(tmp_path / "ms.csv", [HEADER] + [f"{ti:.6f},{di:.6f},2,S1,1"
                                            for ti, di in zip(t_ms, d)])
    with pytest.warns(TimeUnitWarning) as record:
        ingest(tmp_path, tmp_path / "creep.h5")
    message = str(next(w.message for w in record if w.category is TimeUnitWarning))
    assert "ms.csv" in message and "lasts 2e+04 s (5.6 h) with a sample every 6.667 s" in message
    assert "looks like milliseconds; expected time in s (divide by 1000)" in message


@pytest.mark.parametrize("load, looks_like", [("2000", "mN"), ("0.002", "kN")])
def test_load_in_wrong_unit_is_a_warning_with_evidence(tmp_path, load, looks_like):
    write(tmp_path / "a.csv", [HEADER] + test_rows(load=float(load)))
    with pytest.warns(LoadUnitWarning) as record:
        ingest(tmp_path, tmp_path / "creep.h5")
    message = str(next(w.message for w in record if w.category is LoadUnitWarning))
    assert f"load {load} in file" in message and f"looks like {looks_like}; expected N" in message


def test_logarithmic_sampling_and_plausible_units_are_no_jump_and_no_warning(tmp_path):
    """Samples ever further apart (a logarithmic logger: 20 per decade from 10 ms to 1000 s),
    1 N, creep of a few mm: a record of 1000 s is no clock jump and no unit warning; nor is
    the bundled data set (tests/creep/test_fit.py ingests it)."""
    t = np.concatenate([[0.0], np.logspace(-2, 3, 101)])
    d = 3.0 * (1.0 - np.exp(-t / 5.0))
    write(tmp_path / "log.csv", [HEADER] + [f"{ti:.6f},{di:.6f},1,S1,1" for ti, di in zip(t, d)])
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnitWarning)
        ingest(tmp_path, tmp_path / "creep.h5")
    assert len(read_store(tmp_path / "creep.h5")) == 1


def test_plausible_millimetres_give_no_warning(tmp_path):
    write(tmp_path / "a.csv", two_tests())
    with warnings.catch_warnings():
        warnings.simplefilter("error", DisplacementUnitWarning)
        ingest(tmp_path, tmp_path / "creep.h5")


def test_tolerances_accept_what_they_state(tmp_path):
    """Start 1.5 sample intervals after 0, load wandering 0.5 %, spaces, column order, blank
    lines at the end and a byte-order mark: all accepted."""
    rows = test_rows(repeat=1, t0=1.5 / 150.0) + test_rows(repeat=2)
    rows = replace_cell([HEADER] + rows, 5, "load_N", "2.01")[1:]
    reordered = ["\ufeffspecimen, repeat, time_s, load_N, displacement_mm"] + [
        ", ".join([c[3], c[4], c[0], c[2], c[1]]) for c in (r.split(",") for r in rows)]
    write(tmp_path / "a.csv", reordered + ["", ""])
    summary = ingest(tmp_path, tmp_path / "creep.h5")
    assert (summary.n_files, summary.n_tests, summary.n_samples) == (1, 2, 2 * N_ROWS)
    tests = read_store(tmp_path / "creep.h5")
    assert [t.load_N for t in tests] == [2.0, 2.0]  # the median load of each test
    assert tests[0].time_s[0] == pytest.approx(0.01, abs=1e-9)


def test_round_trip_generated_frame_to_store(tmp_path):
    chains = {load: table1()[load] for load in (0.5, 3.0)}
    frame = generate_creep_frame(chains, seed=5, n_specimens=2, n_repeats=3, duration_s=1.0)
    raw = tmp_path / "raw"
    write_raw_folder(frame, raw)
    summary = ingest(raw, tmp_path / "creep.h5")
    assert (summary.n_files, summary.n_tests, summary.n_samples) == (4, 12, len(frame))
    assert summary.tests_per_load == {0.5: 6, 3.0: 6}
    tests = read_store(tmp_path / "creep.h5")
    assert len(tests) == 12
    for test in tests:
        part = frame[(frame["load_N"] == test.load_N) & (frame["specimen"] == test.specimen)
                     & (frame["repeat"] == test.repeat)]
        # CSV holds 6 decimals: time within 5e-7 s, displacement within 5e-7 mm = 5e-10 m.
        np.testing.assert_allclose(test.time_s, part["time_s"], rtol=0, atol=5e-7)
        np.testing.assert_allclose(test.displacement_m, part["displacement_mm"] * 1e-3,
                                   rtol=0, atol=5e-10)
        load_name = f"{test.load_N:g}".replace(".", "p")
        assert test.source_file == f"{test.specimen}_load_{load_name}N.csv"
        # 151 samples per test, repeats in order: repeat r starts on line 2 + (r - 1) * 151.
        assert test.source_first_row == 2 + (test.repeat - 1) * 151


def test_stage_prints_summary(tmp_path, capsys):
    write(tmp_path / "a.csv", two_tests())
    write(tmp_path / "b.csv", [HEADER] + test_rows(specimen="S2", load=0.5))
    out = tmp_path / "creep.h5"
    assert ingest_stage.run(argparse.Namespace(raw=tmp_path, out=out)) == 0
    printed = capsys.readouterr().out
    assert "2 files, 3 tests, 48 samples" in printed
    assert "0.5 N x 1, 2 N x 2" in printed
    assert out.exists()


def test_cli_typo_in_column_name_is_one_line_error(tmp_path, capsys):
    from lapcam.pipeline.cli import main

    write(tmp_path / "mine.csv", [HEADER.replace("displacement_mm", "displacment_mm")]
          + test_rows())
    out = tmp_path / "creep.h5"
    assert main(["ingest", "--raw", str(tmp_path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    assert err.startswith("lapcam ingest: error: ")
    assert "mine.csv, row 1, column 'displacment_mm'" in err
    assert "rename it to 'displacement_mm'" in err
    assert not out.exists()


def test_cli_logs_unit_warning_even_when_a_later_file_is_bad(tmp_path, caplog):
    from lapcam.pipeline.cli import main

    write(tmp_path / "a_metres.csv", [HEADER] + test_rows(scale=1e-3))
    write(tmp_path / "b_bad.csv", replace_cell(two_tests(), 3, "time_s", "x"))
    with caplog.at_level("WARNING", logger="lapcam.pipeline.creep.ingest"):
        assert main(["ingest", "--raw", str(tmp_path), "--out", str(tmp_path / "c.h5")]) == 2
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and "a_metres.csv: looks like metres" in warned[0]
    assert not (tmp_path / "c.h5").exists()


# ---- folders: unreadable entries, the documented fallback, interrupted writes -------------------

def sha256(path):
    import hashlib
    return hashlib.sha256(path.read_bytes()).hexdigest()


def previous_store(path):
    """A store from an earlier, good ingest (which every failed ingest must leave as it was)."""
    raw = path.parent / "prev_raw"
    raw.mkdir(parents=True)
    write(raw / "p.csv", [HEADER] + test_rows(specimen="P"))
    ingest(raw, path)
    return sha256(path)


def broken_link(d):
    (d / "b.csv").symlink_to(d / "gone.csv")
    return "broken symbolic link"


def folder_named_csv(d):
    (d / "b.csv").mkdir()
    return "a folder named like a CSV file"


def fifo(d):
    import os
    os.mkfifo(d / "b.csv")
    return "not a regular file"


def unreadable(d, monkeypatch):
    write(d / "b.csv", two_tests())
    original = type(d).read_bytes

    def read_bytes(self):
        if self.name == "b.csv":
            raise PermissionError(13, "Permission denied", str(self))
        return original(self)
    monkeypatch.setattr(type(d), "read_bytes", read_bytes)
    return "cannot be read (Permission denied)"


@pytest.mark.parametrize("make_entry", [broken_link, folder_named_csv, fifo, unreadable])
def test_unreadable_entry_beside_good_files_is_an_error_naming_it(tmp_path, capsys, monkeypatch,
                                                                 make_entry):
    from lapcam.pipeline.cli import main

    raw, bundled = tmp_path / "raw", tmp_path / "bundled"
    raw.mkdir()
    bundled.mkdir()
    write(raw / "a.csv", two_tests())
    write(bundled / "x.csv", [HEADER] + test_rows(specimen="B"))
    expected = make_entry(raw, monkeypatch) if make_entry is unreadable else make_entry(raw)
    out = tmp_path / "out" / "creep.h5"
    before = previous_store(out)
    # Also with a bundled data set: an unreadable entry is not "no data", so never a fallback.
    assert main(["ingest", "--raw", str(raw), "--bundled", str(bundled), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"lapcam ingest: error: {raw / 'b.csv'}: ")
    assert expected in err
    assert sha256(out) == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["creep.h5", "prev_raw"]


def test_fallback_to_bundled_data_only_for_a_folder_without_csv_and_at_warning(tmp_path, caplog):
    from lapcam.pipeline.cli import main

    raw, bundled = tmp_path / "raw", tmp_path / "bundled"
    raw.mkdir()
    bundled.mkdir()
    (raw / "README.md").write_text("put your files here\n")
    write(bundled / "x.csv", [HEADER] + test_rows(specimen="B"))
    out = tmp_path / "creep.h5"
    with caplog.at_level("INFO"):
        assert main(["ingest", "--raw", str(raw), "--bundled", str(bundled), "--out",
                     str(out)]) == 0
    said = [(r.levelname, r.getMessage()) for r in caplog.records if "bundled" in r.getMessage()]
    assert len(said) == 1 and said[0][0] == "WARNING"
    assert str(raw) in said[0][1] and "README.md" in said[0][1] and str(bundled) in said[0][1]
    assert [t.specimen for t in read_store(out)] == ["B"]


def test_missing_raw_folder_is_an_error_even_with_bundled_data(tmp_path, capsys):
    from lapcam.pipeline.cli import main

    bundled = tmp_path / "bundled"
    bundled.mkdir()
    write(bundled / "x.csv", [HEADER] + test_rows(specimen="B"))
    out = tmp_path / "creep.h5"
    assert main(["ingest", "--raw", str(tmp_path / "typo"), "--bundled", str(bundled), "--out",
                 str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"{tmp_path / 'typo'}: no such folder" in err
    assert not out.exists()


@pytest.mark.parametrize("newline", ["\r\n", "\r"])
def test_windows_and_old_mac_line_ends_are_read(tmp_path, newline):
    (tmp_path / "a.csv").write_bytes((newline.join(two_tests()) + newline).encode())
    summary = ingest(tmp_path, tmp_path / "creep.h5")
    assert (summary.n_tests, summary.n_samples) == (2, 2 * N_ROWS)
    assert [t.source_first_row for t in read_store(tmp_path / "creep.h5")] == [2, 2 + N_ROWS]


def test_upper_case_csv_extension_is_read(tmp_path):
    write(tmp_path / "A.CSV", two_tests())
    assert ingest(tmp_path, tmp_path / "creep.h5").n_tests == 2


@pytest.mark.parametrize("interrupt", [KeyboardInterrupt, RuntimeError])
def test_interrupted_ingest_leaves_no_temporary_file_and_the_previous_store(tmp_path, monkeypatch,
                                                                           interrupt):
    import h5py

    (tmp_path / "raw").mkdir()
    write(tmp_path / "raw" / "a.csv", two_tests())
    out = tmp_path / "out" / "creep.h5"
    before = previous_store(out)
    calls = []
    original = h5py.Group.create_dataset

    def create_dataset(self, *args, **kwargs):
        calls.append(args)
        if len(calls) == 3:                 # in the middle of the second test
            raise interrupt("stopped")
        return original(self, *args, **kwargs)
    monkeypatch.setattr(h5py.Group, "create_dataset", create_dataset)
    with pytest.raises(interrupt):
        ingest(tmp_path / "raw", out)
    assert len(calls) == 3
    assert sha256(out) == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["creep.h5", "prev_raw"]


def test_output_that_cannot_be_written_is_one_line(tmp_path, capsys):
    from lapcam.pipeline.cli import main

    write(tmp_path / "a.csv", two_tests())
    (tmp_path / "taken").mkdir()                         # --out names an existing folder
    assert main(["ingest", "--raw", str(tmp_path), "--out", str(tmp_path / "taken")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "cannot write the creep store" in err
    assert list((tmp_path / "taken").iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv", "taken"]
