"""Cohort sweeps on dask: worker-count independence, worker loss, resume, bad input,
FMU hashes, the start gap, the statistics against published values."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lapcam.models.errors import DataError
from lapcam.pipeline.sweep.cohort import ScenarioSpec, flatten_scenario, load_cohort
from lapcam.pipeline.sweep.config import BOOL_COLUMNS, SweepConfig
from lapcam.pipeline.sweep.execute import run_sweep
from lapcam.pipeline.sweep.fmu_cache import (
    FmuCacheError,
    FmuShipment,
    cached_fmu,
    sha256_bytes,
)
from lapcam.pipeline.sweep.outputs import sweep_report_section
from lapcam.pipeline.sweep.runs import (
    RunSpec,
    _shifted_wall,
    effective_controller_sha256,
    finished,
    patient_system,
    plan_runs,
    run_one,
    set_point_gap_m,
)
from lapcam.pipeline.sweep.runs_table import _RunsTable, read_runs_table
from lapcam.pipeline.sweep.statistics import (
    bootstrap_mean_interval,
    summarise_rows,
    wilson_interval,
)

ROOT = Path(__file__).resolve().parents[2]
PLANT_FMU = ROOT / "fmus" / "Plant.fmu"
DESIGN = ROOT / "results" / "controller" / "controller.json"
needs_fmu = pytest.mark.skipif(not PLANT_FMU.exists() or not DESIGN.exists(),
                               reason="needs fmus/Plant.fmu (make fmus) and lapcam design output")


@dataclass(frozen=True)
class NoEstimation:
    """Stands in for EstimationConfig where no run is retuned (its fields enter no hash)."""


TINY = """
description: tiny test cohort
cohort: {{n_patients: {n}, seed: 3}}
scenarios:
  - path: step.yaml
    name: step_short
    overrides: {{run: {{stop_time_s: 0.3}}}}
controllers: [{controllers}]
default_controller: {design}
"""


@pytest.fixture(scope="session")
def tiny_cohort(wall_step_scenario):
    """Writes a cohort file over a scenario of our own (experiments/closed_loop/ evolves): a
    10 mm thickening at 0.1 s, the design's controller."""
    def write(folder: Path, n: int = 2, controllers: str = "default, open") -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        wall_step_scenario(folder / "step.yaml", PLANT_FMU, step_time_s=0.1, stop_time_s=1.0,
                           controller="{design: results/controller/controller.json, D0_m: 0.010, "
                                      "kp_m_per_N: 1.0}")
        path = folder / "tiny.yaml"
        path.write_text(TINY.format(n=n, design=DESIGN, controllers=controllers))
        return path
    return write


def _frame(rows) -> pd.DataFrame:
    return pd.DataFrame(rows).sort_values("key").reset_index(drop=True)


def _cluster(n_workers: int):
    import dask
    from distributed import Client, LocalCluster
    with dask.config.set({"distributed.scheduler.allowed-failures": 3}):
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
    return cluster, Client(cluster)


@pytest.fixture(scope="module")
def cohort(tmp_path_factory, tiny_cohort):
    if not PLANT_FMU.exists() or not DESIGN.exists():
        pytest.skip("needs fmus/Plant.fmu and results/controller/controller.json")
    return load_cohort(tiny_cohort(tmp_path_factory.mktemp("cohort")))


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    return SweepConfig(fmu_cache_dir=str(tmp_path_factory.mktemp("fmu_cache")),
                             bootstrap_samples=200)


@pytest.fixture(scope="module")
def reference(cohort, config, tmp_path_factory):
    """The tiny cohort on ONE worker (a local cluster started by run_sweep itself)."""
    out = tmp_path_factory.mktemp("one_worker")
    res = run_sweep(cohort, out, config=config, estimation_config=NoEstimation(),
                          workers=1, progress=False)
    assert res.n_failed == 0 and res.n_run == res.n_planned == 4
    return out, res


# ---- the cluster runs ------------------------------------------------------------------------
# Each run costs ~5 s here (rest state, FMU, 0.3 s of simulated time), so the three cluster
# tests share one 2-worker cluster and one 1-worker reference: ~60 s together on 2 cores.

