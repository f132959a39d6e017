"""Stage ``lapcam report``: the tuning report, ONE self-contained HTML page.

``lapcam report --out reports/`` reads the outputs of the earlier stages and writes
``reports/index.html``: every figure is embedded as a base64 PNG (``data:image/png;base64,``),
the style sheet is inline, nothing is fetched from a file or the network, so the page can be
mailed or archived on its own. An engineer reads it top to bottom to decide whether to trust
the controller:

1. verdict: which specs hold where, and what the closed loop did against the open loop;
2. plant and operating points (``controller.json``: gap D, force, distance h, indentation,
   reachability, the linearisation checks against the nonlinear plant);
3. controller and margins (``margins.csv`` and the specs met per operating point), Bode,
   Nyquist, step-response and linearisation figures;
4. closed-loop scenarios (``summary.csv``; each scenario's contact force against time with the
   band [F_min, F_max] drawn, closed loop and D held side by side, drawn here from the runs'
   HDF5 traces; where the closed loop's rms force error is larger than with D held, the
   caption says why, from the summary and the run's sensor reading against the true force);
5. the tissue fit (``metrics.json``, ``parameters.csv``, ``creep_fit.png``);
6. the interaction experiments (``summary.csv``, ``steady_check.csv``, their figures);
7. optional: the online estimation and the cohort sweep, shown only when
   their folder is given and exists.

Each section is one function ``section_<name>(folder, ...) -> str`` (an HTML fragment), listed
in :data:`SECTIONS`; a later stage adds its own by writing such a function (the estimation and
sweep sections first call ``lapcam.pipeline.estimation.report_section(folder)`` (or
``estimation_report_section``) / ``lapcam.pipeline.sweep.sweep_report_section(folder)`` if
those modules provide them, and fall back to rendering the folder's CSV/JSON files and
figures).

Layout: a table sits in its own box that scrolls sideways when the table is wider than the
page (headers break after underscores, notes wrap), images are never wider than the page, so no
element reaches past a 1280 or 800 px window (at 1280 px the design stage's tables are shown
whole).

A required input that is missing is a :class:`DataError` naming the file and the stage that
makes it. The page is written atomically.
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from lapcam.models.errors import DataError
from lapcam.models.fe.comparison import (
    COMPARISON_COLUMNS,
    FIG4_EXPERIMENTS,
    describe_trend,
    trend,
)
from lapcam.models.fe.experiments import VERIFICATION_COLUMNS
from lapcam.models.parameters import EXTRAPOLATION_RULE
from lapcam.pipeline.estimation.results import (
    report_section as estimation_report_section,
)
from lapcam.pipeline.files import atomic_write, check_output_folder
from lapcam.pipeline.sweep.outputs import sweep_report_section

log = logging.getLogger(__name__)


# input folder -> (files the report needs, the command that makes them)
REQUIRED = {
    "controller": (("controller.json", "margins.csv", "bode.png", "step_response.png"),
                   "lapcam design --out {folder}"),
    "closed_loop": (("summary.csv",), "lapcam closed-loop --out {folder}"),
    "fit": (("metrics.json", "parameters.csv", "creep_fit.png"),
            "lapcam fit --data data/processed/creep.h5 --out {folder}"),
    "interaction": (("summary.csv", "steady_check.csv"),
                    "lapcam interaction --out {folder} --fmus fmus"),
}


@dataclass(frozen=True)
class ReportInputs:
    """Folders of the stage outputs the report reads (``estimation``/``sweep`` optional)."""

    controller: Path
    closed_loop: Path
    fit: Path
    interaction: Path
    estimation: Path | None = None
    sweep: Path | None = None
    fe: Path | None = None
    fmi_tools: Path | None = None

    def check(self) -> None:
        """Every required file exists, or a DataError naming it and the stage that makes it."""
        for key, (files, command) in REQUIRED.items():
            folder = Path(getattr(self, key))
            for name in files:
                path = folder / name
                if not path.is_file():
                    raise DataError(f"the report needs this file; make it with "
                                    f"`{command.format(folder=folder)}`", file=str(path))
        for key in ("estimation", "fe", "sweep"):   # optional, but a folder named must exist
            folder = getattr(self, key)
            if folder is not None and not Path(folder).is_dir():
                raise DataError(f"--{key} names no folder (leave the option out to omit its "
                                f"section)", file=str(folder))
        if self.fmi_tools is not None and not Path(self.fmi_tools).is_file():
            raise DataError("--fmi-tools names no file (benchmarks/cosim_comm_step.py --csv "
                            "writes it; leave the option out to omit its section)",
                            file=str(self.fmi_tools))


def esc(value) -> str:
    return html.escape(str(value), quote=True)


def fmt(value, digits: int = 4) -> str:
    """A table cell: numbers to ``digits`` significant figures, booleans as yes/no."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if math.isnan(v):
            return ""
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:.{digits}g}"
    return str(value)


def png_tag(data: bytes, alt: str, width: str = "100%") -> str:
    """An <img> with the PNG embedded as a data URI."""
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise DataError(f"not a PNG image ({alt})")
    b64 = base64.b64encode(data).decode("ascii")
    return (f'<img alt="{esc(alt)}" style="max-width:min({width},100%)" '
            f'src="data:image/png;base64,{b64}">')


def png_file(path: Path, caption: str, width: str = "100%") -> str:
    path = Path(path)
    try:
        tag = png_tag(path.read_bytes(), caption, width)
    except DataError as exc:
        raise DataError(f"not a PNG image: {exc}", file=str(path)) from None
    return f'<figure>{tag}<figcaption>{esc(caption)}</figcaption></figure>'


def figure_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})   # no version metadata
    return buf.getvalue()


