"""The balance rig (models/rig.py) on the tissue bed, against independent references.

References: the closed-form static depth (F_load = L A_seg(delta) / sum 1/k_i), the
quasi-static rigid-contact creep (models/rig.quasi_static_creep: no penalty, no grid, no
inertia), the rig's own equations (pass-through of the commands, no algebraic loop), and the
eigenvalues of the linearised rig + tissue (does the rig ring?).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from lapcam.models.base import simulate
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import chain_for_load, table1
from lapcam.models.rig import (
    RigParams,
    build_rig,
    compose_rig_tissue,
    quasi_static_creep,
    ringing_margin,
    static_depth_m,
)
from lapcam.models.tissue import TissueParams, build_tissue, static_state
from lapcam.models.tissue_steady import static_normal_force_N


def composed(load_N, eta_reading="kNs_per_m"):
    tissue_params = TissueParams(chain=chain_for_load(load_N, table1(eta_reading)), n_slices=1)
    model = compose_rig_tissue(build_rig(RigParams(load_N=load_N)), build_tissue(tissue_params))
    return model, tissue_params


def equilibrium(model, tissue_params, load_N):
    """The composed model's static equilibrium (Newton on its ODE at v = omega = 0)."""
    d0 = static_depth_m(tissue_params, load_N)
    x0 = np.concatenate([[1e3 * d0, 0.0], static_state(tissue_params, d0)])
    u_p = ca.DM(np.concatenate([[load_N, 0.0, 0.0], model.p0()]))
    f = ca.Function("f", [model.x], [ca.substitute(model.ode, ca.vertcat(model.u, model.p), u_p)])
    x = np.array(ca.rootfinder("rig_eq", "newton", f, {"abstol": 1e-12})(x0)).ravel()
    J = np.array(ca.Function("J", [model.x], [ca.jacobian(f(model.x), model.x)])(x))
    assert np.max(np.abs(np.array(f(x)))) < 1e-8      # a true equilibrium (mm/s, mm/s^2)
    return x, J


@pytest.mark.parametrize("load_N", [0.5, 2.0, 5.0])
def test_static_depth_is_where_the_static_force_equals_the_load(load_N):
    model, params = composed(load_N)
    x, _ = equilibrium(model, params, load_N)
    delta = 1e-3 * x[0]
    r = params.radius_m
    # At the rig's equilibrium F_n = F_load exactly; the closed form at that depth must give
    # F_load up to the two known differences (the bound of test_tissue's static test): the
    # penalty layer in series (factor 1 / (1 + 1/penalty_factor)) and the quadrature of the two
    # contact-edge cells, at most 2 m h^2 / 8 / A_seg relative (m the surface slope at the edge).
    closed = static_normal_force_N(params, delta) / (1 + 1 / params.penalty_factor)
    a = math.sqrt(r * r - (r - delta) ** 2)
    area = r * r * math.asin(a / r) - a * (r - delta)
    h = 2 * r / params.n_cells
    tol = 2 * (a / (r - delta)) * h * h / 8 / area
    assert closed == pytest.approx(load_N, rel=tol)
    assert x[1] == pytest.approx(0.0, abs=1e-9)        # at rest [mm/s]


def test_creep_through_the_rig_follows_the_quasi_static_reference():
    load = 2.0
    model, params = composed(load)
    t = np.array([0.0, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0])
    out = simulate(model, t, lambda _t: [load, 0.0, 0.0], rtol=1e-8, atol=1e-8)
    ref = quasi_static_creep(params, load, t, n_points=400)
    # From 0.1 s on (the rig's inertia and the penalty layer matter only in the first ms: the
    # rig's fast time constant m/C ~ 1 ms): the differences are the penalty layer (0.1 % of the
    # compliance), the edge-cell quadrature (<= 0.3 % in force at 1 mm, 0.2 % in depth since
    # F ~ delta^1.5); the reference's own sampling error is < 2e-5 (400, 800 and 1600 points
    # agree to that). 1 % is 3x the first two together (measured: 0.2-0.5 %).
    np.testing.assert_allclose(out["rig.delta"][1:], ref[1:], rtol=0.01)
    # the creep is monotonic (a dead weight on a Voigt chain never lifts) and below the static
    # depth, which it approaches at the rate of the slowest element (tau_4 = 10 s)
    assert np.all(np.diff(out["rig.delta"]) > 0)
    assert out["rig.delta"][-1] < static_depth_m(params, load)
    # the rig carries its load: F_n = F_load - m delta''. From 0.5 s on the creep decelerates
    # by < 0.4 mm/s^2 (measured), so m |delta''| < 1e-4 N with m = 0.25 kg: 1e-4 relative
    np.testing.assert_allclose(out["tissue.F_n"][3:], load, rtol=1e-4)


