"""Tissue bed under the capsule (docs/models.md 2.2) against its independent references.

References: the static closed form ``F_n = L * A_seg(delta) / sum_i(1/k_i)`` (circular-segment
area), the independent steady-state marching solver ``lapcam.models.tissue_steady`` (rigid
contact, no grid, no penalty), mirror symmetry, and the slice decomposition of pan motion.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from lapcam.models.base import simulate
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import SPECIMEN_AREA_M2, VoigtChain, table1
from lapcam.models.tissue import (
    TISSUE_FMU_GRID,
    UPWIND_SMOOTHING_M_PER_S,
    TissueParams,
    build_tissue,
    friction_coefficient,
    inner_faces_m,
    static_state,
)
from lapcam.models.tissue_steady import (
    delta_for_normal_force,
    static_normal_force_N,
    steady_contact,
)
from scipy.integrate import quad
from scipy.optimize import brentq

CHAIN_2N = table1()[2.0]


def steady_outputs(model, delta_m, v_m_per_s, omega_rad_per_s=0.0, x0=None):
    """Outputs of the time-domain model after it has reached its steady state.

    Moving at speed v, every cell's state depends only on the cells upstream, so the whole grid
    [-S, S] is refreshed after a transit time 2S/|v|; six half-width transits (3 full ones) leave
    no trace of the start. At rest the slowest mode is element 4 (tau_4 = 10 s): 200 s leave
    exp(-20) of the start.
    """
    params = model.metadata["params"]
    speed = max(abs(v_m_per_s), abs(omega_rad_per_s) * params.length_m / 2)
    t_end = 200.0 if speed == 0 else min(200.0, 6 * params.half_width_m / speed)
    out = simulate(model, [0.0, 0.9 * t_end, t_end],
                   lambda t: [delta_m, v_m_per_s, omega_rad_per_s], x0=x0, rtol=1e-9, atol=1e-9)
    return {name: values[-1] for name, values in out.items()} | {
        "drift_F_n": out["tissue.F_n"][-1] - out["tissue.F_n"][-2]}


@pytest.fixture(scope="module")
def linear_model():
    """Default grid, linear motion only (all pan slices are identical at omega = 0)."""
    return build_tissue(TissueParams(chain=CHAIN_2N, n_slices=1))


# (1) -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("delta_mm", [0.5, 1.0, 2.0])
def test_static_normal_force_matches_closed_form(linear_model, delta_mm):
    params = linear_model.metadata["params"]
    delta = delta_mm * 1e-3
    out = steady_outputs(linear_model, delta, 0.0)
    r, L = params.radius_m, params.length_m
    # The penalty layer (stiffness k_pen = penalty_factor * k_static) is a spring in series with
    # the bed, so the static pressure is exactly z_c / (sum 1/k_i + 1/k_pen): F_n is the closed
    # form times 1 / (1 + 1/penalty_factor) (-0.1 % at the default 1000). That factor is applied;
    # what remains is the quadrature of the two cells that hold the contact edges: over a cell
    # of width h where z_c is linear with slope m, max(mean z_c, 0) differs from mean max(z_c, 0)
    # by at most m h / 8, so the relative error is at most 2 * m h^2 / 8 / A_seg.
    expected = static_normal_force_N(params, delta) / (1 + 1 / params.penalty_factor)
    a = math.sqrt(r * r - (r - delta) ** 2)
    area = r * r * math.asin(a / r) - a * (r - delta)
    h = 2 * r / params.n_cells
    m = a / (r - delta)
    tol = 2 * m * h * h / 8 / area
    assert out["tissue.F_n"] == pytest.approx(expected, rel=tol)
    # symmetric contact: no drag, edges at +-a. The edges come from the secant of the open gap
    # (= z_c outside the contact) through the two nearest cells outside, the nearer within h of
    # the edge: its error is at most z_c'' h^2 / |z_c'| (z_c'' = r^2/(r-delta)^3 there), with
    # 10 % added for the cell means of z_c (they differ from point values by z_c'' h^2 / 24).
    assert abs(out["tissue.F_p"]) < 1e-9 * out["tissue.F_n"]  # mirror-symmetric grid: round-off
    tol_edge = 1.1 * r * r / (r - delta) ** 3 * h * h / m
    assert out["tissue.s_F"] == pytest.approx(a, abs=tol_edge)
    assert out["tissue.s_B"] == pytest.approx(-a, abs=tol_edge)
    arc = 2 * r * math.asin(a / r)
    assert out["tissue.arc"] == pytest.approx(arc, abs=2 * tol_edge / math.sqrt(1 - (a / r) ** 2))
    # every element of a cell carries the same pressure: k_i u_i is the same for all i (this
    # also checks that the structured state names map to the right states)
    # Tolerance: the start has relaxed to exp(-20); what remains is the upwind smoothing v_0,
    # which at rest leaves a numerical dissipation of rate v_0/h against element 4's relaxation
    # rate k_4/c_4: a relative disturbance of at most (v_0/h) / (k_4/c_4) of the peak pressure.
    k = params.k_Pa_per_m
    p_peak = params.static_bed_stiffness_Pa_per_m * delta
    slowest = min(E / eta for E, eta in zip(CHAIN_2N.stiffness_N_per_m,
                                            CHAIN_2N.viscosity_Ns_per_m))
    tol_Pa = UPWIND_SMOOTHING_M_PER_S / h / slowest * p_peak
    for j in range(1, params.n_cells + 2 * params.n_outer_cells + 1, 3):
        ku = [k[i] * out[f"tissue.u{i + 1}[{j}]"] * 1e-3 for i in range(len(k))]
        assert max(ku) - min(ku) < tol_Pa


def test_static_state_is_the_equilibrium_the_model_relaxes_to():
    """static_state() is a fixed point of the ODE and the state that 200 s of rest reach."""
    params = TissueParams(chain=CHAIN_2N, n_slices=2)
    model = build_tissue(params)
    delta = 1e-3
    x_static = static_state(params, delta)
    xdot, _ = model.function()(x_static, [delta, 0.0, 0.0], model.p0())
    # static_state leaves out the contact smoothing, which adds at most p_eps/2 to a cell's
    # pressure; the fastest dashpot turns that into a rate (p_eps/2)/c_min [m/s], here in mm/s
    c_min = min(params.c_Pa_s_per_m)
    assert np.abs(np.array(xdot)).max() < params.contact_smoothing_Pa / 2 / c_min / 1e-3
    out = steady_outputs(model, delta, 0.0)
    x_end = np.array([out[v.name] for v in model.states])
    # the integrated state differs by the same smoothing (at most p_eps/2/k_min, in mm) and by
    # the upwind smoothing at rest (v_0/h over k_4/c_4 of the peak deflection)
    k_min = min(params.k_Pa_per_m)
    bound = params.contact_smoothing_Pa / 2 / k_min / 1e-3 \
        + UPWIND_SMOOTHING_M_PER_S * params.n_cells / (2 * params.radius_m) \
        / min(E / eta for E, eta in zip(CHAIN_2N.stiffness_N_per_m, CHAIN_2N.viscosity_Ns_per_m)) \
        * np.abs(x_static).max()
    assert np.abs(x_end - x_static).max() < bound


# (2) -------------------------------------------------------------------------------------------
def test_static_closed_form_is_the_integral_of_the_relaxed_bed():
    """The segment-area closed form equals L * int z_c / sum(1/k) ds computed by quadrature."""
    params = TissueParams(chain=CHAIN_2N)
    r, L = params.radius_m, params.length_m
    compliance = sum(SPECIMEN_AREA_M2 / E for E in CHAIN_2N.stiffness_N_per_m)
    for delta in (0.3e-3, 1e-3, 3e-3):
        a = math.sqrt(r * r - (r - delta) ** 2)
        numeric = L * quad(lambda s: delta - (r - math.sqrt(r * r - s * s)), -a, a,
                           epsabs=0, epsrel=1e-13)[0] / compliance
        assert static_normal_force_N(params, delta) == pytest.approx(numeric, rel=1e-11)


def test_steady_solver_tends_to_the_static_limit_as_v_goes_to_zero():
    """The marching solver at v -> 0 converges to p = z_c / sum(1/k_i) (first order in v).

    At small v every element lags by v * tau_i behind the quasi-static deflection p/k_i, so the
    deviation from the static closed form is O(v * tau_4 / a): it must fall ~10x per decade.
    """
    params = TissueParams(chain=CHAIN_2N)
    delta = 1e-3
    static = static_normal_force_N(params, delta)
    errors = []
    for v in (1e-4, 1e-5, 1e-6):
        contact = steady_contact(params, delta, v)
        errors.append(abs(contact.F_n_N / static - 1))
        a = math.sqrt(params.radius_m ** 2 - (params.radius_m - delta) ** 2)
        lag = v * max(CHAIN_2N.retardation_time_s) / a
        assert errors[-1] < 2 * lag            # within the first-order lag bound
        assert abs(contact.F_p_N) < 2 * lag * static
    assert errors[1] < errors[0] / 5 and errors[2] < errors[1] / 5
    assert steady_contact(params, delta, 0.0).F_n_N == static


# (3) -------------------------------------------------------------------------------------------
def test_time_domain_converges_to_steady_solver_as_n_grows():
    """Max relative error of F_n and F_p over 3 depths x 3 speeds falls with N = 20, 40, 80.

    penalty_factor = 1e4 so that the penalty layer's own error (~1/penalty_factor, a floor
    independent of N) stays below the discretisation error at N = 80. The scheme is second-order
    upwind; at least first-order convergence (halving the error per doubling of N) is required.
    """
    cases = [(d, v) for d in (0.25e-3, 0.5e-3, 1e-3) for v in (0.01, 0.05, 0.1)]
    refs = {c: steady_contact(TissueParams(chain=CHAIN_2N), *c) for c in cases}
    table = []
    for n in (20, 40, 80):
        model = build_tissue(TissueParams(chain=CHAIN_2N, n_cells=n, n_slices=1,
                                          penalty_factor=1e4))
        err = 0.0
        for (delta, v), ref in refs.items():
            out = steady_outputs(model, delta, v)
            err = max(err, abs(out["tissue.F_n"] / ref.F_n_N - 1),
                      abs(out["tissue.F_p"] / ref.F_p_N - 1))
        table.append(err)
    print("convergence (N, max rel error):", list(zip((20, 40, 80), table)))
    assert table[1] < table[0] / 2 and table[2] < table[1] / 2
    assert table[2] < 0.01  # the N = 80 errors measured 0.6 % (F_n) and 0.3 % (F_p)


# (4) -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def models_by_load():
    return {F: build_tissue(TissueParams(chain=table1()[F], n_slices=1)) for F in (1.0, 3.0, 5.0)}


@pytest.mark.parametrize("v_mm_per_s", [10.0, 50.0, 100.0])
@pytest.mark.parametrize("F_n", [1.0, 3.0, 5.0])
def test_default_grid_within_5_percent_of_steady_solver(models_by_load, F_n, v_mm_per_s):
    """At the default N: the depth for a given F_n and the pressure drag, within 5 %.

    Each load uses its own Table I row (docs/models.md 1: a run uses the row of its nominal force).
    """
    model = models_by_load[F_n]
    params = model.metadata["params"]
    v = v_mm_per_s * 1e-3
    ref = delta_for_normal_force(params, F_n, v)

    def residual(delta):
        return steady_outputs(model, delta, v)["tissue.F_n"] - F_n

    delta = brentq(residual, 0.8 * ref.delta_m, 1.25 * ref.delta_m, xtol=1e-12)
    out = steady_outputs(model, delta, v)
    assert abs(out["drift_F_n"]) < 1e-6 * F_n        # it really is a steady state
    dev_delta = delta / ref.delta_m - 1
    dev_drag = out["tissue.F_p"] / ref.F_p_N - 1
    print(f"F_n={F_n} N v={v_mm_per_s} mm/s: delta {delta * 1e3:.4f} mm (ref "
          f"{ref.delta_m * 1e3:.4f}, {dev_delta:+.2%}), F_p {out['tissue.F_p']:.4f} N (ref "
          f"{ref.F_p_N:.4f}, {dev_drag:+.2%})")
    assert abs(dev_delta) < 0.05                      # the issue's requirement
    assert abs(dev_drag) < 0.05                       # the issue's requirement
    # the edges: the front one is geometric (z_c(s_F) = 0); both within 2 cells of the reference
    h = 2 * params.radius_m / params.n_cells
    assert out["tissue.s_F"] == pytest.approx(ref.s_F_m, abs=2 * h)
    assert out["tissue.s_B"] == pytest.approx(ref.s_B_m, abs=2 * h)


# (4b) the Tissue FMU's stretched grid ------------------------------------------------
def test_stretched_faces():
    """sinh faces: span [-r, r] exactly, mirror-symmetric, monotonic, finest at s = 0, and
    neighbouring widths within the map's smooth ratio exp(2 beta / n); stretch 0 is the uniform
    grid the Plant's bed relies on, face for face."""
    r, n, beta = 0.0125, 60, 3.0
    f = inner_faces_m(r, n, beta)
    assert f[0] == -r and f[-1] == r and np.array_equal(f, -f[::-1])
    w = np.diff(f)
    assert (w > 0).all() and np.argmin(w) in (n // 2 - 1, n // 2)
    # the centre cells span xi in [0, 2/n] (n even): r sinh(2 beta / n) / sinh(beta), 0.125 mm
    assert w.min() == pytest.approx(r * math.sinh(2 * beta / n) / math.sinh(beta), rel=1e-12)
    assert (w[1:] / w[:-1]).max() < math.exp(2 * beta / n) * (1 + 1e-9)
    assert np.array_equal(inner_faces_m(r, n, 0.0), np.linspace(-r, r, n + 1))
    params = TissueParams(**TISSUE_FMU_GRID)
    faces = params.cell_faces_m()
    assert len(faces) == TISSUE_FMU_GRID["n_cells"] + 2 * params.n_outer_cells + 1
    assert faces[0] == -params.half_width_m and faces[-1] == params.half_width_m
    outer = np.diff(faces)[-params.n_outer_cells - 1:]   # last inner cell, then the outer ones
    assert (outer[1:] > outer[:-1]).all()                   # growing away from the capsule


def test_stretched_grid_static_force_matches_closed_form():
    """As test (1) on the stretched grid: the edge cells' quadrature bound with their own width."""
    params = TissueParams(chain=CHAIN_2N, n_slices=1, **TISSUE_FMU_GRID)
    model = build_tissue(params)
    r = params.radius_m
    s, dx = model.metadata["cell_centres_m"], model.metadata["cell_widths_m"]
    for delta in (0.08e-3, 1e-3):
        out = steady_outputs(model, delta, 0.0)
        expected = static_normal_force_N(params, delta) / (1 + 1 / params.penalty_factor)
        a = math.sqrt(r * r - (r - delta) ** 2)
        area = r * r * math.asin(a / r) - a * (r - delta)
        h = dx[np.argmin(np.abs(np.abs(s) - a))]         # width of the cells holding the edges
        m = a / (r - delta)
        assert out["tissue.F_n"] == pytest.approx(expected, rel=2 * m * h * h / 8 / area)
        assert abs(out["tissue.F_p"]) < 1e-9 * out["tissue.F_n"]  # mirror-symmetric faces


#: Fig. 4(b) at 50 mm/s under 1-5 N with both readings of Table I's eta, and the speed extremes
#: of Fig. 4(a) at 5 N: the operating points of the interaction experiments.
FMU_GRID_CASES = [(reading, F, 50.0) for reading in ("tau_s", "kNs_per_m")
                  for F in (1.0, 2.0, 3.0, 4.0, 5.0)] + \
    [(reading, 5.0, v) for reading in ("tau_s", "kNs_per_m") for v in (10.0, 100.0)]


@pytest.fixture(scope="module")
def fmu_grid_model():
    """The Tissue FMU's grid, one slice; the chain is a run-time parameter (p), as in the FMU."""
    return build_tissue(TissueParams(chain=CHAIN_2N, n_slices=1, **TISSUE_FMU_GRID))


def steady_at_force(model, chain, F_n, v):
    """(depth, outputs) of the model's steady state at normal force F_n and speed v, and the
    steady solver's contact for the same (F_n, v)."""
    params = model.metadata["params"]
    p = model.p0()
    n = chain.n_elements
    p[:n], p[n:2 * n] = chain.stiffness_N_per_m, chain.viscosity_Ns_per_m
    ref = delta_for_normal_force(TissueParams(chain=chain), F_n, v)
    t_end = 6 * params.half_width_m / abs(v)        # three transits (see steady_outputs)

    def run(delta):
        out = simulate(model, [0.0, 0.9 * t_end, t_end], lambda t: [delta, v, 0.0], p=p,
                       x0=static_state(params, delta), rtol=1e-9, atol=1e-9)
        return {name: values[-1] for name, values in out.items()} | {
            "drift_F_n": out["tissue.F_n"][-1] - out["tissue.F_n"][-2]}

    delta = brentq(lambda d: run(d)["tissue.F_n"] - F_n, 0.8 * ref.delta_m, 1.25 * ref.delta_m,
                   xtol=1e-13, rtol=1e-11)
    return delta, run(delta), ref


@pytest.mark.parametrize("reading, F_n, v_mm_per_s", FMU_GRID_CASES)
def test_fmu_grid_within_5_percent_of_steady_solver(fmu_grid_model, reading, F_n, v_mm_per_s):
    """The Tissue FMU's grid: depth and pressure drag within 5 % at every operating
    point of the interaction experiments. The uniform 60-cell grid fails this at 1 N with eta
    read as tau (depth -4.7 %, drag -14.3 %): the contact is 0.08 mm deep, a ~ 1.4 mm wide."""
    chain = table1(reading)[F_n]
    delta, out, ref = steady_at_force(fmu_grid_model, chain, F_n, v_mm_per_s * 1e-3)
    assert abs(out["drift_F_n"]) < 1e-6 * F_n        # it really is a steady state
    dev_delta = delta / ref.delta_m - 1
    dev_drag = out["tissue.F_p"] / ref.F_p_N - 1
    print(f"{reading} F_n={F_n} N v={v_mm_per_s} mm/s: depth {dev_delta:+.2%}, "
          f"drag {dev_drag:+.2%}")
    assert abs(dev_delta) < 0.05                      # the issue's requirement
    assert abs(dev_drag) < 0.05                       # the issue's requirement
    # the edges within 2 local cell widths of the reference
    s, dx = fmu_grid_model.metadata["cell_centres_m"], fmu_grid_model.metadata["cell_widths_m"]
    for name, edge in (("tissue.s_F", ref.s_F_m), ("tissue.s_B", ref.s_B_m)):
        assert out[name] == pytest.approx(edge, abs=2 * dx[np.argmin(np.abs(s - edge))])


def test_stretched_grid_converges_at_1N():
    """The 1 N contact with eta read as tau (0.08 mm deep): the drag error of the stretched grid
    (beta = 3) falls at least 2x per doubling of n = 30, 60, 120 (measured 4.4x and 3.4x:
    second order) and beats the uniform grid of the same n (measured 1.0 % against 11.2 % at
    n = 60). penalty_factor = 1e5: the penalty layer's own compliance is a floor independent of
    n (the bed is ~20x stiffer than statically over the 0.03 s contact transit), measured
    ~2.7 % of this drag at the default 1e3 and ~0.3 % at 1e4, which would hide the grid's
    convergence."""
    chain, F_n, v = table1("tau_s")[1.0], 1.0, 0.05
    beta = TISSUE_FMU_GRID["grid_stretch"]
    errors = {}
    for b, n in [(beta, 30), (beta, 60), (beta, 120), (0.0, 60), (0.0, 120)]:
        model = build_tissue(TissueParams(chain=chain, n_cells=n, grid_stretch=b, n_slices=1,
                                          penalty_factor=1e5))
        _, out, ref = steady_at_force(model, chain, F_n, v)
        errors[b, n] = abs(out["tissue.F_p"] / ref.F_p_N - 1)
    print("1 N drag error (beta, n):", {k: f"{e:.2%}" for k, e in errors.items()})
    assert errors[beta, 60] < errors[beta, 30] / 2 and errors[beta, 120] < errors[beta, 60] / 2
    for n in (60, 120):
        assert errors[beta, n] < errors[0.0, n]


# (5) -------------------------------------------------------------------------------------------
def test_reversing_v_mirrors_the_contact(linear_model):
    fwd = steady_outputs(linear_model, 1e-3, 0.05)
    bwd = steady_outputs(linear_model, 1e-3, -0.05)
    # the grid and the split upwind scheme are exact mirror images: only the integrator's
    # tolerance (1e-9) separates the two runs
    rel = 1e-6
    assert fwd["tissue.F_p"] > 0
    assert bwd["tissue.F_n"] == pytest.approx(fwd["tissue.F_n"], rel=rel)
    for name in ("tissue.F_p", "tissue.F_f", "tissue.F_s", "tissue.F_x"):
        assert bwd[name] == pytest.approx(-fwd[name], rel=rel)
    assert bwd["tissue.s_F"] == pytest.approx(-fwd["tissue.s_B"], rel=rel)
    assert bwd["tissue.s_B"] == pytest.approx(-fwd["tissue.s_F"], rel=rel)
    assert bwd["tissue.theta_F"] == pytest.approx(fwd["tissue.theta_B"], rel=rel)
    # the reference solver mirrors too, and the time-domain drag sign follows it
    ref = steady_contact(linear_model.metadata["params"], 1e-3, -0.05)
    assert ref.F_p_N < 0 and ref.s_F_m < -ref.s_B_m


# (6) -------------------------------------------------------------------------------------------
def test_pan_torque_opposes_rotation_and_equals_the_slice_sum():
    """v = 0, omega > 0: T > 0 (against the rotation), F_x = 0 by symmetry, and T equals the
    sum over slices of l * F_x of a linear-motion bed sliding at omega * l (independent run)."""
    n_slices, omega, delta = 4, 0.5, 1e-3
    pan = build_tissue(TissueParams(chain=CHAIN_2N, n_slices=n_slices))
    out = steady_outputs(pan, delta, 0.0, omega)
    assert out["tissue.T"] > 0
    single = build_tissue(TissueParams(chain=CHAIN_2N, n_slices=1))
    ls = pan.metadata["slice_positions_m"]
    fx = [steady_outputs(single, delta, omega * l)["tissue.F_x"] / n_slices for l in ls]
    # slices at +-l are mirror images: net F_x cancels to the integrator's tolerance
    assert abs(out["tissue.F_x"]) < 1e-6 * max(abs(f) for f in fx)
    assert out["tissue.T"] == pytest.approx(sum(l * f for l, f in zip(ls, fx)), rel=1e-6)


def test_slices_without_pan_equal_linear_motion(linear_model):
    sliced = build_tissue(TissueParams(chain=CHAIN_2N, n_slices=4))
    a = steady_outputs(linear_model, 1e-3, 0.05)
    b = steady_outputs(sliced, 1e-3, 0.05)
    for name in ("tissue.F_n", "tissue.F_p", "tissue.F_x", "tissue.s_F", "tissue.s_B"):
        assert b[name] == pytest.approx(a[name], rel=1e-6)  # integrator tolerance only
    assert abs(b["tissue.T"]) < 1e-9                      # symmetric slices, no pan


# friction and fluid shear ----------------------------------------------------------------------
def test_friction_limits_and_fluid_shear(linear_model):
    params = linear_model.metadata["params"]
    v_t = params.friction_smoothing_speed_m_per_s
    # smooth Coulomb law: 0 at rest, peak mu_s at v_t, mu_d when sliding (|v| >> v_t); the
    # Stribeck term decays as 16 (v_t/v)^3 and tanh(4) = 0.99933, hence the tolerances
    assert friction_coefficient(0.0, 0.1, 0.075, v_t) == 0.0
    assert friction_coefficient(v_t, 0.1, 0.075, v_t) == pytest.approx(0.1, rel=1e-3)
    assert friction_coefficient(50 * v_t, 0.1, 0.075, v_t) == pytest.approx(0.075, rel=1e-3)
    v = 0.05
    out = steady_outputs(linear_model, 1e-3, v)
    assert out["tissue.F_f"] == pytest.approx(params.mu_dynamic * out["tissue.F_n"], rel=1e-3)
    # Eq. 3 over the model's own contact arc, integrated numerically
    th_f, th_b, r = out["tissue.theta_F"], out["tissue.theta_B"], params.radius_m
    shear = params.length_m * quad(lambda th: params.fluid_viscosity_Pa_s * v * math.cos(th)
                                   / params.fluid_film_m * math.cos(th) * r, -th_b, th_f)[0]
    assert out["tissue.F_s"] == pytest.approx(shear, rel=1e-9)
    assert 0 < out["tissue.F_s"] < 0.05 * out["tissue.F_p"]  # docs/models.md: negligible, kept
    assert out["tissue.F_x"] == pytest.approx(
        out["tissue.F_p"] + out["tissue.F_f"] + out["tissue.F_s"], rel=1e-12)


# metadata and scaling --------------------------------------------------------------------------
def test_variables_have_metadata_and_states_are_scaled(linear_model):
    for var in linear_model.variables:
        assert var.unit and var.description
        assert math.isfinite(var.min) and math.isfinite(var.max)
    names = [v.name for v in linear_model.states]
    assert "tissue.u1[3]" in names
    assert all(v.unit == "mm" and v.nominal == 1.0 and v.start == 0.0
               for v in linear_model.states)
    sliced = build_tissue(TissueParams(n_cells=10, n_slices=2))
    assert "tissue.slice2.u4[3]" in [v.name for v in sliced.states]
    # at 5 N the largest deflection is of order 1 mm (the scaling's purpose)
    model = build_tissue(TissueParams(chain=table1()[5.0], n_slices=1))
    t = np.array([0.0, 60.0])
    x = simulate(model, t, lambda _: [2e-3, 0.0, 0.0], rtol=1e-8, atol=1e-8)
    largest = max(abs(x[v.name][-1]) for v in model.states)
    assert 0.1 < largest < 10.0


# (7) -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("field, value", [
    ("penalty_factor", 49.0), ("n_cells", 2), ("n_cells", 10.5), ("n_slices", 0),
    ("radius_m", -0.01), ("length_m", 0.0), ("half_width_m", 0.01), ("mu_dynamic", 0.2),
    ("fluid_film_m", -1e-6), ("friction_smoothing_speed_m_per_s", 0.0),
    ("grid_stretch", -1.0), ("grid_stretch", 9.0), ("grid_stretch", True),
])
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ParameterError, match=field):
        TissueParams(**{field: value})


def test_negative_stiffness_is_rejected():
    E = list(CHAIN_2N.stiffness_N_per_m)
    E[1] = -E[1]
    with pytest.raises(ParameterError, match=r"stiffness_N_per_m\[2\]"):
        TissueParams(chain=VoigtChain(tuple(E), CHAIN_2N.viscosity_Ns_per_m))
    with pytest.raises(ParameterError, match="chain"):
        TissueParams(chain=(1.0, 2.0))