def table(frame: pd.DataFrame, cls: str = "", flag_columns=(), digits: int = 4) -> str:
    """A DataFrame as an HTML table; cells of ``flag_columns`` that are False/"false" are red,
    True green (the columns where True is good)."""
    # a header may break after an underscore, so a column is as wide as its values
    head = "".join(f"<th>{esc(c).replace('_', '_<wbr>')}</th>" for c in frame.columns)
    rows = []
    for _, r in frame.iterrows():
        cells = []
        for c in frame.columns:
            v = r[c]
            style = ""
            if c in flag_columns:
                b = _as_bool(v)
                if b is not None:
                    style = ' class="ok"' if b else ' class="bad"'
            if not style and isinstance(v, str) and len(v) > 30:
                style = ' class="text"'          # prose (notes): wrapped, left-aligned
            cells.append(f"<td{style}>{esc(fmt(v, digits))}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    # the box scrolls sideways when the table is wider than the page
    return (f'<div class="scroll"><table class="{cls}"><thead><tr>{head}</tr></thead><tbody>'
            + "".join(rows) + "</tbody></table></div>")


def _as_bool(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, str) and v.lower() in ("true", "false"):
        return v.lower() == "true"
    return None


def read_csv(path: Path, columns=(), stage: str = "") -> pd.DataFrame:
    path = Path(path)
    try:
        frame = pd.read_csv(path)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise DataError(f"cannot read CSV ({exc}); {stage}", file=str(path)) from None
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise DataError(f"missing column(s) {missing}; expected the output of {stage}",
                        file=str(path), column=missing[0])
    return frame


def read_json(path: Path) -> dict:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"cannot read JSON ({exc})", file=str(path)) from None


def _key(doc: dict, path: str, file: Path):
    """``doc["a"]["b"]`` for path "a.b", or a DataError naming the file and the key."""
    v = doc
    for part in path.split("."):
        if not isinstance(v, dict) or part not in v:
            raise DataError(f"missing key {path!r}; expected the output of `lapcam design`",
                            file=str(file))
        v = v[part]
    return v


def rests_on_rule(what: str, consequence: str, rule: str = EXTRAPOLATION_RULE) -> str:
    """The paragraph that says which values rest on the extrapolation rule: ``what`` (the
    forces or runs), the rule, and what follows for those values."""
    return f'<p class="badtxt">{esc(what)}; {esc(rule)}. {esc(consequence)}</p>'


def extrapolated(frame: pd.DataFrame) -> pd.Series:
    """The rows of a stage table whose tissue rests on the rule (``tissue_extrapolated``)."""
    return frame["tissue_extrapolated"].map(_as_bool).fillna(False).astype(bool)


def _loads(values) -> str:
    return ", ".join(f"{float(F):g}" for F in values)


#: What the tissue models of controller.json's ``tissue_model`` are (docs/models.md 2.2, 2.10).
TISSUE_MODEL_NAMES = {"layer": "the viscoelastic bonded layer the FE study confirms, default",
                      "bed": "the Winkler bed, kept for comparison"}


def section_verdict(inputs: ReportInputs) -> str:
    """Summary at the top: specs per operating point, closed vs open loop outcome."""
    doc = read_json(inputs.controller / "controller.json")
    f = inputs.controller / "controller.json"
    ach = _key(doc, "achieved", f)
    met, not_met = ach.get("met_at", []), ach.get("not_met_at", [])
    summary = read_csv(inputs.closed_loop / "summary.csv", ("scenario", "mode", "fall", "overload",
                                                            "time_outside_band_s", "duration_s",
                                                            "rms_error_N"),
                       "`lapcam closed-loop`")
    model = doc.get("tissue_model", "bed")
    items = [f"<li>Tissue model of the design and the loop: <b>{esc(model)}</b> "
             f"({esc(TISSUE_MODEL_NAMES.get(model, model))}; params.yaml <code>tissue.model</code>; "
             f"docs/validation.md compares the two models' margins, gaps and verdicts).</li>",
             f"<li>Design specs met at <b>{len(met)}</b> of {len(met) + len(not_met)} operating "
             f"points" + (f"; <b class=\"badtxt\">not met</b> at {esc(', '.join(not_met))}"
                          if not_met else "") + ".</li>"]
    infeasible = [p for p in ach.get("operating_points", []) if p.get("physically_infeasible")
                  and p.get("specs_judged", "all") == "all"]
    for p in infeasible:
        items.append(f"<li>{esc(p.get('operating_point'))}: no controller can meet the spec "
                     f"here: {esc(p.get('note', ''))}</li>")
    extrapolated = [p.get("operating_point") for p in ach.get("operating_points", [])
                    if p.get("tissue_extrapolated")]
    if extrapolated:
        items.append(f"<li>Operating points whose tissue rests on the extrapolation rule (a "
                     f"force outside the fitted loads): {esc(', '.join(extrapolated))}; see "
                     f"Plant and operating points.</li>")
    for mode in ("closed", "open"):
        s = summary[summary["mode"] == mode]
        if s.empty:
            continue
        falls = int(s["fall"].map(_as_bool).sum())
        over = int(s["overload"].map(_as_bool).sum())
        frac = (s["time_outside_band_s"] / s["duration_s"]).max() * 100.0
        label = "closed loop" if mode == "closed" else "D held (open loop)"
        items.append(f"<li>{label}: {len(s)} scenarios, {falls} with a fall, {over} with an "
                     f"overload, at most {frac:.2f} % of a run outside the band.</li>")
    worse = closed_worse(summary)
    if worse:
        items.append("<li class=\"badtxt\">The closed loop's rms force error is larger than with "
                     "D held in " + esc(", ".join(f"{s} ({c:.3g} against {h:.3g} N)"
                                                  for s, (c, h) in worse.items()))
                     + "; their figures' captions say why.</li>")
    return "<h2 id=\"verdict\">Verdict</h2><ul>" + "".join(items) + "</ul>"


