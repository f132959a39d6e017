"""The FE study's physics checks: Hertz, the specimen creep test, equilibrium and friction.

Fast versions of the stage's verification (coarser meshes, shorter runs); the references are
closed forms written out here, not the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from lapcam.models.fe.contact import ContactState, solve_step
from lapcam.models.fe.material import ContinuumChain
from lapcam.models.fe.study import (
    CapsuleRun,
    Discretisation,
    KernelCache,
    hertz_check,
    simulate_capsule,
    specimen_creep,
    steady_values,
)
from lapcam.models.parameters import VoigtChain, chain_for_load, table1


def test_hertz_line_contact_on_a_thick_layer():
    """a = sqrt(4 P' r / (pi E*)), p0 = 2 P' / (pi a), E* = E / (1 - nu^2): within 3 %."""
    nu, r, a = 0.45, 0.0125, 0.002
    res = hertz_check(radius_m=r, nu=nu, half_width_m=a, thickness_factor=60.0,
                      h_surface_m=0.0002, E_Pa=2.0e4)
    E_star = 2.0e4 / (1 - nu * nu)
    P = a * a * math.pi * E_star / (4 * r)           # the load the check applied
    assert res["a_fe_m"] == pytest.approx(a, rel=0.03)
    assert res["p0_fe_Pa"] == pytest.approx(2 * P / (math.pi * a), rel=0.03)
    assert res["force_balance"] == pytest.approx(1.0, rel=1e-9)
    assert res["penetration_m"] < 0.01 * res["delta_m"]


@pytest.mark.parametrize("load", [0.5, 5.0])
def test_specimen_creep_reproduces_eq1(load):
    chain = chain_for_load(load, table1())
    res = specimen_creep(chain, load, 0.030, 0.45, 20.0)
    t = res["time_s"][1:]
    eq1 = sum(load / E * (1 - np.exp(-E * t / eta))
              for E, eta in zip(chain.stiffness_N_per_m, chain.viscosity_Ns_per_m))
    assert np.max(np.abs(res["displacement_m"][1:] / eq1 - 1)) < 0.05


def test_uniaxial_compliance_mapping():
    """D(t) = (A0 / h0) sum (1/E_i)(1 - exp(-t/tau_i)), written out for one element."""
    chain = VoigtChain((1000.0,), (50.0,))
    mat = ContinuumChain.from_specimen(chain, 0.03, 0.45)
    assert mat.creep_compliance(0.2) == pytest.approx(4e-4 / 0.03 / 1000.0
                                                      * (1 - math.exp(-0.2 / 0.05)))
    assert mat.shear_creep_compliance(1e9) == pytest.approx(2 * 1.45 * 4e-4 / 0.03 / 1000.0)


@pytest.fixture(scope="module")
def kernels():
    return KernelCache()


COARSE = Discretisation(h_surface_m=0.0005, travel_step_m=0.0004, dt_first_s=0.002,
                        dt_max_s=0.05)


def short_run(F=2.0, v=0.05, chain=None, mu=(0.1, 0.075), travel=0.008, reading="kNs_per_m"):
    chain = chain or chain_for_load(F, table1(reading))
    return CapsuleRun("linear_speed", F, v, chain, reading, travel_m=travel,
                      indentation_s=0.3, mu_static=mu[0], mu_dynamic=mu[1])


def test_base_reaction_balances_the_contact_force(kernels):
    """Apply the run's last contact forces to the full FE model of the layer: the reactions
    at the fixed base balance the capsule's horizontal and normal force, and the surface
    displacement of the full solve is the kernel's (translation invariance)."""
    run = short_run()
    mat = ContinuumChain.from_specimen(run.chain, 0.03, 0.45)
    series = simulate_capsule(run, mat, COARSE, kernels, keep_forces=True)
    nodes, forces, X, _ = series["_forces"][-1]
    kernel = series["_kernel"]
    op = kernel.operator
    x_strip = series["_strip_x_m"][nodes]
    # place the strip nodes on the kernel mesh's surface nodes (same spacing, corner at 0)
    idx = np.array([int(np.argmin(np.abs(op.surface_x_m - x))) for x in x_strip])
    assert np.allclose(op.surface_x_m[idx], x_strip, atol=1e-9)
    u = op.solve(op.surface_load(idx, forces))
    Rx, Ry = op.base_reaction_totals(u)
    L = run.length_m
    assert -L * Rx == pytest.approx(series["F_x_N"][-1], rel=1e-6)
    assert L * Ry == pytest.approx(series["F_n_N"][-1], rel=1e-6)
    assert series["F_n_N"][-1] == pytest.approx(run.normal_force_N, rel=1e-9)
    # the kernel (loads shifted from the kernel mesh's centre) against the direct solve with
    # the loads where they are: the same up to the far ends' influence (here 8 mm closer to
    # one end)
    G = kernel.matrix_at(x_strip, x_strip, nodes % 2)
    direct = u[op.surface_dofs[idx].ravel()]
    assert np.abs(G @ forces.ravel() - direct).max() < 1e-4 * np.abs(direct).max()


def test_sliding_contact_slips_with_the_dynamic_coefficient(kernels):
    run = short_run()
    mat = ContinuumChain.from_specimen(run.chain, 0.03, 0.45)
    s = simulate_capsule(run, mat, COARSE, kernels)
    assert s["n_stick"][-1] == 0
    # every node slips: friction = mu_d * sum(lambda) * cos(theta), within the contact's
    # small angles of mu_d * F_n
    assert s["friction_N"][-1] == pytest.approx(run.mu_dynamic * s["F_n_N"][-1], rel=0.02)
    assert s["F_x_N"][-1] == pytest.approx(s["pressure_drag_N"][-1] + s["friction_N"][-1],
                                           rel=1e-12)
    assert np.max(s["penetration_m"][1:] / s["delta_m"][1:]) < 0.01


def test_elastic_frictionless_sliding_has_no_pressure_drag(kernels):
    """A (nearly) elastic layer: the steady contact is symmetric, no drag without friction;
    the viscoelastic one has drag (the test can tell them apart)."""
    elastic = VoigtChain((2000.0,), (2000.0 * 1e-6,))
    drags = []
    for chain in (elastic, chain_for_load(2.0, table1())):
        run = short_run(chain=chain, mu=(0.0, 0.0))
        mat = ContinuumChain.from_specimen(chain, 0.03, 0.45)
        s = simulate_capsule(run, mat, COARSE, kernels)
        drags.append(steady_values(run, s)["pressure_drag_N"])
    assert abs(drags[0]) < 0.01 * 2.0
    assert drags[1] > 0.05


def test_frictionless_contact_solver_on_a_winkler_foundation():
    """A diagonal compliance (Winkler springs of stiffness k per node) under a rigid cylinder:
    each node's force is k times the overlap, the depth follows from the force balance."""
    r, k, s = 0.0125, 2.0e5, 0.0002
    x = (np.arange(-40, 41)) * s
    n = len(x)
    G = np.eye(2 * n) / k
    P = 50.0
    res = solve_step(x_ref=x, nodes=np.arange(n), base=np.zeros((n, 2)), G=G,
                     prev_positions=np.stack([x, np.zeros(n)], 1), X=0.0, X_prev=0.0,
                     delta_prev=0.0, delta_guess=1e-4, P=P, r=r, mu_s=0.0, mu_d=0.0,
                     state=ContactState(), gap_tol_m=1e-12)
    assert -res.forces[:, 1].sum() == pytest.approx(P)
    assert np.all(res.gap_m[res.active] > -1e-11)
    assert np.all(res.normal[~res.active] == 0)
    assert res.active.sum() >= 5
