"""The FE against the bed and the paper's closed form at the same geometry, and a bed calibrated to the FE.
"""

from __future__ import annotations

import math

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.models.fe.config import FEConfig, reading_of
from lapcam.models.parameters import VoigtChain, chain_for_load

COMPARISON_COLUMNS = ("experiment", "eta_reading", "normal_force_N", "speed_m_per_s",
                      "fe_depth_mm", "bed_depth_mm", "cf_depth_mm",
                      "fe_horizontal_force_N", "bed_horizontal_force_N",
                      "cf_horizontal_force_N", "cf_plus_friction_horizontal_force_N",
                      "bed_over_fe_horizontal", "cf_over_fe_horizontal",
                      "bed_over_fe_depth", "fe_pressure_drag_N", "bed_pressure_drag_N",
                      "cf_pressure_drag_N", "cf_normal_force_at_fe_geometry_N",
                      "cf_normal_force_at_bed_geometry_N", "cf_horizontal_at_bed_geometry_N",
                      "fe_theta_F_deg", "fe_theta_B_deg", "bed_theta_F_deg", "bed_theta_B_deg",
                      "bed_rig_horizontal_force_N", "bed_rig_depth_mm",
                      "tissue_extrapolated", "tissue_from_load_N",
                      "wall_thickness_mm", "time_s", "model_depth_mm", "model_horizontal_force_N",
                      "model_over_fe_depth", "model_over_fe_horizontal")

#: The Fig. 4 experiments (both readings): the runs the calibration and the closed form's
#: choices are computed over.
FIG4_EXPERIMENTS = ("linear_speed", "linear_speed_tau_s", "normal_force", "normal_force_tau_s")

#: comparison.csv's capsule runs: Fig. 4 and the wall thickness (settled values).
CAPSULE_EXPERIMENTS = FIG4_EXPERIMENTS + ("thickness",)


def bed_steady(chain: VoigtChain, F: float, v: float, config: FEConfig, stiffness=1.0) -> dict:
    """The bed's steady state (independent steady solver) for a normal force and speed, with
    its chain's stiffnesses and viscosities scaled by ``stiffness`` (1: the bed as it is)."""
    from lapcam.models.tissue import TissueParams, friction_coefficient
    from lapcam.models.tissue_steady import delta_for_normal_force
    scaled = VoigtChain(tuple(stiffness * E for E in chain.stiffness_N_per_m),
                        tuple(stiffness * e for e in chain.viscosity_Ns_per_m))
    params = TissueParams(chain=scaled, radius_m=config.radius_m, length_m=config.length_m,
                          mu_static=config.mu_static, mu_dynamic=config.mu_dynamic)
    c = delta_for_normal_force(params, F, v)
    mu = float(friction_coefficient(v, params.mu_static, params.mu_dynamic,
                                    params.friction_smoothing_speed_m_per_s))
    return {"depth_m": c.delta_m, "pressure_drag_N": c.F_p_N, "friction_N": mu * F,
            "horizontal_force_N": c.F_p_N + mu * F, "theta_F_rad": c.theta_F_rad,
            "theta_B_rad": c.theta_B_rad}


def closed_form_at(row_geometry, chain, config: FEConfig, run_time_s, speed, thickness,
                   choices=None):
    from lapcam.models import paper_contact as pc
    g = pc.Geometry(theta_F_rad=row_geometry["theta_F_rad"],
                    theta_B_rad=row_geometry["theta_B_rad"], delta_m=row_geometry["depth_m"],
                    time_since_load_s=run_time_s, indentation_s=config.indentation_s,
                    speed_m_per_s=speed, wall_thickness_m=thickness)
    kwargs = dict(radius_m=config.radius_m, length_m=config.length_m,
                  specimen_height_m=config.specimen_height_m)
    return g, pc.forces(g, chain, choices or pc.Choices(), **kwargs), kwargs


def _close(a, b) -> bool:
    return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)