def section_plant(inputs: ReportInputs) -> str:
    """The controller, limits, loop, and the operating points with the linearisation checks."""
    f = inputs.controller / "controller.json"
    doc = read_json(f)
    ctl = _key(doc, "controller", f)
    lim = _key(doc, "limits", f)
    ops = _key(doc, "achieved.operating_points", f)
    rows = []
    for p in ops:
        op = p.get("op", {})
        rows.append({"operating point": p.get("operating_point"),
                     "tissue row [N]": op.get("load_row_N"),
                     "tissue from [N]": op.get("tissue_from_load_N"),
                     "tissue extrapolated": op.get("tissue_extrapolated", False),
                     "wall H [mm]": _mm(op.get("wall_m")), "gap D [mm]": _mm(op.get("D_m")),
                     "target F_c [N]": op.get("target_F_c_N"), "F_c [N]": op.get("F_c_N"),
                     "h [mm]": _mm(op.get("h_m")), "indentation [mm]": _mm(op.get("delta_m")),
                     "dF_c/dD [N/mm]": _per_mm(p.get("dc_gain_N_per_m")),
                     "reachable": op.get("reachable"),
                     "reduced order": p.get("reduced_order"),
                     "note": p.get("note", "")})
    frame = pd.DataFrame(rows)
    gains = pd.DataFrame([{
        "type": ctl.get("type"), "Kp [mm/N]": _mm(ctl.get("kp_m_per_N")),
        "Ki [mm/(N s)]": _mm(ctl.get("ki_m_per_Ns")),
        "Kd [mm s/N]": _mm(ctl.get("kd_m_s_per_N")),
        "Ts [ms]": _ms(ctl.get("sample_time_s")), "set point [N]": doc.get("set_point_N"),
        "F_min [N]": lim.get("F_min_N"), "F_max [N]": lim.get("F_max_N"),
        "D range [mm]": f"{fmt(_mm(lim.get('D_min_m')))} - {fmt(_mm(lim.get('D_max_m')))}",
        "arm rate [mm/s]": _mm(lim.get("arm_rate_limit_m_per_s"))}])
    checks = doc.get("linearisation_checks", {})
    check_txt = ""
    if checks:
        dc, st = checks.get("dc_gain", {}), checks.get("small_step", {})
        check_txt = (f"<p>Linearisation at {esc(checks.get('operating_point'))}: static gain "
                     f"{fmt(dc.get('linear_N_per_m'))} N/m against a finite difference of the "
                     f"nonlinear rest state {fmt(dc.get('finite_difference_N_per_m'))} N/m "
                     f"(relative difference {fmt(dc.get('relative_difference'), 2)}); a "
                     f"{fmt(_mm(st.get('step_m')))} mm step of D: largest difference between the "
                     f"nonlinear plant and the reduced linear model {fmt(st.get('max_abs_difference_N'), 3)}"
                     f" N on a {fmt(st.get('step_amplitude_N'), 3)} N response.</p>")
    extra = ""
    feas = doc.get("feasibility")
    if isinstance(feas, dict) and feas:
        rows = []
        for k, v in feas.items():
            if isinstance(v, (dict, list)) or k == "note":
                continue
            if k.endswith("_m") and isinstance(v, (int, float)):
                k, v = k[:-2] + " [mm]", float(v) * 1e3
            elif k.endswith("_N"):
                k = k[:-2] + " [N]"
            rows.append({"quantity": k.replace("_", " "), "value": v})
        extra = ("<h3>What the magnet and the arm can reach</h3>" + table(pd.DataFrame(rows))
                 + (f"<p>{esc(feas['note'])}</p>" if "note" in feas else ""))
    return ("<h2 id=\"plant\">Plant and operating points</h2>"
            "<p>The plant (capsule, viscoelastic wall, dipole magnet) is linearised from the stator "
            "gap D and the wall thickness H to the contact force F_c at each operating point, "
            "reduced by balanced truncation, and closed through the arm, the force sensor and "
            "the computation delay (see the design stage's documentation).</p>"
            + "<h3>Controller</h3>" + table(gains)
            + "<h3>Operating points</h3>" + _design_extrapolation(doc)
            + table(frame, flag_columns=("reachable",)) + check_txt + extra)


def _design_extrapolation(doc: dict) -> str:
    ex = doc.get("tissue_extrapolation") or {}
    if not ex.get("loads_N"):
        return ""
    return rests_on_rule(f"Design: the tissue at {_loads(ex['loads_N'])} N lies outside the "
                         f"fitted loads ({_loads(ex.get('fitted_loads_N', []))} N)",
                         "The values there are marked tissue extrapolated.",
                         ex.get("rule", EXTRAPOLATION_RULE))


def section_margins(inputs: ReportInputs) -> str:
    f = inputs.controller / "controller.json"
    doc = read_json(f)
    margins = read_csv(inputs.controller / "margins.csv",
                       ("operating_point", "phase_margin_deg", "gain_margin_db", "crossover_hz",
                        "settling_s", "overshoot_N"), "`lapcam design`")
    specs = _key(doc, "specs", f)
    by_name = {p.get("operating_point"): p for p in _key(doc, "achieved.operating_points", f)}
    for col in ("margins_met", "settling_met", "overshoot_met", "all_met"):
        margins[col] = [by_name.get(n, {}).get(col) for n in margins["operating_point"]]
    spec_txt = (f"Specs: phase margin at least {fmt(specs.get('phase_margin_deg_min'))} deg, gain "
                f"margin at least {fmt(specs.get('gain_margin_db_min'))} dB, settling within "
                f"{fmt(specs.get('settling_time_s_max'))} s (to "
                f"{fmt(specs.get('settling_tolerance_N'))} N) after the wall-thickness step, no "
                f"force above {fmt(specs.get('peak_force_after_step_N_max'))} N.")
    figs = [png_file(inputs.controller / "bode.png", "Bode plot of the loop at every operating "
                     "point"),
            png_file(inputs.controller / "step_response.png", "Response to the wall-thickness "
                     "step (linear sampled loop and with the arm's rate and range limits)")]
    for name, cap in (("nyquist.png", "Nyquist plot (zoom on -1)"),
                      ("linearisation_check.png", "Small step of D: nonlinear plant against the "
                       "reduced linear model"),
                      ("envelope.png", "Operating envelope: the contact force the arm reaches on "
                       "each wall, the largest set point that rejects the wall step, the band "
                       "and the set point")):
        if (inputs.controller / name).is_file():
            figs.append(png_file(inputs.controller / name, cap))
    return ("<h2 id=\"margins\">Margins and step responses</h2><p>" + esc(spec_txt) + "</p>"
            + _verdicts_paragraph(margins)
            + table(margins, flag_columns=("margins_met", "settling_met", "overshoot_met",
                                           "all_met"))
            + '<div class="grid2">' + "".join(figs) + "</div>")


