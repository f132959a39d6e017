"""The controller file (controller.json): read here, written by the design.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError
from lapcam.pipeline.control.design_config import DesignConfig


def read_controller_file(design) -> dict:
    """A controller document: ``design`` is the path of a controller.json, or the document
    itself (a mapping, as a sweep hands a retuned controller to its runs)."""
    if isinstance(design, dict):
        return design
    p = Path(design)
    if not p.is_file():
        raise DataError("controller design not found; run `lapcam design` first", file=str(p))
    try:
        return json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"not a controller file (JSON): {exc}", file=str(p)) from None





def _finite(v):
    """JSON-safe number: inf/NaN become strings."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, float, np.floating, np.integer)):
        v = float(v)
        return v if math.isfinite(v) else str(v)
    return v


def controller_json(result: dict, config: DesignConfig, checks: dict) -> dict:
    g, ref = result["gains"], result["ref"]
    rows = result["rows"]
    magnet = result["magnet"]
    return {
        "controller": {
            "type": config.controller_type, "form": "velocity (incremental) PID, "
            "u_k = sat(u_{k-1} + clip(s_k (v_k - v_{k-1}), rate Ts)), error e = F_meas - F_ref",
            "kp_m_per_N": g.kp_m_per_N, "ki_m_per_Ns": g.ki_m_per_Ns,
            "kd_m_s_per_N": g.kd_m_s_per_N, "derivative_filter_s": g.derivative_filter_s,
            "sample_time_s": g.sample_time_s,
            "computation_delay_samples": config.computation_delay_samples,
            "gain_schedule": {"kind": "magnet_stiffness",
                              "formula": "s = k_m(h_ref) / k_m(h_meas), k_m = -dF_my/dh",
                              "h_ref_m": ref.h_m,
                              "k_m_ref_N_per_m": magnet.stiffness_N_per_m(ref.h_m)},
        },
        "set_point_N": config.set_point_N,
        "limits": {"F_min_N": config.F_min_N, "F_max_N": config.F_max_N,
                   "D_min_m": config.D_min_m, "D_max_m": config.D_max_m,
                   "arm_rate_limit_m_per_s": config.arm_rate_limit_m_per_s},
        "loop": {"arm_natural_frequency_Hz": config.arm_natural_frequency_Hz,
                 "arm_damping": config.arm_damping,
                 "force_sensor_lag_s": config.force_sensor_lag_s,
                 "disturbance_step_m": config.disturbance_step_m},
        "specs": {"phase_margin_deg_min": config.phase_margin_spec_deg,
                  "gain_margin_db_min": config.gain_margin_spec_dB,
                  "settling_time_s_max": config.settling_time_spec_s,
                  "settling_tolerance_N": config.settling_tolerance_N,
                  "peak_force_after_step_N_max": config.F_max_N},
        "achieved": {
            "all_met": all(r["all_met"] for r in rows),
            "met_at": [r["operating_point"] for r in rows if r["all_met"]],
            "not_met_at": [r["operating_point"] for r in rows if not r["all_met"]],
            "worst_phase_margin_deg": min(r["phase_margin_deg"] for r in rows),
            "worst_gain_margin_db": min(r["gain_margin_db"] for r in rows),
            "operating_points": [{k: _finite(v) if not isinstance(v, (dict, list)) else v
                                  for k, v in r.items()} for r in rows],
        },
        "tissue_parameters": result.get("tissue_parameters", "Table I"),
        "tissue_extrapolation": result.get("tissue_extrapolation", {}),
        "feasibility": result.get("feasibility", {}),
        "operating_point_reading": (
            "row_<L>N: the tissue of Table I row L at the set point (the loop regulates every "
            "patient to the set point); band_<F>N: the band's edges with their own rows, margins "
            "only; wall_<H>mm: walls at the set point. physically_infeasible marks a spec no "
            "controller can meet with this magnet and arm (see note)"),
        "linearisation_checks": checks,
        "design_search": result["search"],
    }


MARGIN_COLUMNS = ["operating_point", "phase_margin_deg", "gain_margin_db", "crossover_hz",
                  "settling_s", "overshoot_N"]


# after the columns: which specs apply, whether they hold, and what no controller can do
MARGIN_FLAG_COLUMNS = ["specs_judged", "all_met", "physically_infeasible", "tissue_extrapolated",
                       "tissue_from_load_N", "note"]

