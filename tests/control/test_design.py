"""Controller design: linearisation against the nonlinear plant, margins recomputed
independently, the PID's z-domain model against the law it stands for, spec violations."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest
import scipy.linalg as sl
from lapcam.models.errors import FitError, ParameterError
from lapcam.models.magnet_statics import MagnetModel
from lapcam.models.parameters import table1
from lapcam.models.plant_statics import PlantCase
from lapcam.pipeline.config import load_section
from lapcam.pipeline.control.design import design_gains
from lapcam.pipeline.control.design_config import DesignConfig
from lapcam.pipeline.control.law import PidGains, PidLaw
from lapcam.pipeline.control.linearisation import balanced_truncation
from lapcam.pipeline.control.loop import (
    actuator_and_sensor,
    build_loop,
    evaluate,
    margins_from_response,
    settling_time_s,
)
from lapcam.pipeline.control.operating_points import (
    dc_gain_check,
    find_operating_point,
    step_check,
    step_feasibility,
)

CONFIG = DesignConfig()


@pytest.fixture(scope="module")
def default_point():
    case = PlantCase.build()
    return find_operating_point("default", case, 2.0, CONFIG.default_wall_m, CONFIG.set_point_N,
                                CONFIG.D_min_m, CONFIG.D_max_m)


@pytest.fixture(scope="module")
def default_loop(default_point):
    return build_loop(default_point, CONFIG, MagnetModel(), default_point.h_m)


def test_operating_point_has_the_wanted_force_and_the_rest_geometry(default_point):
    op = default_point
    # the secant stops within 1e-7 N of the target
    assert op.F_c_N == pytest.approx(CONFIG.set_point_N, abs=1e-6)
    # h = H + D + e_s + e_r - delta (docs/models.md 2.4), e_s = 10 mm, e_r = 6 mm
    assert op.h_m == pytest.approx(op.wall_m + op.D_m + 0.016 - op.delta_m, abs=1e-12)
    # at rest the pull carries weight and contact force: coaxial dipole closed form
    pull = 3 * 4e-7 * math.pi * 18.7 * 1.5 / (2 * math.pi * op.h_m ** 4)
    assert pull - 0.050 * 9.81 == pytest.approx(op.F_c_N, rel=1e-6)  # Newton residual 1e-6


def test_dc_gain_matches_finite_difference_of_rest_state(default_point):
    check = dc_gain_check(default_point)
    # central difference over +-0.05 mm: truncation ~ (5*6/6) (dD/h)^2 ~ 5e-6 relative,
    # rest-state solves converge to 1e-10 N / 1e-4 mm -> 2e-6 relative; 1e-4 leaves room.
    assert check["relative_difference"] < 1e-4
    # and it is the magnet's negative stiffness softened by the tissue: |dF/dD| > k_m
    k_m = MagnetModel().stiffness_N_per_m(default_point.h_m)
    assert -check["linear_N_per_m"] > k_m


def test_small_step_response_matches_the_nonlinear_plant(default_point, default_loop):
    up = step_check(default_point, default_loop.plant, 1e-4, 0.5, 51)
    down = step_check(default_point, default_loop.plant, -1e-4, 0.5, 51)
    odd = 0.5 * (up["nonlinear_dF_N"] - down["nonlinear_dF_N"])   # even (quadratic) part cancels
    amp = np.max(np.abs(up["linear_dF_N"]))
    assert amp > 0.01          # 0.1 mm at ~200 N/m: ~0.02 N, far above solver noise
    # the cubic term of F ~ h^-4 is ~5 (dh/h)^2 = 2e-5 of the step; CVODES at rtol 1e-8
    assert np.max(np.abs(odd - up["linear_dF_N"])) < 1e-4 * amp


def test_reduced_model_keeps_the_frequency_response(default_loop):
    # balanced truncation drops Hankel values < 1e-9 of the largest: error bound 2 sum(sigma)
    assert default_loop.reduction_error_rel < 1e-6
    assert default_loop.plant.nstates < 20


def test_margins_function_against_closed_form():
    # L(s) = k e^{-s tau} / s: crossover at w = k, PM = 90 deg - k tau; phase -180 deg at
    # w = pi / (2 tau), where |L| = 2 k tau / pi: GM = -20 log10(2 k tau / pi)
    k, tau = 3.0, 0.05
    w = np.logspace(-2, 3, 200001)
    L = k * np.exp(-1j * w * tau) / (1j * w)
    m = margins_from_response(w, L)
    # grid spacing 5.8e-5 relative in w: interpolation errors far below 1e-3
    assert m["crossover_rad_per_s"] == pytest.approx(k, rel=1e-4)
    assert m["phase_margin_deg"] == pytest.approx(90 - math.degrees(k * tau), abs=1e-3)
    assert m["gain_margin_db"] == pytest.approx(-20 * math.log10(2 * k * tau / math.pi),
                                                abs=1e-3)


def _full_order_sampled_plant(op):
    """ZOH sampling of arm -> full plant (390 states) -> sensor lag, by its own matrix
    exponential (not python-control's c2d, not the reduced model)."""
    lin = op.lin
    iD, iF = lin.input_names.index("plant.D"), lin.output_names.index("plant.F_c")
    wn, zeta, tau = (CONFIG.arm_natural_frequency_rad_per_s, CONFIG.arm_damping,
                     CONFIG.force_sensor_lag_s)
    n = lin.A.shape[0]
    # states: arm (D, Ddot), plant, sensor lag
    A = np.zeros((n + 3, n + 3))
    A[0, 1] = 1.0
    A[1, 0], A[1, 1] = -wn ** 2, -2 * zeta * wn
    A[2:2 + n, 2:2 + n] = lin.A
    A[2:2 + n, 0] = lin.B[:, iD]
    A[-1, 2:2 + n] = lin.C[iF] / tau
    A[-1, 0] += lin.D[iF, iD] / tau
    A[-1, -1] = -1.0 / tau
    B = np.zeros((n + 3, 1))
    B[1, 0] = wn ** 2
    Ts = CONFIG.sample_time_s
    M = sl.expm(np.block([[A, B], [np.zeros((1, n + 4))]]) * Ts)
    Ad, Bd = M[:n + 3, :n + 3], M[:n + 3, n + 3:]
    Cd = np.zeros((1, n + 3))
    Cd[0, -1] = 1.0
    return Ad, Bd, Cd


def _full_order_loop_response(sampled, gains, schedule, omega):
    """Loop frequency response from the FULL-order linearisation (390 states), sampled with its
    own matrix exponential, evaluated by dense solves: independent of the reduced model,
    python-control's interconnect and the design's frequency-response path."""
    Ad, Bd, Cd = sampled
    Ts = CONFIG.sample_time_s
    n3 = Ad.shape[0]
    out = []
    for w in omega:
        z = np.exp(1j * w * Ts)
        G = (Cd @ np.linalg.solve(z * np.eye(n3) - Ad, Bd))[0, 0]
        C = gains.kp_m_per_N + gains.ki_m_per_Ns * Ts / (z - 1)
        out.append(-schedule * C * z ** -CONFIG.computation_delay_samples * G)
    return np.array(out)


def test_margins_recomputed_from_the_full_order_model(default_point, default_loop):
    gains = PidGains(0.0025, 0.045, 0.0, CONFIG.derivative_filter_s, CONFIG.sample_time_s)
    r = evaluate(gains, default_loop, CONFIG)
    # bracket the crossovers found by the design path and refine by bisection on the
    # independent full-order response
    def bisect(f, lo, hi):
        f_lo = f(lo)             # one full-order evaluation per halving (each is a dense solve)
        for _ in range(30):      # bracket ratio 1.56 -> 4e-10 relative
            mid = math.sqrt(lo * hi)
            f_mid = f(mid)
            if f_lo * f_mid <= 0:
                hi = mid
            else:
                lo, f_lo = mid, f_mid
        return math.sqrt(lo * hi)

    sampled = _full_order_sampled_plant(default_point)

    def L(w):
        return _full_order_loop_response(sampled, gains, default_loop.schedule, [w])[0]

    wc = 2 * math.pi * r["crossover_hz"]
    wc_full = bisect(lambda w: abs(L(w)) - 1.0, 0.8 * wc, 1.25 * wc)
    pm_full = 180.0 + math.degrees(np.angle(L(wc_full)))
    w180 = 2 * math.pi * r["phase_crossover_hz"]
    w180_full = bisect(lambda w: np.angle(L(w) * -1), 0.8 * w180, 1.25 * w180)
    gm_full = -20 * math.log10(abs(L(w180_full)))
    # reduction error < 1e-6 and interpolation on a 3000-point grid: 0.05 deg / 0.02 dB
    assert r["phase_margin_deg"] == pytest.approx(pm_full, abs=0.05)
    assert r["gain_margin_db"] == pytest.approx(gm_full, abs=0.02)
    assert r["crossover_hz"] == pytest.approx(wc_full / (2 * math.pi), rel=1e-3)
    # python-control's own margin routine on the reduced loop agrees too
    loop = -default_loop.schedule * gains.transfer_function() \
        * ct.tf([1.0], [1.0, 0.0], CONFIG.sample_time_s) * default_loop.Gd[0, 0]
    gm, pm, *_ = ct.stability_margins(loop, method="frd")
    assert 20 * math.log10(gm) == pytest.approx(gm_full, abs=0.05)
    assert pm == pytest.approx(pm_full, abs=0.1)


def test_pid_transfer_function_is_the_law():
    gains = PidGains(0.003, 0.04, 0.0005, 0.02, 0.01)
    law = PidLaw(gains, 0.0, math.inf)
    rng = np.random.default_rng(3)
    e = rng.standard_normal(200)
    u = np.array([law.update(v) for v in e])
    t = np.arange(200) * 0.01
    ref = ct.forced_response(gains.transfer_function(), t, e).outputs.ravel()
    # same recursion in floating point: agreement to rounding
    np.testing.assert_allclose(u, ref, rtol=0, atol=1e-12)


def test_absurd_gains_are_reported_as_not_meeting_the_specs(default_loop):
    absurd = PidGains(0.05, 0.5, 0.0, CONFIG.derivative_filter_s, CONFIG.sample_time_s)
    r = evaluate(absurd, default_loop, CONFIG)
    assert r["gain_margin_db"] < CONFIG.gain_margin_spec_dB
    assert not r["margins_met"]
    sluggish = PidGains(1e-4, 1e-4, 0.0, CONFIG.derivative_filter_s, CONFIG.sample_time_s)
    r = evaluate(sluggish, default_loop, CONFIG)
    assert r["margins_met"] and not r["settling_met"] and math.isinf(r["settling_s"])


def test_design_fails_loudly_when_no_gain_meets_the_margins(default_loop):
    from dataclasses import replace
    cfg = replace(CONFIG, kp_min_m_per_N=0.03, kp_max_m_per_N=0.05, ki_min_m_per_Ns=0.3,
                  ki_max_m_per_Ns=0.5, n_grid=3)
    with pytest.raises(FitError, match="no gains"):
        design_gains([default_loop], cfg)


def test_designed_gains_meet_specs_at_the_default_point(default_loop):
    from dataclasses import replace
    cfg = replace(CONFIG, n_grid=12)
    gains, _ = design_gains([default_loop], cfg)
    r = evaluate(gains, default_loop, cfg)
    assert r["phase_margin_deg"] >= cfg.phase_margin_spec_deg + cfg.margin_buffer_deg
    assert r["gain_margin_db"] >= cfg.gain_margin_spec_dB + cfg.margin_buffer_dB
    assert r["settling_s"] <= cfg.settling_time_spec_s


def test_settling_time_definition():
    t = np.arange(6) * 0.1
    assert settling_time_s(t, np.array([1.0, 0.5, 0.05, 0.2, 0.01, 0.0]), 0.1) == pytest.approx(0.4)
    assert math.isinf(settling_time_s(t, np.array([1.0, 0, 0, 0, 0, 0.5]), 0.1))


def test_config_rejects_bad_values(tmp_path):
    with pytest.raises(ParameterError, match="controller_type"):
        DesignConfig(controller_type="LQR")
    with pytest.raises(ParameterError, match="F_min_N"):
        DesignConfig(F_min_N=3.0)
    # specs that would accept an unstable loop; a grid given upside down
    for kwargs, match in (({"phase_margin_spec_deg": -10.0}, r"phase_margin_spec_deg must be "
                           r"in \(0, 180\) deg, got -10.0 \(a margin of 0 or less"),
                          ({"gain_margin_spec_dB": 0.0}, "gain_margin_spec_dB must be > 0 dB"),
                          ({"margin_buffer_deg": -1.0}, "margin_buffer_deg must be >= 0"),
                          ({"kp_min_m_per_N": 0.1}, r"kp_min_m_per_N < kp_max_m_per_N, got 0.1 "
                           r"and 0.05 \(swapped\?\)"),
                          ({"ki_min_m_per_Ns": 0.5}, "ki_min_m_per_Ns < ki_max_m_per_Ns")):
        with pytest.raises(ParameterError, match=match):
            DesignConfig(**kwargs)
    p = tmp_path / "params.yaml"
    p.write_text("design:\n  set_point: 2.0\n")
    with pytest.raises(ParameterError, match="unknown key"):
        load_section(p, "design", DesignConfig)


def test_arm_model_is_second_order_at_4_hz():
    arm, sensor = actuator_and_sensor(CONFIG)
    poles = np.linalg.eigvals(arm.A)
    wn = np.abs(poles)
    np.testing.assert_allclose(wn, 2 * math.pi * 4.0, rtol=1e-12)
    np.testing.assert_allclose(-poles.real / wn, 0.8, rtol=1e-12)
    assert ct.dcgain(sensor) == pytest.approx(1.0)


def _dipole_pull_N(h_m):
    """Coaxial dipole attraction 3 mu0 m_s m_r / (2 pi h^4), m_s = 18.7, m_r = 1.5 A m^2."""
    return 3 * 4e-7 * math.pi * 18.7 * 1.5 / (2 * math.pi * h_m ** 4)


def test_gap_from_the_rest_relation_is_the_rest_state(default_point):
    case = default_point.case
    D, h, delta = case.gap_for_force_m(CONFIG.set_point_N, CONFIG.default_wall_m)
    # rest_state (brentq on the force balance, then a Newton polish of all 390 states) is an
    # independent solve: its force at that D is the target to its 1e-10 N convergence
    assert case.rest_force_N(D, CONFIG.default_wall_m) == pytest.approx(2.0, abs=1e-6)
    assert _dipole_pull_N(h) - 0.050 * 9.81 == pytest.approx(2.0, rel=1e-9)   # brentq xtol
    assert h == pytest.approx(CONFIG.default_wall_m + D + 0.016 - delta, abs=1e-15)
    # the fast static force agrees with rest_state off the operating point too
    for D_m, H_m in ((0.0, 0.036), (0.02, 0.026)):
        assert case.static_force_N(D_m, H_m) == pytest.approx(case.rest_force_N(D_m, H_m),
                                                              abs=1e-7)


def test_thickest_wall_is_flagged_with_the_force_reachable_at_D_min(default_point):
    op = find_operating_point("thick", default_point.case, 2.0, 0.046, 2.0, CONFIG.D_min_m,
                              CONFIG.D_max_m)
    assert not op.reachable and op.D_m == CONFIG.D_min_m
    # 2 N needs the same h and delta as on the 26 mm wall: D shifts by exactly -20 mm
    assert op.D_needed_m == pytest.approx(default_point.D_m - 0.020, abs=1e-9)
    # at D = 0 the rest force is the dipole pull at the rest h minus the weight: below 2 N
    assert op.F_c_N == pytest.approx(_dipole_pull_N(op.h_m) - 0.050 * 9.81, rel=1e-6)
    assert CONFIG.F_min_N < op.F_c_N < 0.8
    feas = step_feasibility(op, CONFIG)
    assert not feas["step_feasible"]


def test_step_feasibility_of_the_stiff_row():
    """The 0.5 N row's tissue is stiffest: at 2 N it sinks least, so on the 26 mm wall the gap is
    smallest and a +10 mm wall step needs D < 0; the force reachable at D = 0 after the step is
    below the settling band: no controller settles there."""
    case = PlantCase.build(table1()[0.5])
    op = find_operating_point("stiff", case, 0.5, CONFIG.default_wall_m, 2.0, CONFIG.D_min_m,
                              CONFIG.D_max_m)
    feas = step_feasibility(op, CONFIG)
    assert op.reachable and feas["D_after_step_needed_m"] < 0 and not feas["step_feasible"]
    F_end = case.rest_force_N(0.0, CONFIG.default_wall_m + CONFIG.disturbance_step_m)
    assert feas["F_c_at_range_end_after_step_N"] == pytest.approx(F_end, abs=1e-7)
    assert F_end < CONFIG.set_point_N - CONFIG.settling_tolerance_N


def test_balanced_truncation_gramians_against_scipy():
    """Hankel singular values sqrt(eig(Wc Wo)) with scipy's own Lyapunov solver (a second
    Schur factorisation per equation) on a random stable system."""
    rng = np.random.default_rng(7)
    n = 12
    A = rng.standard_normal((n, n))
    A -= (np.max(np.linalg.eigvals(A).real) + 0.5) * np.eye(n)
    B, C = rng.standard_normal((n, 2)), rng.standard_normal((1, n))
    sys = ct.ss(A, B, C, np.zeros((1, 2)))
    red, sigma = balanced_truncation(sys, rel_tol=0.0)
    Wc = sl.solve_continuous_lyapunov(A, -B @ B.T)
    Wo = sl.solve_continuous_lyapunov(A.T, -C.T @ C)
    ref = np.sqrt(np.sort(np.abs(np.linalg.eigvals(Wc @ Wo)))[::-1])
    # eig(Wc Wo) squares the conditioning: the reference resolves Hankel values only down to
    # about sqrt(eps) sigma_1 = 1.5e-8 sigma_1, hence the absolute part; above, 1e-6 relative
    np.testing.assert_allclose(sigma, ref, rtol=1e-6, atol=1e-8 * ref[0])
    # keeping every state the reduced model is the system itself
    w = 1j * np.logspace(-2, 2, 7)
    for s_ in w:
        G = C @ np.linalg.solve(s_ * np.eye(n) - A, B)
        Gr = red.C @ np.linalg.solve(s_ * np.eye(red.nstates) - red.A, red.B)
        np.testing.assert_allclose(Gr, G, rtol=1e-8, atol=1e-10)


def test_fitted_rigid_element_is_brought_into_the_model_range():
    """A 4-element fit of 3-element data holds a near-rigid element (E ~ 4e11 N/m); the tissue
    model declares E, eta <= 1e9: the element becomes E = 1e9 with the static compliance
    (sum 1/E_i) unchanged to 1e-5 relative, the other elements untouched."""
    from lapcam.models.parameters import VoigtChain
    from lapcam.pipeline.control.design import within_model_range
    t1 = table1()[0.5]
    E = t1.stiffness_N_per_m[:3] + (4.374e11,)
    eta = t1.viscosity_Ns_per_m[:3] + (8.748e13,)
    fixed, notes = within_model_range({0.5: VoigtChain(E, eta), 2.0: table1()[2.0]})
    c = fixed[0.5]
    assert c.stiffness_N_per_m[3] == 1e9 and c.viscosity_Ns_per_m[3] <= 1e9
    assert c.stiffness_N_per_m[:3] == E[:3] and c.viscosity_Ns_per_m[:3] == eta[:3]
    comp = sum(1 / e for e in E)
    assert abs(sum(1 / e for e in c.stiffness_N_per_m) - comp) / comp < 1e-5
    assert fixed[2.0] == table1()[2.0] and len(notes) == 1 and "element 4" in notes[0]


def test_judged_settling_respects_the_arm_rate_limit(default_loop):
    """With the arm's limits the force cannot settle before the arm has travelled the 10 mm the
    wall step asks for at its 30 mm/s: settling >= 0.33 s, while the unlimited linear loop may
    be faster; the designed gains meet every spec at the default point."""
    from lapcam.pipeline.control.design import judge
    gains = PidGains(0.00284, 0.04526, 0.0, CONFIG.derivative_filter_s, CONFIG.sample_time_s)
    r = judge(gains, default_loop, CONFIG)
    travel_s = CONFIG.disturbance_step_m / CONFIG.arm_rate_limit_m_per_s
    assert r["settling_rate_limited_s"] >= travel_s
    assert r["settling_s"] == max(r["settling_linear_s"], r["settling_rate_limited_s"])
    assert r["max_arm_speed_m_per_s"] <= CONFIG.arm_rate_limit_m_per_s + 1e-12
    # the gap closes by the step (same force needs the same h): D ends 10 mm lower
    assert r["D_range_m"][0] == pytest.approx(default_loop.op.D_m - CONFIG.disturbance_step_m,
                                              abs=2e-5)
    # (0.02 mm = 4 mN at dF/dD = 210 N/m: the integral action has removed the error by the
    # end of the 3 s run and the arm does not undershoot its final gap; measured 2.4 um)
    assert r["step_feasible"] and r["all_met"] and not r["physically_infeasible"]


def test_band_edges_outside_the_fitted_loads_take_the_nearest_row():
    """A fit at 1 and 4 N only: F_min = 0.5 N and F_max = 5 N lie outside it, so the band's
    points take the 1 N and 4 N rows' tissue (the same plant as those rows, nothing
    extrapolated in load) and are flagged; the set point (2 N) is inside and interpolated."""
    from lapcam.pipeline.control.operating_points import operating_points
    t1 = table1()
    chains = {1.0: t1[1.0], 4.0: t1[4.0]}
    points = {op.name: op for op in operating_points(DesignConfig(), chains)}
    assert set(points) == {"row_1N", "row_4N", "band_0.5N", "band_5N", "wall_26mm_default",
                           "wall_18mm_thinnest", "wall_46mm_thickest"}
    for name, row in (("band_0.5N", 1.0), ("band_5N", 4.0)):
        op = points[name]
        assert op.tissue_extrapolated and op.tissue_from_load_N == row
        assert op.case is points[f"row_{row:g}N"].case
        assert op.F_c_N == pytest.approx(op.target_F_c_N, abs=1e-6)
    for name in ("row_1N", "row_4N", "wall_26mm_default", "wall_46mm_thickest"):
        assert not points[name].tissue_extrapolated
    assert points["wall_26mm_default"].tissue_from_load_N == 2.0
    assert points["wall_26mm_default"].case is not points["row_1N"].case