def _verdicts_paragraph(margins: pd.DataFrame) -> str:
    """How many operating points each envelope verdict has (margins.csv's ``verdict``)."""
    if "verdict" not in margins:
        return ""
    counts = margins["verdict"].value_counts()
    return ("<p>" + esc("Verdicts (operating envelope: a limit of the magnet and the arm apart "
                        "from a controller that fails): " + ", ".join(
                            f"{n} {v}" for v, n in counts.items()) + ".") + "</p>")


def _trace(path: Path, signals=("plant.F_c",)):
    """time_s and signals from a closed-loop run's HDF5 file, or None if absent/unreadable."""
    import h5py
    if not path.is_file():
        return None
    try:
        with h5py.File(path, "r") as f:
            out = {"time_s": np.asarray(f["time_s"])}
            for s in signals:
                if s in f:
                    out[s] = np.asarray(f[s])
    except (OSError, KeyError):
        return None
    return out if "plant.F_c" in out else None


def closed_loop_figure(scenario: str, traces: dict, band: tuple, set_point: float) -> bytes:
    """Contact force against time, closed loop | D held side by side, band drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.0), dpi=80, sharey=True)
    F_min, F_max = band
    top = max([F_max * 1.15] + [float(np.nanmax(tr["plant.F_c"])) * 1.05
                                for tr in traces.values() if tr is not None])
    for ax, mode, title, colour in ((axes[0], "closed", "closed loop", "tab:blue"),
                                    (axes[1], "open", "D held (open loop)", "tab:red")):
        ax.axhspan(F_min, F_max, color="g", alpha=0.08)
        ax.axhline(F_min, color="r", lw=0.7)
        ax.axhline(F_max, color="r", lw=0.7)
        ax.axhline(set_point, color="k", lw=0.5, ls=":")
        tr = traces.get(mode)
        if tr is None:
            ax.text(0.5, 0.5, "no trace", transform=ax.transAxes, ha="center")
        else:
            ax.plot(tr["time_s"], tr["plant.F_c"], color=colour, lw=1)
        ax.set_title(f"{scenario}: {title}", fontsize=9)
        ax.set_xlabel("time [s]")
        ax.set_ylim(0, top)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("contact force F_c [N]")
    fig.tight_layout()
    try:
        return figure_png(fig)
    finally:
        plt.close(fig)



SENSOR_SIGNAL = "force_sensor.F_c"     # the force sensor block's reading in the closed-loop runs
CHASE_S = 0.25       # after the start at rest: the loop's first move, when reading and truth part
READING_MEAN_S = 0.1     # the reading averaged over this long before CHASE_S (its white noise)


def _hysteresis_band_N() -> float:
    """The force sensor model's hysteresis band [N] (its default: the scenarios keep it)."""
    import inspect

    from lapcam.pipeline.control.sensors import ForceSensor
    return float(inspect.signature(ForceSensor).parameters["hysteresis_N"].default)


def _chase(closed_trace) -> str:
    """The true force against the sensor's reading from the start at rest to CHASE_S, from the
    closed run's trace; "" without the reading or a run that short."""
    if closed_trace is None or SENSOR_SIGNAL not in closed_trace:
        return ""
    t, F, reading = (closed_trace[k] for k in ("time_s", "plant.F_c", SENSOR_SIGNAL))
    if t[-1] < CHASE_S:
        return ""
    i = int(np.argmin(np.abs(t - CHASE_S)))
    window = (t > t[i] - READING_MEAN_S) & (t <= t[i])
    read = float(np.nanmean(reading[window])) if np.isfinite(reading[window]).any() else math.nan
    if math.isnan(read):
        return ""
    way = "falls" if F[i] < F[0] else "rises"
    return (f" From rest the true force {way} from {F[0]:.3f} N at the start to {F[i]:.3f} N "
            f"at {t[i]:.2f} s while the sensor reads {read:.3f} N (its mean over the "
            f"{READING_MEAN_S:g} s before).")


def closed_worse(summary: pd.DataFrame) -> dict[str, tuple[float, float]]:
    """{scenario: (closed, held-D rms force error [N])} of the scenarios whose closed-loop
    rms force error is larger than with D held."""
    out = {}
    for scenario, rows in summary.groupby("scenario", sort=False):
        rms = rows.set_index("mode")["rms_error_N"].astype(float)
        if {"closed", "open"} <= set(rms.index) and rms["closed"] > rms["open"]:
            out[scenario] = (float(rms["closed"]), float(rms["open"]))
    return out


def closed_worse_note(rows: pd.DataFrame, closed_trace) -> str:
    """Why a scenario's closed-loop rms force error exceeds its held-D one, as a paragraph for
    its figure's caption; "" where it does not. ``rows``: the scenario's summary rows (closed
    and open), ``closed_trace``: its closed run (:func:`_trace`) or None."""
    worse = closed_worse(rows)
    if not worse:
        return ""
    closed, held = next(iter(worse.values()))
    open_row = rows[rows["mode"] == "open"].iloc[0]
    times = f", {closed / held:.3g} times" if held > 0 else ""
    low, high = (f"{float(open_row[c]):.3f}" for c in ("min_Fc_N", "max_Fc_N"))
    held_range = f"at {low} N" if low == high else f"within {low}-{high} N"
    return ('<span class="why badtxt"><br>'
            f"The closed loop's rms force error, {closed:.3g} N, is larger than with D held "
            f"({held:.3g} N{times}; held, the true force stays {held_range}). The loop "
            f"regulates the force sensor's reading, not the true force: the reading carries the "
            f"sensor's gain error and lags the true force inside its hysteresis band "
            f"({_hysteresis_band_N():.2f} N wide), so the loop moves D on an error it cannot see: "
            f"the reading can sit on the set point while the true force is up to half the "
            f"band off it."
            + esc(_chase(closed_trace)) + "</span>")


