"""The controller retuned on the estimated plant, and every controller judged on the patient's true plant.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
from lapcam.models.errors import FitError
from lapcam.models.parameters import VoigtChain
from lapcam.models.plant_statics import PlantCase
from lapcam.models.tissue import TissueParams
from lapcam.models.tissue_steady import delta_for_normal_force
from lapcam.pipeline.control.design import judge
from lapcam.pipeline.estimation.config import EstimationConfig
from lapcam.pipeline.estimation.estimator import EstimationResult, estimate_from_window
from lapcam.pipeline.estimation.insertion import (
    measure_window,
    measure_window_fe,
    plant_case,
)
from lapcam.pipeline.estimation.patients import Patient


def operating_point(name: str, chain: VoigtChain, wall_m: float, F_target_N: float,
                    design_config, load_row_N: float = 2.0, model: str = "layer"):
    """``controller_design.find_operating_point`` on the one-slice plant (fast; the same
    vertical physics), then the linearisation of the design's two-slice plant at the same rest
    state (both slices' states are the one slice's)."""
    from lapcam.pipeline.control.linearisation import linearise
    from lapcam.pipeline.control.operating_points import (
        OperatingPoint,
        find_operating_point,
    )
    c1, c2 = plant_case(chain, 1, model), plant_case(chain, 2, model)
    op1 = find_operating_point(name, c1, load_row_N, wall_m, F_target_N, design_config.D_min_m,
                               design_config.D_max_m)
    nc = c1.plant.x.numel() - c1.tissue.x.numel()      # the capsule's states come first
    x1 = op1.lin.x
    x2 = np.concatenate([x1[:nc], x1[nc:], x1[nc:]])
    u2 = c2.inputs(op1.D_m, wall_m)
    xdot = np.array(c2.plant.function()(x2, u2, c2.plant.p0())[0]).ravel()
    if x2.size != c2.plant.x.numel() or np.max(np.abs(xdot)) > 1e-6:
        raise FitError(f"operating point {name}: the one-slice rest state is not a rest state "
                       f"of the two-slice plant (max |dx/dt| {np.max(np.abs(xdot)):.2e})")
    # the base plant object with the chain's parameter vector: its Jacobian function is cached
    lin = linearise(PlantCase.build(n_slices=2, model=model).plant, x2, u2, p=c2.plant.p0())
    return OperatingPoint(name, load_row_N, wall_m, op1.D_m, F_target_N, op1.F_c_N, op1.h_m,
                          op1.delta_m, op1.reachable, lin, c2)


def _feasible_set_point(chain, wall_m, design_config, config) -> tuple[float, bool]:
    """The set point the retune uses: the design's, unless the arm cannot hold it with
    ``D_margin_m`` of its range to spare (module docstring)."""
    c1 = plant_case(chain, 1, config.tissue_model)
    F = design_config.set_point_N
    lo, hi = design_config.D_min_m + config.D_margin_m, design_config.D_max_m - config.D_margin_m
    F_at_lo, F_at_hi = c1.rest_force_N(lo, wall_m), c1.rest_force_N(hi, wall_m)
    step = config.set_point_step_N
    floor = design_config.F_min_N + design_config.settling_tolerance_N
    if F_at_lo < F:                       # even the smallest gap gives too little force
        F_new = math.floor(F_at_lo / step + 1e-9) * step
        return (max(F_new, floor), F_new >= floor)
    if F_at_hi > F:                       # even the largest gap gives too much force
        F_new = math.ceil(F_at_hi / step - 1e-9) * step
        ceiling = design_config.F_max_N - design_config.settling_tolerance_N
        return (min(F_new, ceiling), F_new <= ceiling)
    return F, True


def retune(result: EstimationResult, design_config, config: EstimationConfig) -> dict:
    """Design the controller for the estimated plant (fills ``result.controller``)."""
    from lapcam.models.magnet_statics import MagnetModel
    from lapcam.pipeline.control.controller_file import controller_json
    from lapcam.pipeline.control.design import design_gains
    from lapcam.pipeline.control.loop import build_loop
    started = time.perf_counter()
    magnet = MagnetModel()
    F_set, feasible = design_config.set_point_N, True
    op = operating_point("estimated", result.chain, result.wall_thickness_m, F_set,
                         design_config, config.template_load_N, config.tissue_model)
    lo = design_config.D_min_m + config.D_margin_m
    hi = design_config.D_max_m - config.D_margin_m
    if not (op.reachable and lo <= op.D_m <= hi):
        F_set, feasible = _feasible_set_point(result.chain, result.wall_thickness_m,
                                              design_config, config)
        op = operating_point("estimated", result.chain, result.wall_thickness_m, F_set,
                             replace(design_config, set_point_N=F_set), config.template_load_N,
                             config.tissue_model)
    cfg = replace(design_config, set_point_N=F_set)
    note = ""
    if F_set != design_config.set_point_N:
        note = (f"set point {F_set:g} N: {design_config.set_point_N:g} N needs D outside "
                f"[{lo * 1e3:g}, {hi * 1e3:g}] mm on this wall")
    if not feasible:
        note = (f"no set point >= F_min + settling tolerance is reachable with D in "
                f"[{lo * 1e3:g}, {hi * 1e3:g}] mm: this magnet cannot anchor the capsule with "
                f"a margin on this wall; kept at {F_set:g} N")
    loop = build_loop(op, cfg, magnet, op.h_m)
    gains, search = design_gains([loop], replace(cfg, n_grid=int(config.retune_n_grid)))
    row = judge(gains, loop, cfg)      # the design's own judge: the same rules everywhere
    doc = controller_json({"gains": gains, "rows": [row], "search": search, "ref": op,
                           "magnet": magnet}, cfg,
                          {"note": "retuned on the plant estimated at insertion "
                                   "(lapcam estimate); judged on the estimated plant"})
    doc["estimation"] = {"patient": result.patient,
                         "stiffness_scale": result.stiffness_scale,
                         "time_scale": result.time_scale,
                         "wall_thickness_m": result.wall_thickness_m,
                         "template_load_N": config.template_load_N,
                         "set_point_feasible": feasible,
                         "design_set_point_N": design_config.set_point_N}
    result.controller, result.set_point_N, result.set_point_feasible = doc, F_set, feasible
    result.retune_note = note
    doc["estimation"]["note"] = note
    result.retune_s = time.perf_counter() - started
    return doc


def gains_of(controller: dict):
    """PidGains and the schedule's h_ref [m] of a controller.json-style dict."""
    from lapcam.pipeline.control.law import PidGains
    c = controller["controller"]
    return (PidGains(float(c["kp_m_per_N"]), float(c["ki_m_per_Ns"]), float(c["kd_m_s_per_N"]),
                     float(c["derivative_filter_s"]), float(c["sample_time_s"])),
            float(c["gain_schedule"]["h_ref_m"]))


