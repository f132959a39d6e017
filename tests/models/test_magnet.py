"""The magnetic coupling against independent references (docs/models.md 2.4).

References: (a) the coaxial closed form 3 mu0 m_s m_r / (2 pi h^4); (b) minus the gradient of
the dipole-dipole interaction energy U, by central finite differences in numpy; (c) Newton's
third law (the force on the stator is minus the force on the rotor).
"""

import math

import numpy as np
import pytest
from lapcam.models.errors import ParameterError
from lapcam.models.magnet import MagnetParams, build_magnet

MU0 = 4e-7 * math.pi


def evaluate(model, dx, h, dpsi=0.0, p=None):
    f = model.function()
    p = model.p0() if p is None else p
    return np.array(f([], [dx, h, dpsi], p)[1]).ravel()


def interaction_energy_J(m_rotor, m_stator, r_rotor, r_stator):
    """U = -mu0/(4 pi |r|^3) [3 (m1.r)(m2.r)/|r|^2 - m1.m2], r from rotor to stator [J]."""
    r = np.asarray(r_stator, float) - np.asarray(r_rotor, float)
    rho = np.linalg.norm(r)
    m1, m2 = np.array([0.0, m_rotor]), np.array([0.0, m_stator])
    return -MU0 / (4 * math.pi * rho ** 3) * (3 * (m1 @ r) * (m2 @ r) / rho ** 2 - m1 @ m2)


def force_by_energy_gradient(m_rotor, m_stator, r_rotor, r_stator, on="rotor", step=1e-6):
    """F = -grad U with respect to the position of `on`, central differences [N]."""
    F = np.zeros(2)
    for k in range(2):
        e = np.zeros(2)
        e[k] = step
        if on == "rotor":
            up = interaction_energy_J(m_rotor, m_stator, np.add(r_rotor, e), r_stator)
            down = interaction_energy_J(m_rotor, m_stator, np.subtract(r_rotor, e), r_stator)
        else:
            up = interaction_energy_J(m_rotor, m_stator, r_rotor, np.add(r_stator, e))
            down = interaction_energy_J(m_rotor, m_stator, r_rotor, np.subtract(r_stator, e))
        F[k] = -(up - down) / (2 * step)
    return F


@pytest.mark.parametrize("m_r, m_s", [(1.5, 18.7), (0.8, 40.0)])
@pytest.mark.parametrize("h", [0.030, 0.052, 0.080])
def test_coaxial_force_is_the_closed_form(m_r, m_s, h):
    model = build_magnet(MagnetParams(moment_rotor_A_m2=m_r, moment_stator_A_m2=m_s))
    F_x, F_y, T = evaluate(model, 0.0, h)
    expected = 3 * MU0 * m_s * m_r / (2 * math.pi * h ** 4)
    # Same formula in double precision, written differently: agreement to rounding.
    assert F_y == pytest.approx(expected, rel=1e-12)
    assert F_x == 0.0 and T == 0.0


@pytest.mark.parametrize("dx, h", [(0.0, 0.052), (0.004, 0.052), (-0.015, 0.045),
                                   (0.030, 0.040), (0.120, 0.052)])
def test_force_is_minus_the_energy_gradient(dx, h):
    params = MagnetParams()
    F_x, F_y, _ = evaluate(build_magnet(params), dx, h)
    r_rotor, r_stator = np.zeros(2), np.array([dx, h])
    expected = force_by_energy_gradient(params.moment_rotor_A_m2, params.moment_stator_A_m2,
                                        r_rotor, r_stator)
    scale = params.coaxial_force_N(h)
    # Central differences with a 1 um step: truncation ~ (1e-6/0.04)^2 ~ 1e-9 relative and
    # rounding ~ 1e-16 * U / step ~ 1e-10 N; 1e-7 of the coaxial force leaves a wide margin.
    assert F_x == pytest.approx(expected[0], abs=1e-7 * scale)
    assert F_y == pytest.approx(expected[1], abs=1e-7 * scale)


def test_lateral_force_pulls_towards_the_stator_and_turns_repulsive_far_off_axis():
    model = build_magnet()
    assert evaluate(model, 0.005, 0.052)[0] > 0          # stator to the right: pulled right
    assert evaluate(model, -0.005, 0.052)[0] < 0
    # y-force of two vertical dipoles vanishes where 5 h^2 = 3 rho^2 (dx = h sqrt(2/3)).
    h = 0.052
    assert evaluate(model, h * math.sqrt(2 / 3) * 0.99, h)[1] > 0
    assert evaluate(model, h * math.sqrt(2 / 3) * 1.01, h)[1] < 0


@pytest.mark.parametrize("dx, h", [(0.0, 0.052), (0.010, 0.050), (-0.025, 0.035)])
def test_newtons_third_law(dx, h):
    params = MagnetParams()
    F_rotor = evaluate(build_magnet(params), dx, h)[:2]
    # Force on the stator, two independent ways: energy gradient w.r.t. the stator position,
    # and the same model with the roles swapped (the stator as "rotor", sitting at -r).
    by_energy = force_by_energy_gradient(params.moment_rotor_A_m2, params.moment_stator_A_m2,
                                         np.zeros(2), np.array([dx, h]), on="stator")
    swapped = MagnetParams(moment_rotor_A_m2=params.moment_stator_A_m2,
                           moment_stator_A_m2=params.moment_rotor_A_m2)
    by_swap = evaluate(build_magnet(swapped), -dx, -h)[:2]
    scale = params.coaxial_force_N(h)
    # Tolerances: finite differences as above; the swap is exact up to rounding.
    np.testing.assert_allclose(by_energy, -F_rotor, rtol=0, atol=1e-7 * scale)
    np.testing.assert_allclose(by_swap, -F_rotor, rtol=0, atol=1e-12 * scale)