@pytest.fixture(scope="module")
def two_workers():
    cluster, client = _cluster(2)
    yield client
    client.close()
    cluster.close()


@needs_fmu
def test_two_workers_one_killed_mid_sweep_give_the_rows_of_one_worker(cohort, config, reference,
                                                                      two_workers, tmp_path):
    """Results do not depend on the number of workers, and a worker killed (SIGKILL) while it
    runs a task loses no result and duplicates none: the scheduler reschedules the task."""
    ref_dir, ref = reference
    client = two_workers
    killed = {}

    pid_of = client.run(os.getpid)                       # worker address -> process id

    def killer():
        # mid-sweep: kill a worker that has delivered a result and is running another one, so
        # results come from >= 2 processes and one task is lost with its worker
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            runs = tmp_path / "runs"
            done = set()
            for f in (runs.glob("*.json") if runs.exists() else ()):
                try:
                    done.add(json.loads(f.read_text())["pid"])
                except (OSError, ValueError, KeyError):
                    pass
            busy = [w for w, keys in client.processing().items()
                    if pid_of.get(w) in done and any(str(k).startswith("lapcam-run-")
                                                     for k in keys)]
            if busy:
                killed[busy[0]] = pid_of[busy[0]]
                os.kill(pid_of[busy[0]], signal.SIGKILL)
                return
            time.sleep(0.05)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    res = run_sweep(cohort, tmp_path, config=config, estimation_config=NoEstimation(),
                          client=client, progress=False)
    thread.join(5)
    assert killed, "no worker was killed mid-sweep: the test proved nothing"
    assert res.n_failed == 0 and res.n_run == 4
    files = sorted(p.name for p in (tmp_path / "runs").glob("*.json"))
    assert len(files) == 4
    assert sorted(pd.read_csv(tmp_path / "runs.csv")["key"]) == sorted(f[:-5] for f in files)
    pids = {json.loads((tmp_path / "runs" / f).read_text())["pid"] for f in files}
    assert len(pids) >= 2, "one worker did everything: worker-count independence not shown"
    # bitwise: the same inputs on the same code give the same floating-point numbers
    pd.testing.assert_frame_equal(_frame(res.rows), _frame(ref.rows), check_exact=True)
    assert (tmp_path / "runs.csv").read_text() == (ref_dir / "runs.csv").read_text()
    _assert_table_is_the_csv(tmp_path)
    rows = _frame(ref.rows)
    # physics: every run starts at rest at the 2 N set point (set_point_gap_m from the static
    # closed form; run_scenario's rest state on the discretised bed), and max F_c is that start
    # value: the 3 % sensor gain error times the loop moves it by < 0.05 N before the step
    assert np.all(np.abs(rows["max_Fc_N"] - 2.0) < 0.05)


def _assert_table_is_the_csv(out: Path) -> None:
    """runs.h5 holds the rows of runs.csv (same columns, values to the CSV's 6 digits)."""
    import h5py
    table = read_runs_table(out / "runs.h5")
    csv = pd.read_csv(out / "runs.csv", keep_default_na=False, na_values=[""])
    assert list(table.columns) == list(csv.columns) and len(table) == len(csv)
    for c in csv.columns:
        if c in BOOL_COLUMNS:
            assert [{True: "true", False: "false", None: ""}[v] for v in table[c]] == \
                ["" if pd.isna(v) else str(v).lower() for v in csv[c]], c
        elif pd.api.types.is_numeric_dtype(table[c]):
            np.testing.assert_allclose(table[c].astype(float), csv[c].astype(float),
                                       rtol=5e-6, equal_nan=True, err_msg=c)
        else:
            assert list(table[c]) == ["" if pd.isna(v) else str(v) for v in csv[c]], c  # text
    with h5py.File(out / "runs.h5") as f:
        assert bool(f.attrs["complete"]) and f.attrs["n_rows"] == len(csv)
        assert f["runs/min_Fc_N"].attrs["unit"] == "N"
        assert f["runs/time_outside_band_s"].attrs["unit"] == "s"


