"""The controller file (controller.json): read here, written by the design.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, unknown_name
from lapcam.pipeline.control.design_config import CONTROLLER_TYPES, DesignConfig


def read_controller_file(design) -> dict:
    """A controller document, checked against its schema (:func:`check_controller_document`):
    ``design`` is the path of a controller.json, or the document itself (a mapping, as a
    sweep hands a retuned controller to its runs)."""
    if isinstance(design, dict):
        return check_controller_document(design, "controller document (in memory)")
    p = Path(design)
    if not p.is_file():
        raise DataError("controller design not found; run `lapcam design` first", file=str(p))
    try:
        doc = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"not a controller file (JSON): {exc}", file=str(p)) from None
    return check_controller_document(doc, str(p))


#: The top-level keys of a controller file: those the controller reads (checked) and the
#: design's record of how it was found (free form).
DOCUMENT_KEYS = {"controller", "set_point_N", "limits", "loop", "specs", "achieved",
                 "tissue_model", "tissue_parameters", "tissue_extrapolation", "feasibility",
                 "operating_point_reading", "linearisation_checks", "design_search",
                 "estimation"}
#: ``controller``: key -> (required, kind); kinds below.
CONTROLLER_KEYS = {"type": (True, "type"), "form": (False, "text"),
                   "kp_m_per_N": (True, ">=0"), "ki_m_per_Ns": (True, ">=0"),
                   "kd_m_s_per_N": (True, ">=0"), "derivative_filter_s": (True, ">0"),
                   "sample_time_s": (True, ">0"), "computation_delay_samples": (True, "int>=0"),
                   "gain_schedule": (True, "mapping")}
SCHEDULE_KEYS = {"kind": (True, "schedule"), "formula": (False, "text"),
                 "h_ref_m": (True, ">0"), "k_m_ref_N_per_m": (False, ">0")}
LIMIT_KEYS = {"F_min_N": (True, ">0"), "F_max_N": (True, ">0"), "D_min_m": (True, ">=0"),
              "D_max_m": (True, ">0"), "arm_rate_limit_m_per_s": (True, ">0")}
LOOP_KEYS = {"arm_natural_frequency_Hz": (False, ">0"), "arm_damping": (False, ">0"),
             "force_sensor_lag_s": (False, ">=0"), "disturbance_step_m": (False, ">0")}
SCHEDULE_KINDS = ("magnet_stiffness",)
_EXPECTED = {">=0": "a finite number >= 0", ">0": "a finite number > 0",
             "int>=0": "a whole number >= 0", "text": "a text", "mapping": "a mapping",
             "type": f"one of {list(CONTROLLER_TYPES)}",
             "schedule": f"one of {list(SCHEDULE_KINDS)}"}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _ok(kind: str, v) -> bool:
    if kind == ">=0":
        return _is_number(v) and v >= 0
    if kind == ">0":
        return _is_number(v) and v > 0
    if kind == "int>=0":
        return _is_number(v) and float(v).is_integer() and v >= 0
    if kind == "text":
        return isinstance(v, str)
    if kind == "mapping":
        return isinstance(v, dict)
    if kind == "type":
        return v in CONTROLLER_TYPES
    return v in SCHEDULE_KINDS


def _check_section(data, schema: dict, where: str, file: str) -> None:
    if not isinstance(data, dict):
        raise DataError(f"{where}: expected a mapping, got {data!r}", file=file)
    for key in data:
        if key not in schema:
            raise DataError(f"{where}.{key}: {unknown_name('key', key, schema, n=3)}; expected "
                            f"some of {sorted(schema)}", file=file)
    for key, (required, kind) in schema.items():
        if key not in data:
            if required:
                raise DataError(f"{where}.{key}: missing; expected {_EXPECTED[kind]} (a "
                                f"controller file of `lapcam design` has it)", file=file)
            continue
        if not _ok(kind, data[key]):
            raise DataError(f"{where}.{key}: expected {_EXPECTED[kind]}, got {data[key]!r}",
                            file=file)


def check_controller_document(doc, file: str) -> dict:
    """``doc`` if it is a controller document the controller can run on, else a
    :class:`DataError` naming ``file`` and the key: known keys only; gains, filter, sample
    time and delay numbers in range; a known ``type`` and gain schedule; the limits a band
    and a gap range; the set point inside [F_min, F_max]."""
    if not isinstance(doc, dict):
        raise DataError(f"expected a mapping of {sorted(DOCUMENT_KEYS)}, got "
                        f"{type(doc).__name__}", file=file)
    for key in doc:
        if key not in DOCUMENT_KEYS:
            raise DataError(f"{unknown_name('key', key, DOCUMENT_KEYS, n=3)}; expected some of "
                            f"{sorted(DOCUMENT_KEYS)}", file=file)
    for key in ("controller", "set_point_N", "limits"):
        if key not in doc:
            raise DataError(f"{key}: missing (a controller file of `lapcam design` has it)",
                            file=file)
    _check_section(doc["controller"], CONTROLLER_KEYS, "controller", file)
    _check_section(doc["controller"]["gain_schedule"], SCHEDULE_KEYS,
                   "controller.gain_schedule", file)
    _check_section(doc["limits"], LIMIT_KEYS, "limits", file)
    if "loop" in doc:
        _check_section(doc["loop"], LOOP_KEYS, "loop", file)
    lim = doc["limits"]
    if not lim["F_min_N"] < lim["F_max_N"]:
        raise DataError(f"limits: F_min_N ({lim['F_min_N']}) must be below F_max_N "
                        f"({lim['F_max_N']})", file=file)
    if not lim["D_min_m"] < lim["D_max_m"]:
        raise DataError(f"limits: D_min_m ({lim['D_min_m']}) must be below D_max_m "
                        f"({lim['D_max_m']})", file=file)
    sp = doc["set_point_N"]
    if not _is_number(sp):
        raise DataError(f"set_point_N: expected a finite number of N, got {sp!r}", file=file)
    if not lim["F_min_N"] <= sp <= lim["F_max_N"]:
        raise DataError(f"set_point_N: {sp:g} N is outside the force band [limits.F_min_N, "
                        f"limits.F_max_N] = [{lim['F_min_N']:g}, {lim['F_max_N']:g}] N; expected "
                        f"a set point inside the band", file=file)
    return doc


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
        "tissue_model": config.tissue_model,
        "tissue_parameters": result.get("tissue_parameters", "Table I"),
        "tissue_extrapolation": result.get("tissue_extrapolation", {}),
        "feasibility": result.get("feasibility", {}),
        "operating_point_reading": (
            "row_<L>N: the tissue of the parameter table's row L (the fit's loads, else Table "
            "I) at the set point (the loop regulates every patient to the set point); "
            "band_<F>N: the band's edges with their own load's tissue, margins only; "
            "wall_<H>mm: walls at the set point. physically_infeasible marks a spec no "
            "controller can meet with this magnet and arm (see note); tissue_extrapolated a "
            "force outside the fitted loads, where the nearest row's tissue is used; verdict "
            "(operating envelope): meets_specs, meets_with_limits (missed only where the arm's "
            "range ends; verdict_reason says how much), outside_envelope (no admissible set "
            "point on that wall with this magnet), fails_specs (the controller's failure)"),
        "linearisation_checks": checks,
        "design_search": result["search"],
    }


MARGIN_COLUMNS = ["operating_point", "phase_margin_deg", "gain_margin_db", "crossover_hz",
                  "settling_s", "overshoot_N"]


# after the columns: which specs apply, whether they hold, and what no controller can do
MARGIN_FLAG_COLUMNS = ["specs_judged", "all_met", "physically_infeasible", "tissue_extrapolated",
                       "tissue_from_load_N", "note"]

# the operating envelope's verdict (pipeline/control/envelope.py): safety apart from performance
VERDICT_COLUMNS = ["verdict", "verdict_reason", "max_set_point_N", "max_rejectable_step_mm"]

