"""The composed plant (capsule + tissue + magnet) against balances computed another way.

References, none of them the plant's own code:
- static equilibrium: brentq on F_my(h(delta)) - m g = F_n,static(delta), with the coaxial
  dipole closed form and the bed's static closed form ``L int z_c ds / (sum 1/k_i + 1/k_pen)``
  by scipy quadrature;
- steady following (linear and pan): the magnetic force from the gradient of the dipole energy
  (by hand below) balances the tissue's resistance from the independent steady-state solver
  ``lapcam.models.tissue_steady`` (a march in s, no grid, no penalty layer).
"""

import math
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from lapcam.models.base import simulate
from lapcam.models.capsule import CapsuleParams
from lapcam.models.errors import ParameterError
from lapcam.models.magnet import MagnetParams, build_magnet
from lapcam.models.parameters import SPECIMEN_AREA_M2
from lapcam.models.plant import PlantParams, build_plant, rest_state
from lapcam.models.tissue import build_tissue, friction_coefficient
from lapcam.models.tissue_steady import steady_contact
from scipy.integrate import quad
from scipy.optimize import brentq

MU0 = 4e-7 * math.pi
D, H = 0.010, 0.026          # stator gap and wall thickness of the default case [m]


def dipole_force_on_rotor(m_r, m_s, dx, h):
    """(F_x, F_y) [N] = grad_r U, U = -mu0 m_r m_s / (4 pi) (3 h^2/rho^5 - 1/rho^3), by hand."""
    rho2 = dx * dx + h * h
    rho5 = rho2 ** 2.5
    c = -MU0 * m_r * m_s / (4 * math.pi)
    return (c * 3 * dx / rho5 * (1 - 5 * h * h / rho2),
            c * 3 * h / rho5 * (3 - 5 * h * h / rho2))


def static_normal_force_N(tp, delta):
    """L * int z_c(s) ds / (sum 1/k_i + 1/k_pen), z_c = delta - (r - sqrt(r^2 - s^2)) [N]."""
    r, L = tp.radius_m, tp.length_m
    if delta <= 0:
        return 0.0
    a = math.sqrt(r * r - (r - delta) ** 2)
    area, _ = quad(lambda s: delta - (r - math.sqrt(r * r - s * s)), -a, a, epsabs=0,
                   epsrel=1e-12)
    k = np.array(tp.chain.stiffness_N_per_m) / SPECIMEN_AREA_M2
    k_static = 1.0 / np.sum(1.0 / k)
    # The penalty layer is a spring k_pen = penalty_factor * k_static in series with the bed.
    return L * area / (1.0 / k_static + 1.0 / (tp.penalty_factor * k_static))


def gap_to_h(params, delta):
    return H + D + params.magnet.e_s_m + params.magnet.e_r_m - delta


@pytest.fixture(scope="module")
def plant():
    params = PlantParams()
    return params, build_plant(params)


@pytest.fixture(scope="module")
def settled(plant):
    """The plant under constant D = 10 mm, H = 26 mm, integrated for 150 s from the capsule
    at delta = 0 on undeformed tissue (not from the model's start, which is already at rest)."""
    params, model = plant
    t = np.array([0.0, 50.0, 100.0, 150.0])
    u = np.array([D, 0.0, 0.0, H])
    # rtol 1e-8: the equilibrium is checked to 1 %, the settling to 1e-5.
    return simulate(model, t, lambda _t: u, x0=np.zeros(model.x.numel()), rtol=1e-8,
                    atol=1e-10)


def reference_equilibrium(params, D_m=D, H_m=H):
    """(delta, F_n) solving F_my(h(delta)) - m g = F_n,static(delta) with brentq."""
    tp, mp = params.tissue, params.magnet
    weight = params.capsule.mass_kg * params.capsule.g_m_per_s2

    def residual(delta):
        h = H_m + D_m + mp.e_s_m + mp.e_r_m - delta
        pull = 3 * MU0 * mp.moment_stator_A_m2 * mp.moment_rotor_A_m2 / (2 * math.pi * h ** 4)
        return pull - weight - static_normal_force_N(tp, delta)

    delta_ref = brentq(residual, 1e-7, 0.5 * tp.radius_m, xtol=1e-14)
    return delta_ref, static_normal_force_N(tp, delta_ref)


