"""Closed-loop runs: the metrics of summary.csv, and the controller through the master."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from lapcam.models.errors import ParameterError
from lapcam.pipeline.cosim import CosimResult
from lapcam.pipeline.scenarios.closed_loop import (
    ClosedLoopConfig,
    load_trace,
    run_scenario,
    summarise,
)
from lapcam.pipeline.stages.closed_loop import run_all

from tests.closed_loop_scenarios import tiny_scenario
from tests.processes import processes_in_session

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ClosedLoopConfig()


def test_summary_metrics_on_a_known_trace():
    t = np.arange(0, 3.0, 0.01)                    # 300 samples
    F = np.full_like(t, 2.0)
    F[50:60] = 0.3                                 # 0.1 s below F_min
    F[100:105] = 5.5                               # 0.05 s above F_max
    F[200] = 2.2                                   # last excursion > 0.1 N from the final 2 N
    x_s = np.zeros_like(t)
    x_s[150] = 0.011                               # one sample 11 mm ahead of the capsule
    res = CosimResult(t, {"plant.F_c": F, "loop.x_s": x_s, "plant.x": np.zeros_like(t)}, {})
    row = summarise("synthetic", "closed", res, CONFIG)
    assert row["min_Fc_N"] == 0.3 and row["max_Fc_N"] == 5.5
    assert row["time_outside_band_s"] == pytest.approx(0.15, abs=1e-9)
    assert row["overload"] and row["decoupled"] and row["fall"]      # fall: decoupled
    assert row["settling_s"] == pytest.approx(2.01, abs=1e-9)
    rms = math.sqrt((10 * 1.7 ** 2 + 5 * 3.5 ** 2 + 0.2 ** 2) / 300)
    assert row["rms_error_N"] == pytest.approx(rms, rel=1e-12)


def test_controller_holds_the_band_through_a_wall_step(tmp_path, bed_plant_fmu,
                                                       wall_step_scenario):
    """A bed Plant.fmu through the master with the controller (explicit gains, not a stage
    output): a 10 mm thickening at 0.3 s, from the 26 mm wall to 36 mm, which the bed's pull
    still reaches at D = 0 (the layer's stops at 35.4 mm: docs/validation.md). The force must
    stay inside [F_min, F_max] and come back."""
    scenario = wall_step_scenario(
        tmp_path / "step.yaml", bed_plant_fmu, step_time_s=0.3, stop_time_s=1.5,
        sensor="\n    gain_error: 0.0\n    hysteresis_N: 0.0",
        controller="{sample_time_s: 0.01, set_point_N: 2.0, kp_m_per_N: 0.0024, "
                   "ki_m_per_Ns: 0.045, h_ref_m: 0.051, computation_delay_samples: 1, D0_m: 0.010}")
    res, row = run_scenario(scenario, "closed", CONFIG)
    F = res["plant.F_c"]
    t = res.time_s
    assert not row["fall"] and not row["overload"]
    assert row["time_outside_band_s"] == 0.0
    # the 10 mm step drops the pull from 2.5 N to ~1.2 N at once (F_c ~ 0.7 N); the loop then
    # closes the gap by 10 mm at <= 30 mm/s: back within 0.1 N of 2 N (noise 0.02 N) by 1.3 s
    assert np.min(F[t > 0.3]) < 1.0
    assert np.all(np.abs(F[t > 1.3] - 2.0) < 0.1)
    assert np.max(np.abs(np.diff(res["loop.D"]) / np.diff(t))) <= 0.030 + 1e-9


def test_parallel_stage_writes_one_summary_equal_to_the_serial_runs(tmp_path):
    """Two scenarios x {closed, open} on a 2-process pool: ONE summary.csv with all four rows
    in scenario/mode order, a trace per run, and the same numbers as running them here."""
    if not (ROOT / "fmus" / "Plant.fmu").exists():
        pytest.skip("fmus/Plant.fmu not built (make fmus)")
    files = [tiny_scenario(tmp_path / "a_thin.yaml", 0.022),
             tiny_scenario(tmp_path / "b_thick.yaml", 0.030)]
    modes = ["closed", "open"]
    par, ser = tmp_path / "par", tmp_path / "ser"
    par.mkdir()
    ser.mkdir()
    messages = []
    rows_par, fail_par = run_all(files, modes, CONFIG, par, 2, messages.append)
    # the serial reference: one scenario is enough to compare numbers (and halves the cost)
    rows_ser, fail_ser = run_all(files[:1], modes, CONFIG, ser, 1, lambda m: None)
    assert not fail_par and not fail_ser
    summary = (par / "summary.csv").read_text().splitlines()
    assert len(summary) == 5
    assert [ln.split(",")[:2] for ln in summary[1:]] == [
        ["a_thin", "closed"], ["a_thin", "open"], ["b_thick", "closed"], ["b_thick", "open"]]
    assert sum("wall" in m for m in messages) == 5          # per run, and the total
    for rp, rs in zip(rows_par, rows_ser):
        assert rp["scenario"] == rs["scenario"] and rp["mode"] == rs["mode"]
        for k in ("min_Fc_N", "max_Fc_N", "rms_error_N"):
            # same code and seeds, but the workers run one BLAS thread: LU rounding differs in
            # the last bits, which moves the adaptive steps; results agree to the solver's rtol
            # (1e-6), not bitwise (measured: 5.5e-8 relative)
            assert rp[k] == pytest.approx(rs[k], rel=1e-6)
    # the thinning raises the force with D held, the thickening lowers it; the trace is there
    opened = {r["scenario"]: r for r in rows_par if r["mode"] == "open"}
    assert opened["a_thin"]["max_Fc_N"] > 2.3 and opened["b_thick"]["min_Fc_N"] < 1.7
    tr = load_trace(par / "a_thin_open.h5")
    assert tr.time_s[0] == 0.0 and np.max(tr["plant.F_c"]) == pytest.approx(
        opened["a_thin"]["max_Fc_N"], rel=1e-12)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux's /proc to list "
                    "the processes of the command's session")
def test_sigterm_to_closed_loop_with_two_workers_leaves_no_process_and_no_temporary_file(
        tmp_path):
    """SIGTERM (what a scheduler, a CI runner or a supervisor sends) to `lapcam closed-loop
    --workers 2` while both workers run: exit status 143 and one line, like Ctrl-C; no worker,
    no resource tracker left in the command's session, no FMU work folder, no temporary file
    in --out."""
    if not (ROOT / "fmus" / "Plant.fmu").exists():
        pytest.skip("fmus/Plant.fmu not built (make fmus)")
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    for name, H in (("a_thin", 0.022), ("b_thick", 0.030)):
        path = tiny_scenario(scenarios / f"{name}.yaml", H)
        path.write_text(path.read_text().replace("stop_time_s: 0.3", "stop_time_s: 600"))
    out, scratch = tmp_path / "out", tmp_path / "tmp"
    scratch.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "lapcam.pipeline.cli", "closed-loop", "--scenarios",
         str(scenarios), "--out", str(out), "--workers", "2", "--modes", "closed",
         "--params", str(ROOT / "params.yaml")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        env=dict(os.environ, TMPDIR=str(scratch)), start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(list(scratch.glob("lapcam-cosim-*"))) < 2:   # both workers run their FMU
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the two runs did not start within 120 s"
            time.sleep(0.1)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)                      # to the command only
        _, err = proc.communicate(timeout=60)
        deadline = time.monotonic() + 20
        while processes_in_session(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = processes_in_session(proc.pid)
    finally:
        if proc.poll() is None:
            proc.kill()
        if processes_in_session(proc.pid):       # do not leave them to the next test
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143, err
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("INFO")]
    assert len(lines) == 1 and "lapcam closed-loop: terminated (SIGTERM)" in lines[0], err
    assert left == [], left
    assert list(scratch.iterdir()) == []
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp") or ".tmp" in p.suffixes]
    assert not (tmp_path / "timings").exists()      # no --timings: nothing beside --out


def test_config_validation():
    with pytest.raises(ParameterError, match="workers"):
        ClosedLoopConfig(workers=0)
    with pytest.raises(ParameterError, match="F_min_N < set_point_N"):
        ClosedLoopConfig(set_point_N=6.0)


def test_continuous_motion_matches_a_finely_held_arm(tmp_path):
    """The loop hands the master the arm's exact trajectory between ticks (continuous D)
    instead of holding D from tick to tick. With a 1 ms tick the held D lags the exact one by
    at most rate x tick = 0.03 mm, i.e. ~0.005 N at the magnet's ~0.16 N/mm near 2 N: the two
    runs of a 10 mm thickening must agree to 0.01 N in F_c (and the metrics with them), while
    the continuous run needs far fewer solver steps (no contact transient after each tick)."""
    fmu = ROOT / "fmus" / "Plant.fmu"
    if not fmu.exists():
        pytest.skip("fmus/Plant.fmu not built (make fmus)")
    results = {}
    for continuous in (True, False):
        path = tiny_scenario(tmp_path / f"step_{continuous}.yaml",
                              H_input="{step: {time_s: 0.05, before: 0.026, after: 0.036}}",
                              tick_s=0.001,
                              loop_extra=f"continuous_motion: {str(continuous).lower()}")
        results[continuous] = run_scenario(path, "closed", CONFIG)
    (cont, row_c), (held, row_h) = results[True], results[False]
    assert np.max(np.abs(cont["plant.F_c"] - held["plant.F_c"])) < 0.01
    assert abs(row_c["min_Fc_N"] - row_h["min_Fc_N"]) < 0.01
    # the loop really moved the arm (else the comparison shows nothing): > 1 mm in 0.25 s
    assert np.ptp(cont["loop.D"]) > 1e-3
    assert cont.stats["steps"] < 0.5 * held.stats["steps"]
