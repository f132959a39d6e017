"""Operating points of the design: rest states at a wanted force, and what the arm can reach.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import control as ct
import numpy as np
from lapcam.models.base import simulate
from lapcam.models.errors import FitError, ParameterError
from lapcam.models.geometry import stator_gap_m
from lapcam.models.parameters import VoigtChain, table1
from lapcam.models.plant_statics import PlantCase
from lapcam.pipeline.control.design_config import DesignConfig
from lapcam.pipeline.control.linearisation import Linearisation, linearise
from scipy.optimize import brentq


@dataclass
class OperatingPoint:
    """A linearisation point: name, tissue chain's load row [N], wall H [m], gap D [m], the
    contact force wanted and obtained [N], and whether D lies in the arm's range.

    ``D_needed_m`` is the gap the wanted force needs (outside the range when not reachable);
    ``judged`` says which specs apply there: "all" (the loop regulates to this force) or
    "margins" (a point the loop passes through, e.g. the band's edges: stability only)."""

    name: str
    load_row_N: float
    wall_m: float
    D_m: float
    target_F_c_N: float
    F_c_N: float
    h_m: float
    delta_m: float
    reachable: bool
    lin: Linearisation = field(repr=False)
    case: PlantCase = field(repr=False)
    D_needed_m: float = math.nan
    judged: str = "all"
    tissue_extrapolated: bool = False
    tissue_from_load_N: float = math.nan

    def summary(self) -> dict:
        return {"name": self.name, "load_row_N": self.load_row_N, "wall_m": self.wall_m,
                "D_m": self.D_m, "target_F_c_N": self.target_F_c_N, "F_c_N": self.F_c_N,
                "h_m": self.h_m, "delta_m": self.delta_m, "reachable": self.reachable,
                "D_needed_m": self.D_needed_m, "judged": self.judged,
                "tissue_extrapolated": self.tissue_extrapolated,
                "tissue_from_load_N": self.tissue_from_load_N}


def _gap_guess_m(case: PlantCase, wall_m: float, F_target_N: float) -> float:
    """D [m] from the closed forms: delta with the static bed force (tissue_steady) equal to
    F_target, h with F_my(h) = F_target + m g, then D = h - H - e_s - e_r + delta."""
    from lapcam.models.tissue_steady import static_normal_force_N
    tp, mp = case.params.tissue, case.params.magnet
    delta = brentq(lambda d: static_normal_force_N(tp, d) - F_target_N, 1e-9,
                   0.5 * tp.radius_m, xtol=1e-12)
    h = case.magnet_model().distance_for_pull_m(F_target_N + case.weight_N)
    return stator_gap_m(h, wall_m, mp.e_s_m, mp.e_r_m, delta)


def _secant_gap_m(name: str, case: PlantCase, wall_m: float, F_target_N: float) -> float:
    """Fallback: secant steps on ``rest_state``'s F_c(D) from the closed-form guess until
    within 1e-7 N of the target."""
    def excess(D):
        return case.rest_force_N(D, wall_m) - F_target_N

    D0 = _gap_guess_m(case, wall_m, F_target_N)
    D1 = D0 + 1e-4
    f0, f1 = excess(D0), excess(D1)
    for _ in range(20):
        if abs(f1) < 1e-7 or not math.isfinite(f1) or f1 == f0:
            break
        D0, D1, f0 = D1, D1 - f1 * (D1 - D0) / (f1 - f0), f1
        f1 = excess(D1)
    if not (math.isfinite(f1) and abs(f1) < 1e-6):
        raise FitError(f"operating point {name}: no gap D gives F_c = {F_target_N} N at H = "
                       f"{wall_m * 1e3:.1f} mm (secant ended at D = {D1 * 1e3:.3f} mm, "
                       f"F_c - target = {f1} N)")
    return D1


def find_operating_point(name: str, case: PlantCase, load_row_N: float, wall_m: float,
                         F_target_N: float, D_min_m: float, D_max_m: float,
                         judged: str = "all") -> OperatingPoint:
    """Rest state with F_c = F_target at wall H, linearised there.

    The gap comes from the rest relation directly (:meth:`PlantCase.gap_for_force_m`: the
    indentation where the plant's own bed carries F, the distance where the pull is F + m g),
    then ``rest_state`` gives the full state there; if its force misses the target by more than
    1e-6 N, secant steps on ``rest_state`` refine D. Outside [D_min, D_max] the nearer end is
    used (``reachable`` False, ``D_needed_m`` keeps the gap the force would need)."""
    if judged not in ("all", "margins"):
        raise ParameterError(f"find_operating_point: judged must be 'all' or 'margins', got "
                             f"{judged!r}")
    try:
        D_needed = case.gap_for_force_m(F_target_N, wall_m)[0]
    except (ValueError, ParameterError):      # no bracket: fall back to the secant
        D_needed = math.nan
    reachable = bool(D_min_m <= D_needed <= D_max_m)
    D = min(max(D_needed, D_min_m), D_max_m) if math.isfinite(D_needed) else D_needed
    rest = case.rest(D, wall_m) if math.isfinite(D) else None
    pl = case.plant
    iF = pl.index("outputs", "plant.F_c")
    if math.isfinite(D_needed) and reachable and (
            rest is None or abs(float(rest[1][iF]) - F_target_N) > 1e-6):
        D_needed = D = _secant_gap_m(name, case, wall_m, F_target_N)
        rest = case.rest(D, wall_m)
    elif not math.isfinite(D_needed):
        D_needed = _secant_gap_m(name, case, wall_m, F_target_N)
        reachable = bool(D_min_m <= D_needed <= D_max_m)
        D = min(max(D_needed, D_min_m), D_max_m)
        rest = case.rest(D, wall_m)
    if rest is None:
        raise FitError(f"operating point {name}: no rest state at D = {D * 1e3:.2f} mm, "
                       f"H = {wall_m * 1e3:.1f} mm (the capsule falls)")
    x, y = rest
    lin = linearise(pl, x, case.inputs(D, wall_m))
    return OperatingPoint(name, load_row_N, wall_m, float(D), F_target_N, float(y[iF]),
                          float(y[pl.index("outputs", "plant.h")]),
                          float(y[pl.index("outputs", "plant.delta")]), reachable, lin, case,
                          float(D_needed), judged)


def operating_points(config: DesignConfig,
                     chains: dict[float, VoigtChain] | None = None) -> list[OperatingPoint]:
    """The operating points of the design (module docstring, "Operating points").

    1. ``row_<L>N``: the tissue of every row L of ``chains`` (the fit's loads, else Table I)
       at the set point on the default wall
       (all specs: a patient's wall may be like any row, the loop holds it at the set point);
    2. ``band_<F>N``: the band's edges F_min and F_max, each with the tissue of its own load
       (tissue_at_load: interpolated between rows, the nearest row's outside them, flagged
       ``tissue_extrapolated``), default wall: margins only (the loop passes through them);
    3. ``wall_<H>mm_<label>``: the default, thinnest and thickest walls at the set point with
       the set point's tissue (as the band's; all specs; the default wall is the same point as
       the set point's row, kept under its own name).

    ``chains``: {load [N]: VoigtChain}, the tissue rows (default Table I; the pipeline passes
    the fit's parameters.csv).
    """
    from lapcam.models.parameters import tissue_at_load
    chains = table1() if chains is None else dict(chains)
    model = config.tissue_model
    cases = {load: PlantCase.build(chain, model=model) for load, chain in chains.items()}
    sp = config.set_point_N

    def tissue(F):
        """(case, extrapolated, from load) at force F: a tabulated row's own case, the nearest
        row's outside the table (models.parameters.tissue_at_load), else an interpolated one."""
        t = tissue_at_load(F, chains)
        if t.from_load_N in cases:
            return cases[t.from_load_N], t.extrapolated, t.from_load_N
        return PlantCase.build(t.chain, model=model), False, F

    points = []
    for load, case in cases.items():
        points.append(replace(find_operating_point(f"row_{load:g}N", case, load,
                                                   config.default_wall_m, sp, config.D_min_m,
                                                   config.D_max_m), tissue_from_load_N=load))
    for F in (config.F_min_N, config.F_max_N):
        case, extrapolated, from_load = tissue(F)
        points.append(replace(find_operating_point(f"band_{F:g}N", case, F,
                                                   config.default_wall_m, F, config.D_min_m,
                                                   config.D_max_m, judged="margins"),
                              tissue_extrapolated=extrapolated, tissue_from_load_N=from_load))
    nominal, extrapolated, from_load = tissue(sp)
    row = sp
    same = next((op for op in points if op.case is nominal and op.judged == "all"), None)
    for label, wall in (("default", config.default_wall_m), ("thinnest", config.thin_wall_m),
                        ("thickest", config.thick_wall_m)):
        name = f"wall_{wall * 1e3:g}mm_{label}"
        if same is not None and wall == config.default_wall_m:
            points.append(replace(same, name=name, load_row_N=row,
                                  tissue_extrapolated=extrapolated,
                                  tissue_from_load_N=from_load))
            continue
        points.append(replace(find_operating_point(name, nominal, row, wall, sp, config.D_min_m,
                                                   config.D_max_m),
                              tissue_extrapolated=extrapolated, tissue_from_load_N=from_load))
    return points


def step_feasibility(op: OperatingPoint, config: DesignConfig) -> dict:
    """Can ANY controller settle at this point after the wall step? After the step the same
    force needs the same h and delta, so the gap must move by exactly minus the step:
    ``D_after = D_needed - step``. If that is outside [D_min, D_max] no controller can bring
    the force back; the force at the range's end on the new wall is given (rest relation)."""
    step = config.disturbance_step_m
    # an OperatingPoint built without D_needed_m (NaN): at a reachable point it is D itself
    D_needed = op.D_needed_m if math.isfinite(op.D_needed_m) else op.D_m
    D_after = D_needed - step
    feasible = bool(op.reachable and config.D_min_m <= D_after <= config.D_max_m)
    out = {"D_after_step_needed_m": float(D_after), "step_feasible": feasible}
    if not feasible:
        D_end = min(max(D_after, config.D_min_m), config.D_max_m)
        out["F_c_at_range_end_after_step_N"] = op.case.static_force_N(D_end, op.wall_m + step)
    return out


def feasibility_summary(points: list[OperatingPoint], config: DesignConfig) -> dict:
    """What the magnet and the arm can reach at all (numbers for controller.json): the force at
    D = D_min on the thickest wall, the thickest wall on which the set point is reachable, and
    the force a SUDDEN wall thinning by the disturbance step gives at the default point before
    anything moves (tissue dashpots locked: the pull at h - step, minus the weight)."""
    ref = next(op for op in points if op.name.endswith("_default"))
    case = ref.case
    thick = next(op for op in points if op.name.endswith("_thickest"))
    sp = config.set_point_N
    e = case.params.magnet.e_s_m + case.params.magnet.e_r_m

    def excess(H):
        return case.static_force_N(config.D_min_m, H) - sp

    lo, hi = config.thin_wall_m * 0.5, 0.2
    H_max = brentq(excess, lo, hi, xtol=1e-7) if excess(lo) > 0 > excess(hi) else math.nan
    step = config.disturbance_step_m
    sudden = case.magnet_model().pull_N(ref.h_m - step) - case.weight_N
    return {
        "set_point_N": sp,
        "thickest_wall_m": thick.wall_m,
        "D_needed_on_thickest_wall_m": thick.D_needed_m,
        "F_c_at_D_min_on_thickest_wall_N": case.static_force_N(config.D_min_m, thick.wall_m),
        "thickest_wall_with_set_point_reachable_m": H_max,
        "sudden_thinning_step_m": step,
        "F_c_right_after_sudden_thinning_N": sudden,
        "sudden_thinning_overloads": bool(sudden > config.F_max_N),
        "h_at_default_point_m": ref.h_m,
        "e_s_plus_e_r_m": e,
        "note": ("a wall thinning faster than the arm (rate limit) cannot be followed by any "
                 "controller: the pull rises as (h/(h - dH))^4 at once; the closed-loop "
                 "scenarios thin the wall at a rate the arm can follow"),
    }


def dc_gain_check(op: OperatingPoint, dD_m: float = 5e-5) -> dict:
    """Static gain dF_c/dD of the linearisation (``-C A^-1 B + D``, full order) against the
    central finite difference of ``rest_state``'s F_c over D (+-dD) at the operating point."""
    lin = op.lin
    iD = lin.input_names.index("plant.D")
    iF = lin.output_names.index("plant.F_c")
    dc = float(-(lin.C[iF] @ np.linalg.solve(lin.A, lin.B[:, iD])) + lin.D[iF, iD])
    fd = (op.case.rest_force_N(op.D_m + dD_m, op.wall_m)
          - op.case.rest_force_N(op.D_m - dD_m, op.wall_m)) / (2 * dD_m)
    return {"linear_N_per_m": dc, "finite_difference_N_per_m": float(fd),
            "relative_difference": abs(dc - fd) / abs(fd)}


def step_check(op: OperatingPoint, reduced: ct.StateSpace, step_m: float = 1e-4,
               duration_s: float = 1.0, n: int = 101) -> dict:
    """Small step of D (default 0.1 mm) from rest: the nonlinear plant (CVODES via
    ``models.base.simulate``) against the reduced linear model's step response (ct.step_response,
    the same zero-order-held input)."""
    pl = op.case.plant
    t = np.linspace(0.0, duration_s, n)
    u0 = op.case.inputs(op.D_m, op.wall_m)
    u1 = u0.copy()
    u1[pl.index("inputs", "plant.D")] += step_m
    nl = simulate(pl, t, lambda _t: u1, x0=op.lin.x, rtol=1e-8, atol=1e-10)
    dF_nl = nl["plant.F_c"] - op.F_c_N
    lin = ct.step_response(reduced[["F_c"], ["D"]], t).outputs.ravel() * step_m
    return {"time_s": t, "nonlinear_dF_N": dF_nl, "linear_dF_N": lin,
            "max_abs_difference_N": float(np.max(np.abs(dF_nl - lin))),
            "step_amplitude_N": float(np.max(np.abs(lin)))}