def test_static_equilibrium_matches_the_independent_balance(plant, settled):
    params, model = plant
    weight = params.capsule.mass_kg * params.capsule.g_m_per_s2
    delta_ref, F_ref = reference_equilibrium(params)
    delta, F_c = settled["plant.delta"][-1], settled["plant.F_c"][-1]
    print(f"equilibrium at D = 10 mm: plant delta = {delta * 1e3:.4f} mm, F_c = {F_c:.4f} N, "
          f"h = {settled['plant.h'][-1] * 1e3:.3f} mm; reference delta = {delta_ref * 1e3:.4f} "
          f"mm, F_n = {F_ref:.4f} N")
    # Settled: the slowest element (tau_4 = 10 s) decays by exp(-5) over the last 50 s, so a
    # change below 1e-5 delta there leaves less than 1e-7 delta still to come.
    assert abs(settled["plant.delta"][-1] - settled["plant.delta"][-2]) < 1e-5 * delta
    # The 40-cell bed's static F_n differs from the integral by <= 0.8 % over delta =
    # 0.5-1.5 mm (measured: the mesh's quadrature error at the contact edges), which moves
    # delta by about 2/3 of that (F_n ~ delta^1.5); 1 % on delta. F_c follows the magnet,
    # whose stiffness 4F/h ~ 200 N/m against the bed's ~3000 N/m shrinks that error below
    # 0.05 %; 0.1 % on F_c.
    assert delta == pytest.approx(delta_ref, rel=1e-2)
    assert F_c == pytest.approx(F_ref, rel=1e-3)
    # At rest the bed follows the capsule wherever z_c > 0, so the contact arc is the
    # geometric 2 r asin(a/r), a = sqrt(r^2 - (r - delta)^2); the bed finds its edges between
    # cell centres: within one cell width (2r/n_cells) in total.
    r = params.tissue.radius_m
    arc = 2 * r * math.asin(math.sqrt(r * r - (r - delta) ** 2) / r)
    assert abs(settled["plant.contact_length"][-1] - arc) < 2 * r / params.tissue.n_cells
    # Newton at rest: pull - weight - contact = 0, and h is the gap geometry.
    assert settled["plant.F_m"][-1] - weight == pytest.approx(F_c, rel=1e-6)
    assert settled["plant.h"][-1] == pytest.approx(gap_to_h(params, delta), rel=1e-12)


def test_start_values_are_the_rest_state_the_plant_settles_to(plant, settled):
    _, model = plant
    x0 = model.x0()
    u = np.array([v.start for v in model.inputs])
    xdot = np.array(model.function()(x0, u, model.p0())[0]).ravel()
    # States are order 1 (mm, mm/s, rad, rad/s): a rest state has derivatives ~ 0.
    assert np.max(np.abs(xdot)) < 1e-6
    i = model.index("states", "capsule.delta_mm")
    # The integration from delta = 0 has 1e-7 of the slow creep still to go (see above) and
    # the bed's upwind smoothing diffusion (rate ~1e-5 1/s) not yet settled: 1e-5.
    assert x0[i] * 1e-3 == pytest.approx(settled["plant.delta"][-1], rel=1e-5)


@pytest.mark.parametrize("D_m", [0.004, 0.020])
def test_rest_state_at_other_gaps_matches_the_independent_balance(plant, D_m):
    params, model = plant
    x = rest_state(model, build_tissue(params.tissue), build_magnet(params.magnet),
                   u=[D_m, 0.0, 0.0, H])
    y = np.array(model.function()(x, [D_m, 0.0, 0.0, H], model.p0())[1]).ravel()
    delta_ref, F_ref = reference_equilibrium(params, D_m=D_m)
    delta = y[model.index("outputs", "plant.delta")]
    F_c = y[model.index("outputs", "plant.F_c")]
    print(f"rest at D = {D_m * 1e3:.0f} mm: delta {delta * 1e3:.4f} mm (reference "
          f"{delta_ref * 1e3:.4f}), F_c {F_c:.4f} N (reference {F_ref:.4f})")
    # Tolerances as for the integrated equilibrium (the 40-cell mesh's quadrature error).
    assert delta == pytest.approx(delta_ref, rel=1e-2)
    assert F_c == pytest.approx(F_ref, rel=1e-3)


def test_no_rest_state_when_the_pull_cannot_hold_the_capsule(plant):
    params, model = plant
    # D = 60 mm: h = 102 mm, pull 0.16 N < weight 0.49 N: the capsule falls.
    assert rest_state(model, build_tissue(params.tissue), build_magnet(params.magnet),
                      u=[0.060, 0.0, 0.0, H]) is None


