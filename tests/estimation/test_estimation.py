"""Tissue estimation at insertion and retuning on the Winkler bed (``tissue_model: bed``): the
truth is the plant simulation (models/plant.py), never the estimator's own creep model. The
layer estimator against the FE truth: test_fe_truth.py."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from lapcam.models.base import simulate
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import SPECIMEN_AREA_M2, table1
from lapcam.models.specimen import build_creep_specimen
from lapcam.models.tissue import TissueParams
from lapcam.models.tissue_steady import static_normal_force_N
from lapcam.pipeline.cli import main
from lapcam.pipeline.config import load_section
from lapcam.pipeline.estimation.config import EstimationConfig
from lapcam.pipeline.estimation.estimator import (
    N_MAP,
    estimate_from_window,
    scaled_chain,
    window_model,
)
from lapcam.pipeline.estimation.insertion import (
    indentation_from_arc_m,
    measure_window,
    plant_case,
    segment_area_from_arc_m2,
)
from lapcam.pipeline.estimation.patients import Patient
from lapcam.pipeline.estimation.retune import truth_checks

CONFIG = EstimationConfig(tissue_model="bed")
NOISE_FREE = dict(force_noise_N=0.0, contact_length_noise_m=0.0, force_gain_error=0.0,
                  force_hysteresis_N=0.0, hall_noise_m=0.0)
#: The default controller of `lapcam design` (results/controller/controller.json, PI gains and
#: schedule reference as designed for Table I), as a fixture independent of the results folder.
DEFAULT_CONTROLLER = {
    "controller": {"type": "PI", "kp_m_per_N": 0.002421515100899295,
                   "ki_m_per_Ns": 0.0452554379811705, "kd_m_s_per_N": 0.0,
                   "derivative_filter_s": 0.02, "sample_time_s": 0.01,
                   "computation_delay_samples": 1,
                   "gain_schedule": {"kind": "magnet_stiffness", "h_ref_m": 0.05098581810563971}},
    "set_point_N": 2.0,
    "limits": {"F_min_N": 0.5, "F_max_N": 5.0, "D_min_m": 0.0, "D_max_m": 0.06,
               "arm_rate_limit_m_per_s": 0.03}}


def test_contact_geometry_against_the_static_closed_form():
    """arc -> A_seg, delta against tissue_steady's closed form F = L A_seg / sum(1/k_i)."""
    tp = TissueParams()
    r, L = tp.radius_m, tp.length_m
    for delta in (0.2e-3, 1.0e-3, 2.5e-3):
        a = math.sqrt(r * r - (r - delta) ** 2)
        arc = 2 * r * math.asin(a / r)                   # r (theta_F + theta_B), theta_F = theta_B
        assert indentation_from_arc_m(arc, r) == pytest.approx(delta, rel=1e-12)
        k = np.array(tp.k_Pa_per_m)
        F = L * segment_area_from_arc_m2(arc, r) / np.sum(1 / k)
        assert F == pytest.approx(static_normal_force_N(tp, delta), rel=1e-12)


def test_window_model_is_the_specimen_creep_under_the_held_force():
    """The estimator's exact-exponential stepping against CVODES on the creep specimen model
    (models/specimen.py) driven by the same zero-order-held force, mapped through the geometry."""
    model = window_model(CONFIG)
    n, dt = model.n, model.dt
    t = np.arange(n) * dt
    F = 1.8 + 0.2 * (1 - np.exp(-t / 0.3)) + 0.01 * np.sin(7 * t)     # any force history
    theta = np.array([math.log(1.3), math.log(0.7)])
    zeros = np.zeros(N_MAP)
    arc, d_eq = (np.array(v).ravel() for v in model.arc(theta, F[1:].reshape(1, -1), zeros,
                                                        zeros))
    chain = scaled_chain(table1()[2.0], 1.3, 0.7)
    spec = build_creep_specimen(chain)
    # the interval [t_k, t_k+1) holds F_{k+1}: simulate's ZOH holds u(t_k), so shift by one
    out = simulate(spec, t, lambda tk: [F[min(int(round(tk / dt)) + 1, n - 1)]],
                   rtol=1e-10, atol=1e-12)  # states in mm
    np.testing.assert_allclose(d_eq, out["specimen.d"], rtol=1e-7, atol=1e-12)  # CVODES at rtol 1e-10
    A = d_eq * SPECIMEN_AREA_M2 / model.length_m
    np.testing.assert_allclose(segment_area_from_arc_m2(arc, model.radius_m), A,
                               rtol=1e-10, atol=1e-16)     # the Newton inverse of A_seg(phi)