def test_default_pull_is_about_weight_plus_two_newtons():
    params = MagnetParams()
    H, D, delta = 0.026, 0.010, 0.0
    h = H + D + params.e_s_m + params.e_r_m - delta
    F_y = evaluate(build_magnet(params), 0.0, h)[1]
    weight = 0.050 * 9.81
    print(f"default pull at D = 10 mm, H = 26 mm, delta = 0: h = {h * 1e3:.1f} mm, "
          f"F_y = {F_y:.4f} N = mg + {F_y - weight:.4f} N")
    # docs/models.md 2.4 promises "about mg + 2 N": within +-0.5 N of that (the dipole gives 1.81 N).
    assert 1.5 < F_y - weight < 2.5


@pytest.mark.parametrize("h, dpsi", [(0.051, math.pi / 2), (0.040, 0.3), (0.070, -1.0)])
def test_yaw_torque_law(h, dpsi):
    T = evaluate(build_magnet(), 0.0, h, dpsi)[2]
    # The assumed law of docs/models.md 2.4; T_max = 15 mN.m at 51 mm.
    assert T == pytest.approx(15e-3 * (0.051 / h) ** 3 * math.sin(dpsi), rel=1e-12)


def dipole_table(h_lo=0.030, h_hi=0.080, n=51):
    h = np.linspace(h_lo, h_hi, n)
    return tuple(h), tuple(MagnetParams().coaxial_force_N(v) for v in h)


@pytest.mark.parametrize("method", ["bspline", "linear"])
def test_force_table_reproduces_its_points_and_keeps_the_dipole_shape(method):
    h_tab, F_tab = dipole_table()
    model = build_magnet(MagnetParams(force_table_h_m=h_tab, force_table_F_N=F_tab,
                                      force_table_method=method))
    for h, F in zip(h_tab[::7], F_tab[::7]):
        # At the knots both interpolants are the data (bspline: interpolating spline).
        assert evaluate(model, 0.0, h)[1] == pytest.approx(F, rel=1e-9)
    dipole = build_magnet()
    h = 0.0425  # between knots (spacing 1 mm)
    # Interpolation error of h^-4 with 1 mm knots at 42 mm: cubic ~ (1/42)^4 * 10 ~ 3e-6,
    # linear ~ (1 mm)^2/8 * 20/h^2 ~ 1.4e-3 relative.
    rel = 1e-4 if method == "bspline" else 2e-3
    for dx in (0.0, 0.01, -0.02):
        np.testing.assert_allclose(evaluate(model, dx, h)[:2], evaluate(dipole, dx, h)[:2],
                                   rtol=rel, atol=1e-9)


def test_force_table_gives_nan_outside_and_declares_its_range():
    h_tab, F_tab = dipole_table()
    model = build_magnet(MagnetParams(force_table_h_m=h_tab, force_table_F_N=F_tab))
    for h in (0.029, 0.081):
        F_x, F_y, _ = evaluate(model, 0.001, h)
        assert math.isnan(F_x) and math.isnan(F_y)
    h_var = model.inputs[model.index("inputs", "magnet.h")]
    assert (h_var.min, h_var.max) == (h_tab[0], h_tab[-1])


def test_interface_metadata():
    model = build_magnet()
    assert model.name == "Magnet" and model.x.numel() == 0 and not model.states
    assert [v.name for v in model.inputs] == ["magnet.dx", "magnet.h", "magnet.dpsi"]
    assert [v.name for v in model.outputs] == ["magnet.F_x", "magnet.F_y", "magnet.T"]
    assert [v.unit for v in model.outputs] == ["N", "N", "N.m"]
    for v in model.variables:
        assert v.unit and v.description and v.nominal and v.nominal > 0
        assert math.isfinite(v.min) and math.isfinite(v.max)   # every range declared


@pytest.mark.parametrize("kwargs, match", [
    ({"moment_rotor_A_m2": -1.5}, "moment_rotor_A_m2"),
    ({"moment_stator_A_m2": float("nan")}, "moment_stator_A_m2"),
    ({"e_s_m": 0.0}, "e_s_m"),
    ({"torque_max_Nm": "15"}, "torque_max_Nm"),
    ({"force_table_h_m": (0.03, 0.04, 0.05, 0.06)}, "together"),
    ({"force_table_h_m": (0.03, 0.04, 0.04, 0.06), "force_table_F_N": (4, 3, 2, 1)},
     "strictly increasing"),
    ({"force_table_h_m": (0.03, 0.04, 0.05, 0.06), "force_table_F_N": (4, 3, -2, 1)},
     r"force_table_F_N\[2\]"),
    ({"force_table_h_m": (0.03, 0.04, 0.05), "force_table_F_N": (4, 3, 2, 1)}, "3 h values"),
    ({"force_table_h_m": (0.03, 0.04, 0.05), "force_table_F_N": (4, 3, 2)}, "at least 4"),
    ({"force_table_method": "cubic"}, "force_table_method"),
])
def test_bad_parameters_are_parameter_errors(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        MagnetParams(**kwargs)