def test_runs_table_is_rewritten_as_rows_arrive_and_marked_incomplete(tmp_path):
    """While a sweep runs, runs.h5 holds every row that has arrived (throttled by interval_s),
    flagged incomplete; the final write of the sweep flags it complete."""
    import h5py
    path = tmp_path / "runs.h5"
    rows = [{"key": f"k{i}", "min_Fc_N": 1.5 + i, "fall": i == 1 or None, "patient_seed": i,
             "kp_m_per_N": 2e-3, "error": "" if i else "no rest state"} for i in range(3)]
    table = _RunsTable(path, {}, n_planned=3, interval_s=0.0)
    for i, row in enumerate(rows):
        table.add(row["key"], row)
        got = read_runs_table(path)
        assert list(got["key"]) == [r["key"] for r in rows[:i + 1]]
        with h5py.File(path) as f:
            assert not f.attrs["complete"] and f.attrs["n_planned"] == 3
    assert table.writes == 3
    assert list(got["fall"]) == [None, True, None] and list(got["patient_seed"]) == [0, 1, 2]
    assert list(got["error"]) == ["no rest state", "", ""]
    with h5py.File(path) as f:
        assert f["runs/kp_m_per_N"].attrs["unit"] == "m/N" and f["runs/fall"].attrs["unit"] == ""
    slow = _RunsTable(path, {}, n_planned=3, interval_s=3600.0)
    slow.add("a", rows[0])          # the first row is written at once ...
    slow.add("b", rows[1])          # ... the next waits for the interval or flush()
    assert len(read_runs_table(path)) == 1
    slow.flush()
    assert len(read_runs_table(path)) == 2 and slow.writes == 2
    with pytest.raises(DataError, match="bad.h5: not a readable runs table"):
        (tmp_path / "bad.h5").write_text("not hdf5")
        read_runs_table(tmp_path / "bad.h5")


@needs_fmu
def test_a_rerun_skips_finished_runs_and_redoes_only_missing_or_torn_ones(cohort, config,
                                                                         reference, two_workers,
                                                                         tmp_path):
    ref_dir, ref = reference
    (tmp_path / "runs").mkdir()
    for p in (ref_dir / "runs").glob("*.json"):
        (tmp_path / "runs" / p.name).write_bytes(p.read_bytes())
    res = run_sweep(cohort, tmp_path, config=config, estimation_config=NoEstimation(),
                          progress=False)        # no client: none is started when all is done
    assert (res.n_skipped, res.n_run) == (4, 0)
    keys = sorted(p.stem for p in (tmp_path / "runs").glob("*.json"))
    (tmp_path / "runs" / f"{keys[0]}.json").unlink()                    # interrupted before
    (tmp_path / "runs" / f"{keys[1]}.json").write_text('{"spec_sha')     # torn (not ours)
    res = run_sweep(cohort, tmp_path, config=config, estimation_config=NoEstimation(),
                          client=two_workers, progress=False)
    assert (res.n_skipped, res.n_run, res.n_failed) == (2, 2, 0)
    pd.testing.assert_frame_equal(_frame(res.rows), _frame(ref.rows), check_exact=True)