def moving_stator_run(model, x0, speed_m_per_s, yaw_rate_rad_per_s, t_end_s):
    """Integrate the plant with the stator moving at a constant speed and yaw rate.

    x_s and psi_s become two extra states (x_s' = V, psi_s' = Omega), so the stator moves
    smoothly rather than in zero-order-hold steps. Returns the states at t_end - 1 s and t_end.
    """
    f = model.function()
    nx = model.x.numel()
    X = ca.SX.sym("X", nx + 2)
    u = ca.vertcat(D, X[nx], X[nx + 1], H)
    ode = ca.vertcat(f(X[:nx], u, model.p0())[0], speed_m_per_s, yaw_rate_rad_per_s)
    integrator = ca.integrator("moving", "cvodes", {"x": X, "ode": ode}, 0.0,
                               [t_end_s - 1.0, t_end_s], {"reltol": 1e-8, "abstol": 1e-10})
    xf = np.array(integrator(x0=np.concatenate([x0, [0.0, 0.0]]))["xf"])
    outputs = []
    for k in range(2):
        y = np.array(f(xf[:nx, k], [D, xf[nx, k], xf[nx + 1, k], H], model.p0())[1]).ravel()
        outputs.append((xf[:, k], {v.name: y[i] for i, v in enumerate(model.outputs)}))
    return outputs


def settled_state(model, settled):
    return np.array([settled[v.name][-1] for v in model.states])


def test_capsule_follows_a_moving_stator_and_the_lateral_forces_balance(plant, settled):
    params, model = plant
    tp, mp = params.tissue, params.magnet
    V = 0.020  # m/s
    (_, y1), (x2, y2) = moving_stator_run(model, settled_state(model, settled), V, 0.0, 4.0)
    i_v = model.index("states", "capsule.v_x_mm_per_s")
    v_x = x2[i_v] * 1e-3
    x_s = x2[-2]
    lag = x_s - y2["plant.x"]
    delta = y2["plant.delta"]
    h = gap_to_h(params, delta)
    print(f"following at {V * 1e3:.0f} mm/s: lag {lag * 1e3:.3f} mm, delta {delta * 1e3:.4f} mm, "
          f"F_c {y2['plant.F_c']:.4f} N, F_x {y2['plant.F_x']:.4f} N")
    # Steady: speed equal to the stator's, lag and indentation no longer changing.
    assert v_x == pytest.approx(V, rel=1e-4)
    assert y2["plant.delta"] == pytest.approx(y1["plant.delta"], rel=1e-4)
    assert 0 < lag < 0.01

    ref = steady_contact(tp, delta, V)
    r = tp.radius_m
    thF, thB = ref.theta_F_rad, ref.theta_B_rad
    F_s = tp.length_m * tp.fluid_viscosity_Pa_s * V / tp.fluid_film_m * r * (
        0.5 * (thF + thB) + 0.25 * (math.sin(2 * thF) + math.sin(2 * thB)))   # Eq. 3
    F_f = friction_coefficient(V, tp.mu_static, tp.mu_dynamic,
                               tp.friction_smoothing_speed_m_per_s) * ref.F_n_N
    F_mx, F_my = dipole_force_on_rotor(mp.moment_rotor_A_m2, mp.moment_stator_A_m2, lag, h)
    weight = params.capsule.mass_kg * params.capsule.g_m_per_s2
    # Momentum balance at constant speed. Tolerances: the plant's 40-cell bed is within 0.9 %
    # of the steady solver on F_p and 0.4 % on F_n at 10-100 mm/s (measured); 1.5 % on the
    # total resistance, 1 % on the normal force.
    assert F_mx == pytest.approx(ref.F_p_N + F_f + F_s, rel=1.5e-2)
    assert F_my - weight == pytest.approx(ref.F_n_N, rel=1e-2)
    # and the plant's own outputs say the same (the wiring: F_c is the tissue's F_n)
    assert y2["plant.F_x"] == pytest.approx(F_mx, rel=1e-4)
    assert y2["plant.F_c"] == pytest.approx(F_my - weight, rel=1e-4)