def section_closed_loop(inputs: ReportInputs) -> str:
    folder = inputs.closed_loop
    summary = read_csv(folder / "summary.csv",
                       ("scenario", "mode", "duration_s", "min_Fc_N", "max_Fc_N",
                        "time_outside_band_s", "fall", "overload", "decoupled", "settling_s",
                        "rms_error_N"), "`lapcam closed-loop`")
    doc = read_json(inputs.controller / "controller.json")
    lim = doc.get("limits", {})
    band = (float(lim.get("F_min_N", 0.5)), float(lim.get("F_max_N", 5.0)))
    set_point = float(doc.get("set_point_N", 2.0))
    summary = summary.copy()
    summary["outside_band_pct"] = 100.0 * summary["time_outside_band_s"] / summary["duration_s"]
    # closed and open of a scenario next to each other
    summary["_m"] = summary["mode"].map({"closed": 0, "open": 1})
    summary = summary.sort_values(["scenario", "_m"]).drop(columns="_m")
    ok = summary.copy()
    for c in ("fall", "overload", "decoupled"):       # "no" is good: flag the negation
        ok[f"no {c}"] = ~summary[c].map(lambda v: bool(_as_bool(v)))
    ok = ok.drop(columns=["fall", "overload", "decoupled"])
    parts = ["<h2 id=\"closed-loop\">Closed-loop scenarios</h2>",
             f"<p>Each scenario runs with the controller (closed) and with the gap D held at its "
             f"start value (open). Band [F_min, F_max] = [{fmt(band[0])}, {fmt(band[1])}] N "
             f"(green), set point {fmt(set_point)} N (dotted). Contact force F_c is the plant's "
             f"(the truth), not the sensor's reading.</p>",
             table(ok, flag_columns=("no fall", "no overload", "no decoupled"))]
    for scenario in dict.fromkeys(summary["scenario"]):
        traces = {m: _trace(folder / f"{scenario}_{m}.h5", ("plant.F_c", SENSOR_SIGNAL))
                  for m in ("closed", "open")}
        why = closed_worse_note(summary[summary["scenario"] == scenario], traces["closed"])
        if any(v is not None for v in traces.values()):
            tag = png_tag(closed_loop_figure(scenario, traces, band, set_point),
                          f"{scenario}: contact force, closed and open loop")
        elif (folder / f"{scenario}.png").is_file():
            tag = png_tag((folder / f"{scenario}.png").read_bytes(), scenario)
        else:
            tag = f"<p>{esc(scenario)}: no trace in {esc(folder)}</p>"
        parts.append(f'<figure class="scenario" id="scenario-{esc(scenario)}">{tag}'
                     f"<figcaption>{esc(scenario)}{why}</figcaption></figure>")
    return "".join(parts)


def section_fit(inputs: ReportInputs) -> str:
    folder = inputs.fit
    metrics = read_json(folder / "metrics.json")
    if "loads" not in metrics:
        raise DataError("missing key 'loads'; expected the output of `lapcam fit`",
                        file=str(folder / "metrics.json"))
    m_rows = []
    for key, v in metrics["loads"].items():
        row = {"load [N]": v.get("load_N", key)}
        for k, val in v.items():
            if k != "load_N" and not isinstance(val, (dict, list)):
                row[k] = val
        m_rows.append(row)
    params = read_csv(folder / "parameters.csv", ("load_N", "n_elements"), "`lapcam fit`")
    n_rep = int(metrics.get("n_elements_reported", params["n_elements"].max()))
    sel = params[params["n_elements"] == n_rep]
    cols = ["load_N", "n_elements"] + [c for c in params.columns
                                       if c.split("_")[0][:-1] in ("E", "tau")
                                       and not c.endswith(("_low", "_high"))] + \
        [c for c in ("rms_mm", "aic", "bic") if c in params.columns]
    figs = [png_file(folder / "creep_fit.png", "Creep tests and fitted Voigt chains (Fig. 2a)")]
    if (folder / "residuals.png").is_file():
        figs.append(png_file(folder / "residuals.png", "Residuals of the fits"))
    cover = (f"<p>The fit covers the loads {esc(_loads(sorted(sel['load_N'].unique())))} N; "
             f"a stage that needs the tissue at a force between them interpolates, and "
             f"{esc(EXTRAPOLATION_RULE)} (the sections below name the values that rest on "
             f"this).</p>")
    return ("<h2 id=\"fit\">Tissue fit (creep tests, Eq. 1)</h2>" + cover +
            f"<p>The table shows the {n_rep}-element fits (the fit's time is in "
            f"results/timings/fit.json, outside the tracked outputs). {esc(metrics.get('confidence_intervals', ''))}</p>"
            + table(pd.DataFrame(m_rows)) + f"<h3>Parameters ({n_rep} elements, SI)</h3>"
            + table(sel[[c for c in cols if c in sel.columns]])
            + '<div class="grid2">' + "".join(figs) + "</div>")