@needs_fmu
def test_retuned_runs_use_the_patients_controller_and_a_rerun_reuses_it(config, two_workers,
                                                                       tmp_path, tiny_cohort):
    from lapcam.pipeline.estimation.config import EstimationConfig
    est = EstimationConfig(retune_n_grid=4)   # a coarse gain grid: the retune is the cost here
    cohort = load_cohort(tiny_cohort(tmp_path / "c", n=1, controllers="default, retuned"))
    patient = cohort.patients[0]
    out = tmp_path / "o"
    res = run_sweep(cohort, out, config=config, estimation_config=est,
                          client=two_workers, progress=False)
    assert (res.n_failed, res.n_run, res.n_estimated) == (0, 2, 1)
    rows = {r["controller"]: r for r in res.rows}
    assert rows["retuned"]["error"] == "" and rows["default"]["error"] == ""
    saved = json.loads((out / "controllers" / f"{patient.name}.json").read_text())
    assert rows["retuned"]["kp_m_per_N"] == saved["controller"]["controller"]["kp_m_per_N"]
    default_kp = cohort.default_controller["controller"]["kp_m_per_N"]
    assert rows["default"]["kp_m_per_N"] == default_kp != rows["retuned"]["kp_m_per_N"]
    # the insertion test's estimate (static indentation within 10 %; on the Winkler
    # bed delta ~ k^(-2/3), so 10 % in depth is ~15 % in stiffness)
    assert rows["retuned"]["est_stiffness_scale"] == pytest.approx(patient.stiffness_scale,
                                                                   rel=0.15)
    (out / "runs" / f"{rows['retuned']['key']}.json").unlink()      # lost: rerun it ...
    res2 = run_sweep(cohort, out, config=config, estimation_config=est,
                           client=two_workers, progress=False)
    assert (res2.n_run, res2.n_skipped, res2.n_estimated) == (1, 1, 0)   # ... without re-estimating
    assert _frame(res2.rows).equals(_frame(res.rows))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["default_vs_retuned"]["pairs"] == 1
    html = sweep_report_section(out)
    assert "Virtual-patient cohort sweep" in html and "data:image/png;base64," in html


def test_a_retuned_run_with_the_default_controller_takes_the_default_result():
    from lapcam.pipeline.estimation.patients import Patient
    from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
    doc = json.loads(DESIGN.read_text()) if DESIGN.exists() else \
        {"controller": {"kp_m_per_N": 1e-3}, "set_point_N": 2.0, "limits": {}}
    retuned = {**doc, "estimation": {"note": "fields the loop does not read may differ"}}
    spec = ScenarioSpec("s", "s.yaml", {"fmus": {"plant": "0" * 64}})
    default_result = {"row": {"error": "", "min_Fc_N": 1.25, "fall": False}}
    res = run_one(Patient(name="p"), spec, "retuned", None, ClosedLoopConfig(), "/none",
                        {"controller": retuned}, doc, default_result)
    assert res["reused"] and res["row"] == default_result["row"]
    other = {**doc, "set_point_N": 1.5}                 # a lowered set point: must simulate
    assert effective_controller_sha256(other) != effective_controller_sha256(doc)
    with pytest.raises(FmuCacheError):            # ... so it goes for the (absent) FMU
        run_one(Patient(name="p"), spec, "retuned", None, ClosedLoopConfig(), "/none",
                      {"controller": other}, doc, default_result)


def test_a_finished_run_of_another_spec_is_not_skipped(tmp_path):
    from lapcam.pipeline.estimation.patients import Patient
    spec = ScenarioSpec("s", "s.yaml", {"fmus": {}})
    run = RunSpec("p__s__default", Patient(name="p"), spec, "default", "a" * 64)
    assert not finished(tmp_path, run)
    path = tmp_path / "runs" / f"{run.key}.json"
    path.parent.mkdir()
    path.write_text(json.dumps({"spec_sha256": "b" * 64, "row": {}}))   # other cohort/code
    assert not finished(tmp_path, run)
    path.write_text(json.dumps({"spec_sha256": "a" * 64, "row": {}}))
    assert finished(tmp_path, run)


def test_run_hash_changes_with_what_the_run_depends_on(cohort):
    from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
    base = {r.key: r.spec_sha256 for r in plan_runs(cohort, ClosedLoopConfig(),
                                                          NoEstimation())}
    assert len(base) == 4 and len(set(base.values())) == 4
    other = {r.key: r.spec_sha256 for r in plan_runs(
        cohort, ClosedLoopConfig(F_max_N=4.0), NoEstimation())}
    assert not set(base.values()) & set(other.values())


# ---- FMU shipping ----------------------------------------------------------------------------