@pytest.mark.parametrize("eta_reading", ["kNs_per_m", "tau_s"])
@pytest.mark.parametrize("load_N", [0.5, 1.0, 5.0])
def test_rig_is_stable_and_rings_only_where_the_margin_says(load_N, eta_reading):
    """Eigenvalues of the linearised rig + tissue at the static state: all stable; oscillatory
    modes exactly where ringing_margin < 1 (the mass on the penalty spring), and those decay
    within 3 ms (so they cannot show on the 10 ms output grid)."""
    model, params = composed(load_N, eta_reading)
    _, J = equilibrium(model, params, load_N)
    ev = np.linalg.eigvals(J)
    assert ev.real.max() < 0
    oscillatory = ev[np.abs(ev.imag) > 1e-6 * np.abs(ev)]   # beyond eigensolver round-off
    margin = ringing_margin(params, RigParams(load_N=load_N), load_N)
    if margin > 1.5:   # the estimate uses the static contact width: 50 % clear of the boundary
        assert oscillatory.size == 0
    elif margin < 0.5:
        assert oscillatory.size == 2
    if oscillatory.size:
        assert np.all(-1.0 / oscillatory.real < 3e-3)


def test_rig_passes_the_commands_and_has_no_algebraic_loop():
    rig = build_rig(RigParams(load_N=3.0))
    f = rig.function()
    x = [1.2, -0.5]                                    # mm, mm/s
    u = [3.0, 0.05, 0.7, 2.5]                          # F_load, v_cmd, omega_cmd, F_n
    xdot, y = (np.array(v).ravel() for v in f(x, u, rig.p0()))
    m = 0.050 + 3.0 / 9.81
    assert xdot[0] == pytest.approx(-0.5)
    assert xdot[1] == pytest.approx(1e3 * (3.0 - 2.5) / m, rel=1e-12)   # mm/s^2
    assert list(y) == pytest.approx([1.2e-3, 0.05, 0.7, -0.5e-3], rel=1e-15)
    # rig.delta depends on the state only: the loop rig -> tissue -> rig is not algebraic
    assert not ca.depends_on(rig.y[0], rig.u)
    assert [v.name for v in rig.inputs] == ["rig.F_load", "rig.v_cmd", "rig.omega_cmd", "rig.F_n"]
    assert rig.index("states", "rig.delta_mm") == 0
    assert rig.inputs[0].start == 3.0


def test_damper_opposes_sinking():
    rig = build_rig(RigParams(damping_Ns_per_m=10.0))
    xdot, _ = rig.function()([0.0, 2.0], [1.0, 0, 0, 1.0], rig.p0())
    m = 0.050 + 1.0 / 9.81
    assert float(xdot[1]) == pytest.approx(-1e3 * 10.0 * 2e-3 / m, rel=1e-12)


@pytest.mark.parametrize("field,value", [("frame_mass_kg", 0.0), ("damping_Ns_per_m", -1.0),
                                         ("load_N", float("nan")), ("radius_m", -0.01)])
def test_bad_rig_parameters_name_the_field(field, value):
    with pytest.raises(ParameterError, match=field):
        RigParams(**{field: value})


def test_static_depth_rejects_impossible_loads():
    params = TissueParams(chain=table1()[2.0], n_slices=1)
    with pytest.raises(ParameterError, match="load"):
        static_depth_m(params, 0.0)
    with pytest.raises(ParameterError, match="radius"):
        static_depth_m(params, 1e4)
