"""The interaction experiments (pipeline/interaction.py): steady values against the independent
steady-state solver, the master against native integration, experiment files, the stage.

Runtime: the physics runs integrate the rig + a one-slice tissue natively (linear motion has
all pan slices identical, so one slice is the four-slice FMU's bed to 1e-6: test_tissue), a
subset of the shipped runs with their shipped motion phases; one run goes through the master
on the FMUs.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
from lapcam.fmus.export import export_fmu
from lapcam.models.errors import DataError
from lapcam.models.rig import build_rig
from lapcam.pipeline.cli import main
from lapcam.pipeline.scenarios.interaction import (
    SUMMARY_COLUMNS,
    InteractionConfig,
    Run,
    check_rows,
    load_experiment,
    native_model,
    run_master,
    run_native,
    simulate_all,
    summary_row,
)

ROOT = Path(__file__).resolve().parents[2]
EXPERIMENTS = ROOT / "experiments" / "interaction"


def shipped(file, **match):
    """The run of a shipped experiment file whose fields equal ``match``."""
    runs = [r for r in load_experiment(EXPERIMENTS / file)
            if all(getattr(r, k) == pytest.approx(v) for k, v in match.items())]
    assert len(runs) == 1, (file, match)
    return runs[0]


CASES = [  # (file, run): the extremes of Fig. 4(a) and 4(b), both readings of Table I's eta
    ("linear_speed.yaml", {"speed_m_per_s": 0.010}),
    ("linear_speed.yaml", {"speed_m_per_s": 0.100}),
    ("normal_force.yaml", {"normal_force_N": 1.0}),
    ("linear_speed_tau_s.yaml", {"speed_m_per_s": 0.100}),
    ("normal_force_tau_s.yaml", {"normal_force_N": 2.0}),
    # the smallest contact of all (0.08 mm deep): what the Tissue FMU's stretched grid is for
    ("normal_force_tau_s.yaml", {"normal_force_N": 1.0}),
]


@pytest.mark.parametrize("file,match", CASES, ids=[f"{f[:-5]}-{list(m.values())[0]:g}"
                                                   for f, m in CASES])
def test_steady_values_within_5_percent_of_the_steady_solver(file, match):
    """End of the shipped motion phase: depth and pressure drag within 5 % of the
    steady solver at (F_n, v) (models/tissue_steady: delta_for_normal_force, steady_contact),
    and the motion phase long enough: no drift left."""
    run = shipped(file, **match)
    series = run_native(run)
    row = summary_row(run, series)
    checks = {c["quantity"]: c for c in check_rows(run, row, series)}
    for quantity in ("depth_m", "pressure_drag_N", "horizontal_force_N"):
        c = checks[quantity]
        print(f"{run.experiment}/{run.label} {quantity}: {c['simulated']:.6g} vs "
              f"{c['reference']:.6g} ({c['relative_deviation']:+.2%})")
        assert abs(c["relative_deviation"]) < 0.05                     # the requirement
        # steady: over the last 10 % of the motion phase the value moved by < 1e-4 relative
        # (a tenth of the grid's own error); the contact transit argument of the files' comments
        assert abs(c["relative_drift_last_10pct"]) < 1e-4
    # the rig carries the dead weight and slides at the commanded speed
    assert series["tissue.F_n"][-1] == pytest.approx(run.normal_force_N, rel=1e-6)
    assert series["rig.v"][-1] == run.speed_m_per_s
    # before the motion (indentation only) there is no horizontal force (symmetric contact)
    i = np.searchsorted(series["time_s"], run.indentation_s) - 1
    assert abs(series["tissue.F_x"][i]) < 1e-9


def test_pan_torque_within_5_percent_of_the_steady_slices():
    """Pan at pi rad/s under 2 N on a two-slice bed (slices at +-L/4 slide at +-omega L/4): the
    torque and depth against the steady solver's slices (one depth for the rigid capsule, its
    F_n shared by the slices), within 5 %. Two slices and the plant's uniform 40-cell grid (F_p
    within 0.9 % of the steady solver, models/plant.py) keep the runtime low; the reference uses
    the same slice positions."""
    run = shipped("pan.yaml", omega_rad_per_s=math.pi)
    model = native_model(run, n_slices=2, n_cells=40, grid_stretch=0.0)
    series = run_native(run, model=model)
    row = summary_row(run, series)
    params = model.metadata["tissue"]["params"]
    checks = {c["quantity"]: c for c in check_rows(run, row, series, params)}
    for quantity in ("depth_m", "torque_Nm"):
        c = checks[quantity]
        print(f"pan {quantity}: {c['simulated']:.6g} vs {c['reference']:.6g} "
              f"({c['relative_deviation']:+.2%})")
        assert abs(c["relative_deviation"]) < 0.05                     # the requirement
        assert abs(c["relative_drift_last_10pct"]) < 1e-4              # steady (as above)
    assert row["torque_Nm"] > 0                    # against the rotation
    assert abs(row["horizontal_force_N"]) < 1e-6 * row["torque_Nm"] / 0.02  # slices cancel


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory, tissue_fmu):
    """Rig.fmu exported here (no pipeline stage keeps one: the interaction stage exports it
    itself, 2 states); Tissue.fmu the pipeline's (tests/conftest.py ``tissue_fmu``)."""
    tissue = tissue_fmu
    out = tmp_path_factory.mktemp("rig_fmus")
    export_fmu(build_rig(), out)
    (out / "Tissue.fmu").symlink_to(tissue)
    return out