def _float(value) -> float:
    return float("nan") if value in ("", None) else float(value)


def layer_values(layer, experiment, F, v, H_mm) -> dict:
    """The layer model's columns of a capsule run from its layer.csv row (empty if none)."""
    for r in layer:
        if r["experiment"] == experiment and _close(r["normal_force_N"], F) \
                and _close(r["speed_m_per_s"], v) and _close(r["wall_thickness_mm"], H_mm):
            return {"model_depth_mm": _float(r["model_depth_mm"]),
                    "model_horizontal_force_N": _float(r["model_horizontal_force_N"])}
    return {"model_depth_mm": float("nan"), "model_horizontal_force_N": float("nan")}


def indentation_at(indentation, F, t_s) -> dict | None:
    """FE, layer and bed depth [mm] of the indentation run at force F at time t_s, linear
    between the FE's samples (indentation.csv); None if t_s lies beyond its samples."""
    rows = sorted((r for r in indentation if _close(r["normal_force_N"], F)),
                  key=lambda r: float(r["time_s"]))
    if not rows or not float(rows[0]["time_s"]) <= t_s <= float(rows[-1]["time_s"]) * (1 + 1e-12):
        return None
    t = np.array([float(r["time_s"]) for r in rows])
    return {k: float(np.interp(t_s, t, [_float(r[k]) for r in rows]))
            for k in ("fe_depth_mm", "model_depth_mm", "bed_depth_mm")}


