"""The capsule rigid body (Eq. 5 with yaw, docs/models.md 2.3) against closed-form motions."""

import math

import numpy as np
import pytest
from lapcam.models.base import simulate
from lapcam.models.capsule import CapsuleParams, build_capsule
from lapcam.models.errors import ParameterError

M, L, R, G = 0.050, 0.080, 0.0125, 9.81
INPUTS = ("F_mx", "F_my", "T_m", "F_n", "F_x", "T_t")


def run(model, t, forces, x0_si=(0, 0, 0, 0, 0, 0)):
    u = np.array([forces.get(name, 0.0) for name in INPUTS])
    # State scaling: positions in mm, speeds in mm/s, angles in rad, rates in rad/s.
    x0 = np.array(x0_si, dtype=float) * np.array([1e3, 1e3, 1e3, 1e3, 1, 1])
    return simulate(model, t, lambda _t: u, x0=x0)


def test_inertia_is_the_solid_cylinder_formula():
    # m (3 r^2 + L^2) / 12 with the paper's numbers, by hand: 2.862e-5 kg.m^2.
    assert CapsuleParams().inertia_kg_m2 == pytest.approx(2.8619791666e-5, rel=1e-9)


def test_constant_lateral_force_gives_a_parabola():
    model = build_capsule()
    t = np.linspace(0.0, 0.5, 11)
    x0, v0 = 0.002, -0.010
    out = run(model, t, {"F_mx": 0.12, "F_x": 0.02}, x0_si=(x0, v0, 0, 0, 0, 0))
    a = (0.12 - 0.02) / M
    # CVODES at rtol 1e-10 on a polynomial solution: 1e-8 relative is far above its error.
    np.testing.assert_allclose(out["capsule.x"], x0 + v0 * t + a * t ** 2 / 2, rtol=1e-8,
                               atol=1e-12)
    np.testing.assert_allclose(out["capsule.v_x"], v0 + a * t, rtol=1e-8, atol=1e-12)
    # No vertical force given: the vertical motion is free fall, independent of x.
    np.testing.assert_allclose(out["capsule.delta"], -G * t ** 2 / 2, rtol=1e-8, atol=1e-12)


def test_free_fall():
    model = build_capsule()
    t = np.linspace(0.0, 0.3, 7)
    out = run(model, t, {})   # no magnet, no tissue: only gravity
    # Same tolerance argument as the parabola.
    np.testing.assert_allclose(out["capsule.delta"], -G * t ** 2 / 2, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(out["capsule.v_y"], -G * t, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(out["capsule.x"], 0.0, atol=1e-15)


def test_vertical_balance_holds_the_capsule_still():
    model = build_capsule()
    t = np.linspace(0.0, 1.0, 5)
    # Pull = weight + contact force: no acceleration (Eq. 5, y).
    out = run(model, t, {"F_my": M * G + 1.7, "F_n": 1.7}, x0_si=(0, 0, 0.001, 0, 0, 0))
    np.testing.assert_allclose(out["capsule.delta"], 0.001, rtol=1e-10)


def test_constant_torque_gives_a_parabola_in_yaw():
    model = build_capsule()
    t = np.linspace(0.0, 0.2, 9)
    out = run(model, t, {"T_m": 2e-4, "T_t": 0.5e-4}, x0_si=(0, 0, 0, 0, 0.1, 0.5))
    inertia = M * (3 * R ** 2 + L ** 2) / 12
    alpha = 1.5e-4 / inertia
    np.testing.assert_allclose(out["capsule.psi"], 0.1 + 0.5 * t + alpha * t ** 2 / 2,
                               rtol=1e-8)
    np.testing.assert_allclose(out["capsule.omega"], 0.5 + alpha * t, rtol=1e-8)


def test_states_are_scaled_and_named_with_their_unit():
    model = build_capsule()
    assert model.name == "Capsule"
    assert [(v.name, v.unit) for v in model.states] == [
        ("capsule.x_mm", "mm"), ("capsule.v_x_mm_per_s", "mm/s"), ("capsule.delta_mm", "mm"),
        ("capsule.v_y_mm_per_s", "mm/s"), ("capsule.psi_rad", "rad"),
        ("capsule.omega_rad_per_s", "rad/s")]
    assert [v.name for v in model.outputs] == ["capsule.x", "capsule.v_x", "capsule.delta",
                                               "capsule.v_y", "capsule.psi", "capsule.omega"]
    assert [v.unit for v in model.outputs] == ["m", "m/s", "m", "m/s", "rad", "rad/s"]
    # A 3 mm indentation is the state value 3 and the output 0.003 m.
    f = model.function()
    _, y = f([0, 0, 3.0, 0, 0, 0], np.zeros(6), model.p0())
    assert float(y[2]) == pytest.approx(0.003, rel=1e-15)
    for v in model.variables:
        assert v.unit and v.description
        assert math.isfinite(v.min) and math.isfinite(v.max)   # every range declared


@pytest.mark.parametrize("kwargs, match", [
    ({"mass_kg": 0.0}, "mass_kg"), ({"radius_m": -0.01}, "radius_m"),
    ({"length_m": math.inf}, "length_m"), ({"g_m_per_s2": None}, "g_m_per_s2"),
])
def test_bad_parameters_are_parameter_errors(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        CapsuleParams(**kwargs)
