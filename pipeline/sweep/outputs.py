"""The sweep's outputs: summary, figure and the report section.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import pandas as pd
from lapcam.models.errors import DataError
from lapcam.pipeline.files import atomic_write, save_png
from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
from lapcam.pipeline.sweep.cohort import Cohort
from lapcam.pipeline.sweep.config import FIGURE, RUNS_TABLE, SweepConfig
from lapcam.pipeline.sweep.runs import _read_json
from lapcam.pipeline.sweep.runs_table import _clean, _csv_frame, write_runs_table
from lapcam.pipeline.sweep.statistics import summarise_rows


def write_outputs(out: Path, rows: list[dict], cohort: Cohort, closed_loop: ClosedLoopConfig,
                  config: SweepConfig, n_planned: int | None = None) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_runs_table(out / RUNS_TABLE, rows, n_planned=len(rows) if n_planned is None
                     else n_planned, complete=n_planned is None or len(rows) == n_planned)
    if rows:
        frame = _csv_frame(rows)
        atomic_write(out / "runs.csv",
                     lambda tmp: frame.to_csv(tmp, index=False, float_format="%.6g"))
    table, comparison = summarise_rows(rows, config)
    if table:
        st = pd.DataFrame(table)
        atomic_write(out / "summary.csv",
                     lambda tmp: st.to_csv(tmp, index=False, float_format="%.6g"))
    doc = {"cohort_file": cohort.source, "description": cohort.description,
           "n_patients": len(cohort.patients), "scenarios": [s.name for s in cohort.scenarios],
           "controllers": list(cohort.controllers),
           "default_controller": cohort.default_controller_path,
           "band_N": [closed_loop.F_min_N, closed_loop.F_max_N],
           "confidence_level": config.confidence_level,
           "intervals": "rates: Wilson score; means: percentile bootstrap "
                        f"({config.bootstrap_samples} resamples, seed {config.bootstrap_seed})",
           "n_runs_finished": len(rows), "summary": table, "default_vs_retuned": comparison}
    atomic_write(out / "summary.json",
                 lambda tmp: Path(tmp).write_text(json.dumps(_clean(doc), indent=1)))
    if rows:
        plot_outcomes(rows, closed_loop, out / FIGURE)


def plot_outcomes(rows: list[dict], closed_loop: ClosedLoopConfig, path: Path) -> None:
    """Extremes of F_c and time outside the band against wall thickness and stiffness scale."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    df = pd.DataFrame(rows)
    df = df[df["error"].fillna("") == ""]
    colours = {"default": "tab:blue", "retuned": "tab:green", "open": "tab:red"}
    markers = {"default": "o", "retuned": "^", "open": "s"}       # retuned often = default
    fig, axes = plt.subplots(3, 2, figsize=(9, 8.5), dpi=100, sharex="col")
    ys = (("min_Fc_N", "min F_c [N]"), ("max_Fc_N", "max F_c [N]"),
          ("time_outside_band_s", "time outside band [s]"))
    xs = (("wall_thickness_m", 1e3, "wall thickness H(0) [mm]"),
          ("stiffness_scale", 1.0, "stiffness scale [-]"))
    for i, (ycol, ylabel) in enumerate(ys):
        for j, (xcol, xk, xlabel) in enumerate(xs):
            ax = axes[i, j]
            for ctl, g in df.groupby("controller"):
                bad = g["fall"].astype(bool) | g["overload"].astype(bool)
                ax.scatter(g[xcol] * xk, g[ycol].astype(float), s=22, alpha=0.8,
                           marker=markers.get(ctl, "o"), facecolors="none",
                           edgecolors=colours.get(ctl, "k"), label=ctl)
                if bad.any():
                    ax.scatter(g[xcol][bad] * xk, g[ycol][bad].astype(float), s=40,
                               marker="x", color=colours.get(ctl, "k"))
            if ycol != "time_outside_band_s":
                ax.axhline(closed_loop.F_min_N, color="k", lw=0.6, ls="--")
                ax.axhline(closed_loop.F_max_N, color="k", lw=0.6, ls="--")
            if xcol == "stiffness_scale":
                ax.set_xscale("log")
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(ylabel)
            if i == 2:
                ax.set_xlabel(xlabel)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"cohort sweep: {df['patient'].nunique()} patients, band "
                 f"[{closed_loop.F_min_N:g}, {closed_loop.F_max_N:g}] N (dashed), x = fall or "
                 f"overload", fontsize=9)
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: save_png(fig, tmp))
    finally:
        plt.close(fig)