def comparison_rows(summary: list[dict], config: FEConfig, chains, rig=(), layer=(),
                    indentation=()):
    """comparison.csv rows and closed_form_choices rows for the runs in ``summary``.

    Capsule runs (Fig. 4 under both readings, the wall thickness): FE, bed, closed form and the
    layer model (``layer``: layer.csv's rows, the model run as the FE was) settled values.
    Indentation runs: one row per ``fe.indentation_sample_times_s``, the FE's, the layer's and
    the bed's depth at that time (``indentation``: indentation.csv's rows); no horizontal force.

    The bed's numbers are its steady state for the run's own chain (the steady solver; it has no
    wall thickness: the thickness rows' bed values are the same at every wall); ``rig`` (the
    interaction stage's summary rows, optional) adds the bed's time-domain rig runs, which use
    Table I. The closed form's choices (closed_form_choices.csv) are computed over the Fig. 4
    runs."""
    from lapcam.models import paper_contact as pc
    rows, choice_rows, bed_cache = [], [], {}

    def rig_value(exp, F, v, key):
        for r in rig:
            if r["experiment"] == exp and abs(float(r["normal_force_N"]) - F) < 1e-9 \
                    and abs(float(r["speed_m_per_s"]) - v) < 1e-12:
                return float(r[key])
        return float("nan")
    for s in summary:
        if s["experiment"] == "indentation":
            rows += _indentation_rows(s, config, indentation)
            continue
        if s["experiment"] not in CAPSULE_EXPERIMENTS:
            continue
        reading = reading_of(s["experiment"])
        F, v = float(s["normal_force_N"]), float(s["speed_m_per_s"])
        H = config.thickness_m if s["experiment"] in FIG4_EXPERIMENTS else \
            1e-3 * float(s["wall_thickness_mm"])
        chain = chain_for_load(F, chains[reading])
        key = (reading, F, v)
        if key not in bed_cache:
            bed_cache[key] = bed_steady(chain, F, v, config)
        bed = bed_cache[key]
        t_run = config.indentation_s + config.travel_m / v
        fe_geo = {"theta_F_rad": math.radians(float(s["theta_F_deg"])),
                  "theta_B_rad": math.radians(float(s["theta_B_deg"])),
                  "depth_m": 1e-3 * float(s["depth_mm"])}
        g, cf_fe, kw = closed_form_at(fe_geo, chain, config, t_run, v, H)
        _, cf_bed, _ = closed_form_at(bed, chain, config, t_run, v, H)
        fe_fx = float(s["horizontal_force_N"])
        # the closed form's own depth: the indentation at which, with the FE's contact angles,
        # its normal force equals the run's (F_y is affine in delta at fixed angles)
        d1, d2 = fe_geo["depth_m"], 1.5 * fe_geo["depth_m"]
        f1 = closed_form_at(fe_geo, chain, config, t_run, v, H)[1].normal_N
        f2 = closed_form_at(fe_geo | {"depth_m": d2}, chain, config, t_run, v, H)[1].normal_N
        cf_depth = d1 + (F - f1) * (d2 - d1) / (f2 - f1)
        model = layer_values(layer, s["experiment"], F, v, s["wall_thickness_mm"])
        fe_depth = float(s["depth_mm"])
        rows.append({
            "experiment": s["experiment"], "eta_reading": reading, "normal_force_N": F,
            "speed_m_per_s": v, "fe_depth_mm": float(s["depth_mm"]),
            "bed_depth_mm": 1e3 * bed["depth_m"], "cf_depth_mm": 1e3 * cf_depth,
            "fe_horizontal_force_N": fe_fx, "bed_horizontal_force_N": bed["horizontal_force_N"],
            "cf_horizontal_force_N": cf_fe.horizontal_N,
            "cf_plus_friction_horizontal_force_N": cf_fe.horizontal_N + config.mu_dynamic * F,
            "bed_over_fe_horizontal": bed["horizontal_force_N"] / fe_fx,
            "cf_over_fe_horizontal": cf_fe.horizontal_N / fe_fx,
            "bed_over_fe_depth": 1e3 * bed["depth_m"] / float(s["depth_mm"]),
            "fe_pressure_drag_N": float(s["pressure_drag_N"]),
            "bed_pressure_drag_N": bed["pressure_drag_N"],
            "cf_pressure_drag_N": cf_fe.F_stress_x_N,
            "cf_normal_force_at_fe_geometry_N": cf_fe.normal_N,
            "cf_normal_force_at_bed_geometry_N": cf_bed.normal_N,
            "cf_horizontal_at_bed_geometry_N": cf_bed.horizontal_N,
            "fe_theta_F_deg": float(s["theta_F_deg"]), "fe_theta_B_deg": float(s["theta_B_deg"]),
            "bed_theta_F_deg": math.degrees(bed["theta_F_rad"]),
            "bed_theta_B_deg": math.degrees(bed["theta_B_rad"]),
            "bed_rig_horizontal_force_N": rig_value(s["experiment"], F, v, "horizontal_force_N"),
            "bed_rig_depth_mm": rig_value(s["experiment"], F, v, "depth_mm"),
            # where the run's tissue came from: its summary row's flags (experiments.tissue_flags)
            "tissue_extrapolated": s["tissue_extrapolated"],
            "tissue_from_load_N": s["tissue_from_load_N"],
            "wall_thickness_mm": float(s["wall_thickness_mm"]), "time_s": "",
            **model, "model_over_fe_depth": model["model_depth_mm"] / fe_depth,
            "model_over_fe_horizontal": model["model_horizontal_force_N"] / fe_fx})
        if s["experiment"] not in FIG4_EXPERIMENTS:
            continue
        for geo_name, geo in (("fe", fe_geo), ("bed", bed)):
            gg, _, kw = closed_form_at(geo, chain, config, t_run, v, config.thickness_m)
            for eff in pc.choice_effects(gg, chain, **kw):
                choice_rows.append({"experiment": s["experiment"], "normal_force_N": F,
                                    "speed_m_per_s": v, "geometry": geo_name} | eff)
    return rows, choice_rows, bed_cache


