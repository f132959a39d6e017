"""Virtual patients: scaling of the true tissue, patient files, cohort statistics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lapcam.models.errors import DataError, ParameterError
from lapcam.pipeline.estimation.patients import (
    CohortConfig,
    Patient,
    load_patient,
    load_patients,
    sample_cohort,
    save_patient,
)

ROOT = Path(__file__).resolve().parents[2]
PATIENTS = ROOT / "experiments" / "patients"
TABLE1 = ROOT / "models" / "table1_creep_parameters.csv"


def _table1_row(load_N):
    """Table I read straight from the CSV (kN/m, eta in kN.s/m), independent of table1()."""
    frame = pd.read_csv(TABLE1, comment="#")
    row = frame[frame["load_N"] == load_N].iloc[0]
    E = np.array([row[f"E{i}_kN_per_m"] for i in range(1, 5)]) * 1e3
    eta = np.array([row[f"eta{i}"] for i in range(1, 5)]) * 1e3
    return E, eta


def test_chain_scales_stiffness_and_time_of_the_template():
    p = Patient("x", template_load_N=3.0, stiffness_scale=1.7, time_scale=0.6,
                element_stiffness_scales=(1.0, 2.0, 1.0, 0.5))
    E0, eta0 = _table1_row(3.0)
    c = p.chain()
    np.testing.assert_allclose(c.stiffness_N_per_m, E0 * 1.7 * np.array([1, 2, 1, 0.5]),
                               rtol=1e-12)  # exact arithmetic
    np.testing.assert_allclose(c.retardation_time_s, eta0 / E0 * 0.6, rtol=1e-12)
    # eta_i = E_i tau_i: the dashpots scale with both factors
    np.testing.assert_allclose(c.viscosity_Ns_per_m,
                               eta0 * 1.7 * 0.6 * np.array([1, 2, 1, 0.5]), rtol=1e-12)
    # Eq. 1: the static compliance is the template's divided by the stiffness scale
    p1 = Patient("y", template_load_N=3.0, stiffness_scale=1.7)
    assert p1.chain().static_compliance_m_per_N == pytest.approx(
        np.sum(1 / E0) / 1.7, rel=1e-12)


def test_plant_start_values_are_plant_fmu_parameters():
    fmpy = pytest.importorskip("fmpy")
    fmu = ROOT / "fmus" / "Plant.fmu"
    if not fmu.exists():
        pytest.skip("fmus/Plant.fmu not built (make fmus)")
    names = {v.name for v in fmpy.read_model_description(str(fmu)).modelVariables}
    values = Patient("x", stiffness_scale=2.0).plant_start_values()
    assert set(values) == {f"tissue.E{i}" for i in range(1, 5)} | \
        {f"tissue.eta{i}" for i in range(1, 5)}
    assert set(values) <= names
    E0, _ = _table1_row(2.0)
    assert values["tissue.E4"] == pytest.approx(2.0 * E0[3], rel=1e-12)


def test_bundled_patient_files_load():
    patients = {p.name: p for p in load_patients(PATIENTS)}
    assert {"nominal", "stiff", "soft", "slow", "thin", "thick"} <= set(patients)
    assert patients["stiff"].stiffness_scale == 2.0
    assert patients["slow"].time_scale == 2.0
    assert patients["thick"].wall_thickness_m == pytest.approx(0.046)
    assert patients["thin"].wall_thickness_m == pytest.approx(0.018)


def test_save_and_load_round_trip(tmp_path):
    p = sample_cohort(1, 5)[0]
    save_patient(p, tmp_path / "p.yaml")
    assert load_patient(tmp_path / "p.yaml") == p
    assert not list(tmp_path.glob("*.tmp*"))      # atomic: no temporary file left


@pytest.mark.parametrize("text, key, expect", [
    ("name: a\nstifness_scale: 2\n", "stifness_scale", "typo for 'stiffness_scale'"),
    ("name: a\nstiffness_scale: -1\n", "stiffness_scale", "must be > 0"),
    ("name: a\nstiffness_scale: soft\n", "stiffness_scale", "must be a number"),
    ("name: a\nelement_stiffness_scales: [1, 2]\n", "element_stiffness_scales", "4 numbers"),
    ("name: a\nwall_thickness_m: 26\n", "wall_thickness_m", "18-46 mm"),
    ("name: a\nforce_noise_N: -0.1\n", "force_noise_N", ">= 0"),
    ("name: a\ntime_scale: .nan\n", "time_scale", "finite"),
    ("name: a\nforce_gain_error: 3\n", "force_gain_error", "fraction"),
])
def test_bad_patient_file_names_file_and_key(tmp_path, text, key, expect):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(DataError) as info:
        load_patient(path)
    msg = str(info.value)
    assert str(path) in msg and f"'{key}'" in msg and expect in msg


@pytest.mark.parametrize("text, expect", [("", "empty"), ("- 1\n- 2\n", "mapping"),
                                          ("name: [unclosed\n", "not valid YAML")])
def test_malformed_patient_files(tmp_path, text, expect):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=expect):
        load_patient(path)
    with pytest.raises(DataError, match="not found"):
        load_patient(tmp_path / "missing.yaml")


def test_cohort_statistics_match_the_spec():
    n = 4000
    cohort = sample_cohort(n, 11)
    k = np.array([p.stiffness_scale for p in cohort])
    t = np.array([p.time_scale for p in cohort])
    w = np.array([p.wall_thickness_m for p in cohort])
    for scale in (k, t):
        # median 1: the sample median of 4000 log-normal draws has sd ~ 1.25 sigma/sqrt(n) = 0.7 %
        assert np.median(scale) == pytest.approx(1.0, abs=0.025)
        # "spread about a factor 2": 95 % within [1/2, 2]; binomial sd sqrt(.95 .05 / n) = 0.34 %
        assert np.mean((scale > 0.5) & (scale < 2.0)) == pytest.approx(0.95, abs=0.015)
    # stiffness and time scale are drawn independently
    assert abs(np.corrcoef(np.log(k), np.log(t))[0, 1]) < 0.06   # 4 sd of r for n = 4000
    assert w.min() >= 0.018 and w.max() <= 0.046
    # mean 26 mm: Beta(2,5) on 28 mm has sd 4.8 mm, so the mean of 4000 has sd 0.08 mm
    assert w.mean() == pytest.approx(0.026, abs=0.0003)
    # the tail of thick walls (D < 0 needed at 2 N): Beta(2,5) has P(X > x) = (1-x)^5 (1+5x),
    # 2.45 % above 36 mm; binomial sd for n = 4000 is 0.24 %, so 4 sd is 1 %
    x = (0.036 - 0.018) / 0.028
    assert np.mean(w > 0.036) == pytest.approx((1 - x) ** 5 * (1 + 5 * x), abs=0.01)
    g = np.array([p.force_gain_error for p in cohort])
    assert g.min() >= -0.03 and g.max() <= 0.03
    assert len({p.seed for p in cohort}) == n and len({p.name for p in cohort}) == n


def test_cohort_is_reproducible_and_seeded():
    assert sample_cohort(5, 3) == sample_cohort(5, 3)
    assert sample_cohort(5, 3) != sample_cohort(5, 4)
    with pytest.raises(ParameterError):
        sample_cohort(0, 1)
    with pytest.raises(ParameterError):
        CohortConfig(wall_mean_m=0.05)
    a, b = CohortConfig().wall_beta_ab
    assert (a, b) == pytest.approx((2.0, 5.0))
    assert CohortConfig.sigma_ln(2.0) == pytest.approx(math.log(2) / 1.96, rel=1e-3)
