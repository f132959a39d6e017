"""The operating envelope against computations it does not make: the rest relation scanned over the
arm's range and over set points, the bed's exact D + H symmetry, the dipole pull law written out,
the verdict rules on constructed cases, and the bad-input lines."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from lapcam.models.errors import ParameterError
from lapcam.models.plant_statics import PlantCase
from lapcam.pipeline.control.design_config import DesignConfig
from lapcam.pipeline.control.envelope import (
    WallEnvelope,
    check_magnet_serves,
    check_set_point,
    classify,
    envelope_grid,
    indentation_m,
    wall_envelope,
    with_magnet,
)

BED = replace(DesignConfig(), tissue_model="bed")
LAYER = replace(DesignConfig(), tissue_model="layer")


@pytest.fixture(scope="module")
def bed():
    return PlantCase.build(n_slices=1, model="bed")


@pytest.fixture(scope="module")
def layer():
    return PlantCase.build(n_slices=1, model="layer")


def scan(case, wall_m, config, n):
    """static_force_N over n gaps spread over the arm's range."""
    return np.array([case.static_force_N(D, wall_m)
                     for D in np.linspace(config.D_min_m, config.D_max_m, n)])


@pytest.mark.parametrize("model, wall_m, n", [("bed", 0.026, 61), ("bed", 0.046, 61),
                                              ("layer", 0.036, 4)])
def test_band_is_what_a_scan_of_the_arm_range_reaches(bed, layer, model, wall_m, n):
    """The envelope's warm-started solves against PlantCase.static_force_N's bracketing ones."""
    case, config = (bed, BED) if model == "bed" else (layer, LAYER)
    env = wall_envelope(case, wall_m, config)
    forces = scan(case, wall_m, config, n)
    # the rest force falls with D over the whole range: the band's edges are its ends
    assert np.all(np.diff(forces) <= 0)
    assert forces[0] == pytest.approx(env.F_at_D_min_N, rel=1e-9)
    assert forces[-1] == pytest.approx(env.F_at_D_max_N, abs=1e-9)
    # one step thicker: the top of the band there
    assert case.static_force_N(config.D_min_m, wall_m + config.disturbance_step_m) == \
        pytest.approx(env.F_at_D_min_after_step_N, rel=1e-9)


def test_bed_step_is_a_shift_of_the_gap(bed):
    """The bed does not feel H: F depends on D + H only, so the largest rejectable thickening
    is D_needed - D_min exactly and the set point for the whole step is F(D_min + s, H)."""
    env = wall_envelope(bed, 0.026, BED)
    assert env.max_rejectable_step_m == pytest.approx(env.D_needed_m - BED.D_min_m, abs=1e-10)
    s = BED.disturbance_step_m
    assert env.max_set_point_N == pytest.approx(bed.static_force_N(BED.D_min_m + s, 0.026),
                                                rel=1e-9)


@pytest.mark.parametrize("model", ["bed", "layer"])
def test_thickest_wall_is_where_the_rest_force_at_D_min_is_the_set_point(bed, layer, model):
    case, config = (bed, BED) if model == "bed" else (layer, LAYER)
    env = wall_envelope(case, config.default_wall_m, config)
    H = env.thickest_wall_m
    F = config.set_point_N
    # rest relation solved for F (static_force_N), not for D (the envelope's secant)
    assert case.static_force_N(config.D_min_m, H) == pytest.approx(F, abs=1e-6)
    # 0.05 mm either side of it the force at D_min is on the right side of the set point
    assert case.static_force_N(config.D_min_m, H - 5e-5) > F > \
        case.static_force_N(config.D_min_m, H + 5e-5)


def test_thickest_wall_serves_the_lowest_set_point_where_nothing_else_is(bed):
    """46 mm on the bed: 2 N is unreachable and no admissible set point rejects the whole step;
    the lowest admissible one (F_min + tol) is reached at D_min on the wall that much thicker."""
    env = wall_envelope(bed, 0.046, BED)
    assert not env.set_point_reachable and math.isnan(env.max_set_point_N)
    low = BED.F_min_N + BED.settling_tolerance_N
    assert env.admissible_N[0] == low
    H = 0.046 + env.step_at_lowest_set_point_m
    assert 0 < env.step_at_lowest_set_point_m < BED.disturbance_step_m
    assert bed.static_force_N(BED.D_min_m, H) == pytest.approx(low, abs=1e-6)