def _indentation_rows(s, config: FEConfig, indentation) -> list[dict]:
    """comparison.csv's rows of one indentation run: the depths at the sample times (a time
    beyond the run's press, from an earlier run of the group, is left out)."""
    out = []
    F = float(s["normal_force_N"])
    for t in config.indentation_sample_times_s:
        at = indentation_at(indentation, F, t)
        if at is None:
            continue
        out.append({"experiment": s["experiment"], "eta_reading": reading_of(s["experiment"]),
                    "normal_force_N": F, "speed_m_per_s": 0.0,
                    "fe_depth_mm": at["fe_depth_mm"], "bed_depth_mm": at["bed_depth_mm"],
                    "bed_over_fe_depth": at["bed_depth_mm"] / at["fe_depth_mm"],
                    "tissue_extrapolated": s["tissue_extrapolated"],
                    "tissue_from_load_N": s["tissue_from_load_N"],
                    "wall_thickness_mm": float(s["wall_thickness_mm"]), "time_s": t,
                    "model_depth_mm": at["model_depth_mm"],
                    "model_over_fe_depth": at["model_depth_mm"] / at["fe_depth_mm"]})
    return out


class BedCurve:
    """The bed's steady normal force and pressure drag against depth at one speed (steady
    solver on a depth grid), so that a stiffness factor s on every k_i and c_i costs nothing:
    with k and c scaled by s the element deflections are unchanged and the pressure scales by
    s, so ``F_n(delta; s) = s F_n(delta; 1)`` and ``F_p(delta; s) = s F_p(delta; 1)``."""

    def __init__(self, chain: VoigtChain, v: float, config: FEConfig, n: int = 32):
        from lapcam.models.tissue import TissueParams, friction_coefficient
        from lapcam.models.tissue_steady import steady_contact
        params = TissueParams(chain=chain, radius_m=config.radius_m, length_m=config.length_m,
                              mu_static=config.mu_static, mu_dynamic=config.mu_dynamic)
        # 5 um up: the grid the bundled data's calibration was computed on; below it, down to
        # 10 nm, the small forces F / s of a stiff tissue at the search's largest factor
        self.delta = np.concatenate([np.geomspace(1e-8, 5e-6, 12, endpoint=False),
                                     np.geomspace(5e-6, 0.45 * config.radius_m, n)])
        cs = [steady_contact(params, d, v) for d in self.delta]
        self.F_n = np.array([c.F_n_N for c in cs])
        self.F_p = np.array([c.F_p_N for c in cs])
        self.mu = float(friction_coefficient(v, params.mu_static, params.mu_dynamic,
                                             params.friction_smoothing_speed_m_per_s))

    def at(self, F: float, s: float = 1.0) -> dict:
        target = math.log(F / s)
        lf = np.log(self.F_n)
        if not lf[0] <= target <= lf[-1]:
            raise ParameterError(f"bed curve: normal force {F} N at stiffness factor {s} is "
                                 f"outside the depth grid")
        depth = math.exp(np.interp(target, lf, np.log(self.delta)))
        F_p = s * math.exp(np.interp(target, lf, np.log(np.maximum(self.F_p, 1e-300))))
        return {"depth_m": depth, "pressure_drag_N": F_p,
                "horizontal_force_N": F_p + self.mu * F}


