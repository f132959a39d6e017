"""Bad input to the CLI, params.yaml, system files and the co-simulation API: one line naming
what, where and what would be right, exit status 2, nothing written, previous outputs intact
(checked by hash). Each test is a line of docs/failure_modes.md."""

from __future__ import annotations

import errno
import hashlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from lapcam.models.errors import DataError, ParameterError
from lapcam.pipeline import files as files_module
from lapcam.pipeline.cli import _os_error, main
from lapcam.pipeline.creep.store import CreepTest, write_store

ROOT = Path(__file__).resolve().parents[1]
CONTROLLER = ROOT / "results" / "controller" / "controller.json"


def tree_hashes(folder: Path) -> dict:
    """{relative path: SHA-256} of every file under ``folder`` (what a failed command must
    leave exactly as it was)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def one_line_error(capsys, *needles) -> str:
    """The command's stderr: one line, no traceback, containing every needle."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


@pytest.fixture()
def previous_output(tmp_path):
    """An output folder holding a previous run's files; returns (folder, their hashes)."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "cosim.h5").write_bytes(b"previous result")
    (out / "summary.csv").write_text("previous summary\n")
    return out, tree_hashes(out)


def plant_system(tmp_path, plant_fmu, body: str) -> Path:
    path = tmp_path / "system.yaml"
    path.write_text(f"fmus: {{plant: {plant_fmu}}}\n{body}")
    return path


# ---- 1. misspelt FMU input names ---------------------------------------------------------------

def test_misspelt_input_in_a_system_file_is_an_error_with_close_matches(
        tmp_path, plant_fmu, capsys, previous_output):
    out, before = previous_output
    system = plant_system(tmp_path, plant_fmu, "inputs:\n  plant.HH: 0.030\n"
                          "run: {stop_time_s: 0.1}\n")
    assert main(["cosim", str(system), "--out", str(out), "--no-progress"]) == 2
    one_line_error(capsys, "'plant.HH'", "close matches: plant.H")
    assert tree_hashes(out) == before


def test_an_external_signal_nothing_reads_is_an_error(plant_fmu):
    from lapcam.pipeline.cosim import Master, System
    system = System(fmus={"plant": plant_fmu}, inputs={"wall_H": lambda t: 0.03})
    with pytest.raises(ParameterError, match="'wall_H'.*nothing reads it"):
        Master(system)


def test_misspelt_start_value_is_an_error_with_close_matches(plant_fmu):
    from lapcam.pipeline.cosim import Master, System
    with pytest.raises(ParameterError, match="'plant.HH'.*close matches: plant.H"):
        Master(System(fmus={"plant": plant_fmu}, start_values={"plant.HH": 0.03}))


def test_start_value_outside_the_declared_range_is_an_error(plant_fmu):
    from lapcam.pipeline.cosim import Master, System
    master = Master(System(fmus={"plant": plant_fmu}))
    try:
        fmu = master.fmus["plant"]
        high = fmu._bound("plant.H", "max")
    finally:
        master.close()
    assert high is not None, "plant.H declares a max in the Plant FMU"
    with pytest.raises(ParameterError, match=r"plant\.H = .* outside its declared range"):
        Master(System(fmus={"plant": plant_fmu}, start_values={"plant.H": 2 * high}))


# ---- 2. connections between different units ----------------------------------------------------

def test_a_connection_between_different_units_is_an_error(pipeline_fmus):
    from lapcam.pipeline.cosim import Master, System
    system = System(fmus={"capsule": pipeline_fmus["Capsule"],
                          "tissue": pipeline_fmus["PlantTissue"]},
                    connections=[("capsule.omega", "tissue.v")])
    with pytest.raises(ParameterError, match=r"'capsule.omega' is in rad/s, 'tissue.v' in m/s"):
        Master(system)


# ---- 3. params.yaml ---------------------------------------------------------------------------

def test_params_file_that_does_not_exist_is_an_error(tmp_path, capsys):
    assert main(["closed-loop", "--out", str(tmp_path / "o"),
                 "--params", str(tmp_path / "nothere.yaml")]) == 2
    one_line_error(capsys, "nothere.yaml", "parameter file not found")
    assert not (tmp_path / "o").exists()


def test_params_looked_up_in_another_working_folder_is_an_error(tmp_path, capsys,
                                                               monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["closed-loop", "--out", str(tmp_path / "o")]) == 2
    one_line_error(capsys, "params.yaml: parameter file not found", str(tmp_path),
                   "--params FILE")


def test_a_number_in_exponent_notation_is_a_number_and_quoted_it_is_text(tmp_path):
    """PyYAML follows YAML 1.1, which reads 5e-3 (no dot) as the text '5e-3'; lapcam reads it
    as YAML 1.2 does, a number, so the advice "remove the quotes" is never given for a value
    without quotes."""
    from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
    params = tmp_path / "params.yaml"
    params.write_text("closed_loop:\n  fall_force_N: 5e-2\n  settling_tolerance_N: 1E-1\n")
    config = ClosedLoopConfig.from_params(params)
    assert (config.fall_force_N, config.settling_tolerance_N) == (0.05, 0.1)
    params.write_text("closed_loop:\n  fall_force_N: '5e-1'\n")
    with pytest.raises(ParameterError, match=r"got the text '5e-1' \(remove the quotes\)"):
        ClosedLoopConfig.from_params(params)


@pytest.mark.parametrize("text, needles", [
    ("closed_lop:\n  workers: 1\n", ["unknown section 'closed_lop'",
                                      "close matches: closed_loop"]),
    ("closed_loop:\n  fall_force_N: '0.5'\n", ["closed_loop.fall_force_N",
                                                "expected a number", "remove the quotes"]),
    ("closed_loop:\n  workers: 1\n   bad: [\n", ["line 3, column", "not valid YAML"]),
    ("closed_loop:\n  worker: 1\n", ["unknown key(s) ['worker']",
                                      "close matches for 'worker': workers"]),
])
def test_a_bad_params_file_is_one_line_naming_file_and_key(tmp_path, capsys, text, needles):
    params = tmp_path / "params.yaml"
    params.write_text(text)
    assert main(["closed-loop", "--out", str(tmp_path / "o"), "--params", str(params)]) == 2
    one_line_error(capsys, str(params), *needles)


@pytest.mark.parametrize("stage", [["fmus"], ["design"]])
def test_an_unknown_tissue_model_is_one_line_and_writes_nothing(tmp_path, capsys, stage):
    params = tmp_path / "params.yaml"
    params.write_text("tissue:\n  model: winkler\n")
    out = tmp_path / "o"
    assert main(stage + ["--out", str(out), "--params", str(params)]) == 2
    one_line_error(capsys, str(params), "tissue.model", "'winkler' is not a tissue model",
                   "layer, bed")
    assert not out.exists()


def test_a_missing_section_gives_its_defaults_at_warning_level(tmp_path, caplog):
    from lapcam.pipeline.config import load_section
    from lapcam.pipeline.control.design_config import DesignConfig
    params = tmp_path / "params.yaml"
    params.write_text("fit:\n  max_elements: 2\n")
    with caplog.at_level("WARNING"):
        config = load_section(params, "design", DesignConfig)
    assert config == DesignConfig()
    assert any(r.levelname == "WARNING" and "no 'design:' section" in r.getMessage()
               for r in caplog.records)
    caplog.clear()
    params.write_text("fit:\ndesign:\n  n_grid: 12\n")    # `fit:` left empty by an edit
    from lapcam.pipeline.creep.fit import FitConfig
    with caplog.at_level("WARNING"):
        assert load_section(params, "fit", FitConfig) == FitConfig()
    assert [r.getMessage() for r in caplog.records if r.levelname == "WARNING"] == [
        f"{params}: section 'fit:' is empty: its built-in defaults are used"]


def test_every_stage_reads_only_known_sections():
    """add_params_argument rejects a section read_params would reject, so every stage's
    parser builds (a stage reading an unlisted section fails here, not on a user)."""
    from lapcam.pipeline.cli import build_parser
    build_parser()


# ---- 5. numeric options -----------------------------------------------------------------------

@pytest.mark.parametrize("argv, needle", [
    (["cosim", "s.yaml", "--out", "o", "--rtol", "0"], "argument --rtol: must be in (0, 1)"),
    (["cosim", "s.yaml", "--out", "o", "--output-interval", "0"],
     "argument --output-interval: must be > 0"),
    (["cosim", "s.yaml", "--out", "o", "--stop-time", "-1"], "argument --stop-time: must be > 0"),
    (["cosim", "s.yaml", "--out", "o", "--stop-time", "nan"], "expected a finite number"),
    (["closed-loop", "--out", "o", "--workers", "0"], "argument --workers: must be a whole"),
    (["interaction", "--out", "o", "--rtol", "1"], "argument --rtol: must be in (0, 1)"),
    (["sweep", "c.yaml", "--out", "o", "--workers", "-2"], "argument --workers"),
    (["estimation", "--cohort", "0", "--out", "o"], "argument --cohort: must be a whole"),
    (["estimation", "--cohort", "2", "--seed", "-1", "--out", "o"], "argument --seed"),
])
def test_a_non_positive_numeric_option_is_an_error(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    one_line_error(capsys, f"lapcam {argv[0]}: error:", needle)
    assert list(tmp_path.iterdir()) == []


def test_run_settings_in_a_system_file_are_checked(tmp_path, plant_fmu, capsys):
    system = plant_system(tmp_path, plant_fmu, "run: {stop_time_s: 0.1, rtol: '1e-6'}\n")
    assert main(["cosim", str(system), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    one_line_error(capsys, str(system), "run.rtol: expected a number in (0, 1), got '1e-6'")
    assert not (tmp_path / "o").exists()


# ---- 6. names that become paths ---------------------------------------------------------------

@pytest.mark.skipif(not CONTROLLER.exists(), reason="needs results/controller (make test-inputs)")
def test_a_patient_name_cannot_write_outside_the_output_folder(tmp_path, capsys):
    patient = tmp_path / "p.yaml"
    patient.write_text("name: ../../escaped\n")
    out = tmp_path / "deep" / "out"
    assert main(["estimation", "--patient", str(patient), "--out", str(out),
                 "--controller", str(CONTROLLER), "--params", str(ROOT / "params.yaml"),
                 "--no-progress"]) == 2
    one_line_error(capsys, str(patient), "'../../escaped'", "letters, digits")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["p.yaml"]


def test_a_name_that_resolves_outside_its_folder_is_refused(tmp_path):
    from lapcam.pipeline.files import child_path
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "a.json").symlink_to(tmp_path / "elsewhere.json")
    assert child_path(tmp_path / "out", "b", ".json", "run") == tmp_path / "out" / "b.json"
    with pytest.raises(ParameterError, match="resolves outside"):
        child_path(tmp_path / "out", "a", ".json", "run")
    for bad in ("..", "../x", "a/b", ".hidden", "-rf", ""):
        with pytest.raises(ParameterError, match="becomes a file name"):
            child_path(tmp_path / "out", bad, ".json", "run")


def test_cohort_names_are_checked_before_any_run():
    from lapcam.pipeline.estimation.patients import CohortConfig, sample_cohort
    with pytest.raises(ParameterError, match="becomes a file name"):
        sample_cohort(1, 0, CohortConfig(name_prefix="../x"))


# ---- 4. a selection of closed-loop runs -------------------------------------------------------

SUMMARY_HEADER = ("scenario,mode,duration_s,min_Fc_N,max_Fc_N,time_outside_band_s,fall,"
                  "overload,decoupled,settling_s,rms_error_N\n")


def _summary(out: Path, scenarios) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = "".join(f"{s},{m},2.5,1.9,2.1,0,false,false,false,0.5,0.01\n"
                   for s in scenarios for m in ("closed", "open"))
    (out / "summary.csv").write_text(SUMMARY_HEADER + rows)


def test_closed_loop_only_into_a_full_results_folder_is_refused(tmp_path, capsys):
    from lapcam.pipeline.scenarios.closed_loop import SUMMARY_COLUMNS
    assert SUMMARY_HEADER.strip().split(",") == SUMMARY_COLUMNS
    out = tmp_path / "closed_loop"
    _summary(out, ["anchoring", "thickness_step"])
    before = tree_hashes(out)
    assert main(["closed-loop", "--out", str(out), "--only", "thickness_step",
                 "--params", str(ROOT / "params.yaml")]) == 2
    one_line_error(capsys, "2 other run(s) (anchoring closed, anchoring open)", "--merge")
    assert tree_hashes(out) == before
    assert main(["closed-loop", "--out", str(out), "--modes", "closed",
                 "--params", str(ROOT / "params.yaml")]) == 2
    one_line_error(capsys, "anchoring open, thickness_step open")
    assert tree_hashes(out) == before


def test_closed_loop_only_names_an_unknown_scenario_with_close_matches(tmp_path, capsys):
    assert main(["closed-loop", "--out", str(tmp_path / "o"), "--only", "thicknes_step",
                 "--params", str(ROOT / "params.yaml")]) == 2
    one_line_error(capsys, "'thicknes_step'", "close matches: thickness_step")


def test_closed_loop_merge_keeps_the_other_rows(tmp_path):
    from lapcam.pipeline.stages.closed_loop import (
        kept_rows,
        previous_rows,
        write_summary,
    )
    out = tmp_path / "closed_loop"
    _summary(out, ["anchoring", "thickness_step"])
    previous = previous_rows(out / "summary.csv")
    planned = {("thickness_step", "closed")}
    kept = kept_rows(previous, planned, True, out)
    assert sorted((r["scenario"], r["mode"]) for r in kept) == [
        ("anchoring", "closed"), ("anchoring", "open"), ("thickness_step", "open")]
    new = dict(previous[2], max_Fc_N=3.25, fall=True)
    assert (new["scenario"], new["mode"]) == ("thickness_step", "closed")
    write_summary(sorted(kept + [new], key=lambda r: (r["scenario"], r["mode"])),
                  out / "summary.csv")
    merged = previous_rows(out / "summary.csv")
    assert len(merged) == 4
    assert merged[2]["max_Fc_N"] == 3.25 and merged[2]["fall"] is True
    assert merged[0] == previous[0] and merged[3] == previous[3]
    # a full run (every row planned) keeps none of the old rows, with or without --merge
    everything = {(r["scenario"], r["mode"]) for r in previous}
    assert kept_rows(previous, everything, False, out) == []
    # ... nor does one after a scenario file was removed: a full run is the whole summary
    assert kept_rows(previous, {("anchoring", "closed"), ("anchoring", "open")}, False, out,
                     selection=False) == []


# ---- 7. files and folders, interrupts ---------------------------------------------------------

def test_out_that_is_a_file_is_one_line(tmp_path, capsys):
    out = tmp_path / "out"
    out.write_text("a file, not a folder")
    assert main(["closed-loop", "--out", str(out), "--only", "anchoring",
                 "--params", str(ROOT / "params.yaml")]) == 2
    one_line_error(capsys, str(out), "is a file; expected an output folder")
    assert out.read_text() == "a file, not a folder"
    # where no stage checks first (a file in the way of a folder further down), the OS error
    # is one line too
    assert main(["closed-loop", "--out", str(out / "sub"), "--only", "anchoring",
                 "--params", str(ROOT / "params.yaml")]) == 2
    one_line_error(capsys, str(out / "sub"), "a folder was expected there")
    assert out.read_text() == "a file, not a folder"


def test_a_folder_where_a_file_is_expected_is_one_line(tmp_path, capsys):
    assert main(["cosim", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    one_line_error(capsys, str(tmp_path), "is a folder")
    assert main(["closed-loop", "--out", str(tmp_path / "o"), "--params", str(tmp_path)]) == 2
    one_line_error(capsys, str(tmp_path), "is a folder")


@pytest.mark.parametrize("signum, status, word", [(signal.SIGINT, 130, "interrupted (Ctrl-C)"),
                                                 (signal.SIGTERM, 143, "terminated (SIGTERM)")],
                         ids=["SIGINT", "SIGTERM"])
def test_ctrl_c_is_one_line_exit_130_and_leaves_no_temporary_files(tmp_path, plant_fmu, signum,
                                                                    status, word):
    """SIGINT (Ctrl-C) or SIGTERM (a scheduler's stop) to a running `lapcam cosim`: exit
    status 130 or 143, one line, no FMU work folder and no temporary file left, the previous
    output intact."""
    system = plant_system(tmp_path, plant_fmu, "inputs:\n  plant.H: 0.026\n"
                          "  plant.D: {ramp: {slope_per_s: 0.0001, initial: 0.010}}\n"
                          "  plant.x_s: 0.0\n  plant.psi_s: 0.0\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / "cosim.h5").write_bytes(b"previous result")
    before = tree_hashes(out)
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    env = dict(os.environ, TMPDIR=str(scratch))
    proc = subprocess.Popen([sys.executable, "-m", "lapcam.pipeline.cli", "cosim", str(system),
                             "--out", str(out), "--stop-time", "1000", "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            # a shell's background job ignores SIGINT, and a child would
                            # inherit that: the command gets the default, as in a terminal
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while not any(scratch.glob("lapcam-cosim-*")):   # the master has loaded the FMU
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run did not start within 120 s"
            time.sleep(0.1)
        time.sleep(1.0)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == status, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and f"lapcam cosim: {word}" in lines[0], err
    assert list(scratch.iterdir()) == []
    assert tree_hashes(out) == before


# ---- 8. the Python API ------------------------------------------------------------------------

def test_run_rejects_non_positive_settings(plant_fmu):
    from lapcam.pipeline.cosim import System, run
    system = System(fmus={"plant": plant_fmu})
    for kwargs, match in (({"output_interval_s": 0.0}, "output_interval_s"),
                          ({"rtol": 0.0}, "rtol"), ({"rtol": float("nan")}, "rtol")):
        with pytest.raises(ParameterError, match=match):
            run(system, 0.1, progress=False, **kwargs)
    with pytest.raises(ParameterError, match="stop_time_s"):
        run(system, 0.0, progress=False)


def test_a_missing_fmu_is_an_error_naming_it(tmp_path):
    from lapcam.pipeline.cosim import Master, System
    with pytest.raises(ParameterError, match="nothere.fmu"):
        Master(System(fmus={"plant": tmp_path / "nothere.fmu"}))


def test_a_yaml_syntax_error_names_file_line_and_column(tmp_path):
    from lapcam.pipeline.cosim import System
    path = tmp_path / "s.yaml"
    path.write_text("fmus:\n  plant: a.fmu\ninputs: [\n")
    with pytest.raises(DataError, match=rf"{path}: line \d+, column \d+: not valid YAML"):
        System.from_yaml(path)


def test_a_misspelt_time_function_parameter_is_an_error_with_close_matches():
    from lapcam.pipeline.cosim import time_function
    ramp = {"ramp": {"slope_per_s": 0.01, "stop": 1.0}}
    with pytest.raises(DataError, match=r"unknown ramp parameter 'stop'; close matches: stop_s"):
        time_function(ramp, "inputs.plant.x_s")
    ramp["ramp"]["stop_s"] = ramp["ramp"].pop("stop")
    assert time_function(ramp, "inputs.plant.x_s")(5.0) == pytest.approx(0.01 * 1.0)


def test_initial_states_from_an_fmu_that_does_not_exist_is_an_error(tmp_path, plant_fmu):
    from lapcam.pipeline.cosim import System
    path = plant_system(tmp_path, plant_fmu, "initial_states_from: nothere.fmu\n")
    with pytest.raises(DataError, match=r"initial_states_from: FMU .*nothere.fmu not found"):
        System.from_yaml(path)


@pytest.mark.parametrize("text, needle", [
    ("fmus: {plant: 3}\n", "fmus.plant: expected the path of a .fmu file, got 3"),
    ("system: 5\n", "system: expected a file name, got 5"),
    ("system: nothere.yaml\n", "nothere.yaml not found"),
    ("fmus: {plant: a.fmu}\ninputs: [1]\n", "inputs: expected a mapping, got [1]"),
    ("fmus: {plant: a.fmu}\ninputs: {plant.H: {ramp: 3}}\n",
     "inputs.plant.H: ramp takes a mapping of parameters, got 3"),
])
def test_a_system_file_of_the_wrong_shape_is_an_error_naming_the_key(tmp_path, text, needle):
    from lapcam.pipeline.cosim import System
    path = tmp_path / "s.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=str(path)) as exc:
        System.from_yaml(path)
    assert needle in str(exc.value)


# ---- 9. a full disk half-way through a stage's outputs ---------------------------------------
# One line naming the file that could not be written, exit status 2, and the output folder
# exactly as it was (never new files beside old ones). The full disk is injected where every
# output file is created (the temporary file of pipeline/files.atomic_write): the n-th creation
# fails with ENOSPC, for every n up to the number of files the stage writes. Each failing run
# would write other bytes than the previous run (other data, another stop time), so a file
# replaced on the way would change its hash.

class DiskFullAt:
    """Stands in for the ``tempfile`` module of pipeline/files.py: ``mkstemp`` fails with
    ENOSPC (as ``open`` does on a full file system, naming the file) at its ``n``-th call;
    with ``n = 0`` it only counts."""

    def __init__(self, n: int):
        self.n, self.calls = n, 0

    def mkstemp(self, **kwargs):
        self.calls += 1
        if self.calls == self.n:
            name = os.path.join(kwargs["dir"], kwargs["prefix"] + "x1y2z3" + kwargs["suffix"])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), name)
        return tempfile.mkstemp(**kwargs)


def run_with_disk_full_at(monkeypatch, n: int, argv: list[str]) -> tuple[int, DiskFullAt]:
    fake = DiskFullAt(n)
    with monkeypatch.context() as patch:
        patch.setattr(files_module, "tempfile", fake)
        status = main(argv)
    return status, fake


def check_every_position(monkeypatch, capsys, out, first_argv, failing_argv, stage):
    """Run ``first_argv`` (the previous outputs, counting the files written), then
    ``failing_argv`` with the disk full at each file in turn."""
    status, counter = run_with_disk_full_at(monkeypatch, 0, first_argv)
    assert status == 0
    assert counter.calls >= 1
    before = tree_hashes(out)
    capsys.readouterr()
    for n in range(1, counter.calls + 1):
        status, fake = run_with_disk_full_at(monkeypatch, n, failing_argv)
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert status == 2, (n, err)
        assert len(lines) == 1 and lines[0].startswith(f"lapcam {stage}: error: "), (n, err)
        assert "No space left on device" in lines[0] and str(out) in lines[0], (n, err)
        assert "x1y2z3" not in lines[0], "names the output, not its temporary file"
        assert tree_hashes(out) == before, f"disk full at file {n}: the folder changed"
        assert not [p for p in out.rglob("*") if ".tmp" in p.name], n
    return counter.calls


def creep_tests(scale: float) -> list[CreepTest]:
    """Two 6 s tests at 2 N: a two-element creep curve, ``scale`` mm at the end."""
    t = np.arange(301) / 50.0
    d_mm = scale * (0.5 * (1 - np.exp(-t / 0.1)) + 0.5 * (1 - np.exp(-t / 2.0)))
    return [CreepTest(load_N=2.0, specimen="S1", repeat=r, time_s=t,
                      displacement_m=d_mm * (1 + 0.01 * r) * 1e-3) for r in (1, 2)]


def test_disk_full_during_the_fit_leaves_the_previous_outputs(tmp_path, monkeypatch, capsys):
    params = tmp_path / "params.yaml"
    params.write_text("fit:\n  max_elements: 2\n")
    first, second, out = tmp_path / "first.h5", tmp_path / "second.h5", tmp_path / "fit"
    write_store(first, creep_tests(1.0))
    write_store(second, creep_tests(1.5))
    argv = ["fit", "--out", str(out), "--params", str(params), "--data"]
    n = check_every_position(monkeypatch, capsys, out, argv + [str(first)],
                             argv + [str(second)], "fit")
    assert n == 4      # parameters.csv, metrics.json and the two figures


def test_disk_full_during_ingest_leaves_the_previous_store(tmp_path, monkeypatch, capsys):
    header = "time_s,displacement_mm,load_N,specimen,repeat"
    for name, scale in (("first", 1.0), ("second", 1.5)):
        raw = tmp_path / name
        raw.mkdir()
        rows = [f"{t:.4f},{scale * (1 - np.exp(-t)):.6f},2,S1,1" for t in np.arange(50) / 10]
        (raw / "a.csv").write_text("\n".join([header, *rows]) + "\n")
    out = tmp_path / "store"
    argv = ["ingest", "--out", str(out / "creep.h5"), "--raw"]
    n = check_every_position(monkeypatch, capsys, out, argv + [str(tmp_path / "first")],
                             argv + [str(tmp_path / "second")], "ingest")
    assert n == 1      # creep.h5


def test_disk_full_during_cosim_leaves_the_previous_outputs(tmp_path, monkeypatch, capsys,
                                                            plant_fmu):
    system = plant_system(tmp_path, plant_fmu, "inputs:\n  plant.H: 0.026\n  plant.D: 0.010\n"
                          "  plant.x_s: 0.0\n  plant.psi_s: 0.0\n")
    out = tmp_path / "out"
    argv = ["cosim", str(system), "--out", str(out), "--no-progress", "--stop-time"]
    n = check_every_position(monkeypatch, capsys, out, argv + ["0.05"], argv + ["0.1"], "cosim")
    assert n == 2      # cosim.h5 and signals.png


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT], ids=["ENOSPC", "EDQUOT"])
def test_the_message_says_what_to_do(code):
    line = _os_error(OSError(code, os.strerror(code), "results/fit/metrics.json"))
    assert line.startswith("results/fit/metrics.json: ")
    assert "free space there and run again" in line and "previous outputs are whole" in line


# ---- 10. runs that would take hours: estimated and refused before the work --------------------

def test_a_fit_grid_a_million_times_the_defaults_is_refused_with_its_estimate(tmp_path):
    """fit.n_tau_starts = 1000: sum_n C(1000, n), n = 1..4, sets to screen (the closed form,
    counted here apart from the code) against the defaults' sum_n C(10, n) = 385: one line,
    exit status 2, no output. A subprocess with a time limit: without the check the fit would
    start screening 4e10 sets."""
    import math
    params = tmp_path / "params.yaml"
    params.write_text("fit:\n  n_tau_starts: 1000\n")
    store = tmp_path / "creep.h5"
    write_store(store, creep_tests(1.0))
    proc = subprocess.run([sys.executable, "-m", "lapcam.pipeline.cli", "fit", "--data",
                           str(store), "--out", str(tmp_path / "fit"), "--params", str(params)],
                          capture_output=True, text=True, timeout=120)
    sets = sum(math.comb(1000, n) for n in range(1, 5))
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert f"fit.n_tau_starts = 1000, fit.max_elements = 4: {sets:.3g} sets" in lines[0]
    assert f"{sets / 385:.3g} times the 385 of the built-in defaults" in lines[0]
    assert "years" in lines[0] and "--allow-long-run" in lines[0]
    assert not (tmp_path / "fit").exists()


def test_a_huge_cohort_is_refused_before_sampling(tmp_path, capsys):
    main(["estimation", "--cohort", "100000", "--out", str(tmp_path / "e"), "--controller",
          str(CONTROLLER)])
    err = one_line_error(capsys, "--cohort 100000: 1e+05 patients", "5e+03 times the 20",
                         "--allow-long-run")
    assert "days" in err
    assert not (tmp_path / "e").exists()
    cohort = tmp_path / "cohort.yaml"
    cohort.write_text("cohort: {n_patients: 1000000, seed: 0}\n"
                      "scenarios: [{name: s, file: nowhere.yaml}]\n")
    from lapcam.pipeline.sweep.cohort import load_cohort
    with pytest.raises(ParameterError, match=r"cohort.n_patients = 1000000: 1e\+06 patients.*"
                                             r"5e\+03 times the 200"):
        load_cohort(cohort)


def test_a_recording_that_would_not_fit_in_memory_is_refused_before_the_run(tmp_path, capsys,
                                                                          plant_fmu):
    """12 signals and the time every 1 us over 1000 s: (1e9 + 2) samples x 13 x 8 bytes =
    96.9 GiB, against the 4 GiB limit; the same check with a limit of a few kB refuses a
    0.1 s run, and a limit above its need lets it run."""
    system = plant_system(tmp_path, plant_fmu, "inputs:\n  plant.H: 0.026\n  plant.D: 0.010\n"
                          "  plant.x_s: 0.0\n  plant.psi_s: 0.0\n")
    out = tmp_path / "out"
    assert main(["cosim", str(system), "--out", str(out), "--stop-time", "1000",
                 "--output-interval", "1e-6", "--no-progress"]) == 2
    one_line_error(capsys, "recording 12 signals every 1e-06 s over 1000 s",
                   f"{(1e9 + 2) * 13 * 8 / 2**30:.3g} GiB", "--output-interval", "--allow-long-run")
    assert not out.exists()
    from lapcam.pipeline.cosim import System, run
    need = (0.1 / 0.001 + 2) * 13 * 8
    with pytest.raises(ParameterError, match="more than the"):
        run(System.from_yaml(system), 0.1, output_interval_s=0.001, progress=False,
            record_fmu_outputs=True, max_record_bytes=need / 2)
    result = run(System.from_yaml(system), 0.1, output_interval_s=0.001, progress=False,
                 record_fmu_outputs=True, max_record_bytes=need * 2)
    assert len(result.time_s) == 101 and len(result.signals) == 12


def test_work_above_ten_times_the_defaults_is_a_warning_and_above_a_thousand_an_error(caplog):
    from lapcam.pipeline.cost import check_work
    assert check_work("x = 5", "units", 5, 1, "quick", False) == 5
    assert not caplog.records
    assert check_work("x = 50", "units", 50, 1, "quick", False, seconds_per_unit=90) == 50
    assert "x = 50: 50 units, about 1.25 h, 50 times the 1 of the built-in defaults (quick): " \
           "a long run" in caplog.text
    with pytest.raises(ParameterError, match="x = 5000: .* more than 1000 times their work"):
        check_work("x = 5000", "units", 5000, 1, "quick", False)
    assert check_work("x = 5000", "units", 5000, 1, "quick", True) == 5000


# ---- 11. numbers that are not numbers ---------------------------------------------------------

@pytest.mark.parametrize("spec, needle", [
    (".nan", "inputs.plant.D: the value must be a finite number, got nan"),
    ("{step: {time_s: .nan, before: 0.01, after: 0.02}}",
     "inputs.plant.D: step.time_s must be a finite number, got nan"),
    ("{step: {time_s: 0.1, before: 0.01, after: .inf}}", "step.after must be a finite number"),
    ("{ramp: {slope_per_s: .inf}}", "ramp.slope_per_s must be a finite number, got inf"),
    ("{ramp: {slope_per_s: 0.001, stop_s: .nan}}", "ramp.stop_s must be a number of seconds"),
    ("{table: {time_s: [0, 1], value: [0.01, .nan]}}",
     "table.value[1] = nan: expected finite numbers"),
    ("{table: {time_s: [0, .inf], value: [0.01, 0.02]}}", "table.time_s[1] = inf"),
], ids=["constant", "step_time", "step_after", "ramp_slope", "ramp_stop", "table_value",
        "table_time"])
def test_a_non_finite_number_in_an_input_is_an_error_naming_it(tmp_path, plant_fmu, spec,
                                                               needle):
    """A step at t = NaN never comes (every comparison with NaN is false) and a NaN input
    reaches the FMU: both ran in silence; now one line naming the file and the parameter."""
    from lapcam.pipeline.cosim import System
    system = plant_system(tmp_path, plant_fmu, f"inputs:\n  plant.H: 0.026\n  plant.D: {spec}\n"
                          "  plant.x_s: 0.0\n  plant.psi_s: 0.0\n")
    with pytest.raises(DataError) as exc:
        System.from_yaml(system)
    assert str(system) in str(exc.value) and needle in str(exc.value)


def test_a_ramp_without_a_stop_is_still_allowed(tmp_path, plant_fmu):
    from lapcam.pipeline.cosim import System
    system = plant_system(tmp_path, plant_fmu, "inputs:\n  plant.H: 0.026\n"
                          "  plant.D: {ramp: {slope_per_s: 0.001, initial: 0.01, stop_s: .inf}}\n"
                          "  plant.x_s: 0.0\n  plant.psi_s: 0.0\n")
    ramp = System.from_yaml(system).inputs["plant.D"]
    assert ramp(0.0) == 0.01 and ramp(1000.0) == pytest.approx(1.01, rel=1e-12)


def test_initial_states_from_an_fmu_of_another_model_is_an_error(tmp_path, pipeline_fmus):
    """components.yaml (Capsule + PlantTissue + Magnet) started from Tissue.fmu, whose mesh is
    not the Plant's: the capsule's states get no start and most of its tissue states are not
    the system's. From Plant.fmu (the same components composed) every state matches."""
    from lapcam.pipeline.cosim import System
    from lapcam.pipeline.cosim.master import Master
    text = (ROOT / "experiments" / "systems" / "components.yaml").read_text()
    text = text.replace("../../fmus/Plant.fmu", str(pipeline_fmus["Tissue"]))
    text = text.replace("../../fmus/", str(ROOT / "fmus") + "/")
    path = tmp_path / "components.yaml"
    path.write_text(text)
    from fmpy import read_model_description
    def states(name):   # the model descriptions' state names, read here with fmpy
        md = read_model_description(str(pipeline_fmus[name]))
        return {d.variable.derivative.name for d in md.derivatives}
    ours = states("Capsule") | states("PlantTissue") | states("Magnet")
    theirs = states("Tissue")
    with pytest.raises(ParameterError) as exc:
        Master(System.from_yaml(path))
    message = str(exc.value)
    assert str(path) in message and f"initial_states_from {pipeline_fmus['Tissue']}" in message
    assert f"{len(ours - theirs)} of the system's {len(ours)} states have no start there " \
           "(capsule.x_mm" in message
    assert f"{len(theirs - ours)} of its {len(theirs)} states are not the system's" in message
    Master(System.from_yaml(ROOT / "experiments" / "systems" / "components.yaml")).close()


def test_an_fmu_whose_binary_has_other_states_than_its_description_is_one_line(
        tmp_path, pipeline_fmus):
    """Capsule.fmu with one ContinuousStateDerivative taken out of its modelDescription.xml:
    its binary has 6 states, the description 5. Passed arrays of 5, the binary would write a
    sixth past them (a heap corruption, exit 134). Asked for its number of states first, it
    is one line, exit status 2, and no unzipped FMU left. A subprocess: a crash must not take
    the test process with it."""
    import re
    import zipfile
    broken = tmp_path / "Capsule.fmu"
    with zipfile.ZipFile(pipeline_fmus["Capsule"]) as src, zipfile.ZipFile(broken, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                last = list(re.finditer(r"\s*<ContinuousStateDerivative [^>]*/>", text))[-1]
                data = (text[:last.start()] + text[last.end():]).encode()
            dst.writestr(item, data)
    system = tmp_path / "system.yaml"
    system.write_text(f"fmus: {{capsule: {broken}}}\nrun: {{stop_time_s: 0.01}}\n")
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    proc = subprocess.run([sys.executable, "-m", "lapcam.pipeline.cli", "cosim", str(system),
                           "--out", str(tmp_path / "out"), "--no-progress"], capture_output=True,
                          text=True, timeout=120, env=dict(os.environ, TMPDIR=str(scratch)))
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert "its binary has 6 continuous states, its modelDescription.xml declares 5" in lines[0]
    assert list(scratch.iterdir()) == []
    assert not (tmp_path / "out").exists()


def test_all_or_nothing_holds_back_nested_writes_and_keeps_every_inode(tmp_path, monkeypatch):
    """The pattern of the design's outputs: plain files and one plot written to two files by
    nested atomic writes (bode.png around nyquist.png), as one unit. With the disk full at
    each creation in turn, every previous file keeps its bytes and its inode (a file replaced
    by the same bytes would keep its hash, not its inode). The design itself costs minutes to
    run, so its stage is not run here."""
    from lapcam.pipeline.files import all_or_nothing, atomic_write
    out = tmp_path / "controller"

    def write_all(text):
        with all_or_nothing():
            atomic_write(out / "margins.csv", lambda tmp: Path(tmp).write_text(text))
            atomic_write(out / "bode.png", lambda bode: atomic_write(
                out / "nyquist.png", lambda nyq: (Path(bode).write_text(text + " bode"),
                                                  Path(nyq).write_text(text + " nyquist"))))
            atomic_write(out / "step_response.png", lambda tmp: Path(tmp).write_text(text))

    def inodes():
        return {p.name: (p.stat().st_ino, p.read_text()) for p in sorted(out.iterdir())}

    counter = DiskFullAt(0)
    monkeypatch.setattr(files_module, "tempfile", counter)
    write_all("first")
    before = inodes()
    assert counter.calls == len(before) == 4 and before["nyquist.png"][1] == "first nyquist"
    for n in range(1, 5):
        monkeypatch.setattr(files_module, "tempfile", DiskFullAt(n))
        with pytest.raises(OSError, match="No space left on device") as exc:
            write_all("second")
        assert Path(exc.value.filename).parent == out, n
        assert inodes() == before, f"disk full at file {n}: the folder changed"
    monkeypatch.setattr(files_module, "tempfile", tempfile)
    write_all("second")
    assert {k: v[1] for k, v in inodes().items()} == {
        "bode.png": "second bode", "margins.csv": "second", "nyquist.png": "second nyquist",
        "step_response.png": "second"}


# ---- 12. a parameters.csv edited by hand: every cell checked where it is read --------------

def table1_parameters_csv(path: Path) -> Path:
    """Table I as a fit's parameters.csv (4-element rows; data line k + 2 holds load k)."""
    from lapcam.models.parameters import table1
    header = ["load_N", "n_elements"] + [f"E{i}_N_per_m" for i in range(1, 5)] \
        + [f"eta{i}_Ns_per_m" for i in range(1, 5)]
    lines = [",".join(header)]
    for load, chain in sorted(table1().items()):
        lines.append(",".join([f"{load:g}", "4"] + [repr(float(v)) for v in
                                                     chain.stiffness_N_per_m
                                                     + chain.viscosity_Ns_per_m]))
    path.write_text("\n".join(lines) + "\n")
    return path


def edit_cell(path: Path, line: int, column: str, value: str) -> None:
    rows = [r.split(",") for r in path.read_text().splitlines()]
    rows[line - 1][rows[0].index(column)] = value
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")


@pytest.mark.parametrize("column, value, needle", [
    ("E2_N_per_m", "nan", "got an empty cell (or NaN); expected a stiffness > 0 in N/m"),
    ("E2_N_per_m", "", "got an empty cell (or NaN); expected a stiffness > 0 in N/m"),
    ("E2_N_per_m", "-5", "got -5; expected a stiffness > 0 in N/m"),
    ("eta3_Ns_per_m", "12 kNs/m", "got '12 kNs/m'; expected a damping > 0 in N s/m"),
    ("eta1_Ns_per_m", "inf", "got inf; expected a damping > 0 in N s/m"),
    ("load_N", "nan", "got an empty cell (or NaN); expected a normal force > 0 in N"),
    ("load_N", "0", "got 0; expected a normal force > 0 in N"),
    ("n_elements", "3.5", "got 3.5; expected a whole number of chain elements >= 1"),
], ids=["nan", "empty", "negative", "text", "inf", "nan_load", "zero_load", "half_element"])
def test_a_bad_cell_in_parameters_csv_names_file_line_and_column(tmp_path, column, value,
                                                                 needle):
    """Before: "VoigtChain.stiffness_N_per_m[1] must be finite and > 0" with no file, row or
    column, or (a NaN load, a fractional n_elements) nothing at all."""
    from lapcam.models.parameters import read_fitted_parameters
    path = table1_parameters_csv(tmp_path / "parameters.csv")
    edit_cell(path, 4, column, value)
    with pytest.raises(DataError) as exc:
        read_fitted_parameters(path)
    assert str(exc.value).startswith(f"{path}, row 4, column '{column}': {needle}"), exc.value


def test_a_load_with_two_rows_of_the_same_chain_is_refused(tmp_path, capsys):
    """Two 4-element rows of one load: the last won in silence. Now one line naming both
    lines, from `lapcam fmus` before anything is built (no output folder)."""
    path = table1_parameters_csv(tmp_path / "parameters.csv")
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines + [lines[3]]) + "\n")
    out = tmp_path / "fmus"
    assert main(["fmus", "--out", str(out), "--fit-table", str(path)]) == 2
    one_line_error(capsys, f"{path}, row {len(lines) + 1}, column 'load_N'",
                   "has a second 4-element row (the first is line 4)")
    assert not out.exists()