def test_master_on_the_fmus_equals_native_integration(fmu_dir):
    """Rig + Tissue FMUs through the co-simulation master == the composed model integrated
    natively, over the whole run (indentation step and motion), and both steady."""
    # 0.3 s of indentation (the fast part of the creep and the step onto the tissue) and
    # 0.5 s of motion at 100 mm/s (50 mm: over three transits of the 2 N contact, 2a = 9 mm)
    run = Run("check", "linear", 2.0, 0.1, 0.0, 0.3, 0.5, 0.01,
                 shipped("normal_force.yaml", normal_force_N=2.0).chain, "kNs_per_m")
    master = run_master(run, fmu_dir, rtol=1e-7)
    native = run_native(run)
    np.testing.assert_allclose(master["time_s"], native["time_s"], atol=1e-12)
    for name in ("rig.delta", "tissue.F_n", "tissue.F_p", "tissue.F_x"):
        scale = np.max(np.abs(native[name]))
        diff = np.max(np.abs(master[name] - native[name]))
        # the master's requirement: the same trajectories within 1e-4 relative. The
        # master runs at rtol 1e-7: F_n at t = 0.01 s (the indentation transient, where the
        # penalty layer turns state errors into force errors ~1000x larger) is off by 1.0-1.3e-5
        # of its peak at 1e-7, but by 2.2e-5 to 1.2e-4 at 1e-6 depending on rounding-level
        # differences of the step sequence (measured with the Python and the compiled step,
        # tolerance factors 0.29-0.31): 1e-6 sits at the requirement's edge
        assert diff <= 1e-4 * scale, f"{name}: {diff:.3g} against {scale:.3g}"
    row = summary_row(run, master)
    checks = {c["quantity"]: c for c in check_rows(run, row, master)}
    assert abs(checks["depth_m"]["relative_deviation"]) < 0.05          #
    assert abs(checks["pressure_drag_N"]["relative_deviation"]) < 0.05  #


# ---- experiment files ------------------------------------------------------------------------

def test_shipped_files_cover_the_papers_runs():
    runs = {f.stem: load_experiment(f) for f in sorted(EXPERIMENTS.glob("*.yaml"))}
    assert [r.speed_m_per_s for r in runs["linear_speed"]] == [0.01, 0.02, 0.05, 0.1]
    assert {r.normal_force_N for r in runs["linear_speed"]} == {5.0}
    assert [r.normal_force_N for r in runs["normal_force"]] == [1, 2, 3, 4, 5]
    assert {r.speed_m_per_s for r in runs["normal_force"]} == {0.05}
    assert [r.omega_rad_per_s for r in runs["pan"]] == pytest.approx(
        [math.pi / 6, math.pi / 4, math.pi / 2, math.pi], rel=1e-15)
    assert [r.normal_force_N for r in runs["creep"]] == [0.5, 1, 2, 3, 4, 5, 6]
    for name in ("linear_speed", "normal_force"):
        a, b = runs[name], runs[name + "_tau_s"]
        assert [(r.normal_force_N, r.speed_m_per_s, r.motion_s) for r in a] == \
            [(r.normal_force_N, r.speed_m_per_s, r.motion_s) for r in b]
        assert {r.eta_reading for r in b} == {"tau_s"}
    # each run's tissue is the Table I row of its own normal force (5 N row at 5 N)
    five = runs["linear_speed"][0].chain         # elements sorted by tau; Table I in kN/m
    assert sorted(five.stiffness_N_per_m) == pytest.approx([2598.4, 3607.3, 8046.2, 9861.9])
    assert runs["pan"][0].indentation_s == 1.0 and runs["creep"][0].indentation_s == 0.0