def sweep_report_section(directory: str | Path) -> str:
    """An HTML section (figure embedded) from a sweep's ``summary.json`` and figure."""
    import html
    directory = Path(directory)
    doc = _read_json(directory / "summary.json")
    if not isinstance(doc, dict):
        raise DataError("no sweep summary (run `lapcam sweep`)", file=str(directory /
                                                                         "summary.json"))
    e = html.escape
    parts = [f"<section id='cohort-sweep'><h2>Virtual-patient cohort sweep</h2>",
             f"<p>Cohort <i>{e(str(doc.get('description', '')))}</i>: "
             f"{doc.get('n_patients')} patients, "
             f"scenarios {e(', '.join(doc.get('scenarios', [])))}, "
             f"{doc.get('n_runs_finished')} runs. Intervals: {e(doc.get('intervals', ''))}, "
             f"{100 * doc.get('confidence_level', 0.95):g} %.</p>",
             "<table><tr><th>controller</th><th>scenario</th><th>runs</th><th>fall rate</th>"
             "<th>overload rate</th><th>runs outside band</th><th>time outside band, mean [s]"
             "</th><th>min F_c p5 [N]</th><th>max F_c p95 [N]</th></tr>"]

    def rate(r, name):
        v, lo, hi = (r.get(f"{name}_rate"), r.get(f"{name}_rate_ci_low"),
                     r.get(f"{name}_rate_ci_high"))
        if v is None:
            return "-"
        return f"{100 * v:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"

    def num(v, fmt=".3f"):
        return "-" if v is None or isinstance(v, str) else format(v, fmt)

    one_scenario = len(doc.get("scenarios", [])) == 1
    for r in doc.get("summary", []):
        if one_scenario and r["scenario"] == "all":
            continue                                      # the same numbers as its scenario
        parts.append(
            f"<tr><td>{e(r['controller'])}</td><td>{e(r['scenario'])}</td>"
            f"<td>{r['n_runs'] - r['n_errors']}</td><td>{rate(r, 'fall')}</td>"
            f"<td>{rate(r, 'overload')}</td><td>{rate(r, 'band_violation')}</td>"
            f"<td>{num(r.get('time_outside_band_s_mean'))} "
            f"[{num(r.get('time_outside_band_s_mean_ci_low'))}, "
            f"{num(r.get('time_outside_band_s_mean_ci_high'))}]</td>"
            f"<td>{num(r.get('min_Fc_N_p5'))}</td><td>{num(r.get('max_Fc_N_p95'))}</td></tr>")
    parts.append("</table>")
    c = doc.get("default_vs_retuned") or {}
    if c:
        parts.append(f"<p>Default against retuned, paired by patient and scenario "
                     f"({c['pairs']} pairs; bad = {e(c['outcome'])}): only the default bad "
                     f"{c['default_only_bad']}, only the retuned bad {c['retuned_only_bad']}, "
                     f"both {c['both_bad']}, neither {c['neither_bad']}.</p>")
        if "retuned_patients" in c:
            parts.append(f"<p>The retune kept the default controller on "
                         f"{c['retuned_equal_to_default_patients']} of "
                         f"{c['retuned_patients']} patients (same gains, set point and "
                         f"limits: their retuned runs are the default runs).</p>")
        if c.get("default_bad_patients"):
            parts.append("<p>Patients on which the default controller leaves the band: "
                         f"{e(', '.join(c['default_bad_patients']))}.</p>")
    fig = directory / FIGURE
    if fig.is_file():
        b64 = base64.b64encode(fig.read_bytes()).decode()
        parts.append(f"<figure><img alt='outcome against wall thickness and stiffness' "
                     f"src='data:image/png;base64,{b64}'><figcaption>Outcome against the "
                     f"patient's wall thickness and stiffness scale.</figcaption></figure>")
    parts.append("</section>")
    return "\n".join(parts)