def test_the_table_read_back_is_table_one(tmp_path):
    """The checked reader returns every value it was given (Table I, written with repr)."""
    from lapcam.models.parameters import read_fitted_parameters, table1
    chains = read_fitted_parameters(table1_parameters_csv(tmp_path / "parameters.csv"))
    assert chains == {float(k): v for k, v in table1().items()}


# ---- 13. block sample times in a system file ------------------------------------------------

@pytest.mark.parametrize("value, shown", [('"10 ms"', "'10 ms'"), ("null", "None"),
                                          ("-0.01", "-0.01"), (".nan", "nan"),
                                          ("true", "True")],
                         ids=["text", "null", "negative", "nan", "bool"])
def test_a_bad_block_sample_time_names_file_block_and_key(tmp_path, plant_fmu, value, shown):
    """Before: a Python traceback (ValueError from float('10 ms')), or a message naming the
    block class's argument list and NoneType, or (true) a sample time of 1 s."""
    from lapcam.pipeline.cosim import System
    system = plant_system(tmp_path, plant_fmu, "inputs:\n  plant.H: 0.026\n  plant.x_s: 0.0\n"
                          "  plant.psi_s: 0.0\nconnections:\n  - [holder.D, plant.D]\n"
                          "blocks:\n  - type: sample_hold\n    name: sensor\n"
                          f"    sample_time_s: {value}\n    signals: [plant.F_c]\n")
    with pytest.raises(DataError) as exc:
        System.from_yaml(system)
    assert str(exc.value).startswith(f"{system}: blocks[0] 'sensor': sample_time_s must be a "
                                     f"number of seconds > 0"), exc.value
    assert str(exc.value).endswith(f"got {shown}")