def calibration_rows(comparison: list[dict], config: FEConfig, chains) -> list[dict]:
    """A stiffness factor s on the bed's k_i and c_i (an effective area A0 / s) fitted to the
    FE per reading: least squares of log(bed/FE) over the Fig. 4 runs (comparison.csv's other
    rows are left out), on the horizontal force
    and, separately, on the depth. The bed model itself is not changed."""
    from scipy.optimize import minimize_scalar
    out = []
    for reading in ("kNs_per_m", "tau_s"):
        sel = [c for c in comparison if c["eta_reading"] == reading
               and c["experiment"] in FIG4_EXPERIMENTS]
        if not sel:
            continue
        curves = {}
        for c in sel:
            key = (c["normal_force_N"], c["speed_m_per_s"])
            if key not in curves:
                curves[key] = BedCurve(chain_for_load(c["normal_force_N"], chains[reading]),
                                       c["speed_m_per_s"], config)

        def bed_at(log_s, c):
            return curves[(c["normal_force_N"], c["speed_m_per_s"])].at(c["normal_force_N"],
                                                                        math.exp(log_s))

        for target, fe_key, bed_key, scale in (
                ("horizontal_force", "fe_horizontal_force_N", "horizontal_force_N", 1.0),
                ("depth", "fe_depth_mm", "depth_m", 1e3)):
            def cost(log_s):
                return sum(math.log(scale * bed_at(log_s, c)[bed_key] / c[fe_key]) ** 2
                           for c in sel)
            res = minimize_scalar(cost, bounds=search_bounds(curves, sel),
                                  method="bounded", options={"xatol": 1e-4})
            s_fit = math.exp(res.x)
            one = [bed_at(0.0, c) for c in sel]
            fit = [bed_at(res.x, c) for c in sel]
            h_before = [b["horizontal_force_N"] / c["fe_horizontal_force_N"]
                        for b, c in zip(one, sel)]
            h_after = [b["horizontal_force_N"] / c["fe_horizontal_force_N"]
                       for b, c in zip(fit, sel)]
            d_before = [1e3 * b["depth_m"] / c["fe_depth_mm"] for b, c in zip(one, sel)]
            d_after = [1e3 * b["depth_m"] / c["fe_depth_mm"] for b, c in zip(fit, sel)]
            lin = [i for i, c in enumerate(sel) if c["experiment"].startswith("linear")]
            out.append({"eta_reading": reading, "fitted_on": target,
                        "stiffness_factor": s_fit,
                        "effective_area_mm2": 1e6 * 4.0e-4 / s_fit,
                        "horizontal_ratio_min_before": min(h_before),
                        "horizontal_ratio_max_before": max(h_before),
                        "horizontal_ratio_min_after": min(h_after),
                        "horizontal_ratio_max_after": max(h_after),
                        "depth_ratio_min_before": min(d_before),
                        "depth_ratio_max_before": max(d_before),
                        "depth_ratio_min_after": min(d_after),
                        "depth_ratio_max_after": max(d_after),
                        "bed_after_10_to_100_mm_per_s_N": " ".join(
                            f"{fit[i]['horizontal_force_N']:.4f}" for i in lin),
                        "speed_trend_bed_after": trend([fit[i]["horizontal_force_N"]
                                                         for i in lin]),
                        "speed_trend_fe": trend([sel[i]["fe_horizontal_force_N"]
                                                  for i in lin])})
    return out


def search_bounds(curves, rows, lo: float = 0.2, hi: float = 50.0) -> tuple[float, float]:
    """log bounds of the stiffness factor: [lo, hi], narrowed to the factors at which every
    run's force stays on its bed curve's depth grid (F / s inside the grid's forces)."""
    for c in rows:
        curve = curves[(c["normal_force_N"], c["speed_m_per_s"])]
        F = c["normal_force_N"]
        lo, hi = max(lo, F / curve.F_n[-1]), min(hi, F / curve.F_n[0])
    if not lo < hi:
        raise ParameterError(f"bed calibration: no stiffness factor keeps every Fig. 4 run on "
                             f"the bed's depth grid (factors {lo:.3g}-{hi:.3g})")
    return math.log(lo) + 1e-9, math.log(hi) - 1e-9      # inside: the grid check is inclusive


def trend(values) -> str:
    if len(values) < 2:
        return ""
    d = np.diff(values)
    return "rises" if (d > 0).all() else "falls" if (d < 0).all() else "mixed"


def describe_trend(values, xs, unit) -> str:
    """'rises', 'falls' or 'rises to its peak at X then falls' (for the report)."""
    t = trend(values)
    if t != "mixed":
        return t
    k = int(np.argmax(values))
    if 0 < k < len(values) - 1 and (np.diff(values[:k + 1]) > 0).all() \
            and (np.diff(values[k:]) < 0).all():
        return f"rises to a peak at {xs[k]:g} {unit}, then falls"
    return "is not monotonic"