def test_fmu_cache_checks_the_hash_before_use(tmp_path):
    data = b"PK\x03\x04 not really an FMU, but bytes with a hash"
    sha = sha256_bytes(data)
    path = cached_fmu(tmp_path, sha, data)
    assert path.read_bytes() == data
    assert cached_fmu(tmp_path, sha) == path              # cached: no bytes needed
    path.write_bytes(data[:-1] + b"!")                          # one byte changed on disk
    with pytest.raises(FmuCacheError, match="expected " + sha):
        cached_fmu(tmp_path, sha)
    assert cached_fmu(tmp_path, sha, data).read_bytes() == data   # repaired from bytes
    with pytest.raises(FmuCacheError, match="not the"):
        cached_fmu(tmp_path, "0" * 64, data)              # bytes under a wrong hash
    with pytest.raises(FmuCacheError, match="not in the cache"):
        cached_fmu(tmp_path, "1" * 64)
    with pytest.raises(FmuCacheError):
        FmuShipment({"2" * 64: data}, str(tmp_path))


# ---- cohort files ----------------------------------------------------------------------------

@needs_fmu
@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("cohort: {n_patients: 2, seed: 3}", "cohort: {n_patients: 0, seed: 3}"),
     "n_patients must be a whole number >= 1"),
    (lambda t: t.replace("n_patients: 2", "n_patient: 2"), "cohort: unknown keys"),
    (lambda t: t.replace("seed: 3}", "seed: 3, config: {stiffnes_median: 2}}"),
     "cohort.config: unknown keys"),
    (lambda t: t.replace("controllers: [default, open]", "controllers: [default, tuned]"),
     "controllers must be a list"),
    (lambda t: t.replace("step.yaml", "stp.yaml"), "scenarios\\[0\\]"),
    (lambda t: t + "wall: 0.03\n", "unknown keys \\['wall'\\]"),
    (lambda t: t.replace("run: {stop_time_s: 0.3}", "run: {stop_time: 0.3}"),
     "run: unknown keys"),
    (lambda t: t.replace("name: step_short", "name: s\n    wall: shifted"), "wall must be"),
    (lambda t: t + "patients: [p01.yaml]\n", "exactly one of"),
    (lambda t: t.replace("default_controller: ", "default_controller: nowhere/"),
     "default_controller .* not found"),
    (lambda t: t.replace("name: step_short", "name: step short"), "scenario name"),
    (lambda t: t.replace("run: {stop_time_s: 0.3}",
                         "run: {stop_time_s: 0.3}, inputs: {plant.HH: 0.03}"),
     r"'plant\.HH'; close matches: plant\.H"),
])
def test_a_bad_cohort_file_gives_a_clear_error(tmp_path, edit, message, tiny_cohort):
    path = tiny_cohort(tmp_path)
    path.write_text(edit(path.read_text()))
    with pytest.raises(DataError, match=message) as exc:
        load_cohort(path)
    assert str(path) in str(exc.value)


@needs_fmu
def test_cohort_of_patient_files_loads_from_any_working_directory(tmp_path, monkeypatch,
                                                                   tiny_cohort):
    from lapcam.pipeline.estimation.patients import Patient, save_patient
    path = tiny_cohort(tmp_path)
    save_patient(Patient(name="thin", wall_thickness_m=0.019), tmp_path / "p" / "thin.yaml")
    save_patient(Patient(name="stiff", stiffness_scale=2.0), tmp_path / "p" / "stiff.yaml")
    text = path.read_text().replace("cohort: {n_patients: 2, seed: 3}",
                                    "patients: [p/thin.yaml, p/stiff.yaml]")
    path.write_text(text)
    monkeypatch.chdir(tmp_path)          # the scenario's design path is relative to the repo
    cohort = load_cohort(path)
    assert [p.name for p in cohort.patients] == ["thin", "stiff"]
    from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
    assert [r.key for r in plan_runs(cohort, ClosedLoopConfig(), None)] == [
        "thin__step_short__default", "thin__step_short__open", "stiff__step_short__default",
        "stiff__step_short__open"]


def test_cli_reports_a_bad_cohort_file_in_one_line(tmp_path, capsys):
    from lapcam.pipeline.cli import main
    bad = tmp_path / "bad.yaml"
    bad.write_text("cohort: {n_patients: 2}\npatients: [a.yaml]\nscenarios: []\n")
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "lapcam sweep: error:" in err and str(bad) in err and "exactly one of" in err


# ---- putting a patient into a scenario -------------------------------------------------------