def test_a_sample_time_a_million_times_too_fine_is_refused_before_the_run(tmp_path):
    """A controller sampling every 1 ns over 0.05 s: 5e7 time events, 1e7 times a 10 ms
    block's 5, refused with the estimate before the FMUs are initialised (before the check it
    ran in silence for hours)."""
    system = tmp_path / "plant_fast.yaml"
    text = (ROOT / "experiments" / "systems" / "plant.yaml").read_text()
    assert "    sample_time_s: 0.01\n" in text
    system.write_text(text.replace("    sample_time_s: 0.01\n", "    sample_time_s: 1.0e-9\n")
                      .replace("../../fmus/", f"{ROOT / 'fmus'}/"))
    out = tmp_path / "out"
    line = refused_in_a_subprocess(["cosim", str(system), "--out", str(out), "--stop-time",
                                    "0.05", "--no-progress"])
    for needle in (f"{system}: block 'controller': sample_time_s = 1e-09 s over 0.05 s",
                   "5e+07 sample instants", "1e+07 times the 5", "give a longer sample_time_s",
                   "--allow-long-run"):
        assert needle in line, (needle, line)
    assert not out.exists()


def refused_in_a_subprocess(argv: list[str], timeout_s: float = 120) -> str:
    """``lapcam argv`` in a subprocess with a time limit (without its cost check the run
    would go on for hours): exit status 2 and one line on stderr, returned."""
    proc = subprocess.run([sys.executable, "-m", "lapcam.pipeline.cli", *argv],
                          capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    return lines[0]


# ---- 14. design grid and FE mesh: estimated and refused before the work ---------------------

def test_a_design_grid_of_2000_points_per_axis_is_refused_with_its_estimate(tmp_path):
    """n_grid 2000: 2000^2 = 4e6 gain sets against the defaults' 40^2 = 1600 (2500 times),
    refused before any plant is built; n_grid 100 (6.25 times) is not refused by the check
    (the design then runs: not here, it takes a minute)."""
    params = tmp_path / "params.yaml"
    params.write_text("tissue: {model: bed}\ndesign:\n  n_grid: 2000\n")
    out = tmp_path / "controller"
    line = refused_in_a_subprocess(["design", "--out", str(out), "--params", str(params)])
    for needle in ("design.n_grid = 2000: 4e+06 gain sets", "2.5e+03 times the 1.6e+03",
                   "--allow-long-run"):
        assert needle in line, (needle, line)
    assert not out.exists()
    from lapcam.pipeline.control.design_config import DesignConfig, grid_points
    assert grid_points(DesignConfig(n_grid=100)) == 10000
    assert grid_points(DesignConfig(n_grid=10, controller_type="PID",
                                    kd_ratios_s=(0.0, 0.01, 0.02))) == 300


def test_a_retune_grid_of_2000_points_per_axis_is_refused(tmp_path, capsys):
    """estimation.retune_n_grid 2000: 4e6 gain sets per patient's retune against the
    defaults' 20^2 = 400 (1e4 times), refused before any patient is sampled."""
    params = tmp_path / "params.yaml"
    params.write_text("tissue: {model: bed}\nestimation:\n  retune_n_grid: 2000\n")
    out = tmp_path / "e"
    assert main(["estimation", "--cohort", "2", "--out", str(out), "--controller",
                 str(CONTROLLER), "--params", str(params)]) == 2
    err = capsys.readouterr().err
    assert "estimation.retune_n_grid = 2000: 4e+06 gain sets" in err, err
    assert "1e+04 times the 400" in err and "--allow-long-run" in err, err
    assert not out.exists()


@pytest.mark.parametrize("h, needle", [
    (2e-5, "times the"),           # 12.5 times finer: 156 times the work, a warning
    (4e-6, "more than 1000 times their work"),
    (1e-6, "more than 1000 times their work"),
], ids=["warned", "work", "work_and_memory"])
def test_a_fine_fe_mesh_is_estimated_before_any_kernel(tmp_path, caplog, h, needle):
    """The capsule runs' work grows as the strip's nodes squared times the steps: the 0.25 mm
    default over h is the nodes' factor, so (0.25 mm / h)^2 the work's, within 2 % (the
    strip's node counts are rounded up to whole nodes). At 1 um the strip matrix alone
    would take hundreds of GiB."""
    import re
    from lapcam.pipeline.stages import fe as fe_stage
    params = tmp_path / "params.yaml"
    params.write_text(f"fe:\n  h_surface_m: {h!r}\n  h_max_m: 0.004\n")
    args = fe_stage_args(tmp_path, params)
    config, runs = fe_stage_runs(params)
    expected = (0.00025 / h) ** 2

    def stated_factor(text):
        return float(re.search(r"capsule runs, ([0-9.e+]+) times the", text).group(1))

    if expected < 1000:
        fe_stage.check_study_cost(args, config, runs)
        assert stated_factor(caplog.text) == pytest.approx(expected, rel=0.02), caplog.text
        return
    with pytest.raises(ParameterError, match=needle) as exc:
        fe_stage.check_study_cost(args, config, runs)
    message = str(exc.value)
    assert f"fe.h_surface_m = {h:g} m" in message and "--allow-long-run" in message
    assert stated_factor(message) == pytest.approx(expected, rel=0.02), message
    args.allow_long_run = True
    fe_stage.check_study_cost(args, config, runs)       # allowed: no error


def test_an_fe_strip_matrix_beyond_memory_is_refused_though_its_work_is_not(tmp_path, caplog):
    """h = 10 um: about 625 times the work (a warning), but a strip of nodes every 5 um over the
    start's contact reach and 1 mm (11.625 mm: 2326 nodes) and the 40 mm travel, a contact
    reach and 1 mm (51.625 mm: 10 326 nodes), 12 652 in all, whose dense (2 n)^2 float64
    matrix takes 8 x 25 304^2 B = 4.77 GiB, above the 4 GiB limit."""
    from lapcam.pipeline.stages import fe as fe_stage
    params = tmp_path / "params.yaml"
    params.write_text("fe:\n  h_surface_m: 1.0e-5\n")
    args = fe_stage_args(tmp_path, params)
    config, runs = fe_stage_runs(params)
    with pytest.raises(ParameterError, match=r"strip matrix takes 4\.77 GiB of memory, more "
                                             r"than the 4 GiB limit; give a larger "
                                             r"fe.h_surface_m, or --allow-long-run"):
        fe_stage.check_study_cost(args, config, runs)
    assert "a long run" in caplog.text


def fe_stage_args(tmp_path, params):
    import argparse
    return argparse.Namespace(params=params, allow_long_run=False, out=tmp_path / "fe")


def fe_stage_runs(params):
    from lapcam.models.fe.config import GROUPS, FEConfig
    from lapcam.models.fe.experiments import capsule_runs
    from lapcam.models.parameters import table1
    from lapcam.pipeline.config import load_section
    config = load_section(params, "fe", FEConfig)
    chains = {"kNs_per_m": table1(), "tau_s": table1()}
    return config, capsule_runs(config, chains, GROUPS)


# ---- 15. an FMU of another FMI version, or a model description that fails the schema ---------

def _relabelled_fmu(source: Path, dest: Path, old: str, new: str) -> Path:
    """A copy of the FMU ``source`` with ``old`` replaced by ``new`` in its
    modelDescription.xml (every other member as it was)."""
    import zipfile
    with zipfile.ZipFile(source) as src, zipfile.ZipFile(dest, "w") as out:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                assert old in text
                data = text.replace(old, new, 1).encode()
            out.writestr(item, data)
    return dest


@pytest.mark.parametrize("old, new, needles", [
    ('fmiVersion="3.0"', 'fmiVersion="2.0"',
     ["instance 'capsule' is an FMI 2.0 FMU; lapcam co-simulates FMI 3.0 model-exchange FMUs"]),
    ("instantiationToken=", "instantiationTokenX=",
     ["not a readable FMU (Failed to validate modelDescription.xml:", "'instantiationTokenX'"]),
], ids=["fmi2", "schema"])
def test_an_fmu_of_another_fmi_version_is_one_line(tmp_path, capsys, pipeline_fmus, old, new,
                                                  needles):
    """Before: FMI 3.0 schema errors for every element of the description, 12 lines."""
    fmu = _relabelled_fmu(pipeline_fmus["Capsule"], tmp_path / "Capsule.fmu", old, new)
    system = tmp_path / "system.yaml"
    system.write_text(f"fmus: {{capsule: {fmu}}}\nrun: {{stop_time_s: 0.1}}\n")
    assert main(["cosim", str(system), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    one_line_error(capsys, str(fmu), *needles)
    assert not (tmp_path / "out").exists()