def section_interaction(inputs: ReportInputs) -> str:
    folder = inputs.interaction
    summary = read_csv(folder / "summary.csv", ("experiment",), "`lapcam interaction`")
    steady = read_csv(folder / "steady_check.csv",
                      ("experiment", "run", "quantity", "simulated", "reference",
                       "relative_deviation"), "`lapcam interaction`")
    figs = [png_file(p, p.stem.replace("_", " ")) for p in sorted(folder.glob("*.png"))]
    worst = steady.loc[steady["relative_deviation"].abs().idxmax()] if len(steady) else None
    worst_txt = "" if worst is None else (
        f"<p>Largest deviation from the independent reference: "
        f"{fmt(100 * abs(worst['relative_deviation']), 3)} % ({esc(worst['experiment'])}, "
        f"{esc(worst['run'])}, {esc(worst['quantity'])}).</p>")
    return ("<h2 id=\"interaction\">Interaction experiments (Fig. 4)</h2>"
            + table(summary) + "<h3>Steady values against the independent references</h3>"
            + worst_txt + table(steady) + '<div class="grid2">' + "".join(figs) + "</div>")


def _optional_section(folder: Path, anchor: str, section) -> str:
    """A later stage's section: the HTML fragment its library renders from ``folder`` (the
    fragment brings its own heading)."""
    return f'<div id="{anchor}">' + str(section(folder)) + "</div>"


def section_estimation(inputs: ReportInputs) -> str:
    """Online estimation and retuning: ``results/estimation``."""
    return _optional_section(inputs.estimation, "estimation", estimation_report_section)


def section_sweep(inputs: ReportInputs) -> str:
    """Cohort sweep: ``results/sweep``."""
    return _optional_section(inputs.sweep, "sweep", sweep_report_section)


def _fe_answers(comp: pd.DataFrame) -> str:
    """Does the FE reproduce the paper (force falls with speed, rises with normal force)?"""
    items = []
    for reading, by_speed, by_force in (("kN.s/m", "linear_speed", "normal_force"),
                                         ("tau [s]", "linear_speed_tau_s", "normal_force_tau_s")):
        lin = comp[comp["experiment"] == by_speed].sort_values("speed_m_per_s")
        nf = comp[comp["experiment"] == by_force].sort_values("normal_force_N")
        text = f"eta read as <b>{esc(reading)}</b>: "
        if len(lin):
            v = (1e3 * lin["speed_m_per_s"]).tolist()
            fe, bed = lin["fe_horizontal_force_N"].tolist(), lin["bed_horizontal_force_N"].tolist()
            verdict = ("reproduced" if trend(fe) == "falls" else
                       "not reproduced" if trend(fe) != "mixed" else
                       "not reproduced over the whole range: it falls only above the peak")
            text += (f"from {v[0]:g} to {v[-1]:g} mm/s the FE horizontal force "
                     f"{describe_trend(fe, v, 'mm/s')} ({', '.join(f'{x:.3f}' for x in fe)} N; "
                     f"the bed {describe_trend(bed, v, 'mm/s')}: "
                     f"{', '.join(f'{x:.3f}' for x in bed)} N). The paper says it falls: "
                     f"{verdict}. ")
        covered = nf[~extrapolated(nf)]
        if len(nf) and len(covered) < 2:
            text += (f"With the normal force: not judged: the trend needs at least two Fig. 4(b) "
                     f"forces inside the fitted loads, and {len(covered)} of the {len(nf)} "
                     f"are (the others use the nearest fitted row's chain, so a trend over "
                     f"them would show the rule, not the tissue).")
        elif len(nf):
            nf = covered
            fe, forces = nf["fe_horizontal_force_N"].tolist(), nf["normal_force_N"].tolist()
            text += (f"With the normal force ({forces[0]:g} to {forces[-1]:g} N) it "
                     f"{describe_trend(fe, forces, 'N')} "
                     f"({', '.join(f'{x:.3f}' for x in fe)} N; the paper: rises).")
        items.append(f"<li>{text}</li>")
    return "<p>Does the FE reproduce the paper's statements?</p><ul>" + "".join(items) + "</ul>"


def _ratio_range(values) -> str:
    values = pd.to_numeric(values, errors="coerce").dropna()
    return "none" if values.empty else f"{values.min():.3f}-{values.max():.3f}"


def _fe_layer_table(comp: pd.DataFrame) -> str:
    """Every FE run of comparison.csv with the bed's and the layer model's depth and horizontal
    force and their ratios to the FE, and the layer model's ratio ranges per reading."""
    cols = ["experiment", "normal_force_N", "speed_m_per_s", "wall_thickness_mm", "time_s",
            "fe_depth_mm", "bed_depth_mm", "model_depth_mm", "bed_over_fe_depth",
            "model_over_fe_depth", "fe_horizontal_force_N", "bed_horizontal_force_N",
            "model_horizontal_force_N", "bed_over_fe_horizontal", "model_over_fe_horizontal",
            "tissue_extrapolated"]
    frame = comp[cols].rename(columns={"model_depth_mm": "layer_depth_mm",
                                       "model_over_fe_depth": "layer_over_fe_depth",
                                       "model_horizontal_force_N": "layer_horizontal_force_N",
                                       "model_over_fe_horizontal": "layer_over_fe_horizontal"})
    ranges = []
    for reading, name in (("kNs_per_m", "the project's reading (eta in kN s/m)"),
                          ("tau_s", "eta read as tau (reported, not required)")):
        sel = comp[comp["eta_reading"] == reading]
        if sel.empty:
            continue
        ranges.append(f"<li>{esc(name)}: depth {_ratio_range(sel['model_over_fe_depth'])}, "
                      f"horizontal force {_ratio_range(sel['model_over_fe_horizontal'])} "
                      f"({len(sel)} row{'' if len(sel) == 1 else 's'})</li>")
    return ("<h3>The FE against the bed and the layer model</h3>"
            "<p>The layer model (models/tissue_layer.py, the bonded viscoelastic layer) run as "
            "the FE was: pressed by its normal force for the press time, then moved at the "
            "run's speed; settled values as the FE's. Indentation rows: pressed at rest, the "
            "depth at <code>time_s</code> (no horizontal force). The bed has no wall "
            "thickness. Layer model over the FE:</p><ul>" + "".join(ranges) + "</ul>"
            + table(frame, digits=4))


