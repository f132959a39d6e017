"""The estimation results: the per-patient summary table, its cohort metrics, figure and report section.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
from lapcam.models.errors import DataError
from lapcam.models.plant import default_plant_tissue
from lapcam.pipeline.control.envelope import VERDICTS
from lapcam.pipeline.estimation.estimator import EstimationResult
from lapcam.pipeline.estimation.insertion import indentation_from_arc_m
from lapcam.pipeline.estimation.patients import Patient
from lapcam.pipeline.files import atomic_write, save_png

SUMMARY_COLUMNS = [
    "patient", "true_stiffness_scale", "true_time_scale", "true_wall_thickness_mm",
    "est_stiffness_scale", "est_stiffness_scale_ci_low", "est_stiffness_scale_ci_high",
    "est_time_scale", "est_time_scale_ci_low", "est_time_scale_ci_high",
    "est_wall_thickness_mm", "true_E1_N_per_m", "true_E2_N_per_m", "true_E3_N_per_m",
    "true_E4_N_per_m", "true_tau1_s", "true_tau2_s", "true_tau3_s", "true_tau4_s",
    "est_E1_N_per_m", "est_E2_N_per_m", "est_E3_N_per_m", "est_E4_N_per_m", "est_tau1_s",
    "est_tau2_s", "est_tau3_s", "est_tau4_s", "true_static_compliance_m_per_N",
    "est_static_compliance_m_per_N", "force_offset_N", "indentation_true_mm",
    "indentation_est_mm", "indentation_error_pct", "drag_true_N", "drag_est_N",
    "drag_error_pct", "truth", "bed_same_model_indentation_error_pct",
    "bed_same_model_drag_error_pct", "wall_seen_mm", "hold_force_N", "touch_force_N",
    "fe_drag_depth_mm", "fe_horizontal_force_N", "window_s", "hold_gap_mm", "default_set_point_N",
    "retuned_set_point_N", "set_point_feasible", "default_phase_margin_deg",
    "default_gain_margin_db", "default_settling_s", "default_reachable", "retuned_phase_margin_deg",
    "retuned_gain_margin_db", "retuned_settling_s", "retuned_reachable", "default_meets_specs",
    "retuned_meets_specs", "default_fails_because", "retuned_fails_because", "retune_note",
    "verdict", "verdict_reason", "max_set_point_N", "max_rejectable_step_mm", "error"]


#: Per-patient wall times: in the rows and the returned frame, not in summary.csv (they differ
#: from run to run); the stage writes them to its timing file (:func:`timings_doc`).
TIMING_COLUMNS = ["compute_s", "retune_s", "fe_truth_s", "fe_truth_cached", "envelope_s"]
#: The issue's limit on the estimation's compute time [s].
COMPUTE_LIMIT_S = 0.5

BOOL_COLUMNS = ["set_point_feasible", "default_reachable", "retuned_reachable",
                "default_meets_specs", "retuned_meets_specs"]


def _why(r: dict) -> str:
    why = [k.replace("_met", "") for k in ("margins_met", "settling_met", "overshoot_met")
           if not r[k]]
    if not r["reachable"]:
        why.append("unreachable")
    elif r.get("physically_infeasible") and not r.get("step_feasible", True):
        why.append("step_infeasible")     # no controller can: the arm's range ends first
    return "+".join(dict.fromkeys(why))


def summary_row(patient: Patient, result: EstimationResult, checks: dict, verdicts: dict,
                extra: dict | None = None) -> dict:
    """One patient's row; ``extra``: further columns (the same-model comparison, the truth)."""
    tc, ec = patient.chain(), result.chain
    d, t = verdicts["default"], verdicts["retuned"]
    row = {"patient": patient.name, "true_stiffness_scale": patient.stiffness_scale,
           "true_time_scale": patient.time_scale,
           "true_wall_thickness_mm": 1e3 * patient.wall_thickness_m,
           "est_stiffness_scale": result.stiffness_scale,
           "est_stiffness_scale_ci_low": result.stiffness_scale_ci[0],
           "est_stiffness_scale_ci_high": result.stiffness_scale_ci[1],
           "est_time_scale": result.time_scale,
           "est_time_scale_ci_low": result.time_scale_ci[0],
           "est_time_scale_ci_high": result.time_scale_ci[1],
           "est_wall_thickness_mm": 1e3 * result.wall_thickness_m}
    for label, c in (("true", tc), ("est", ec)):
        for i, (E, tau) in enumerate(zip(c.stiffness_N_per_m, c.retardation_time_s), start=1):
            row[f"{label}_E{i}_N_per_m"] = E
            row[f"{label}_tau{i}_s"] = tau
        row[f"{label}_static_compliance_m_per_N"] = c.static_compliance_m_per_N
    row.update({"force_offset_N": result.force_offset_N,
                "indentation_true_mm": 1e3 * checks["indentation_true_m"],
                "indentation_est_mm": 1e3 * checks["indentation_estimated_m"],
                "indentation_error_pct": checks["indentation_error_pct"],
                "drag_true_N": checks["drag_true_N"], "drag_est_N": checks["drag_estimated_N"],
                "drag_error_pct": checks["drag_error_pct"], "window_s": result.window_s,
                "compute_s": result.compute_s, "retune_s": result.retune_s,
                "hold_gap_mm": 1e3 * result.D_hold_m,
                "default_set_point_N": d["op"]["target_F_c_N"],
                "retuned_set_point_N": result.set_point_N,
                "set_point_feasible": result.set_point_feasible,
                "default_phase_margin_deg": d["phase_margin_deg"],
                "default_gain_margin_db": d["gain_margin_db"], "default_settling_s": d["settling_s"],
                "default_reachable": d["reachable"],
                "retuned_phase_margin_deg": t["phase_margin_deg"],
                "retuned_gain_margin_db": t["gain_margin_db"], "retuned_settling_s": t["settling_s"],
                "retuned_reachable": t["reachable"], "default_meets_specs": d["all_met"],
                "retuned_meets_specs": t["all_met"],
                "default_fails_because": "" if d["all_met"] else _why(d),
                "retuned_fails_because": "" if t["all_met"] else _why(t),
                "retune_note": result.retune_note})
    w = result.window
    fe = w.fe_truth if w is not None else None
    row.update({"wall_seen_mm": 1e3 * w.wall_seen_m if w is not None else math.nan,
                "hold_force_N": w.hold_force_N if w is not None else math.nan,
                "touch_force_N": w.touch_force_N if w is not None else math.nan,
                "fe_drag_depth_mm": 1e3 * fe["drag_depth_m"] if fe else math.nan,
                "fe_horizontal_force_N": fe["drag_horizontal_force_N"] if fe else math.nan,
                "fe_truth_s": w.simulate_s if fe else math.nan,     # 0 when from the cache
                "fe_truth_cached": bool(fe["cached"]) if fe else None})
    row.update(extra or {})
    return row


