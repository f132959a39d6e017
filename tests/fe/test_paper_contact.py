"""The paper's closed form (models/paper_contact.py) against limits derived by hand."""

from __future__ import annotations

import math

import pytest
from lapcam.models import paper_contact as pc
from lapcam.models.errors import ParameterError
from lapcam.models.parameters import VoigtChain

CHAIN = VoigtChain((13000.0, 3900.0, 3900.0, 9800.0), (350.0, 330.0, 330.0, 99900.0))
R, L, A0 = 0.0125, 0.080, 4.0e-4


def geometric_angle(delta):
    return math.acos(1 - delta / R)         # where the capsule crosses the undeformed wall


def test_symmetric_static_contact_is_the_relaxed_winkler_segment():
    """theta_F = theta_B at the geometric edges, t -> inf: F_y = L A_seg / (A0 sum 1/E_i) with
    the circular segment A_seg = r^2 theta - r^2 sin(theta) cos(theta), and no x force."""
    delta = 0.002
    th = geometric_angle(delta)
    g = pc.Geometry(th, th, delta, time_since_load_s=5.0)
    f = pc.forces(g, CHAIN, pc.Choices(time="relaxed"), n_points=4001)
    A_seg = R * R * th - R * R * math.sin(th) * math.cos(th)
    J_inf = sum(1 / E for E in CHAIN.stiffness_N_per_m)
    assert f.F_stress_y_N == pytest.approx(L * A_seg / (A0 * J_inf), rel=1e-5)
    assert abs(f.F_stress_x_N) < 1e-9 * f.F_stress_y_N
    assert f.F_viscous_x_N == 0.0


def test_front_contact_only_resists_the_motion_and_time_stiffens():
    delta = 0.0015
    th = geometric_angle(delta)
    early = pc.forces(pc.Geometry(th, 0.3 * th, delta, 1.2), CHAIN)
    late = pc.forces(pc.Geometry(th, 0.3 * th, delta, 8.0), CHAIN)
    assert early.F_stress_x_N > 0
    # J(t) grows with t: the same geometry carries less force later
    assert late.F_stress_y_N < early.F_stress_y_N


def test_fluid_shear_by_hand():
    """Eq. 3: F_x = L mu v r / h * int cos^2 = L mu v r / h [t/2 + sin(2t)/4] over the arc."""
    delta, v = 0.002, 0.05
    th = geometric_angle(delta)
    f = pc.forces(pc.Geometry(th, th, delta, 2.0, speed_m_per_s=v), CHAIN, n_points=4001)
    integral = 2 * (th / 2 + math.sin(2 * th) / 4)
    assert f.F_viscous_x_N == pytest.approx(L * 1e-3 * v * R / 10e-6 * integral, rel=1e-5)
    assert f.F_viscous_y_N == pytest.approx(0.0, abs=1e-12)


def test_printed_and_projected_x_measure_differ_by_the_jacobian():
    delta = 0.002
    th = geometric_angle(delta)
    g = pc.Geometry(th, 0.2 * th, delta, 2.0)
    printed = pc.forces(g, CHAIN, pc.Choices(x_measure="printed"))
    projected = pc.forces(g, CHAIN, pc.Choices(x_measure="projected"))
    assert projected.F_stress_x_N < printed.F_stress_x_N      # cos(theta) < 1
    assert projected.F_stress_x_N > math.cos(th) * printed.F_stress_x_N


def test_strain_reading_scales_with_the_wall_thickness():
    delta = 0.002
    th = geometric_angle(delta)
    thin = pc.forces(pc.Geometry(th, th, delta, 2.0, wall_thickness_m=0.015), CHAIN,
                     pc.Choices(strain="strain"))
    h0 = pc.forces(pc.Geometry(th, th, delta, 2.0, wall_thickness_m=0.030), CHAIN,
                   pc.Choices(strain="strain"))
    disp = pc.forces(pc.Geometry(th, th, delta, 2.0), CHAIN)
    assert thin.F_stress_y_N == pytest.approx(2 * h0.F_stress_y_N)
    assert h0.F_stress_y_N == pytest.approx(disp.F_stress_y_N)


def test_bad_choice_and_geometry():
    with pytest.raises(ParameterError, match="amplitude"):
        pc.Choices(amplitude="typo")
    with pytest.raises(ParameterError, match="indentation"):
        pc.forces(pc.Geometry(0.2, 0.1, -0.001, 1.0), CHAIN)