def write(tmp_path, text, name="exp.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


GOOD = """experiment: t
motion: linear
indentation_s: 1.0
runs:
  - {normal_force_N: 2.0, speed_m_per_s: 0.05, motion_s: 1.0}
"""


@pytest.mark.parametrize("old,new,message", [
    ("motion: linear", "motion: slide", "motion must be one of"),
    ("motion: linear", "motion: linear\nspeed: 3", "unknown key"),
    ("normal_force_N: 2.0, ", "", r"runs\[1\].normal_force_N is missing"),
    ("normal_force_N: 2.0", "normal_force_N: -1", r"runs\[1\].normal_force_N must be > 0"),
    ("motion_s: 1.0", "motion_s: 1.0, omega: 2", r"runs\[1\]. unknown key"),
    ("speed_m_per_s: 0.05", "speed_m_per_s: 2.0", "input ranges"),
    ("indentation_s: 1.0", "indentation_s: 0", "indentation_s must be > 0"),
    ("experiment: t", "experiment: t\neta_reading: seconds", "eta_reading must be one of"),
])
def test_bad_experiment_files_name_file_and_key(tmp_path, old, new, message):
    assert old in GOOD
    path = write(tmp_path, GOOD.replace(old, new))
    with pytest.raises(DataError, match=message) as info:
        load_experiment(path)
    assert str(path) in str(info.value)


def test_a_run_outside_the_tables_loads_takes_the_nearest_row(tmp_path, caplog):
    """A run at 9 N on Table I (0.5-6 N): the 6 N row's chain (models.parameters.
    EXTRAPOLATION_RULE), flagged on the run, and one WARNING naming the file and the force."""
    from lapcam.models.parameters import table1
    path = write(tmp_path, GOOD.replace("normal_force_N: 2.0", "normal_force_N: 9.0"))
    with caplog.at_level("WARNING"):
        runs = load_experiment(path)
    far = [r for r in runs if r.normal_force_N == 9.0]
    assert len(far) == 1 and far[0].tissue_extrapolated and far[0].tissue_from_load_N == 6.0
    assert far[0].chain == table1()[6.0]
    assert all(not r.tissue_extrapolated for r in runs if r is not far[0])
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and str(path) in warned[0] and "9 N" in warned[0]


def test_stage_writes_summary_timeseries_and_figures(tmp_path):
    """`lapcam interaction --backend native` on a small experiment: the files and their layout."""
    exp = write(tmp_path, """experiment: small
motion: linear
indentation_s: 0.5
output_interval_s: 0.02
runs:
  - {normal_force_N: 1.0, speed_m_per_s: 0.1, motion_s: 0.6}
""")
    creep = write(tmp_path, """experiment: small_creep
motion: creep
indentation_s: 0.0
output_interval_s: 0.1
runs:
  - {normal_force_N: 1.0, motion_s: 0.5}
""", "creep.yaml")
    out = tmp_path / "out"
    assert main(["interaction", "--out", str(out), "--backend", "native",
                 "--experiments", str(exp), str(creep)]) == 0
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == SUMMARY_COLUMNS
    assert [r["experiment"] for r in rows] == ["small", "small_creep"]
    assert float(rows[0]["speed_m_per_s"]) == 0.1 and float(rows[1]["speed_m_per_s"]) == 0.0
    with h5py.File(out / "timeseries.h5") as h5:
        g = h5["small"]["F1N_v100mm_per_s"]
        assert list(g)[0] == "time_s" and g["time_s"].attrs["unit"] == "s"
        assert g["tissue.F_x"].attrs["unit"] == "N" and g["rig.delta"].attrs["unit"] == "m"
        assert g["time_s"][-1] == pytest.approx(1.1)
        assert float(rows[0]["horizontal_force_N"]) == pytest.approx(g["tissue.F_x"][-1])
    for name in ("small.png", "small_creep.png", "steady_check.csv"):
        assert (out / name).stat().st_size > 0
    assert not list(out.glob("*.tmp*"))        # written atomically (pipeline.files.atomic_write)


def test_stage_reports_a_bad_file_as_one_line(tmp_path, capsys):
    path = write(tmp_path, GOOD.replace("motion: linear", "motion: slide"))
    assert main(["interaction", "--out", str(tmp_path / "o"), "--backend", "native",
                 "--experiments", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "motion must be one of" in err[0] and str(path) in err[0]


def test_worker_pool_gives_the_serial_results_in_run_order(tmp_path):
    """simulate_all on 2 processes == in-process, run for run (the pool sorts the runs by
    length; the results must come back in the file's order), bit for bit."""
    exp = write(tmp_path, """experiment: pool
motion: linear
indentation_s: 0.2
output_interval_s: 0.02
runs:
  - {normal_force_N: 1.0, speed_m_per_s: 0.1, motion_s: 0.2}
  - {normal_force_N: 2.0, speed_m_per_s: 0.1, motion_s: 0.4}
""")
    runs = load_experiment(exp)
    serial = simulate_all(runs, "native", None, 1e-6, 1e-8, workers=1, progress=False)
    pooled = simulate_all(runs, "native", None, 1e-6, 1e-8, workers=2, progress=False)
    assert [s["time_s"][-1] for s in pooled] == pytest.approx([0.4, 0.6])  # the file's order
    for a, b in zip(serial, pooled):
        assert set(a) == set(b)
        for name in a:
            np.testing.assert_array_equal(a[name], b[name])


def test_params_section_is_checked(tmp_path):
    from lapcam.models.errors import ParameterError
    from lapcam.pipeline.config import load_section
    path = tmp_path / "params.yaml"
    path.write_text("interaction:\n  workers: 0\n")
    with pytest.raises(ParameterError, match="interaction.workers"):
        load_section(path, "interaction", InteractionConfig)
    path.write_text("interaction:\n  worker: 2\n")
    with pytest.raises(ParameterError, match="unknown key"):
        load_section(path, "interaction", InteractionConfig)
    assert load_section(ROOT / "params.yaml", "interaction", InteractionConfig).workers >= 1