def test_largest_set_point_for_the_step_against_a_scan_of_set_points(layer):
    """Each set point on a 0.01 N grid: does a gap in the arm's range give it on the wall one
    step thicker (gap_for_force_m)? The envelope's figure lies between the last yes and the
    first no."""
    H, s = LAYER.default_wall_m, LAYER.disturbance_step_m
    env = wall_envelope(layer, H, LAYER)
    grid = np.arange(1.84, 1.93, 0.01)
    ok = [layer.gap_for_force_m(F, H + s)[0] >= LAYER.D_min_m for F in grid]
    assert ok[0] and not ok[-1] and ok == sorted(ok, reverse=True)
    last = grid[np.flatnonzero(ok)[-1]]
    assert last <= env.max_set_point_N < last + 0.01


def test_the_figures_grid_is_the_rest_relation_and_the_walls_envelope(bed):
    """envelope.csv's band (warm-started over neighbouring walls) against static_force_N, and
    its step curve against wall_envelope's largest set point on the same wall."""
    g = envelope_grid(bed, BED)
    assert np.allclose(np.diff(g["wall_m"]), BED.disturbance_step_m / 4)
    for i in (0, len(g["wall_m"]) // 2, len(g["wall_m"]) - 1):
        H = g["wall_m"][i]
        assert g["F_at_D_min_N"][i] == pytest.approx(bed.static_force_N(BED.D_min_m, H),
                                                     rel=1e-9)
        assert g["F_at_D_max_N"][i] == pytest.approx(bed.static_force_N(BED.D_max_m, H),
                                                     abs=1e-9)
    i = int(np.argmin(np.abs(g["wall_m"] - 0.026)))
    expected = wall_envelope(bed, g["wall_m"][i], BED).max_set_point_N
    assert g["max_set_point_for_step_N"][i] == pytest.approx(expected, rel=1e-9)


def test_magnet_needed_against_the_dipole_pull_law(bed):
    """The stator moment that holds 2 N on the 46 mm wall after the step, at D = 0: the coaxial
    dipole pull 3 mu0 m_r m_s / (2 pi h^4) written out, and the rest relation with that magnet."""
    env = wall_envelope(bed, 0.046, BED)
    mp = bed.params.magnet
    H = 0.046 + BED.disturbance_step_m
    delta = indentation_m(bed, 2.0, H)
    h = H + BED.D_min_m + mp.e_s_m + mp.e_r_m - delta
    m_s = env.stator_moment_needed_A_m2
    pull = 3 * 4e-7 * math.pi * mp.moment_rotor_A_m2 * m_s / (2 * math.pi * h ** 4)
    assert pull - bed.weight_N == pytest.approx(2.0, rel=1e-9)
    assert m_s == pytest.approx(env.pull_scale_needed * mp.moment_stator_A_m2, rel=1e-12)
    stronger = with_magnet(bed, replace(mp, moment_stator_A_m2=m_s))
    assert stronger.static_force_N(BED.D_min_m, H) == pytest.approx(2.0, abs=1e-6)
    assert wall_envelope(stronger, 0.046, BED).step_rejectable


def test_one_slice_statics_are_the_design_plants(layer):
    """The envelope uses the one-slice plant: the same vertical rest relation as the design's
    two slices."""
    two = PlantCase.build(n_slices=2, model="layer")
    assert layer.static_force_N(0.0, 0.036) == pytest.approx(two.static_force_N(0.0, 0.036),
                                                             rel=1e-9)


def _env(**kw):
    base = dict(wall_m=0.036, set_point_N=2.0, step_m=0.01, F_at_D_min_N=1.88,
                F_at_D_max_N=0.0, F_at_D_min_after_step_N=0.66, admissible_N=(0.6, 1.88),
                max_set_point_N=0.66, D_needed_m=-6e-4, max_rejectable_step_m=math.nan,
                thickest_wall_m=math.nan, pull_scale_needed=2.1,
                stator_moment_needed_A_m2=39.0)
    base.update(kw)
    return WallEnvelope(**base)


def _row(**kw):
    base = dict(margins_met=True, settling_met=False, overshoot_met=True, reachable=False,
                step_feasible=False, all_met=False, specs_judged="all")
    base.update(kw)
    return base


def test_verdicts_keep_a_physical_limit_apart_from_the_controller(bed):
    limited = classify(_row(), _env(), bed, BED)
    assert limited[0] == "meets_with_limits"
    assert "set points 0.6-1.88 N are reachable" in limited[1]
    assert "0.660 N" in limited[1] and "39 A.m^2" in limited[1]
    step = classify(_row(reachable=True), _env(max_rejectable_step_m=9.39e-3,
                                               thickest_wall_m=0.0454), bed, BED)
    assert step[0] == "meets_with_limits" and "at most 9.39 mm" in step[1]
    # no admissible set point: outside, whatever the controller did
    outside = _env(F_at_D_min_N=0.5, admissible_N=(0.6, 0.5), max_set_point_N=math.nan)
    for row in (_row(), _row(margins_met=False), _row(all_met=True, settling_met=True)):
        verdict, reason = classify(row, outside, bed, BED)
        assert verdict == "outside_envelope" and "39 A.m^2" in reason
    # a missed margin, or slow settling where the step is rejectable, is the controller's
    assert classify(_row(margins_met=False), _env(), bed, BED)[0] == "fails_specs"
    slow = _env(max_rejectable_step_m=0.02, thickest_wall_m=0.056, D_needed_m=0.02)
    assert classify(_row(reachable=True, step_feasible=True), slow, bed, BED)[0] == "fails_specs"
    # the judge's D-shift finds the step feasible, the exact envelope 0.03 mm short: physical
    short = _env(max_rejectable_step_m=9.97e-3, thickest_wall_m=0.04597, D_needed_m=0.01)
    assert classify(_row(reachable=True, step_feasible=True), short, bed, BED)[0] == \
        "meets_with_limits"
    met = _row(reachable=True, step_feasible=True, settling_met=True, all_met=True)
    assert classify(met, slow, bed, BED)[0] == "meets_specs"
    # a band edge: margins only, its settling is no spec
    edge = _row(specs_judged="margins", all_met=True, reachable=True, step_feasible=False)
    assert classify(edge, slow, bed, BED)[0] == "meets_specs"


@pytest.mark.parametrize("F", [0.4, 5.5, math.nan])
def test_set_point_outside_the_band_is_one_line(bed, F):
    with pytest.raises(ParameterError, match=r"outside the force band \[design.F_min_N, "
                                             r"design.F_max_N\] = \[0.5, 5\] N") as info:
        wall_envelope(bed, 0.026, BED, set_point_N=F)
    assert "\n" not in str(info.value)
    check_set_point(0.5, BED)     # the band's edges are inside


def test_a_magnet_that_serves_no_wall_is_one_line(bed):
    mp = bed.params.magnet
    check_magnet_serves(bed, BED)                  # the plant's own magnet serves
    weak = with_magnet(bed, replace(mp, moment_stator_A_m2=1.0))
    with pytest.raises(ParameterError, match=r"moment_stator_A_m2 = 1 A.m\^2 gives at most "
                                             r".* no wall in \[18, 46\] mm can be served; "
                                             r"expected a stator of at least") as info:
        check_magnet_serves(weak, BED)
    assert "\n" not in str(info.value)
    # the magnet model's largest stator with an arm that only opens to 10 mm
    strong = with_magnet(bed, replace(mp, moment_stator_A_m2=1000.0))
    with pytest.raises(ParameterError, match=r"gives at least .* at D = 10 mm on the thickest"):
        check_magnet_serves(strong, replace(BED, D_max_m=0.010))
    with pytest.raises(ParameterError, match="keep the plant's geometry"):
        with_magnet(bed, replace(mp, e_s_m=0.02))