def test_capsule_follows_a_turning_stator_and_the_torques_balance(plant, settled):
    params, model = plant
    tp, mp = params.tissue, params.magnet
    Omega = math.pi / 4  # rad/s, inside the paper's pi/6..pi
    (_, y1), (x2, y2) = moving_stator_run(model, settled_state(model, settled), 0.0, Omega, 5.0)
    omega = x2[model.index("states", "capsule.omega_rad_per_s")]
    dpsi = x2[-1] - y2["plant.psi"]
    delta = y2["plant.delta"]
    h = gap_to_h(params, delta)
    assert omega == pytest.approx(Omega, rel=1e-4)
    assert y2["plant.delta"] == pytest.approx(y1["plant.delta"], rel=1e-4)
    assert abs(y2["plant.x"]) < 1e-9   # symmetric slices: no net lateral force

    # Steady torque of the slice beds, slice by slice from the steady solver (v_m = Omega l_m).
    M = tp.n_slices
    l = -tp.length_m / 2 + tp.length_m / M * (np.arange(M) + 0.5)
    T_ref = F_n_ref = 0.0
    for l_m in l:
        v_m = Omega * l_m
        ref = steady_contact(tp, delta, v_m)
        r = tp.radius_m
        thF, thB = ref.theta_F_rad, ref.theta_B_rad
        F_s = tp.length_m * tp.fluid_viscosity_Pa_s * v_m / tp.fluid_film_m * r * (
            0.5 * (thF + thB) + 0.25 * (math.sin(2 * thF) + math.sin(2 * thB)))
        F_f = friction_coefficient(v_m, tp.mu_static, tp.mu_dynamic,
                                   tp.friction_smoothing_speed_m_per_s) * ref.F_n_N
        T_ref += l_m * (ref.F_p_N + F_f + F_s) / M     # each slice carries L/M of the length
        F_n_ref += ref.F_n_N / M
    T_m = mp.torque_max_Nm * (mp.torque_h_ref_m / h) ** 3 * math.sin(dpsi)
    _, F_my = dipole_force_on_rotor(mp.moment_rotor_A_m2, mp.moment_stator_A_m2, 0.0, h)
    weight = params.capsule.mass_kg * params.capsule.g_m_per_s2
    print(f"panning at {Omega:.3f} rad/s: yaw lag {math.degrees(dpsi):.2f} deg, torque "
          f"{T_m * 1e3:.3f} mN.m (steady solver {T_ref * 1e3:.3f}), F_c {y2['plant.F_c']:.4f} N")
    # Angular momentum balance at constant rate. The 40-cell bed's F_p is 1.0 % low at this
    # depth (0.87 mm) and slice speed (16 mm/s) (measured against the steady solver); the
    # torque balance is 1.2 % off at 40 cells and 0.2 % at 80 (measured: the mesh, not the
    # wiring); 2 % on the torque, 1 % on the normal force.
    assert dpsi > 0
    assert T_m == pytest.approx(T_ref, rel=2e-2)
    assert F_my - weight == pytest.approx(F_n_ref, rel=1e-2)


def test_interface(plant):
    params, model = plant
    assert model.name == "Plant"
    assert [v.name for v in model.inputs] == ["plant.D", "plant.x_s", "plant.psi_s", "plant.H"]
    names = [v.name for v in model.outputs]
    for needed in ("plant.F_c", "plant.h", "plant.contact_length", "plant.x", "plant.psi"):
        assert needed in names
    tissue = build_tissue(params.tissue)
    assert model.x.numel() == 6 + tissue.x.numel()
    assert [v.name for v in model.states[6:]] == [v.name for v in tissue.states]
    assert model.states[0].name == "capsule.x_mm"
    assert model.inputs[3].start == 0.026
    for v in model.variables:
        assert v.unit and v.description
        assert math.isfinite(v.min) and math.isfinite(v.max)   # every range declared
    for v in model.states:
        assert v.nominal == 1.0      # states are scaled (mm, mm/s, rad, rad/s)


def test_measured_force_table_plant_declares_its_range_and_fails_outside():
    h_tab = tuple(np.linspace(0.040, 0.060, 21))
    mp0 = MagnetParams()
    table = MagnetParams(force_table_h_m=h_tab,
                         force_table_F_N=tuple(mp0.coaxial_force_N(h) for h in h_tab))
    model = build_plant(PlantParams(magnet=table))
    h_var = model.outputs[model.index("outputs", "plant.h")]
    assert (h_var.min, h_var.max) == (0.040, 0.060)
    f = model.function()
    inside = np.array(f(model.x0(), [D, 0, 0, H], model.p0())[0]).ravel()
    outside = np.array(f(model.x0(), [0.050, 0, 0, H], model.p0())[0]).ravel()  # h = 92 mm
    assert np.all(np.isfinite(inside))
    assert math.isnan(outside[model.index("states", "capsule.v_y_mm_per_s")])


@pytest.mark.parametrize("kwargs, match", [
    ({"capsule": CapsuleParams(radius_m=0.010)}, "radius_m"),
    ({"capsule": CapsuleParams(length_m=0.060)}, "length_m"),
    ({"magnet": "strong"}, "magnet"),
])
def test_bad_parameters_are_parameter_errors(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        PlantParams(**kwargs)


def test_tissue_geometry_must_match_the_capsule():
    tissue = replace(PlantParams().tissue, radius_m=0.011)
    with pytest.raises(ParameterError, match="radius_m"):
        PlantParams(tissue=tissue)