def test_one_slice_window_plant_equals_the_two_slice_plant():
    """With the stator coaxial both pan slices carry the same states: merging them is exact."""
    chain = Patient("x", stiffness_scale=0.8, time_scale=1.5).chain()
    t = np.linspace(0.0, 0.1, 11)
    runs = []
    for slices in (1, 2):
        case = plant_case(chain, slices, "bed")
        pl = case.plant
        u = case.inputs(0.012, 0.024)
        runs.append(simulate(pl, t, lambda _t: u, x0=np.zeros(pl.x.numel()), rtol=1e-8,
                             atol=1e-10))
    for name in ("plant.F_c", "plant.contact_length", "plant.delta", "plant.h"):
        # integration tolerance 1e-8 on states of order 1 (mm): two solves agree to ~1e-6
        np.testing.assert_allclose(runs[0][name], runs[1][name], rtol=1e-5, atol=1e-9)


@pytest.fixture(scope="module")
def noise_free():
    p = Patient("nf", stiffness_scale=1.6, time_scale=0.6, wall_thickness_m=0.022, **NOISE_FREE)
    return p, estimate_from_window(measure_window(p, CONFIG), CONFIG, p.name)


def test_noise_free_window_recovers_the_factors(noise_free):
    p, r = noise_free
    # The only error left is model error: the plant's contact-length output (edge found on its
    # 0.625 mm grid) reads about 1.3 % long at 1 mm, which the A_seg ~ delta^1.5 geometry turns
    # into a stiffness scale about 5 % low (measured 4.6 % on Table I); 7 % bounds it.
    assert r.stiffness_scale == pytest.approx(p.stiffness_scale, rel=0.07)
    # time scale: the same bias spreads into it; measured 5 % on Table I
    assert r.time_scale == pytest.approx(p.time_scale, rel=0.10)
    assert r.wall_thickness_m == pytest.approx(p.wall_thickness_m, abs=0.1e-3)  # 0.1 mm
    assert r.force_offset_N == pytest.approx(0.0, abs=1e-3)   # exact sensor: no correction
    checks = truth_checks(p.chain(), r.chain, CONFIG)
    assert abs(checks["indentation_error_pct"]) < 10       # the acceptance figures
    assert abs(checks["drag_error_pct"]) < 15
    assert r.window_s <= 3.0


def test_noisy_window_recovers_the_factors(noise_free):
    p0, r0 = noise_free
    p = replace(p0, name="noisy", force_noise_N=0.02, contact_length_noise_m=1e-4,
                force_gain_error=0.03, force_hysteresis_N=0.045 * 8.8, hall_noise_m=0.5e-3,
                seed=4)
    r = estimate_from_window(measure_window(p, CONFIG), CONFIG, p.name)
    checks = truth_checks(p.chain(), r.chain, CONFIG)
    assert abs(checks["indentation_error_pct"]) < 10
    assert abs(checks["drag_error_pct"]) < 15
    # the FlexiForce reads low on loading (half its hysteresis, less the +3 % gain): the Hall
    # calibration finds the correction, 0.198 - 0.03 * 2 N = 0.14 N, within the Hall noise
    assert r.force_offset_N == pytest.approx(0.198 - 0.03 * 2.0, abs=0.02)
    # noise moves the estimate from the noise-free one by a few of its standard deviations
    # at most (the interval covers noise, not the model error of the noise-free test)
    for est, est0, sd in ((r.stiffness_scale, r0.stiffness_scale, r.log_scale_std[0]),
                          (r.time_scale, r0.time_scale, r.log_scale_std[1])):
        assert abs(math.log(est / est0)) < 5 * sd + 0.01    # + Hall-offset error (~0.5 %)
    lo, hi = r.stiffness_scale_ci
    assert lo < r.stiffness_scale < hi
    assert r.compute_s < 0.5


def test_hall_calibration_is_what_makes_a_thick_wall_work():
    """On a thick wall the force is low (D at its lower end), so the FlexiForce's loading lag
    (up to 0.2 N) is a large fraction of it: without the Hall calibration the prediction fails."""
    p = Patient("thick", wall_thickness_m=0.046, force_gain_error=0.0, seed=9)
    w = measure_window(p, CONFIG)
    assert w.D_m == 0.0
    errors = {}
    for mode in ("hall", "none"):
        r = estimate_from_window(w, replace(CONFIG, force_calibration=mode), p.name)
        errors[mode] = truth_checks(p.chain(), r.chain, CONFIG)["indentation_error_pct"]
    assert abs(errors["hall"]) < 10
    assert errors["none"] > 10          # too compliant: the force was under-read