def _fe_indentation(folder: Path) -> str:
    """The indentation figure and a link to its CSV (embedded, so the page stays whole)."""
    csv_path, png = folder / "indentation.csv", folder / "indentation.png"
    parts = []
    if png.is_file():
        parts.append(png_file(png, "Pressed at rest: depth against time, FE, layer model and "
                                   "bed (indentation.png)", width="900px"))
    if csv_path.is_file():
        data = base64.b64encode(csv_path.read_bytes()).decode("ascii")
        parts.append(f'<p>Every FE sample: <a download="indentation.csv" '
                     f'href="data:text/csv;base64,{data}">indentation.csv</a> '
                     f"({esc(csv_path)}).</p>")
    return "" if not parts else "<h3>Pressed at rest</h3>" + "".join(parts)


def section_fe(inputs: ReportInputs) -> str:
    """The open finite-element study (``results/fe``): the answer, the bed and the layer model
    against the FE, the calibrated bed, the verification, the Fig. 4 and indentation figures."""
    folder = Path(inputs.fe)
    comp = read_csv(folder / "comparison.csv", COMPARISON_COLUMNS, "`lapcam fe`")
    checks = read_csv(folder / "verification.csv", VERIFICATION_COLUMNS, "`lapcam fe`")
    fig4 = comp[comp["experiment"].isin(FIG4_EXPERIMENTS)]
    ex = comp[extrapolated(comp)].drop_duplicates(["experiment", "normal_force_N",
                                                   "speed_m_per_s", "wall_thickness_mm"])
    ex_txt = "" if ex.empty else rests_on_rule(
        "Runs whose tissue lies outside the fitted loads: " + ", ".join(
            f"{r.experiment} {r.normal_force_N:g} N"
            + (" at rest" if r.experiment == "indentation" else
               f" at {1e3 * r.speed_m_per_s:g} mm/s")
            + f" (the {r.tissue_from_load_N:g} N row)" for r in ex.itertuples()),
        "The FE, the bed and the layer model share that chain, so their comparison holds; what "
        "the runs say about the tissue at that force rests on the rule.")
    parts = ['<h2 id="fe">Finite-element study (continuum reference, Section IV)</h2>',
             ex_txt, _fe_answers(fig4),
             f"<p>Over the Fig. 4 runs the bed's horizontal force is "
             f"{fig4['bed_over_fe_horizontal'].min():.2f}-{fig4['bed_over_fe_horizontal'].max():.2f}"
             f" times the FE's and its depth {fig4['bed_over_fe_depth'].min():.2f}-"
             f"{fig4['bed_over_fe_depth'].max():.2f} times; the paper's closed form (Eqs. 2-4 as "
             f"printed) gives {fig4['cf_over_fe_horizontal'].min():.3f}-"
             f"{fig4['cf_over_fe_horizontal'].max():.3f} of the FE's horizontal force at the "
             f"FE's geometry.</p>",
             table(fig4[["experiment", "normal_force_N", "speed_m_per_s", "fe_depth_mm",
                         "bed_depth_mm", "fe_horizontal_force_N", "bed_horizontal_force_N",
                         "cf_horizontal_force_N", "bed_over_fe_horizontal",
                         "cf_over_fe_horizontal", "tissue_extrapolated"]]),
             _fe_layer_table(comp), _fe_indentation(folder)]
    calibration = folder / "calibration.csv"
    if calibration.is_file():
        parts.append("<h3>A bed calibrated to the FE (computed, not used by the pipeline)</h3>"
                     + table(read_csv(calibration, (), "`lapcam fe`")))
    parts.append("<h3>Verification</h3>" + table(checks))
    figures = [png_file(folder / name, name) for name in
               ("fig4a.png", "fig4b.png", "thickness.png", "creep.png")
               if (folder / name).is_file()]
    parts.append('<div class="grid2">' + "".join(figures) + "</div>")
    return "".join(parts)


FMI_TOOLS_COLUMNS = ("system", "engine", "stop_time_s", "comm_step_s", "max_abs_dF_N",
                     "max_abs_dF_pct_of_max_F", "within_1_pct", "wall_s", "reference_wall_s",
                     "note", "recorded", "machine", "command")


def section_fmi_tools(inputs: ReportInputs) -> str:
    """The systems as SSP archives of co-simulation FMUs in fixed-step engines (Ecos, FMPy's
    co-simulation API) against ``lapcam cosim``: a measurement of benchmarks/cosim_comm_step.py,
    shown with its date, machine and command (too slow to rerun in the pipeline)."""
    frame = read_csv(Path(inputs.fmi_tools), FMI_TOOLS_COLUMNS, "benchmarks/cosim_comm_step.py")
    shown = pd.DataFrame({
        "system": frame["system"], "engine": frame["engine"],
        "until [s]": frame["stop_time_s"], "comm. step [ms]": 1e3 * frame["comm_step_s"],
        "max |dF| [N]": frame["max_abs_dF_N"], "max |dF| [% of max F]":
        frame["max_abs_dF_pct_of_max_F"], "within 1 %": frame["within_1_pct"],
        "wall [s]": frame["wall_s"], "lapcam cosim wall [s]": frame["reference_wall_s"],
        "note": frame["note"]})
    measured = "; ".join(sorted({f"{r.recorded}, {r.machine}: {r.command}"
                                 for r in frame.itertuples()}))
    verdict = []
    for (system, engine), rows in frame.groupby(["system", "engine"], sort=False):
        # per simulated span, longest first: a step that holds at rest can fail once the
        # stator moves, so one verdict over every span would claim too much
        spans = []
        for stop_s, span in sorted(rows.groupby("stop_time_s"), key=lambda g: -g[0]):
            good = span[span["within_1_pct"].map(_as_bool)]
            spans.append(f"over 0-{stop_s:g} s " + (
                f"within 1 % up to a {1e3 * good['comm_step_s'].max():g} ms step" if len(good)
                else "not within 1 % at any step tried (the smallest "
                     f"{1e3 * span['comm_step_s'].min():g} ms)"))
        verdict.append(f"{esc(system)} in {esc(engine)}: " + ", ".join(spans))
    return ('<h2 id="fmi-tools">The FMUs in other tools: fixed communication steps</h2>'
            "<p>The systems of experiments/systems as SSP archives of the co-simulation FMUs "
            "(CVODE inside each FMU), exchanged once per communication step by Ecos and by a "
            "loop over FMPy's co-simulation API, against <code>lapcam cosim</code> (Radau across "
            "the model-exchange FMUs, adaptive steps): the largest difference of the contact "
            "force. " + "; ".join(verdict) + f".</p><p>Measured {esc(measured)}.</p>"
            + table(shown, flag_columns=("within 1 %",)))