def test_wall_profile_is_shifted_to_the_patient_wall():
    from lapcam.pipeline.cosim import time_function
    step = {"step": {"time_s": 0.5, "before": 0.026, "after": 0.036}}
    table = {"table": {"time_s": [0.0, 0.5, 2.5], "value": [0.020, 0.020, 0.040]}}
    ramp = {"ramp": {"start_s": 0.2, "slope_per_s": 0.01, "initial": 0.02}}
    for spec in (step, table, ramp, 0.026):
        shifted = time_function(_shifted_wall(spec, 0.040, "H"), "H")
        original = time_function(spec, "H")
        for t in (0.0, 0.3, 0.7, 2.0, 3.0):
            assert shifted(t) == pytest.approx(original(t) + 0.040 - original(0.0), abs=1e-15)


def test_set_point_gap_gives_the_set_point_on_the_discretised_bed():
    """set_point_gap_m (closed-form static bed, tissue_steady) against the plant's own
    discretised bed solved by Newton (PlantCase.static_force_N): an independent reference."""
    from lapcam.models.plant_statics import PlantCase
    from lapcam.pipeline.estimation.patients import Patient
    p = Patient(name="stiff_thin", stiffness_scale=1.8, time_scale=0.6, wall_thickness_m=0.020)
    D = set_point_gap_m(p, 0.020, 2.0)
    F = PlantCase.build(p.chain()).static_force_N(D, 0.020)
    # the 40-cell bed's depth for a force is within 0.9 % of the closed form (README, tissue):
    # near F ~ delta^1.5 that is ~1.4 % in force, plus the magnet's slope; 3 % covers it
    assert F == pytest.approx(2.0, rel=0.03)
    # a thick wall needs D < 0 for 2 N: the gap is clipped to the arm's range
    assert set_point_gap_m(Patient(name="thick", wall_thickness_m=0.046), 0.046, 2.0) == 0.0


def test_patient_system_sets_tissue_wall_sensors_and_controller(tmp_path, tiny_cohort):
    from lapcam.pipeline.estimation.patients import Patient
    p = Patient(name="p", stiffness_scale=2.0, wall_thickness_m=0.030, force_noise_N=0.05,
                seed=7, force_gain_error=0.01, hall_noise_m=1e-3)
    system = flatten_scenario(tiny_cohort(tmp_path).parent / "step.yaml")
    assert system["fmus"] == {"plant": str(PLANT_FMU)}
    s = patient_system(system, p, "/x/c.json", "loop", D0_m=0.012)
    assert s["start_values"] == pytest.approx(p.plant_start_values(), rel=0)
    assert s["inputs"]["plant.H"] == {"step": {"time_s": 0.1, "before": pytest.approx(0.030),
                                               "after": pytest.approx(0.040)}}
    sensor, loop = s["blocks"]
    assert (sensor["noise_sigma_N"], sensor["seed"], sensor["gain_error"]) == (0.05, 7, 0.01)
    # the scenario's own gain (kp 1.0) is dropped: the variant's design file decides
    assert loop["controller"] == {"design": "/x/c.json", "D0_m": 0.012}
    assert loop["hall"] == {"noise_sigma_m": 1e-3, "seed": 8}
    assert system["blocks"][1]["controller"]["design"] == "results/controller/controller.json"
    kept = patient_system(system, p, "/x/c.json", "loop", wall="scenario")
    assert kept["inputs"]["plant.H"] == system["inputs"]["plant.H"]


# ---- statistics ------------------------------------------------------------------------------

@pytest.mark.parametrize("k, n, low, high", [
    # Newcombe (1998), Stat. Med. 17:857, Table I, method 3 (Wilson score), 4 decimals
    (81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611),
    (1, 29, 0.0061, 0.1718)])
def test_wilson_interval_matches_published_values(k, n, low, high):
    lo, hi = wilson_interval(k, n, 0.95)
    assert lo == pytest.approx(low, abs=5e-5) and hi == pytest.approx(high, abs=5e-5)  # rounding


