"""Control law, interlocks of the safety layer, and the sensor/arm/plan blocks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from lapcam.models.errors import ParameterError
from lapcam.models.magnet_statics import MagnetModel
from lapcam.pipeline.control.arm import Arm, MotionPlan
from lapcam.pipeline.control.force_control import ForceController
from lapcam.pipeline.control.law import PidGains, PidLaw
from lapcam.pipeline.control.safety import SafetyConfig, SafetyLayer
from lapcam.pipeline.control.sensors import ForceSensor, HallSensor

MU0 = 4e-7 * math.pi
WEIGHT_N = 0.050 * 9.81


def coaxial_pull_N(h):
    """Dipole closed form 3 mu0 m_s m_r / (2 pi h^4) with the default moments (docs/models.md 2.4)."""
    return 3 * MU0 * 18.7 * 1.5 / (2 * math.pi * h ** 4)


@pytest.fixture(scope="module")
def safety():
    return SafetyLayer(SafetyConfig(fall_margin_m=0.0))


def test_magnet_model_against_the_dipole_closed_form():
    m = MagnetModel()
    for h in (0.04, 0.051, 0.065):
        assert m.pull_N(h) == pytest.approx(coaxial_pull_N(h), rel=1e-12)
        # d/dh of C h^-4 is -4 C h^-5
        assert m.stiffness_N_per_m(h) == pytest.approx(4 * coaxial_pull_N(h) / h, rel=1e-10)
    assert m.distance_for_pull_m(2.0) == pytest.approx((3 * MU0 * 18.7 * 1.5 / (4 * math.pi))
                                                       ** 0.25, rel=1e-10)


def test_range_interlock(safety):
    # a weak pull (h = 60 mm, D = 3 mm): -5 mm is inside the model bounds, only the range acts
    d = safety.limit(-0.005, 0.003, 0.003, 0.060, 0.8, False, 0.01)
    assert d.D_cmd_m == 0.0 and d.range_limited
    big = SafetyLayer(SafetyConfig(fall_margin_m=0.0, D_max_m=0.060))
    d = big.limit(0.100, 0.059, 0.059, 0.020, 2.0, False, 0.01)   # would be allowed by the pull
    assert d.D_cmd_m == 0.060 and d.range_limited


def test_fall_prevention_bounds_the_gap_through_the_magnet_model(safety):
    h_meas, D_now = 0.051, 0.010
    d = safety.limit(0.040, D_now, D_now, h_meas, 2.0, False, 0.01)
    assert d.fall_limited
    h_pred = h_meas + d.D_cmd_m - D_now
    # the predicted pull is exactly weight + F_min there (closed form, not the block's model)
    assert coaxial_pull_N(h_pred) == pytest.approx(WEIGHT_N + 0.5, rel=1e-9)
    # a request inside the bound passes unchanged
    d = safety.limit(0.012, D_now, D_now, h_meas, 2.0, False, 0.01)
    assert d.D_cmd_m == 0.012 and not (d.fall_limited or d.damage_limited or d.backoff)


def test_fall_margin_is_kept():
    s = SafetyLayer(SafetyConfig(fall_margin_m=0.002))
    d = s.limit(0.040, 0.010, 0.010, 0.051, 2.0, False, 0.01)
    h_pred = 0.051 + d.D_cmd_m - 0.010
    assert coaxial_pull_N(h_pred + 0.002) == pytest.approx(WEIGHT_N + 0.5, rel=1e-9)


def test_damage_prevention_backs_off_and_bounds_from_below(safety):
    # measured force above F_max: the gap opens at the full rate even if the controller asks less
    d = safety.limit(0.010, 0.010, 0.010, 0.051, 5.3, False, 0.01)
    assert d.backoff and d.D_cmd_m == pytest.approx(0.010 + 0.030 * 0.01, abs=1e-15)
    # through the model: a request that would pull harder than weight + F_max is raised
    h_meas, D_now = 0.045, 0.005
    d = safety.limit(0.0, D_now, D_now, h_meas, 3.0, False, 0.01)
    assert d.damage_limited
    assert coaxial_pull_N(h_meas + d.D_cmd_m - D_now) == pytest.approx(WEIGHT_N + 5.0, rel=1e-9)


def test_sensor_validity(safety):
    assert safety.force_valid(2.0, 0.0)
    assert not safety.force_valid(math.nan, 0.0)                  # dropout
    assert not safety.force_valid(2.0, 0.05)                      # stale (> 25 ms old)
    assert not safety.force_valid(-0.5, 0.0)                      # impossible reading
    assert not safety.force_valid(8.8, 0.0)                       # saturated at full scale


def test_hall_estimate_is_the_rest_force(safety):
    from lapcam.models.magnet import build_magnet
    from lapcam.models.plant import build_plant, default_plant_tissue, rest_state
    from lapcam.models.tissue import build_tissue
    plant = build_plant()
    x = rest_state(plant, build_tissue(default_plant_tissue()), build_magnet())
    u = np.array([v.start for v in plant.inputs])
    y = np.array(plant.function()(x, u, plant.p0())[1]).ravel()
    F_c, h = y[plant.index("outputs", "plant.F_c")], y[plant.index("outputs", "plant.h")]
    # at rest the capsule's force balance is F_my(h) = m g + F_c; rest state residual 1e-6
    assert safety.hall_force_N(h) == pytest.approx(F_c, abs=1e-6)


def test_decoupling(safety):
    assert not safety.decoupled(0.005, 0.0, 0.051)
    assert safety.decoupled(0.012, 0.0, 0.051)                   # beyond the 10 mm threshold
    loose = SafetyLayer(SafetyConfig(decoupling_offset_m=0.1))
    # near the lateral pull's peak offset (0.389 h for dipoles) the peak criterion trips
    peak = MagnetModel().lateral_peak_offset_m(0.051)
    assert peak == pytest.approx(0.051 * 0.389, rel=0.01)
    assert loose.decoupled(0.85 * peak, 0.0, 0.051)
    assert not loose.decoupled(0.7 * peak, 0.0, 0.051)


def test_lateral_peak_against_the_dipole_formula():
    # F_x ~ dx (4 dx^2 - h^2) ... with both moments vertical: F_x ∝ dx (1 - 5 h^2/rho^2)/rho^5;
    # its extremum solves d/d(dx) = 0: dense evaluation of the closed form
    h = 0.051
    dx = np.linspace(1e-6, 2 * h, 200001)
    rho2 = dx ** 2 + h ** 2
    fx = np.abs(dx * (1 - 5 * h ** 2 / rho2) / rho2 ** 2.5)
    assert MagnetModel().lateral_peak_offset_m(h) == pytest.approx(dx[np.argmax(fx)], rel=1e-4)


def controller(**kw):
    args = dict(sample_time_s=0.01, set_point_N=2.0, kp_m_per_N=0.0025, ki_m_per_Ns=0.045,
                h_ref_m=0.051, computation_delay_samples=0, D0_m=0.010, x_s_input="plan.x_s",
                x_input="plant.x")
    args.update(kw)
    return ForceController(**args)


def _inputs(F, t_F, h, D, x_s=0.0, x=0.0):
    return {"force_sensor.F_c": F, "force_sensor.t_sample": t_F, "hall.h": h, "arm.D": D,
            "plan.x_s": x_s, "plant.x": x}


def test_controller_falls_back_to_the_hall_estimate_and_flags_it():
    c = controller()
    out = c.step(0.0, _inputs(math.nan, 0.0, 0.050, 0.010))
    assert out["controller.fallback"] == 1.0
    assert out["controller.F_used"] == pytest.approx(coaxial_pull_N(0.050) - WEIGHT_N, rel=1e-9)
    out = c.step(0.01, _inputs(2.0, 0.01, 0.050, 0.010))
    assert out["controller.fallback"] == 0.0 and out["controller.F_used"] == 2.0
    out = c.step(0.05, _inputs(2.0, 0.01, 0.050, 0.010))                 # 40 ms old: stale
    assert out["controller.fallback"] == 1.0


def test_controller_latches_decoupling_and_the_plan_stops():
    c = controller()
    plan = MotionPlan(time_s=[0.0, 2.0], x_s_m=[0.0, 0.1], psi_s_rad=[0.0, 0.0])
    assert c.step(0.0, _inputs(2.0, 0.0, 0.051, 0.010, 0.0, 0.0))["controller.decoupled"] == 0
    assert c.step(0.01, _inputs(2.0, 0.01, 0.051, 0.010, 0.02, 0.0))["controller.decoupled"] == 1
    assert c.step(0.02, _inputs(2.0, 0.02, 0.051, 0.010, 0.0, 0.0))["controller.decoupled"] == 1
    x1 = plan.step(1.0, {"controller.decoupled": 0.0})["plan.x_s"]
    assert x1 == pytest.approx(0.05)
    assert plan.step(1.5, {"controller.decoupled": 1.0})["plan.x_s"] == pytest.approx(0.075)
    assert plan.step(1.9, {"controller.decoupled": 1.0})["plan.x_s"] == pytest.approx(0.075)


def test_closed_loop_on_a_quasi_static_plant_regulates_and_keeps_the_band():
    """A static plant F_c = F_my(h) - m g, h = H + D + 16 mm - delta with a stiff wall
    (delta = F / 2000 N/m), the arm block, and a 10 mm thickening of the wall at 1 s."""
    c = controller(computation_delay_samples=1)
    arm = Arm(D0_m=0.010)
    D, F_min = 0.010, math.inf
    for k in range(4000):                               # 4 s at 1 ms
        t = k * 1e-3
        H = 0.026 if t < 1.0 else 0.036
        F = 0.0
        for _ in range(30):                             # fixed point of the wall's give
            h = H + D + 0.016 - F / 2000.0
            F = coaxial_pull_N(h) - WEIGHT_N
        if k % 10 == 0:
            out = c.step(t, _inputs(F, t, h, D))
        D = arm.step(t, {"controller.D_cmd": out["controller.D_cmd"]})["arm.D"]
        if t > 1.0:
            F_min = min(F_min, F)
    # set point recovered after the step (integral action), and the arm held its limits
    assert F == pytest.approx(2.0, abs=0.02)
    assert D == pytest.approx(0.0, abs=2e-3)           # 10 mm less gap for the thicker wall
    assert 0.0 <= D <= 0.060


def test_pid_law_anti_windup():
    law = PidLaw(PidGains(0.002, 0.05, 0.0, 0.02, 0.01), 0.010, 0.030)
    for _ in range(300):                                # long positive error into the limit
        u = law.update(1.0, 1.0, 0.0, 0.020)
    assert u == 0.020
    u_next = law.update(-1.0, 1.0, 0.0, 0.020)
    assert u_next < 0.020                               # leaves the limit at once: no windup
    # rate limit: one step moves at most rate * Ts
    law = PidLaw(PidGains(1.0, 0.0, 0.0, 0.02, 0.01), 0.010, 0.030)
    assert law.update(1.0) == pytest.approx(0.010 + 0.0003)


def test_force_sensor_noise_gain_hysteresis_and_range():
    s = ForceSensor(noise_sigma_N=0.02, gain_error=0.0, hysteresis_N=0.0, seed=5)
    y = np.array([s.step(0.01 * k, {"plant.F_c": 2.0})["force_sensor.F_c"] for k in range(4000)])
    # 4000 samples: standard error of the sd 0.02 / sqrt(8000) = 2.2e-4 N; of the mean 3.2e-4
    assert np.std(y) == pytest.approx(0.02, abs=1e-3)
    assert np.mean(y) == pytest.approx(2.0, abs=1.5e-3)
    a = ForceSensor(seed=7)
    b = ForceSensor(seed=7)
    assert a.gain_error == b.gain_error and abs(a.gain_error) <= 0.03    # seeded draw
    g = ForceSensor(noise_sigma_N=0.0, gain_error=0.03, hysteresis_N=0.0)
    assert g.step(0.0, {"plant.F_c": 2.0})["force_sensor.F_c"] == pytest.approx(2.06)
    h = ForceSensor(noise_sigma_N=0.0, gain_error=0.0, hysteresis_N=0.4)
    for F in np.linspace(0, 4, 41):
        up = h.step(0.0, {"plant.F_c": F})["force_sensor.F_c"]
    for F in np.linspace(4, 2, 21):
        down = h.step(0.0, {"plant.F_c": F})["force_sensor.F_c"]
    h2 = ForceSensor(noise_sigma_N=0.0, gain_error=0.0, hysteresis_N=0.4)
    for F in np.linspace(0, 2, 21):
        up2 = h2.step(0.0, {"plant.F_c": F})["force_sensor.F_c"]
    assert down - up2 == pytest.approx(0.4, abs=1e-12)        # loading vs unloading branch at 2 N
    sat = ForceSensor(noise_sigma_N=0.0, gain_error=0.0, hysteresis_N=0.0, full_scale_N=8.8)
    assert sat.step(0.0, {"plant.F_c": 20.0})["force_sensor.F_c"] == 8.8
    assert sat.step(0.01, {"plant.F_c": -1.0})["force_sensor.F_c"] == 0.0


def test_force_sensor_drift_dropout_and_burst():
    d = ForceSensor(noise_sigma_N=0.0, gain_error=0.0, hysteresis_N=0.0, drift_per_decade=0.05)
    # 5 % per decade of time: at t = 99 s, log10(100) = 2 decades
    assert d.step(99.0, {"plant.F_c": 2.0})["force_sensor.F_c"] == pytest.approx(2.2)
    s = ForceSensor(noise_sigma_N=0.0, gain_error=0.0, hysteresis_N=0.0,
                    dropouts=[[0.1, 0.2, "nan"], [0.3, 0.4, "stale"]], noise_bursts=[[1, 2, 0.5]])
    assert s.step(0.05, {"plant.F_c": 2.0}) == {"force_sensor.F_c": 2.0, "force_sensor.t_sample": 0.05}
    assert math.isnan(s.step(0.15, {"plant.F_c": 2.0})["force_sensor.F_c"])
    s.step(0.25, {"plant.F_c": 3.0})
    assert s.step(0.35, {"plant.F_c": 4.0}) == {"force_sensor.F_c": 3.0, "force_sensor.t_sample": 0.25}
    y = [s.step(1 + 0.01 * k, {"plant.F_c": 2.0})["force_sensor.F_c"] for k in range(100)]
    assert np.std(y) > 0.3                              # burst sigma 0.5 N (100 samples)
    with pytest.raises(ParameterError, match="mode"):
        ForceSensor(dropouts=[[0, 1, "zero"]])


def test_hall_sensor():
    s = HallSensor(seed=3)
    assert s.sample_time_s == 0.007
    y = np.array([s.step(0.0, {"plant.h": 0.05})["hall.h"] for _ in range(4000)])
    assert np.std(y) == pytest.approx(0.5e-3, rel=0.05)   # 4000 samples: 1.1 % s.e. of the sd


def test_arm_second_order_response_and_rate_limit():
    wn, zeta, dt = 2 * math.pi * 4.0, 0.8, 1e-3
    arm = Arm(sample_time_s=dt, D0_m=0.010)
    t = np.arange(0, 1.0, dt)
    D = np.array([arm.step(tk, {"controller.D_cmd": 0.0101})["arm.D"] for tk in t])
    # closed-form underdamped step response (0.1 mm: rate stays below 30 mm/s)
    wd = wn * math.sqrt(1 - zeta ** 2)
    tt = t                           # the command read at t = 0 acts from then on
    ref = 0.010 + 1e-4 * (1 - np.exp(-zeta * wn * tt) * (np.cos(wd * tt) + zeta * wn / wd
                                                         * np.sin(wd * tt)))
    # exact discretisation: rounding only (1e-9 of the 0.1 mm step)
    np.testing.assert_allclose(D, ref, rtol=0, atol=1e-13)
    big = Arm(sample_time_s=1e-3, D0_m=0.0)
    v = [big.step(k * 1e-3, {"controller.D_cmd": 0.05})["arm.D_rate"] for k in range(1000)]
    assert max(np.abs(v)) == pytest.approx(0.030)
    r = [big.step(1 + k * 1e-3, {"controller.D_cmd": 0.2})["arm.D"] for k in range(3000)]
    assert max(r) == 0.060


@pytest.mark.parametrize("zeta", [0.8, 1.0, 1.5])
def test_arm_trajectory_is_the_exact_motion_between_steps_and_continuous_at_them(zeta):
    """Between steps the arm follows the exact solution of its linear ODE under the held
    command (reference: scipy's matrix exponential), the trajectory a step hands out ends
    exactly where the next step starts, and the rate and range limits hold along it."""
    from scipy.linalg import expm
    wn = 2 * math.pi * 4.0
    arm = Arm(sample_time_s=5e-3, D0_m=0.010, damping=zeta)
    A = np.array([[0.0, 1.0], [-wn ** 2, -2 * zeta * wn]])
    arm.step(0.0, {"controller.D_cmd": 0.0101})      # 0.1 mm: the rate limit stays inactive
    position, speed = arm.trajectory()
    for s in (1e-4, 2.5e-3, 5e-3, 0.05, 0.3):
        e = expm(A * s) @ np.array([0.010 - 0.0101, 0.0])     # e = D - D_cmd, e' = D'
        assert position(s) == pytest.approx(0.0101 + e[0], abs=1e-15)
        assert speed(s) == pytest.approx(e[1], abs=1e-13)
    # continuity at the steps, with a command that changes every step
    rng = np.random.default_rng(4)
    t = 0.0
    for _ in range(40):
        position, speed = arm.trajectory()
        t_next = t + 5e-3
        arm.step(t_next, {"controller.D_cmd": float(0.010 + 2e-4 * rng.standard_normal())})
        assert position(t_next) == arm.D and speed(t_next) == arm.v
        t = t_next
    # a large command: the move from the step is bounded by rate * elapsed time, D by the range
    big = Arm(sample_time_s=5e-3, D0_m=0.059, damping=zeta)
    big.step(0.0, {"controller.D_cmd": 0.2})
    position, speed = big.trajectory()
    s = np.linspace(0.0, 0.2, 401)
    D = np.array([position(x) for x in s])
    assert np.all(np.abs(D - 0.059) <= 0.030 * s + 1e-15) and D.max() == 0.060
    assert max(abs(speed(x)) for x in s) <= 0.030


def test_motion_plan_trajectory_is_the_table_until_it_stops():
    """Between its steps the plan hands out the stator's motion itself (the tables), so x_s
    is continuous; once the decoupling flag stops it, a constant at the stop position."""
    plan = MotionPlan(time_s=[0.0, 0.5, 2.5], x_s_m=[0.0, 0.0, 0.1], psi_s_rad=[0.0, 0.2, 0.2],
                      stop_input="c.decoupled")
    plan.step(0.6, {"c.decoupled": 0.0})
    x_s, psi_s = plan.trajectory()
    for t in (0.6, 0.6049, 0.61):
        assert x_s(t) == pytest.approx(0.05 * (t - 0.5), abs=1e-15)
        assert psi_s(t) == pytest.approx(0.2, abs=1e-15)
    out = plan.step(0.61, {"c.decoupled": 1.0})
    x_s, psi_s = plan.trajectory()
    assert x_s(0.61) == x_s(5.0) == out["plan.x_s"] == pytest.approx(0.0055, abs=1e-15)
