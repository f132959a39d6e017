"""SIGTERM (what a scheduler, a CI runner or a supervisor sends) to `lapcam sweep` on a local
dask cluster of two workers while both run: the same ending as Ctrl-C, and nothing left behind
(no dask worker, nanny, scheduler or resource tracker; no temporary file in --out; no unzipped
FMU folder in the temporary folder)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.processes import alive, descendants, processes_in_session

ROOT = Path(__file__).resolve().parents[2]
PLANT_FMU = ROOT / "fmus" / "Plant.fmu"
DESIGN = ROOT / "results" / "controller" / "controller.json"

COHORT = """
description: two patients, one long run each
cohort: {{n_patients: 2, seed: 3}}
scenarios:
  - path: step.yaml
    name: step_long
    overrides: {{run: {{stop_time_s: 600}}}}
controllers: [default]
default_controller: {design}
"""


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux's /proc to list "
                    "the processes of the command's session")
@pytest.mark.skipif(not PLANT_FMU.exists() or not DESIGN.exists(),
                    reason="needs fmus/Plant.fmu (make fmus) and lapcam design output")
def test_sigterm_to_a_sweep_on_two_workers_leaves_no_process_and_no_temporary_file(
        tmp_path, wall_step_scenario):
    """Two runs of 600 s simulated, one per worker; SIGTERM to the command only once both
    integrate: exit status 143, one line, every process the command started gone (the ones
    seen before the signal, and anything else in its session), no `.tmp` file in --out, no
    `lapcam-cosim-*` work folder (an unzipped FMU) in TMPDIR; the workers' FMU cache (zipped
    FMUs under their hash, kept for the next sweep by design) holds whole files only."""
    cohort_dir = tmp_path / "cohort"
    cohort_dir.mkdir()
    wall_step_scenario(cohort_dir / "step.yaml", PLANT_FMU, step_time_s=0.1, stop_time_s=1.0,
                       controller="{design: results/controller/controller.json, D0_m: 0.010, "
                                  "kp_m_per_N: 1.0}")
    cohort = cohort_dir / "cohort.yaml"
    cohort.write_text(COHORT.format(design=DESIGN))
    out, scratch = tmp_path / "out", tmp_path / "tmp"
    scratch.mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "lapcam.pipeline.cli", "sweep", str(cohort), "--out", str(out),
         "--workers", "2", "--no-progress", "--params", str(ROOT / "params.yaml")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        env=dict(os.environ, TMPDIR=str(scratch)), start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while len(list(scratch.glob("lapcam-cosim-*"))) < 2:   # both workers run their FMU
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the two runs did not start within 180 s"
            time.sleep(0.2)
        time.sleep(1.0)
        # the local cluster's processes (its scheduler and nannies are threads of the command):
        # two workers and multiprocessing's resource tracker
        started = descendants(proc.pid)
        assert len(started) >= 3, started
        proc.send_signal(signal.SIGTERM)                      # to the command only
        _, err = proc.communicate(timeout=90)
        deadline = time.monotonic() + 20
        while (alive(started) or processes_in_session(proc.pid)) and \
                time.monotonic() < deadline:
            time.sleep(0.2)
        left, in_session = alive(started), processes_in_session(proc.pid)
    finally:
        if proc.poll() is None:
            proc.kill()
        if processes_in_session(proc.pid):       # do not leave them to the next test
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 143, err
    assert left == [] and in_session == [], (left, in_session)
    assert not list(scratch.glob("lapcam-cosim-*")), sorted(p.name for p in scratch.iterdir())
    assert not [p for p in out.rglob("*") if ".tmp" in p.name], sorted(out.rglob("*"))
    # dask's workspace keeps its two lock files; a worker killed instead of closed would leave
    # its worker-* folder there
    cache, dask_space = scratch / "lapcam-fmu-cache", scratch / "dask-scratch-space"
    assert {p.name for p in scratch.iterdir()} <= {cache.name, dask_space.name}, \
        sorted(scratch.iterdir())
    assert all(p.suffix == ".fmu" and ".tmp" not in p.name for p in cache.iterdir())
    if dask_space.exists():
        assert {p.name for p in dask_space.iterdir()} <= {"global.lock", "purge.lock"}, \
            sorted(dask_space.iterdir())
    lines = [line for line in err.splitlines()
             if line.strip() and not line.startswith(("INFO", "DEBUG"))]
    assert len(lines) == 1 and "lapcam sweep: terminated (SIGTERM)" in lines[0], err