def test_bootstrap_interval_agrees_with_the_t_interval_on_normal_data():
    from scipy import stats
    x = np.random.default_rng(5).normal(3.0, 2.0, 400)
    lo, hi = bootstrap_mean_interval(x, 0.95, 4000, seed=1)
    t_lo, t_hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    # the percentile bootstrap's interval of a normal mean converges to the t interval; with
    # 4000 resamples its end points scatter by ~2.5 % of the width (MC error of a quantile)
    width = t_hi - t_lo
    assert abs(lo - t_lo) < 0.05 * width and abs(hi - t_hi) < 0.05 * width


def test_summary_counts_rates_per_controller_and_pairs_patients():
    rows = []
    for i in range(10):
        for ctl, fall in (("default", i < 3), ("retuned", i == 0)):
            rows.append({"key": f"p{i}_{ctl}", "patient": f"p{i}", "scenario": "s",
                         "controller": ctl, "duration_s": 1.0, "min_Fc_N": 0.1 if fall else 1.5,
                         "max_Fc_N": 2.1, "time_outside_band_s": 0.2 if fall else 0.0,
                         "fall": fall, "overload": False, "decoupled": False,
                         "settling_s": 0.4, "rms_error_N": 0.1, "error": ""})
    rows.append({**rows[-1], "key": "p10_retuned", "patient": "p10", "error": "no rest state"})
    table, comp = summarise_rows(rows, SweepConfig(bootstrap_samples=200))
    by = {(r["controller"], r["scenario"]): r for r in table}
    d, r = by["default", "all"], by["retuned", "all"]
    assert (d["fall_count"], d["n_runs"], d["n_errors"]) == (3, 10, 0)
    assert (r["fall_count"], r["n_runs"], r["n_errors"]) == (1, 11, 1)
    assert d["fall_rate"] == 0.3 and (d["fall_rate_ci_low"], d["fall_rate_ci_high"]) == \
        wilson_interval(3, 10)
    assert d["time_outside_band_s_mean"] == pytest.approx(0.06, abs=1e-15)
    assert comp["default_only_bad"] == 2 and comp["both_bad"] == 1 and comp["pairs"] == 10
    assert comp["default_bad_patients"] == ["p0", "p1", "p2"]


def test_rest_state_on_the_shared_plant_is_the_rest_state_of_a_plant_built_for_the_tissue():
    """Each worker builds the plant once and solves every patient's rest state with the
    tissue's E, eta as parameter values (PlantCase.build, closed_loop.plant_rest_state); a
    plant built from scratch with the patient's chain must give the same state. Stiff and
    soft, slow and fast tissues, thin and thick walls."""
    from dataclasses import replace

    from lapcam.models.magnet import build_magnet
    from lapcam.models.parameters import VoigtChain
    from lapcam.models.plant import PlantParams, build_plant, default_plant_tissue
    from lapcam.models.plant_statics import PlantCase
    from lapcam.models.tissue import build_tissue
    from lapcam.pipeline.scenarios.closed_loop import plant_rest_state
    chain = default_plant_tissue().chain
    for s_E, s_eta, D0, H0 in [(2.1, 0.5, 0.004, 0.040), (0.5, 3.0, 0.020, 0.020)]:
        E = tuple(s_E * k for k in chain.stiffness_N_per_m)
        eta = tuple(s_eta * c for c in chain.viscosity_Ns_per_m)
        params = PlantParams(tissue=replace(default_plant_tissue(), chain=VoigtChain(E, eta)))
        own = PlantCase(params, build_plant(params), build_tissue(params.tissue),
                        build_magnet(params.magnet))
        assert own.plant.x is not PlantCase.build(VoigtChain(E, eta)).plant.x  # a new build
        ref = own.rest(D0, H0)
        x = plant_rest_state(E, eta, D0, H0)
        assert ref is not None and x is not None
        # the same equations and the same Newton/brentq sequence: equal up to rounding
        # (measured bit-identical); 1e-12 relative to the largest state allows for a
        # different summation order only
        # (if p were ignored, x would be the default tissue's rest state, which is not ref's)
        np.testing.assert_allclose(x, ref[0], rtol=0, atol=1e-12 * np.max(np.abs(ref[0])))