def test_estimate_cli_retuned_passes_where_the_default_fails(tmp_path):
    """A 46 mm wall: the default set point needs D < 0 (unreachable); the retune lowers the set
    point to one the arm can hold, with the margins met on the true plant. The design's judge
    still fails it on settling: after the +10 mm wall step even the lowered set point needs
    D < 0 (the step response with the arm's range cannot settle), and says why."""
    controller = tmp_path / "controller.json"
    controller.write_text(json.dumps(DEFAULT_CONTROLLER))
    patient = tmp_path / "thick.yaml"
    patient.write_text("name: thick\nwall_thickness_m: 0.046\nseed: 6\n")
    out = tmp_path / "out"
    params = tmp_path / "params.yaml"
    # a coarser gain grid than params.yaml's 40 x 40 and the FE truth at reduced size keep the
    # test short (the CLI runs the layer, with the FE as the truth); the design section is
    # left at its defaults (the specs)
    params.write_text("tissue:\n  model: layer\n"
                      "estimation:\n  retune_n_grid: 15\n  fe_truth_cache: false\n"
                      "fe:\n  h_surface_m: 0.0005\n  travel_step_m: 0.0001\n"
                      "  travel_m: 0.006\n  end_distance_m: 0.04\n")
    assert main(["estimation", "--patient", str(patient), "--out", str(out), "--controller",
                 str(controller), "--params", str(params), "--no-progress",
                 "--timings", str(tmp_path / "timings")]) == 0
    text = (out / "summary.csv").read_text()
    frame = pd.read_csv(out / "summary.csv")
    row = frame.iloc[0]
    assert "compute_s" not in frame.columns and "retune_s" not in frame.columns
    timings = json.loads((tmp_path / "timings" / "estimation.json").read_text())
    assert timings["patients"]["thick"]["compute_s"] == timings["compute_s_max"] > 0
    assert timings["compute_s_limit"] == 0.5
    for col in ("indentation_error_pct", "drag_error_pct", "window_s",
                "default_meets_specs", "retuned_meets_specs", "true_stiffness_scale",
                "est_stiffness_scale", "true_wall_thickness_mm", "est_wall_thickness_mm"):
        assert col in frame.columns
    assert ",false," in text and ",true," in text and "True" not in text
    assert not row["default_meets_specs"] and not row["retuned_meets_specs"]
    assert "unreachable" in row["default_fails_because"]
    assert row["retuned_reachable"] and row["retuned_phase_margin_deg"] >= 45.0
    assert row["retuned_fails_because"] == "settling+step_infeasible"
    # the default's failure is the arm's range, not the controller: set points up to the
    # force at D = 0 are reachable, the reason says how much and which magnet would serve
    assert row["verdict"] == "meets_with_limits"
    assert "needs D = -" in row["verdict_reason"] and "A.m^2" in row["verdict_reason"]
    assert pd.isna(row["max_rejectable_step_mm"]) and pd.isna(row["max_set_point_N"])
    assert timings["patients"]["thick"]["envelope_s"] > 0
    assert 0.5 < row["retuned_set_point_N"] < 2.0
    assert abs(row["indentation_error_pct"]) < 10 and abs(row["drag_error_pct"]) < 15
    doc = json.loads((out / "controllers" / "thick.json").read_text())
    assert doc["set_point_N"] == pytest.approx(row["retuned_set_point_N"])
    assert doc["controller"]["kp_m_per_N"] > 0 and "gain_schedule" in doc["controller"]
    assert (out / "estimation.png").stat().st_size > 10_000


def test_configuration_errors(tmp_path):
    with pytest.raises(ParameterError, match="force_calibration"):
        EstimationConfig(force_calibration="magic")
    with pytest.raises(ParameterError, match="window"):
        EstimationConfig(window_s=0.1)
    with pytest.raises(ParameterError, match="cohort"):
        EstimationConfig(cohort={"wall_mean": 0.03})
    params = tmp_path / "params.yaml"
    params.write_text("estimation:\n  windows_s: 2.0\n")
    with pytest.raises(ParameterError, match="windows_s"):
        load_section(params, "estimation", EstimationConfig)


def test_report_section_names_the_patients_the_default_fails_on(tmp_path):
    """The tuning report must show on which patients the default controller fails."""
    from lapcam.pipeline.estimation.results import report_section
    folder = tmp_path / "estimation"
    folder.mkdir()
    (folder / "summary.csv").write_text(
        "patient,true_wall_thickness_mm,indentation_error_pct,drag_error_pct,window_s,compute_s,"
        "default_meets_specs,retuned_meets_specs,default_fails_because,retune_note\n"
        "p_thin,20.0,1.0,-2.0,3.0,0.02,true,true,,\n"
        "p_thick,44.0,-3.5,8.0,3.0,0.03,false,true,unreachable,set point lowered to 0.6 N\n")
    page = report_section(folder)
    assert "on 1 of 2" in page and "the retuned one on 2 of 2" in page
    failing = page[page.index("default controller misses a spec"):]
    assert "p_thick" in failing and "unreachable" in failing and "p_thin" not in failing
    assert "worst |error| 3.50 %" in page and "worst 8.00 %" in page
    assert "results/timings/estimation.json" in page
    # the section is a function of the results only: a timing file beside them changes nothing
    (tmp_path / "timings").mkdir()
    (tmp_path / "timings" / "estimation.json").write_text('{"compute_s_max": 0.031}')
    assert report_section(folder) == page