def write_summary(rows: list[dict], path) -> pd.DataFrame:
    """summary.csv (atomic), booleans written as true/false (the issue's format); returns the
    table with the :data:`TIMING_COLUMNS` too (they are not written)."""
    frame = pd.DataFrame(rows, columns=SUMMARY_COLUMNS + TIMING_COLUMNS)
    out = frame[SUMMARY_COLUMNS].copy()
    for col in BOOL_COLUMNS:
        out[col] = out[col].map(lambda v: "" if not isinstance(v, (bool, np.bool_))
                                else "true" if v else "false")
    atomic_write(path, lambda tmp: out.to_csv(tmp, index=False, float_format="%.6g"))
    return frame


def plot_results(frame: pd.DataFrame, example: EstimationResult, path) -> None:
    """Estimated against true scales and wall (with 95 % intervals); measured and fitted
    indentation of one patient."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 2, figsize=(10, 8), dpi=110)
    for ax, key, label in ((axes[0, 0], "stiffness_scale", "stiffness scale s_E"),
                           (axes[0, 1], "time_scale", "time scale s_t")):
        x, y = frame[f"true_{key}"], frame[f"est_{key}"]
        err = np.vstack([y - frame[f"est_{key}_ci_low"], frame[f"est_{key}_ci_high"] - y])
        ax.errorbar(x, y, yerr=err, fmt="o", ms=4, capsize=2)
        lim = [min(x.min(), y.min()) * 0.9, max(x.max(), y.max()) * 1.1]
        ax.plot(lim, lim, "k--", lw=0.7)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"true {label}")
        ax.set_ylabel(f"estimated {label} (95 % CI)")
        ax.grid(alpha=0.3, which="both")
    ax = axes[1, 0]
    ax.plot(frame["true_wall_thickness_mm"], frame["indentation_error_pct"], "o", ms=4,
            label="static indentation at 2 N")
    ax.plot(frame["true_wall_thickness_mm"], frame["drag_error_pct"], "s", ms=4,
            label="pressure drag at 20 mm/s")
    if pd.to_numeric(frame.get("bed_same_model_indentation_error_pct"),
                     errors="coerce").notna().any():
        ax.plot(frame["true_wall_thickness_mm"], frame["bed_same_model_indentation_error_pct"],
                "o", ms=4, mfc="none", color="tab:blue", label="indentation, bed on bed")
        ax.plot(frame["true_wall_thickness_mm"], frame["bed_same_model_drag_error_pct"], "s",
                ms=4, mfc="none", color="tab:orange", label="drag, bed on bed")
    ax.axhspan(-10, 10, color="g", alpha=0.08, label="indentation spec +-10 %")
    for y in (-15, 15):
        ax.axhline(y, color="tab:orange", lw=0.7, ls="--")
    ax.set_xlabel("true wall thickness [mm]")
    ax.set_ylabel("prediction error [%]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1, 1]
    w = example.window
    r = default_plant_tissue().radius_m
    measured = example.measured_delta_m if example.measured_delta_m is not None \
        else indentation_from_arc_m(w.arc_m, r)
    ax.plot(w.time_s, 1e3 * measured, ".", ms=2, label="measured (potentiometers)")
    ax.plot(w.time_s, 1e3 * example.fitted_delta_m, "-", lw=1.2, label="fitted model")
    ax.plot(w.time_s, 1e3 * w.true_delta_m, "--", lw=1.0,
            label="true indentation (FE)" if w.fe_truth else "true indentation (plant)")
    ax.set_xlabel("time after touch [s]")
    ax.set_ylabel("indentation [mm]")
    ax.set_title(f"insertion test, patient {example.patient}", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def timings_doc(frame: pd.DataFrame, total_s: float) -> dict:
    """The estimation's timing file: per patient the estimation's compute time and the
    retune's, the worst of each, the limit and whether it is met, the stage's total."""
    def worst(column):
        values = pd.to_numeric(frame.get(column), errors="coerce")
        return float(values.max()) if values.notna().any() else None

    per_patient = {str(r["patient"]): {c: (None if pd.isna(r.get(c)) else float(r.get(c)))
                                       for c in TIMING_COLUMNS}
                   for _, r in frame.iterrows()}
    compute = worst("compute_s")
    return {"patients": per_patient, "compute_s_max": compute, "retune_s_max": worst("retune_s"),
            "compute_s_limit": COMPUTE_LIMIT_S,
            "compute_within_limit": None if compute is None else compute <= COMPUTE_LIMIT_S,
            "total_s": total_s}


def write_cohort_metrics(frame: pd.DataFrame, path: Path) -> None:
    """The cohort's figures of merit for `dvc metrics show/diff` (the issue's acceptance numbers)."""
    def worst(column):
        values = pd.to_numeric(frame.get(column), errors="coerce").abs()
        return float(values.max()) if values.notna().any() else None

    def count(column):
        return int(frame[column].astype(str).str.lower().eq("true").sum()) if column in frame else 0

    doc = {"n_patients": int(len(frame)),
           "indentation_error_pct_max_abs": worst("indentation_error_pct"),
           "drag_error_pct_max_abs": worst("drag_error_pct"),
           "bed_same_model_indentation_error_pct_max_abs":
               worst("bed_same_model_indentation_error_pct"),
           "bed_same_model_drag_error_pct_max_abs": worst("bed_same_model_drag_error_pct"),
           "window_s": worst("window_s"),
           "default_meets_specs": count("default_meets_specs"),
           "retuned_meets_specs": count("retuned_meets_specs"),
           # the default controller's envelope verdicts (pipeline/control/envelope.py)
           "verdicts": {v: int(frame["verdict"].eq(v).sum()) if "verdict" in frame else 0
                        for v in VERDICTS}}
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=2) + "\n"))


def _json(v):
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, (np.floating, np.integer)):
        v = float(v)
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    return str(v)


def report_section(folder: str | Path) -> str:
    """The tuning report's section (``lapcam report --estimation DIR``): accuracy against the
    issue's limits, and on which patients the default controller fails the specs and why."""
    import html
    folder = Path(folder)
    path = folder / "summary.csv"
    if not path.is_file():
        raise DataError("no estimation summary; run `lapcam estimation`", file=path)
    frame = pd.read_csv(path)
    e = html.escape

    def flag(column):
        return frame[column].astype(str).str.lower().eq("true") if column in frame \
            else pd.Series(False, index=frame.index)

    default_ok, retuned_ok = flag("default_meets_specs"), flag("retuned_meets_specs")
    def column(name):          # NaN where the summary lacks the column (the text says "nan")
        if name not in frame:
            return pd.Series(math.nan, index=frame.index, dtype=float)
        return pd.to_numeric(frame[name], errors="coerce")

    ind, drag = column("indentation_error_pct").abs(), column("drag_error_pct").abs()
    win = column("window_s")
    # compute times differ from run to run: they stay in the stage's timing file, out of the
    # report (a tracked output), which names the file
    n = len(frame)
    truth = frame["truth"].dropna().astype(str).unique().tolist() if "truth" in frame else []
    fe = truth == ["fe"]
    against = ("against the finite-element truth (each patient's insertion creep record, "
               "relaxed indentation and sliding drag are FE runs; the estimator fits the "
               "bonded-layer model)" if fe else
               "against the simulated plant (the estimator fits its own tissue model)")
    parts = ["<h2>Online tissue estimation and retuning (Section VI.A)</h2>",
             f"<p>{n} virtual patients, {e(against)}. Static indentation at 2 N: worst "
             f"|error| {ind.max():.2f} % (limit 10 %); steady drag at 20 mm/s: worst "
             f"{drag.max():.2f} % (limit 15 %); window {win.max():g} s (limit 3 s); "
             f"estimation compute time: checked by the stage against its "
             f"{COMPUTE_LIMIT_S:g} s limit, in results/timings/estimation.json.</p>"]
    if fe:
        b_ind = column("bed_same_model_indentation_error_pct").abs()
        b_drag = column("bed_same_model_drag_error_pct").abs()
        parts.append(f"<p>For comparison, the Winkler-bed estimator judged on the bed's own "
                     f"simulated truth (the same model on both sides): worst |error| "
                     f"{b_ind.max():.2f} % on indentation, {b_drag.max():.2f} % on drag.</p>")
        cols = [c for c in ("patient", "true_wall_thickness_mm", "true_stiffness_scale",
                            "est_stiffness_scale", "indentation_error_pct", "drag_error_pct",
                            "bed_same_model_indentation_error_pct",
                            "bed_same_model_drag_error_pct") if c in frame]

        def cell(v):
            return f"{v:.3g}" if isinstance(v, float) else str(v)
        rows = "".join("<tr>" + "".join(f"<td>{e(cell(r[c]))}</td>" for c in cols) + "</tr>"
                       for _, r in frame.iterrows())
        parts.append("<details><summary>Per patient: errors against the FE truth and the "
                     "bed's same-model errors [%]</summary><table><tr>"
                     + "".join(f"<th>{e(c)}</th>" for c in cols) + "</tr>" + rows
                     + "</table></details>")
    parts.append(f"<p><b>Default controller meets the specs on {int(default_ok.sum())} of {n} "
                 f"patients; the retuned one on {int(retuned_ok.sum())} of {n}.</b></p>")
    if "verdict" in frame:
        counts = frame["verdict"].fillna("not classified (error)").value_counts()
        parts.append("<p>" + e("Verdicts of the default controller (operating envelope: a "
                               "limit of the magnet and the arm apart from a controller that "
                               "fails): " + ", ".join(f"{n} {v}" for v, n in counts.items())
                               + ".") + "</p>")
    failing = frame[~default_ok]
    if len(failing):
        cols = [c for c in ("patient", "true_wall_thickness_mm", "true_stiffness_scale",
                            "true_time_scale", "default_fails_because", "verdict",
                            "max_set_point_N", "max_rejectable_step_mm", "verdict_reason",
                            "retuned_meets_specs", "retuned_fails_because", "retune_note")
                if c in failing]
        rows = "".join("<tr>" + "".join(f"<td>{e(str(r[c]))}</td>" for c in cols) + "</tr>"
                       for _, r in failing.iterrows())
        parts.append("<h3>Patients on which the default controller misses a spec, and "
                     "why</h3><table><tr>"
                     + "".join(f"<th>{e(c)}</th>" for c in cols) + "</tr>" + rows + "</table>")
    else:
        parts.append("<p>The default controller meets the specs on every patient.</p>")
    figure = folder / "estimation.png"
    if figure.is_file():
        import base64
        data = base64.b64encode(figure.read_bytes()).decode("ascii")
        parts.append(f'<figure><img alt="estimation against truth" style="width:100%" '
                     f'src="data:image/png;base64,{data}"><figcaption>Estimated against true '
                     f'scale factors; measured and fitted indentation of one patient'
                     f'</figcaption></figure>')
    return "".join(parts)