def judge_on_truth(patient: Patient, controllers: dict, design_config,
                   config: EstimationConfig) -> dict:
    """Each controller (name -> controller.json dict) on the patient's true plant at the
    controller's own set point: the design stage's spec verdict and its figures."""
    from lapcam.models.magnet_statics import MagnetModel
    from lapcam.pipeline.control.loop import build_loop
    magnet = MagnetModel()
    loops, out = {}, {}
    for name, doc in controllers.items():
        gains, h_ref = gains_of(doc)
        F_set = float(doc["set_point_N"])
        if F_set not in loops:
            op = operating_point(f"{patient.name}_true", patient.chain(), patient.wall_thickness_m,
                                 F_set, replace(design_config, set_point_N=F_set),
                                 patient.template_load_N, config.tissue_model)
            loops[F_set] = build_loop(op, design_config, magnet, op.h_m)
        lp = loops[F_set]
        lp = replace(lp, schedule=magnet.stiffness_N_per_m(h_ref)
                     / magnet.stiffness_N_per_m(lp.op.h_m))
        out[name] = judge(gains, lp, replace(design_config, set_point_N=F_set))
    return out


def envelope_verdict(patient: Patient, row: dict, design_config) -> dict:
    """The operating envelope's verdict of a controller judged on the patient's true plant
    (``row``: :func:`judge_on_truth`'s result for it): verdict, verdict_reason,
    max_set_point_N and max_rejectable_step_mm at the controller's set point on the true wall
    (:func:`lapcam.pipeline.control.envelope.point_verdict`, statics only), and the time it
    took [s] (``envelope_s``)."""
    from lapcam.pipeline.control.envelope import point_verdict
    started = time.perf_counter()
    case = plant_case(patient.chain(), 1, design_config.tissue_model)
    columns, _ = point_verdict(case, patient.wall_thickness_m, float(row["op"]["target_F_c_N"]),
                               row, design_config)
    return {**columns, "envelope_s": time.perf_counter() - started}


def truth_checks(true_chain: VoigtChain, est_chain: VoigtChain, config: EstimationConfig) -> dict:
    """Static indentation at ``check_force_N`` (closed form) and steady pressure drag at
    ``check_speed_m_per_s`` (tissue_steady's marching solver) with the true and estimated
    chains, both on the Winkler bed (the bed estimator judged on its own model)."""
    out = {}
    for label, chain in (("true", true_chain), ("estimated", est_chain)):
        tp = TissueParams(chain=chain)
        out[f"indentation_{label}_m"] = delta_for_normal_force(tp, config.check_force_N,
                                                               0.0).delta_m
        out[f"drag_{label}_N"] = delta_for_normal_force(tp, config.check_force_N,
                                                        config.check_speed_m_per_s).F_p_N
    return _errors(out)


