"""The operating envelope: the contact forces the magnet and the arm can hold on a wall, the wall
thickening the arm can follow, and the verdict that keeps a physical limit apart from a
controller that fails (docs/models.md 2.6).

Statics only: the rest relation of :class:`lapcam.models.plant_statics.PlantCase` with the
configured tissue model, ``F_my(h) - m g = F_n(delta, H)`` and ``h = H + D + e_s + e_r -
delta`` (docs/models.md 2.4). The pull falls with h and h grows with D, so at rest the contact
force F(D, H) falls monotonically with the gap D and with the wall H. On a wall H the arm
(D in [D_min, D_max]) therefore reaches exactly the band ``[F(D_max, H), F(D_min, H)]``.

A wall thickening by s at set point F is rejected (the loop brings the force back to F) only if
some D in the range gives F on the wall H + s. The thicker wall needs a smaller D, so:

* the largest set point that rejects the step: ``F(D_min, H + s)``, kept at or below
  ``F_max - tol`` (tol: the settling tolerance, so the settled force stays in the band);
* the largest thickening rejectable at set point F: ``H_max(F) - H`` with ``H_max`` the wall on
  which F needs exactly ``D = D_min``;
* the magnet that would serve wall H at the step: the pull is proportional to the stator's
  moment (dipole: ``F_my = 3 mu0 m_r m_s / (2 pi h^4)`` on the axis; a measured force table
  scaled as a whole), and the indentation delta at F belongs to the tissue alone, so the factor
  is ``k = (F + m g) / F_my(h*)`` at ``h* = H + s + D_min + e_s + e_r - delta(F, H + s)``. For a
  stator of the same volume the moment is proportional to the remanence, so k is also the
  remanence factor.

A set point is admissible on a wall when its settled band ``F +- tol`` lies inside ``[F_min,
F_max]`` and the arm reaches it; a wall with no admissible set point is outside the envelope.
The loop is judged after a thickening only (the design's disturbance); a thinning needs a
larger D, and the arm's range ends far above every anchoring gap.

Cost: about 40 steady-state solves of the tissue per wall on the one-slice plant (warm-started
secants, :class:`WarmStatics`): 0.02 s of CPU per wall on the bed, 0.85 s on the layer
(docs/validation.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from lapcam.models.errors import ParameterError
from lapcam.models.geometry import centre_distance_m, stator_gap_m
from lapcam.models.magnet import MagnetParams
from lapcam.models.plant_statics import PlantCase
from lapcam.pipeline.control.design_config import DesignConfig
from scipy.optimize import brentq

#: The verdicts, best first: every spec met; met with a lowered set point or a smaller
#: rejectable step (a physically feasible plan exists, the controller's failures at the
#: design's point are all physical); the wall has no admissible set point with this magnet and
#: arm; the controller fails a spec where the arm and the magnet could serve.
VERDICTS = ("meets_specs", "meets_with_limits", "outside_envelope", "fails_specs")


@dataclass(frozen=True)
class WallEnvelope:
    """What the magnet and the arm can do on one wall, at one set point and one thickening.

    Forces [N]: ``F_at_D_min_N``/``F_at_D_max_N`` the band's top and bottom on this wall,
    ``F_at_D_min_after_step_N`` the top on the wall ``step_m`` thicker; ``admissible_N`` the
    set points (low, high) whose settled band lies in [F_min, F_max] and that the arm reaches
    (low > high: none); ``max_set_point_N`` the largest admissible set point that rejects the
    whole step (NaN: none). At ``set_point_N``: the gap it needs ``D_needed_m`` (outside the
    arm's range when unreachable), the largest rejectable thickening ``max_rejectable_step_m``
    and the thickest wall ``thickest_wall_m`` (NaN when the set point is unreachable here).
    ``pull_scale_needed``: the factor on the stator's moment (or remanence) that holds the set
    point on the thicker wall at D_min; ``stator_moment_needed_A_m2`` that moment (dipole
    magnets; NaN with a force table). ``step_at_lowest_set_point_m``: where neither the set
    point nor the whole step can be served, the largest thickening rejectable at the lowest
    admissible set point (else NaN)."""

    wall_m: float
    set_point_N: float
    step_m: float
    F_at_D_min_N: float
    F_at_D_max_N: float
    F_at_D_min_after_step_N: float
    admissible_N: tuple[float, float]
    max_set_point_N: float
    D_needed_m: float
    max_rejectable_step_m: float
    thickest_wall_m: float
    pull_scale_needed: float
    stator_moment_needed_A_m2: float
    step_at_lowest_set_point_m: float = math.nan

    @property
    def inside(self) -> bool:
        """Some set point is admissible on this wall."""
        return self.admissible_N[0] <= self.admissible_N[1]

    @property
    def set_point_reachable(self) -> bool:
        return math.isfinite(self.max_rejectable_step_m)

    @property
    def step_rejectable(self) -> bool:
        return self.set_point_reachable and self.max_rejectable_step_m >= self.step_m


def check_set_point(F_N: float, config: DesignConfig, where: str = "set point") -> None:
    """A set point must lie in the band [F_min, F_max] (design: section)."""
    if not (isinstance(F_N, (int, float)) and math.isfinite(F_N)
            and config.F_min_N <= F_N <= config.F_max_N):
        raise ParameterError(f"envelope: {where} {F_N!r} N is outside the force band "
                             f"[design.F_min_N, design.F_max_N] = [{config.F_min_N:g}, "
                             f"{config.F_max_N:g}] N; expected a set point inside the band")


def with_magnet(case: PlantCase, magnet: MagnetParams) -> PlantCase:
    """``case`` for the statics with another magnet of the same geometry (e_s, e_r): the rest
    relation (``static_force_N``, ``gap_for_force_m``) uses ``params.magnet``; the composed
    plant (``rest``, linearisations) keeps the magnet it was built with."""
    mp = case.params.magnet
    if (magnet.e_s_m, magnet.e_r_m) != (mp.e_s_m, mp.e_r_m):
        raise ParameterError(f"envelope: another magnet must keep the plant's geometry e_s_m = "
                             f"{mp.e_s_m}, e_r_m = {mp.e_r_m} m, got {magnet.e_s_m}, "
                             f"{magnet.e_r_m} m")
    return replace(case, params=replace(case.params, magnet=magnet))


def indentation_m(case: PlantCase, F_N: float, wall_m: float) -> float:
    """Indentation delta [m] at which the tissue carries F at rest on wall H (the tissue alone,
    whatever the magnet)."""
    return brentq(lambda d: case.bed_force_N(d, wall_m) - F_N, 1e-9,
                  0.5 * case.params.tissue.radius_m, xtol=1e-13, rtol=1e-12)


def _wall_range_m(case: PlantCase) -> tuple[float, float]:
    """The walls the tissue model accepts (the layer's thickness grid; the bed: any)."""
    return getattr(case.params.tissue, "thickness_range_m", (1e-4, 1.0))


def _secant(f, x0: float, lo: float, hi: float):
    """Root of f by secant steps from x0 and x0 (1 + 1e-3), kept inside (lo, hi), to brentq's
    tolerances of PlantCase (1e-13 m + 1e-12 relative); None where a step leaves the interval,
    stalls or does not converge (the caller then takes the bracketing solve)."""
    x1 = x0 * (1 + 1e-3)
    f0, f1 = f(x0), f(x1)
    for _ in range(25):
        if f1 == 0.0:
            return x1
        if f1 == f0:
            return None
        x2 = x1 - f1 * (x1 - x0) / (f1 - f0)
        if not lo < x2 < hi:
            return None
        if abs(x2 - x1) <= 1e-13 + 1e-12 * abs(x2):
            return x2
        x0, f0, x1, f1 = x1, f1, x2, f(x2)
    return None


class WarmStatics:
    """The rest relation of one case, each solve started at the indentation the last one found
    (the envelope's solves lie close together: a secant step or three instead of a dozen
    bracketing steps, each one steady-state solve of the tissue). Where a secant fails, the
    case's own bracketing solve (:meth:`PlantCase.static_force_N`, ``gap_for_force_m``)."""

    def __init__(self, case: PlantCase):
        self.case, self.delta_m = case, None
        self.hi_m = 0.5 * case.params.tissue.radius_m

    def _warm(self, f):
        if self.delta_m is None:
            return None
        d = _secant(f, self.delta_m, 1e-9, self.hi_m)
        if d is not None:
            self.delta_m = d
        return d

    def indentation_m(self, F_N: float, wall_m: float) -> float:
        d = self._warm(lambda dl: self.case.bed_force_N(dl, wall_m) - F_N)
        if d is None:
            d = self.delta_m = indentation_m(self.case, F_N, wall_m)
        return d

    def gap_m(self, F_N: float, wall_m: float) -> float:
        """D [m] that gives F on wall H (no range limit, as ``gap_for_force_m``); NaN if the
        pull at touching housings is below F + m g (no distance gives it)."""
        mp = self.case.params.magnet
        try:
            h = self.case.magnet_model().distance_for_pull_m(F_N + self.case.weight_N)
        except ParameterError:
            return math.nan
        return stator_gap_m(h, wall_m, mp.e_s_m, mp.e_r_m, self.indentation_m(F_N, wall_m))

    def force_N(self, D_m: float, wall_m: float) -> float:
        """Contact force at rest at gap D on wall H (as ``static_force_N``: 0 if the capsule
        falls, inf beyond the tissue's indentation range)."""
        case, mp, mm = self.case, self.case.params.magnet, self.case.magnet_model()

        def pull(dl):
            return mm.pull_N(centre_distance_m(wall_m, D_m, mp.e_s_m, mp.e_r_m, dl)) - case.weight_N

        d = self._warm(lambda dl: pull(dl) - case.bed_force_N(dl, wall_m))
        return pull(d) if d is not None else case.static_force_N(D_m, wall_m)


def thickest_wall_m(statics: WarmStatics, F_N: float, D_m: float, wall_m: float,
                    gap_m: float) -> float:
    """The wall H [m] on which F needs exactly the gap D, from a wall ``wall_m`` on which it
    needs ``gap_m``: secant steps on ``D(F, H) - D``, the first to ``wall_m + gap_m - D`` (exact
    on the bed, where ``dD/dH = -1``; the layer's indentation grows slightly with H, so one or
    two more steps). NaN when it would lie outside the tissue model's walls."""
    lo, hi = _wall_range_m(statics.case)
    H0, f0 = wall_m, gap_m - D_m
    H1 = wall_m + f0
    if not lo <= H1 <= hi:
        return math.nan
    f1 = statics.gap_m(F_N, H1) - D_m
    for _ in range(30):
        if not math.isfinite(f1) or abs(f1) < 1e-10 or f1 == f0:
            break
        H2 = H1 - f1 * (H1 - H0) / (f1 - f0)
        if not lo <= H2 <= hi:
            return math.nan
        H0, f0, H1 = H1, f1, H2
        f1 = statics.gap_m(F_N, H1) - D_m
    return H1 if math.isfinite(f1) and abs(f1) < 1e-9 else math.nan


def magnet_needed(case: PlantCase, F_N: float, wall_m: float, D_m: float,
                  statics: WarmStatics | None = None) -> tuple[float, float]:
    """(factor on the stator's pull, stator moment [A.m^2] or NaN with a force table) that
    makes F the rest force at gap D on wall H (module docstring)."""
    mp = case.params.magnet
    delta = (indentation_m(case, F_N, wall_m) if statics is None
             else statics.indentation_m(F_N, wall_m))
    h = centre_distance_m(wall_m, D_m, mp.e_s_m, mp.e_r_m, delta)
    scale = (F_N + case.weight_N) / case.magnet_model().pull_N(h)
    return scale, (math.nan if mp.has_table else scale * mp.moment_stator_A_m2)


def wall_envelope(case: PlantCase, wall_m: float, config: DesignConfig,
                  set_point_N: float | None = None,
                  step_m: float | None = None) -> WallEnvelope:
    """The envelope of one wall (:class:`WallEnvelope`) at ``set_point_N`` (default: the
    design's) and a thickening ``step_m`` (default: the design's disturbance step)."""
    F = config.set_point_N if set_point_N is None else set_point_N
    s = config.disturbance_step_m if step_m is None else step_m
    check_set_point(F, config)
    tol = config.settling_tolerance_N
    st = WarmStatics(case)
    D = st.gap_m(F, wall_m)          # first: the later solves start at its indentation
    top = st.force_N(config.D_min_m, wall_m)
    bottom = case.static_force_N(config.D_max_m, wall_m)
    top_after = st.force_N(config.D_min_m, wall_m + s)
    admissible = (max(bottom, config.F_min_N + tol), min(top, config.F_max_N - tol))
    best = min(top_after, admissible[1])
    best = best if best >= admissible[0] else math.nan
    reachable = config.D_min_m <= D <= config.D_max_m
    H_max = thickest_wall_m(st, F, config.D_min_m, wall_m, D) if reachable else math.nan
    scale, moment = magnet_needed(case, F, wall_m + s, config.D_min_m, st)
    floor_step = math.nan
    if not reachable and math.isnan(best) and admissible[0] <= admissible[1]:
        # neither the set point nor the whole step: the most the lowest set point rejects
        low = admissible[0]
        floor_step = thickest_wall_m(st, low, config.D_min_m, wall_m,
                                     st.gap_m(low, wall_m)) - wall_m
    return WallEnvelope(wall_m, F, s, top, bottom, top_after, admissible, best, D,
                        H_max - wall_m, H_max, scale, moment, floor_step)


def check_magnet_serves(case: PlantCase, config: DesignConfig) -> None:
    """One line if the plant's magnet leaves every wall of the design's range [thin_wall_m,
    thick_wall_m] without an admissible set point: too weak at D_min on the thinnest wall, or
    too strong at D_max on the thickest."""
    mp, tol = case.params.magnet, config.settling_tolerance_N
    thin, thick = config.thin_wall_m, config.thick_wall_m
    what = ("force table" if mp.has_table else
            f"moment_stator_A_m2 = {mp.moment_stator_A_m2:g} A.m^2")
    top = case.static_force_N(config.D_min_m, thin)
    if top < config.F_min_N + tol:
        scale, moment = magnet_needed(case, config.F_min_N + tol, thin, config.D_min_m)
        need = f"{moment:.3g} A.m^2" if math.isfinite(moment) else f"{scale:.3g} x the pull"
        raise ParameterError(
            f"magnet: {what} gives at most {top:.3g} N at D = {config.D_min_m * 1e3:g} mm on "
            f"the thinnest wall ({thin * 1e3:g} mm), below F_min + settling tolerance = "
            f"{config.F_min_N + tol:g} N: no wall in [{thin * 1e3:g}, {thick * 1e3:g}] mm can "
            f"be served; expected a stator of at least {need}")
    bottom = case.static_force_N(config.D_max_m, thick)
    if bottom > config.F_max_N - tol:
        raise ParameterError(
            f"magnet: {what} gives at least {bottom:.3g} N at D = {config.D_max_m * 1e3:g} mm "
            f"on the thickest wall ({thick * 1e3:g} mm), above F_max - settling tolerance = "
            f"{config.F_max_N - tol:g} N: no wall in [{thin * 1e3:g}, {thick * 1e3:g}] mm can "
            f"be served; expected a weaker stator or a longer arm range (design.D_max_m)")


def _magnet_text(env: WallEnvelope, case: PlantCase, config: DesignConfig) -> str:
    mp = case.params.magnet
    now = "the force table's pull" if mp.has_table else f"{mp.moment_stator_A_m2:g} A.m^2"
    moment = ("" if not math.isfinite(env.stator_moment_needed_A_m2)
              else f"a stator moment of {env.stator_moment_needed_A_m2:.3g} A.m^2 ")
    return (f"{moment}({env.pull_scale_needed:.3g} x {now}) would hold {env.set_point_N:g} N "
            f"at D = {config.D_min_m * 1e3:g} mm after the +{env.step_m * 1e3:g} mm step")


def _limits_text(env: WallEnvelope, config: DesignConfig) -> str:
    """How the wall can be served: the step at the set point, the set point for the step."""
    s_mm, parts = env.step_m * 1e3, []
    if env.set_point_reachable:
        parts.append(f"at {env.set_point_N:g} N the arm rejects a thickening of at most "
                     f"{env.max_rejectable_step_m * 1e3:.2f} mm (design step {s_mm:g} mm)")
    else:
        parts.append(f"{env.set_point_N:g} N needs D = {env.D_needed_m * 1e3:.2f} mm, outside "
                     f"the arm's range [{config.D_min_m * 1e3:g}, {config.D_max_m * 1e3:g}] mm; "
                     f"set points {env.admissible_N[0]:.3g}-{env.admissible_N[1]:.3g} N are "
                     f"reachable")
    if math.isfinite(env.max_set_point_N):
        parts.append(f"the full {s_mm:g} mm step with a set point of at most "
                     f"{env.max_set_point_N:.3f} N")
    else:
        parts.append(f"no admissible set point rejects the full {s_mm:g} mm step (at D = "
                     f"{config.D_min_m * 1e3:g} mm the thicker wall gives "
                     f"{env.F_at_D_min_after_step_N:.3f} N)")
        if math.isfinite(env.step_at_lowest_set_point_m):
            parts.append(f"at the lowest admissible set point, {env.admissible_N[0]:.3g} N, "
                         f"it rejects at most {env.step_at_lowest_set_point_m * 1e3:.2f} mm")
    return "; ".join(parts)


def _safety_text(env: WallEnvelope, config: DesignConfig) -> str:
    F = env.F_at_D_min_after_step_N
    return (f"after the whole step the force settles at {F:.3f} N at D = "
            f"{config.D_min_m * 1e3:g} mm, " + ("inside the band" if F >= config.F_min_N
                                                else f"below F_min = {config.F_min_N:g} N"))


def classify(row: dict, env: WallEnvelope, case: PlantCase,
             config: DesignConfig) -> tuple[str, str]:
    """(verdict, reason) of one operating point or patient: ``row`` is the design's
    :func:`lapcam.pipeline.control.design.judge` result there, ``env`` its wall's envelope at
    the same set point. A wall outside the envelope is never a controller's failure; a spec
    missed only because the arm's range ends (set point unreachable, step not rejectable) is
    met with limits; any other missed spec is the controller's."""
    if not env.inside:
        return "outside_envelope", (
            f"on a {env.wall_m * 1e3:.1f} mm wall the arm reaches "
            f"{env.F_at_D_max_N:.3f}-{env.F_at_D_min_N:.3f} N (D in [{config.D_min_m * 1e3:g}, "
            f"{config.D_max_m * 1e3:g}] mm): no set point with its settled band (+-"
            f"{config.settling_tolerance_N:g} N) inside [{config.F_min_N:g}, "
            f"{config.F_max_N:g}] N; " + _magnet_text(env, case, config))
    margins_only = row.get("specs_judged") == "margins"
    controller = [k.replace("_met", "") for k in ("margins_met", "overshoot_met")
                  if not row[k] and not (margins_only and k == "overshoot_met")]
    # the judge's step check moves D by the step (exact on the bed); the envelope's is exact
    # on every tissue: either one finding the arm's range too short makes it physical
    physical = (not row["reachable"] or not row.get("step_feasible", True)
                or not env.step_rejectable)
    if not margins_only and not row["settling_met"] and not physical:
        controller.append("settling")
    if controller:
        return "fails_specs", (f"the controller misses {'+'.join(controller)} where the arm "
                               f"and the magnet can serve")
    if row["all_met"]:
        reason = "all specs met"
        if not margins_only and env.set_point_reachable:
            reason += (f"; at {env.set_point_N:g} N the arm rejects a thickening of up to "
                       f"{env.max_rejectable_step_m * 1e3:.2f} mm")
            if not env.step_rejectable:
                reason += (f" (after the whole +{env.step_m * 1e3:g} mm step the force at D = "
                           f"{config.D_min_m * 1e3:g} mm, {env.F_at_D_min_after_step_N:.3f} "
                           f"N, is within the settling tolerance)")
        return "meets_specs", reason
    return "meets_with_limits", "; ".join((_limits_text(env, config), _safety_text(env, config),
                                           _magnet_text(env, case, config)))


def envelope_columns(env: WallEnvelope) -> dict:
    """The envelope's figures as table columns (margins.csv, the estimation's summary.csv)."""
    return {"max_set_point_N": env.max_set_point_N,
            "max_rejectable_step_mm": 1e3 * env.max_rejectable_step_m}


def statics_case(case: PlantCase, model: str) -> PlantCase:
    """The one-slice plant of ``case``'s chain: the same vertical rest relation as any number
    of pan slices (tests/control/test_envelope.py), at a fraction of the cost."""
    return PlantCase.build(case.params.tissue.chain, n_slices=1, model=model)


def point_verdict(case: PlantCase, wall_m: float, set_point_N: float, row: dict,
                  config: DesignConfig, cache: dict | None = None) -> tuple[dict, WallEnvelope]:
    """The verdict columns of one judged point (``row``: the judge's result for the plant
    ``case`` at ``set_point_N`` on wall ``wall_m``): verdict, verdict_reason and
    :func:`envelope_columns`; and the envelope. ``cache`` ({}) keeps envelopes of points met
    before (the design's alias points)."""
    statics = statics_case(case, config.tissue_model)
    key = (statics.params.tissue.chain, wall_m, set_point_N)
    env = None if cache is None else cache.get(key)
    if env is None:
        env = wall_envelope(statics, wall_m, config, set_point_N)
        if cache is not None:
            cache[key] = env
    verdict, reason = classify(row, env, statics, config)
    return {"verdict": verdict, "verdict_reason": reason, **envelope_columns(env)}, env


def envelope_grid(case: PlantCase, config: DesignConfig) -> dict:
    """The reachable band over walls for the figure and envelope.csv: {"wall_m",
    "F_at_D_min_N", "F_at_D_max_N", "max_set_point_for_step_N"} on walls a quarter step apart
    from about two thirds of the thinnest to the thickest plus 1.5 steps (inside the tissue
    model's walls). The step's curve is the band's top one step thicker (module docstring),
    read off the same grid; it is capped at F_max - tol and NaN where it falls below F_min +
    tol (no admissible set point rejects the step)."""
    import numpy as np
    lo, hi = _wall_range_m(case)
    s = config.disturbance_step_m
    lo, hi = max(lo, config.thin_wall_m / 1.5), min(hi - s, config.thick_wall_m + 1.5 * s)
    walls = lo + 0.25 * s * np.arange(int(math.floor((hi - lo) / (0.25 * s))) + 1)
    longer = np.concatenate([walls, walls[-1] + 0.25 * s * np.arange(1, 5)])
    st = WarmStatics(case)        # neighbouring walls: each solve starts at the last one's
    st.indentation_m(config.set_point_N, walls[-1])     # a first indentation to start from
    top = np.array([st.force_N(config.D_min_m, H) for H in longer])
    bottom = np.array([case.static_force_N(config.D_max_m, H) for H in walls])
    tol = config.settling_tolerance_N
    best = np.minimum(top[4:], config.F_max_N - tol)
    best[best < np.maximum(bottom, config.F_min_N + tol)] = np.nan
    return {"wall_m": walls, "F_at_D_min_N": top[:len(walls)], "F_at_D_max_N": bottom,
            "max_set_point_for_step_N": best}