# (title in the contents, function, input that must be given and exist; None: always)
SECTIONS = [
    ("Verdict", section_verdict, None),
    ("Plant and operating points", section_plant, None),
    ("Margins and step responses", section_margins, None),
    ("Closed-loop scenarios", section_closed_loop, None),
    ("Tissue fit", section_fit, None),
    ("Interaction experiments", section_interaction, None),
    ("Finite-element study", section_fe, "fe"),
    ("Online estimation", section_estimation, "estimation"),
    ("Cohort sweep", section_sweep, "sweep"),
    ("The FMUs in other tools", section_fmi_tools, "fmi_tools"),
]


STYLE = """
body{font-family:sans-serif;margin:1.5em auto;padding:0 1em;max-width:1200px;color:#222;line-height:1.4;overflow-wrap:break-word}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-top:.6em}
.scroll{overflow-x:auto;margin:.5em 0}
table{border-collapse:collapse;font-size:.8em}
#estimation table,#sweep table{display:block;overflow-x:auto;margin:.5em 0}
#estimation td,#sweep td{white-space:normal}#estimation th,#sweep th{overflow-wrap:anywhere}
th,td{border:1px solid #ccc;padding:2px 6px;text-align:right}
td{white-space:nowrap}th{background:#f0f0f0;vertical-align:bottom}
td.text{text-align:left;white-space:normal;min-width:12em}td.ok{background:#e3f5e1}td.bad{background:#f8d7d7}.badtxt{color:#a00}
figure{margin:.5em 0}figcaption{font-size:.8em;color:#555}img{max-width:100%;height:auto}
.grid2{display:grid;grid-template-columns:repeat(auto-fit,minmax(min(480px,100%),1fr));gap:1em}
pre{font-size:.75em;background:#f7f7f7;overflow-x:auto}
"""


def build_html(inputs: ReportInputs) -> str:
    """The whole page (a string); required inputs checked first."""
    inputs.check()
    body, toc = [], []
    for title, fn, need in SECTIONS:
        if need is not None:
            given = getattr(inputs, need)
            if given is None or not Path(given).exists():
                continue
        body.append(f'<section>{fn(inputs)}</section>')
        toc.append(title)
    contents = "".join(f"<li>{esc(t)}</li>" for t in toc)
    srcs = ", ".join(f"{k}: {esc(getattr(inputs, k))}" for k in
                     ("controller", "closed_loop", "fit", "interaction", "fe", "estimation",
                      "sweep", "fmi_tools")
                     if getattr(inputs, k) is not None)
    return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<title>lapcam: force-controller tuning report</title>"
            f"<style>{STYLE}</style></head><body>"
            "<h1>lapcam: force-controller tuning report</h1>"
            f"<p>Inputs: {srcs}.</p><ol>{contents}</ol>" + "".join(body) + "</body></html>\n")


def _mm(v):
    return None if v is None else float(v) * 1e3


def _ms(v):
    return None if v is None else float(v) * 1e3


def _per_mm(v):
    return None if v is None else float(v) * 1e-3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder (created): index.html, one self-contained page")
    parser.add_argument("--controller", type=Path, default=Path("results/controller"),
                        help="`lapcam design` output (default: results/controller)")
    parser.add_argument("--closed-loop", dest="closed_loop", type=Path,
                        default=Path("results/closed_loop"),
                        help="`lapcam closed-loop` output (default: results/closed_loop)")
    parser.add_argument("--fit", type=Path, default=Path("results/fit"),
                        help="`lapcam fit` output (default: results/fit)")
    parser.add_argument("--interaction", type=Path, default=Path("results/interaction"),
                        help="`lapcam interaction` output (default: results/interaction)")
    parser.add_argument("--estimation", type=Path, default=None,
                        help="optional: online-estimation output (e.g. results/estimation); "
                             "its section appears when given (the folder must exist)")
    parser.add_argument("--fe", type=Path, default=None,
                        help="optional: finite-element study output (e.g. results/fe); its "
                             "section appears when given (the folder must exist)")
    parser.add_argument("--sweep", type=Path, default=None,
                        help="optional: cohort-sweep output (e.g. results/sweep); its section "
                             "appears when given (the folder must exist)")
    parser.add_argument("--fmi-tools", dest="fmi_tools", type=Path, default=None,
                        help="optional: the communication-step table of "
                             "benchmarks/cosim_comm_step.py --csv (e.g. "
                             "benchmarks/results/cosim_comm_step.csv), shown as measured")


def run(args: argparse.Namespace) -> int:
    check_output_folder(args.out)
    inputs = ReportInputs(args.controller, args.closed_loop, args.fit, args.interaction,
                          args.estimation, args.sweep, args.fe, args.fmi_tools)
    page = build_html(inputs)
    out = Path(args.out) / "index.html"
    atomic_write(out, lambda tmp: Path(tmp).write_text(page, encoding="utf-8"))
    log.info("wrote %s (%.1f kB, %d embedded figures)", out, len(page) / 1e3,
             page.count("data:image/png;base64,"))
    return 0