def _errors(out: dict) -> dict:
    out["indentation_error_pct"] = 100 * (out["indentation_estimated_m"]
                                          / out["indentation_true_m"] - 1)
    out["drag_error_pct"] = 100 * (out["drag_estimated_N"] / out["drag_true_N"] - 1)
    return out


def layer_static_indentation_m(chain: VoigtChain, wall_m: float, config: EstimationConfig) \
        -> float:
    """The layer's relaxed indentation [m] at ``check_force_N`` on wall ``wall_m`` (its static
    contact, :mod:`.layer_map`: ``u_H(delta) = F C_s``)."""
    from lapcam.pipeline.estimation.layer_map import estimator_map
    lmap = estimator_map(config, wall_m)
    return float(lmap.delta_of_unit(config.check_force_N * chain.static_compliance_m_per_N))


def layer_drag_N(chain: VoigtChain, wall_m: float, config: EstimationConfig) -> float:
    """The layer's steady pressure drag [N] at ``check_force_N`` and ``check_speed_m_per_s``
    on wall ``wall_m``: ``tissue_layer_steady`` (rigid contact, exact chain marching) at each
    thickness of the layer's grid, interpolated with the layer's cardinal splines in log H
    (its influence matrices at those walls are computed once and kept on disk)."""
    from lapcam.models.plant import default_plant_tissue
    from lapcam.models.tissue_layer import thickness_weights
    from lapcam.models.tissue_layer_steady import delta_for_force
    params = replace(default_plant_tissue("layer"), chain=chain, n_slices=1)
    grid = params.thickness_grid_m
    drags = [delta_for_force(params, config.check_force_N, config.check_speed_m_per_s,
                             H).F_p_N for H in grid]
    return float(sum(f * d for f, d in zip(thickness_weights(wall_m, grid), drags)))


def fe_truth_checks(window, result: EstimationResult, config: EstimationConfig) -> dict:
    """The layer estimate against the FE truth: static indentation at ``check_force_N`` (the
    FE's relaxed contact; the layer's static contact at the estimated wall) and steady
    pressure drag at ``check_speed_m_per_s`` (the FE's sliding run; the layer's steady
    contact at the estimated wall)."""
    truth = window.fe_truth
    out = {"indentation_true_m": truth["static_indentation_m"],
           "drag_true_N": truth["drag_N"],
           "indentation_estimated_m": layer_static_indentation_m(
               result.chain, result.wall_thickness_m, config),
           "drag_estimated_N": layer_drag_N(result.chain, result.wall_thickness_m, config)}
    return _errors(out)


def same_model_bed_errors(patient: Patient, config: EstimationConfig, design_config) -> dict:
    """The bed estimator on the bed's own simulated truth (the estimation before the FE truth:
    an inverse crime, for comparison): its indentation and drag errors [%]."""
    bed = replace(config, tissue_model="bed")
    window = measure_window(patient, bed, (design_config.D_min_m, design_config.D_max_m))
    result = estimate_from_window(window, bed, patient.name)
    checks = truth_checks(patient.chain(), result.chain, bed)
    return {"bed_same_model_indentation_error_pct": checks["indentation_error_pct"],
            "bed_same_model_drag_error_pct": checks["drag_error_pct"]}


def estimate_patient(patient: Patient, config: EstimationConfig, design_config=None,
                     fe_config=None) -> EstimationResult:
    """Insertion test on ``patient`` (the FE's truth or the plant's simulated one, noisy
    sensors), estimation, retune (``fe_config``: the ``fe:`` section, default FEConfig())."""
    if design_config is None:
        from lapcam.pipeline.control.design_config import DesignConfig
        design_config = DesignConfig()
    D_range = (design_config.D_min_m, design_config.D_max_m)
    if uses_fe_truth(config):
        window = measure_window_fe(patient, config, D_range, fe_config)
    else:
        window = measure_window(patient, config, D_range)
    result = estimate_from_window(window, config, patient.name)
    retune(result, design_config, config)
    return result


def uses_fe_truth(config: EstimationConfig) -> bool:
    return config.tissue_model == "layer" and config.fe_truth


def checks_for(patient: Patient, result: EstimationResult, config: EstimationConfig) -> dict:
    """The truth checks of the configured estimation (FE truth, or the plant's own model)."""
    if uses_fe_truth(config):
        return fe_truth_checks(result.window, result, config)
    if config.tissue_model == "layer":
        out = {"indentation_true_m": layer_static_indentation_m(
                   patient.chain(), patient.wall_thickness_m, config),
               "drag_true_N": layer_drag_N(patient.chain(), patient.wall_thickness_m, config),
               "indentation_estimated_m": layer_static_indentation_m(
                   result.chain, result.wall_thickness_m, config),
               "drag_estimated_N": layer_drag_N(result.chain, result.wall_thickness_m, config)}
        return _errors(out)
    return truth_checks(patient.chain(), result.chain, config)

