"""Tuning report: one self-contained page, rendered by headless Chromium, every image decoded.

The inputs are small, fake but well-formed stage outputs written into tmp_path (the layouts
of `lapcam design`, `closed-loop`, `fit` and `interaction`), so the test needs no stage run.
"""

from __future__ import annotations

import base64
import html
import json
import re
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lapcam.models.errors import DataError
from lapcam.pipeline.cli import main
from lapcam.pipeline.cosim import CosimResult
from lapcam.pipeline.stages.report import ReportInputs, build_html

CHROMIUM = Path("/usr/bin/chromium")
SCENARIOS = ("thickness_step", "traverse_50mm_s")


def _png(path: Path, width_px: int, height_px: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig = plt.figure(figsize=(width_px / 50, height_px / 50), dpi=50)
    fig.gca().plot([0, 1], [0, 1])
    fig.savefig(path, format="png")
    plt.close(fig)


def _op(name, load, wall, D, F, met, infeasible=False):
    row = {"operating_point": name, "phase_margin_deg": 60.0, "gain_margin_db": 12.0,
           "crossover_hz": 1.5, "settling_s": 0.2, "overshoot_N": 0.01, "margins_met": True,
           "settling_met": met, "overshoot_met": True, "all_met": met,
           "op": {"name": name, "load_row_N": load, "wall_m": wall, "D_m": D, "target_F_c_N": 2.0,
                  "F_c_N": F, "h_m": 0.051, "delta_m": 0.001, "reachable": met},
           "reduced_order": 6, "dc_gain_N_per_m": -200.0}
    if infeasible:
        row.update(physically_infeasible=True, note="2 N needs D = -10 mm; 0.69 N at D = 0")
    return row


@pytest.fixture()
def stage_outputs(tmp_path):
    ctl, cl, fit, inter = (tmp_path / n for n in ("controller", "closed_loop", "fit", "interaction"))
    for d in (ctl, cl, fit, inter):
        d.mkdir()
    ops = [_op("row_2N", 2.0, 0.026, 0.010, 2.0, True),
           _op("wall_46mm_thickest", 2.0, 0.046, 0.0, 0.69, False, infeasible=True)]
    doc = {"controller": {"type": "PI", "kp_m_per_N": 0.0024, "ki_m_per_Ns": 0.045,
                          "kd_m_s_per_N": 0.0, "sample_time_s": 0.01},
           "set_point_N": 2.0,
           "limits": {"F_min_N": 0.5, "F_max_N": 5.0, "D_min_m": 0.0, "D_max_m": 0.06,
                      "arm_rate_limit_m_per_s": 0.03},
           "specs": {"phase_margin_deg_min": 45.0, "gain_margin_db_min": 6.0,
                     "settling_time_s_max": 1.0, "settling_tolerance_N": 0.1,
                     "peak_force_after_step_N_max": 5.0},
           "achieved": {"met_at": ["row_2N"], "not_met_at": ["wall_46mm_thickest"],
                        "operating_points": ops}}
    (ctl / "controller.json").write_text(json.dumps(doc))
    pd.DataFrame([{k: o[k] for k in ("operating_point", "phase_margin_deg", "gain_margin_db",
                                     "crossover_hz", "settling_s", "overshoot_N")} for o in ops]
                 ).to_csv(ctl / "margins.csv", index=False)
    _png(ctl / "bode.png", 300, 200)
    _png(ctl / "step_response.png", 250, 150)
    rows = []
    t = np.linspace(0.0, 2.0, 201)
    for s in SCENARIOS:
        for mode, F in (("closed", 2.0 + 0.3 * np.sin(t)), ("open", 2.0 + 2.0 * t)):
            CosimResult(t, {"plant.F_c": F}, {"plant.F_c": "N"}).to_hdf5(cl / f"{s}_{mode}.h5")
            rows.append({"scenario": s, "mode": mode, "duration_s": 2.0, "min_Fc_N": F.min(),
                         "max_Fc_N": F.max(), "time_outside_band_s": 0.0 if mode == "closed"
                         else 0.5, "fall": "false", "overload": str(mode == "open").lower(),
                         "decoupled": "false", "settling_s": 0.5, "rms_error_N": 0.1})
    pd.DataFrame(rows).to_csv(cl / "summary.csv", index=False)
    (fit / "metrics.json").write_text(json.dumps({
        "fit_time_s": 3.2, "n_elements_reported": 2,
        "loads": {"2": {"load_N": 2.0, "n_tests": 25, "max_deviation_pct_of_final": 1.1}}}))
    pd.DataFrame([{"load_N": 2.0, "n_elements": 2, "E1_N_per_m": 1e4, "E2_N_per_m": 2e4,
                   "tau1_s": 0.05, "tau2_s": 10.0, "rms_mm": 0.01}]).to_csv(
        fit / "parameters.csv", index=False)
    _png(fit / "creep_fit.png", 200, 120)
    pd.DataFrame([{"experiment": "creep", "normal_force_N": 2.0, "depth_mm": 1.04}]).to_csv(
        inter / "summary.csv", index=False)
    pd.DataFrame([{"experiment": "creep", "run": "F2N", "quantity": "depth_m",
                   "simulated": 1.04e-3, "reference": 1.035e-3,
                   "relative_deviation": 0.0048}]).to_csv(inter / "steady_check.csv", index=False)
    _png(inter / "creep.png", 180, 100)
    return ReportInputs(ctl, cl, fit, inter)


def _png_widths(page: str) -> list[int]:
    """Widths from the IHDR chunk of every embedded PNG (bytes 16-20, big-endian)."""
    out = []
    for b64 in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page):
        data = base64.b64decode(b64)
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
        out.append(struct.unpack(">I", data[16:20])[0])
    return out


def test_page_is_self_contained(stage_outputs):
    page = build_html(stage_outputs)
    # nothing is loaded from elsewhere: every src is a data URI, no link/script/url()
    srcs = re.findall(r'src="([^"]*)"', page)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "<link" not in page and "<script" not in page and "url(" not in page
    assert "http://" not in page and "https://" not in page
    # 2 controller figures + one per scenario + fit + interaction figure
    widths = _png_widths(page)
    assert len(widths) == 2 + len(SCENARIOS) + 1 + 1
    assert {300, 250, 200, 180} <= set(widths)        # the input figures, embedded unchanged


def test_the_verdict_names_the_tissue_model_of_the_controller(stage_outputs):
    f = stage_outputs.controller / "controller.json"
    assert "Tissue model of the design and the loop: <b>bed</b>" in build_html(stage_outputs)
    doc = json.loads(f.read_text())
    doc["tissue_model"] = "layer"
    f.write_text(json.dumps(doc))
    page = build_html(stage_outputs)
    assert "Tissue model of the design and the loop: <b>layer</b>" in page
    assert "bonded layer" in page


def test_missing_required_input_names_the_file_and_the_stage(stage_outputs):
    (stage_outputs.fit / "metrics.json").unlink()
    with pytest.raises(DataError, match=r"fit/metrics\.json.*lapcam fit"):
        build_html(stage_outputs)


def test_malformed_summary_names_the_column(stage_outputs):
    path = stage_outputs.closed_loop / "summary.csv"
    pd.read_csv(path).drop(columns="rms_error_N").to_csv(path, index=False)
    with pytest.raises(DataError, match=r"summary\.csv.*rms_error_N"):
        build_html(stage_outputs)


def test_optional_sections_appear_only_when_present(stage_outputs, tmp_path):
    est = tmp_path / "estimation"
    est.mkdir()
    pd.DataFrame([{"patient": "p1", "indentation_error_pct": 3.2}]).to_csv(
        est / "summary.csv", index=False)
    from dataclasses import replace
    with_est = build_html(replace(stage_outputs, estimation=est))
    # the estimation stage's own section (estimation.report_section) states the worst error
    assert 'id="estimation"' in with_est and "worst |error| 3.20 %" in with_est
    assert 'id="sweep"' not in with_est
    assert 'id="estimation"' not in build_html(stage_outputs)
    # an optional folder that is named must exist (leaving the option out omits the section)
    with pytest.raises(DataError, match=r"absent: --sweep names no folder"):
        build_html(replace(stage_outputs, estimation=est, sweep=tmp_path / "absent"))


def test_fmi_tools_section_reads_the_benchmark_table(stage_outputs, tmp_path):
    """The communication-step table (benchmarks/cosim_comm_step.py --csv): the largest step
    within 1 % per system, engine and simulated span is read from the rows, the measurement's
    date and command are shown; a table without its columns, or a file that is not there, names the file."""
    from dataclasses import replace

    from lapcam.pipeline.stages.report import FMI_TOOLS_COLUMNS
    rows = []
    for system, engine, stop, step, dF, within in (
            ("plant", "Ecos", 1.0, 0.02, 0.05, False),
            ("plant", "Ecos", 1.0, 0.01, 0.0014, True),
            ("plant", "Ecos", 1.0, 0.005, 0.0007, True),
            ("components", "FMPy CS", 1.0, 0.002, float("inf"), False),
            ("components", "FMPy CS", 1.5, 0.0001, 0.3, False),
            ("components", "FMPy CS", 1.5, 0.0002, 3.0, False),
            ("components", "FMPy CS", 0.5, 0.0001, 0.001, True)):
        row = dict.fromkeys(FMI_TOOLS_COLUMNS, 1.0)
        row.update(system=system, engine=engine, stop_time_s=stop, comm_step_s=step,
                   max_abs_dF_N=dF, within_1_pct=within, note="yes" if within else "no", recorded="2026-12-17",
                   machine="test CPU, 2 cores", command="benchmarks/cosim_comm_step.py --csv x")
        rows.append(row)
    path = tmp_path / "cosim_comm_step.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    page = build_html(replace(stage_outputs, fmi_tools=path))
    assert 'id="fmi-tools"' in page
    assert "plant in Ecos: over 0-1 s within 1 % up to a 10 ms step" in page
    # each simulated span on its own, the longest first
    assert ("components in FMPy CS: over 0-1.5 s not within 1 % at any step tried (the "
            "smallest 0.1 ms), over 0-1 s not within 1 % at any step tried (the smallest 2 ms), "
            "over 0-0.5 s within 1 % up to a 0.1 ms step") in page
    assert "Measured 2026-12-17, test CPU, 2 cores: benchmarks/cosim_comm_step.py --csv x" in page
    assert 'id="fmi-tools"' not in build_html(stage_outputs)
    pd.DataFrame(rows).drop(columns="wall_s").to_csv(path, index=False)
    with pytest.raises(DataError, match=r"cosim_comm_step\.csv.*wall_s"):
        build_html(replace(stage_outputs, fmi_tools=path))
    with pytest.raises(DataError, match=r"absent\.csv: --fmi-tools names no file"):
        build_html(replace(stage_outputs, fmi_tools=tmp_path / "absent.csv"))


def _fe_folder(tmp_path: Path) -> tuple[Path, list[dict]]:
    """A small `lapcam fe` output: three linear-speed rows (the FE's horizontal force falling
    with speed) and one verification check; the folder and the comparison rows."""
    from lapcam.models.fe.comparison import COMPARISON_COLUMNS
    from lapcam.models.fe.experiments import VERIFICATION_COLUMNS
    fe = tmp_path / "fe"
    fe.mkdir()
    rows = []
    for v, f_fe, f_bed in ((0.01, 0.9, 0.7), (0.05, 0.8, 1.2), (0.1, 0.7, 1.5)):
        row = dict.fromkeys(COMPARISON_COLUMNS, 1.0)
        row.update(experiment="linear_speed", speed_m_per_s=v, normal_force_N=5.0,
                   fe_horizontal_force_N=f_fe, bed_horizontal_force_N=f_bed,
                   bed_over_fe_horizontal=f_bed / f_fe)
        rows.append(row)
    pd.DataFrame(rows).to_csv(fe / "comparison.csv", index=False)
    pd.DataFrame([dict(zip(VERIFICATION_COLUMNS, ("hertz", "half_width_m", 1.98e-3, 2e-3,
                                                 -0.0082)))]).to_csv(fe / "verification.csv",
                                                                    index=False)
    return fe, rows


def test_fe_section_answers_from_the_comparison_and_lists_the_checks(stage_outputs, tmp_path):
    """results/fe: the answer to "does speed lower the horizontal force" is read from the FE
    column of comparison.csv (here falling, so "reproduced"), with the bed's ratio range and
    the verification table; a missing comparison column is an error naming the file."""
    from dataclasses import replace

    fe, rows = _fe_folder(tmp_path)
    page = build_html(replace(stage_outputs, fe=fe))
    assert 'id="fe"' in page and "falls (0.900, 0.800, 0.700 N" in page
    assert "The paper says it falls: reproduced" in page and "0.78-2.14 times" in page
    assert "half_width_m" in page
    assert 'id="fe"' not in build_html(stage_outputs)
    pd.DataFrame(rows).drop(columns="bed_over_fe_depth").to_csv(fe / "comparison.csv",
                                                                 index=False)
    with pytest.raises(DataError, match="comparison.csv.*bed_over_fe_depth"):
        build_html(replace(stage_outputs, fe=fe))


def test_a_later_stage_fills_its_section_through_its_hook(stage_outputs, tmp_path, monkeypatch):
    """The sweep's section is the sweep library's own rendering of its folder, placed as is."""
    from dataclasses import replace

    from lapcam.pipeline.stages import report
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    monkeypatch.setattr(report, "sweep_report_section",
                        lambda d: f"<h2>Cohort sweep</h2><p id='hooked'>{Path(d).name}</p>")
    page = build_html(replace(stage_outputs, sweep=sweep))
    assert '<div id="sweep"><h2>Cohort sweep</h2><p id=\'hooked\'>sweep</p></div>' in page


def test_cli_writes_the_page_atomically(stage_outputs, tmp_path):
    out = tmp_path / "reports"
    s = stage_outputs
    code = main(["report", "--out", str(out), "--controller", str(s.controller),
                 "--closed-loop", str(s.closed_loop), "--fit", str(s.fit),
                 "--interaction", str(s.interaction)])
    assert code == 0
    assert [p.name for p in out.iterdir()] == ["index.html"]       # no temporary file left
    (s.controller / "margins.csv").unlink()
    assert main(["report", "--out", str(out), "--controller", str(s.controller),
                 "--closed-loop", str(s.closed_loop), "--fit", str(s.fit),
                 "--interaction", str(s.interaction)]) == 2     # clear error, exit status 2
    assert [p.name for p in out.iterdir()] == ["index.html"]


# at the load event (which waits for every image) each image's state and decoded size,
# written into the DOM for --dump-dom; synchronous, so a loaded machine cannot race it
CHECK_SCRIPT = """<script>
window.addEventListener('load', function () {
  var r = [].map.call(document.images, function (i) {
    return [i.complete, i.naturalWidth, i.naturalHeight]; });
  var p = document.createElement('pre'); p.id = 'image-check';
  p.textContent = JSON.stringify(r); document.body.appendChild(p);
});
</script>"""


def _png_shapes_decoded(page: str) -> list[tuple[int, int]]:
    """(height, width) of every embedded PNG decoded in full by matplotlib's reader (Pillow:
    zlib stream and CRCs checked; a truncated image raises, where a browser would show the
    decoded part)."""
    import io

    import matplotlib.image as mpimg
    return [mpimg.imread(io.BytesIO(base64.b64decode(b64)), format="png").shape[:2]
            for b64 in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)]


def _chromium() -> str:
    """The headless browser, or the test skips saying which package brings it."""
    if CHROMIUM.exists():
        return str(CHROMIUM)
    if shutil.which("chromium") is None:
        pytest.skip("headless Chromium (/usr/bin/chromium, Debian package chromium) not installed")
    return shutil.which("chromium")


def _rendered(page: str, script: str, result_id: str, probe: Path, width_px: int = 0):
    """The DOM after the load event of ``page`` with ``script`` added, and the JSON the script
    wrote into ``<pre id=result_id>`` (a viewport ``width_px`` wide, if given)."""
    probe.write_text(page.replace("</body>", script + "</body>"), encoding="utf-8")
    size = [f"--window-size={width_px},900", "--hide-scrollbars"] if width_px else []
    proc = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", *size,
                           "--virtual-time-budget=10000", "--dump-dom", probe.as_uri()],
                          capture_output=True, text=True, timeout=120)
    dom = proc.stdout
    m = re.search(rf'<pre id="{result_id}">(.*?)</pre>', dom, re.S)
    assert m, f"the check script did not run; chromium stderr: {proc.stderr[-2000:]}"
    return dom, json.loads(html.unescape(m.group(1)))


def test_page_renders_in_headless_chromium(stage_outputs, tmp_path):
    page = build_html(stage_outputs)
    widths = _png_widths(page)
    dom, images = _rendered(page, CHECK_SCRIPT, "image-check", tmp_path / "probe.html")
    # every embedded image decoded, at the pixel width its PNG header states
    assert len(images) == len(widths)
    assert all(decoded and w > 0 and h > 0 for decoded, w, h in images)
    assert [w for _, w, _ in images] == widths
    assert [(h, w) for _, w, h in images] == _png_shapes_decoded(page)
    # the sections and tables survived the browser's parser
    for anchor in ("verdict", "plant", "margins", "closed-loop", "fit", "interaction"):
        assert f'id="{anchor}"' in dom
    assert dom.count("<table") >= 7
    for s in SCENARIOS:
        assert f'id="scenario-{s}"' in dom



# at the load event: every element whose right edge lies past the viewport, unless it sits in a
# sideways-scrolling box that itself fits (the box's scroll bar reaches the rest), and every
# such box whose content is wider than the box (a table not shown whole), with the heading
# above it
LAYOUT_SCRIPT = """<script>
window.addEventListener('load', function () {
  var limit = document.documentElement.clientWidth;
  function right(el) { return el.getBoundingClientRect().right + window.scrollX; }
  function scroller(el) {
    for (var a = el.parentElement; a && a !== document.body; a = a.parentElement) {
      var ox = getComputedStyle(a).overflowX;
      if (ox === 'auto' || ox === 'scroll') return a;
    }
    return null;
  }
  function heading(el) {
    for (var e = el; e; e = e.previousElementSibling || e.parentElement) {
      if (e.tagName === 'H2' || e.tagName === 'H3') return e.textContent;
    }
    return '';
  }
  var past = [], cut = [];
  [].forEach.call(document.body.querySelectorAll('*'), function (el) {
    var r = el.getBoundingClientRect();
    if (r.width === 0 && r.height === 0) return;
    var box = scroller(el);
    if (right(el) > limit + 0.5 && !(box && right(box) <= limit + 0.5))
      past.push([el.tagName, heading(el), Math.round(right(el) - limit)]);
    var ox = getComputedStyle(el).overflowX;
    if ((ox === 'auto' || ox === 'scroll') && el.scrollWidth > el.clientWidth)
      cut.push([heading(el), el.scrollWidth - el.clientWidth]);
  });
  var p = document.createElement('pre'); p.id = 'layout-check';
  p.textContent = JSON.stringify({width: limit, past: past, cut: cut});
  document.body.appendChild(p);
});
</script>"""


@pytest.fixture()
def wide_outputs(stage_outputs, tmp_path):
    """The stage outputs with the design stage's full tables (twelve operating points, the
    margins table's own columns, notes as long as the design writes) and an FE section whose
    indentation figure is 1000 px wide."""
    from dataclasses import replace
    f = stage_outputs.controller / "controller.json"
    doc = json.loads(f.read_text())
    note = ("after the +10 mm wall step 5 N needs D = -7.88 mm; at the range's end the force is "
            "2.045 N; band edge: the loop passes through this force but does not regulate to "
            "it; only the margins are specs here")
    ops = [dict(_op(f"row_{k}N", float(k), 0.026, 0.010, 2.0, True), note=note)
           for k in range(1, 13)]
    doc["achieved"].update(operating_points=ops, met_at=[o["operating_point"] for o in ops],
                           not_met_at=[])
    f.write_text(json.dumps(doc))
    pd.DataFrame([{"operating_point": o["operating_point"], "phase_margin_deg": 71.2523,
                   "gain_margin_db": 12.7517, "crossover_hz": 1.56067, "settling_s": 0.475,
                   "overshoot_N": 6.62815e-06, "specs_judged": "all", "all_met": "true",
                   "physically_infeasible": "false", "tissue_extrapolated": "false",
                   "tissue_from_load_N": 0.5, "note": note} for o in ops]).to_csv(
        stage_outputs.controller / "margins.csv", index=False)
    fe, _ = _fe_folder(tmp_path)
    _png(fe / "indentation.png", 1000, 300)
    return replace(stage_outputs, fe=fe)


@pytest.mark.parametrize("width_px", [1280, 800])
def test_page_fits_the_viewport_in_headless_chromium(wide_outputs, tmp_path, width_px):
    """At 1280 and 800 px no element reaches past the viewport's right edge (a table wider
    than the page scrolls inside its own box); at 1280 px the operating-point and margins
    tables are shown whole, their notes column included."""
    page = build_html(wide_outputs)
    _, layout = _rendered(page, LAYOUT_SCRIPT, "layout-check", tmp_path / "layout.html",
                          width_px)
    assert layout["width"] == width_px
    assert layout["past"] == [], f"past the right edge [tag, heading, px]: {layout['past']}"
    if width_px == 1280:
        cut = [c for c in layout["cut"] if c[0] in ("Operating points",
                                                   "Margins and step responses")]
        assert cut == [], f"tables not shown whole [heading, px hidden]: {cut}"

def test_the_normal_force_trend_is_judged_only_over_covered_loads():
    """The FE's Fig. 4(b) trend with normal force is a statement about the tissue: rows whose
    tissue rests on the extrapolation rule (tissue_extrapolated) are left out of it, and with
    fewer than two covered forces the report says why it does not judge it."""
    from lapcam.pipeline.stages.report import _fe_answers

    def frame(flags):
        return pd.DataFrame({"experiment": "normal_force", "normal_force_N": [1.0, 3.0, 5.0],
                             "speed_m_per_s": 0.05, "fe_horizontal_force_N": [0.1, 0.4, 0.3],
                             "bed_horizontal_force_N": 0.2, "tissue_extrapolated": flags})

    text = _fe_answers(frame([False, False, True]))
    assert "With the normal force (1 to 3 N) it rises (0.100, 0.400 N" in text
    text = _fe_answers(frame([False, True, True]))
    assert "not judged" in text and "1 of the 3" in text and "With the normal force (" not in text
    text = _fe_answers(frame([False, False, False]))      # all covered: 0.1, 0.4, 0.3
    assert "With the normal force (1 to 5 N) it rises to a peak at 3 N, then falls" in text


def test_the_caption_says_why_exactly_where_the_closed_loop_is_worse(stage_outputs):
    """A made-up summary: closed worse than D held in thickness_step (its closed trace with the
    sensor's reading) and traverse_50mm_s (no reading in its trace), equal in noise_burst, better
    in anchoring. Only the first two figures' captions say why, with the rms errors from the
    summary and, where the reading is there, the true force against the reading at 0.25 s."""
    cl = stage_outputs.closed_loop
    rows = []
    for scenario, closed, held in (("thickness_step", 0.2, 0.05), ("traverse_50mm_s", 0.3, 0.1),
                                   ("noise_burst", 0.1, 0.1), ("anchoring", 0.1, 0.5)):
        for mode, rms in (("closed", closed), ("open", held)):
            rows.append({"scenario": scenario, "mode": mode, "duration_s": 2.0, "min_Fc_N": 1.9,
                         "max_Fc_N": 2.1, "time_outside_band_s": 0.0, "fall": "false",
                         "overload": "false", "decoupled": "false", "settling_s": 0.5,
                         "rms_error_N": rms})
    pd.DataFrame(rows).to_csv(cl / "summary.csv", index=False)
    t = np.round(np.arange(0.0, 2.0 + 1e-9, 0.01), 10)
    truth = np.where(t < 0.25, 2.005 - (2.005 - 1.84) * t / 0.25, 1.84)   # falls, then stays
    CosimResult(t, {"plant.F_c": truth, "force_sensor.F_c": np.full_like(t, 2.0)},
                {"plant.F_c": "N", "force_sensor.F_c": "N"}).to_hdf5(
        cl / "thickness_step_closed.h5")
    page = build_html(stage_outputs)
    captions = dict(re.findall(r'<figure class="scenario" id="scenario-([^"]+)">.*?'
                               r'<figcaption>(.*?)</figcaption>', page, re.S))
    assert set(captions) == {"thickness_step", "traverse_50mm_s", "noise_burst", "anchoring"}
    assert {s for s, c in captions.items() if 'class="why' in c} == {"thickness_step",
                                                                      "traverse_50mm_s"}
    step, traverse = html.unescape(captions["thickness_step"]), captions["traverse_50mm_s"]
    assert ("rms force error, 0.2 N, is larger than with D held (0.05 N, 4 times; held, the "
            "true force stays within 1.900-2.100 N)") in step
    assert "hysteresis band (0.40 N wide)" in step
    assert ("From rest the true force falls from 2.005 N at the start to 1.840 N at 0.25 s "
            "while the sensor reads 2.000 N") in step
    assert "(0.1 N, 3 times" in traverse and "From rest" not in traverse
    assert ("larger than with D held in thickness_step (0.2 against 0.05 N), traverse_50mm_s "
            "(0.3 against 0.1 N); their figures") in page


def test_margins_section_counts_the_verdicts_and_shows_the_envelope(stage_outputs):
    """margins.csv with the envelope's verdicts: the section counts them, the table carries the
    reason and the envelope figure appears; without the column nothing is claimed."""
    ctl = stage_outputs.controller
    assert "Verdicts" not in build_html(stage_outputs)
    frame = pd.read_csv(ctl / "margins.csv")
    frame["verdict"] = ["meets_specs", "meets_with_limits"]
    frame["verdict_reason"] = ["all specs met", "2 N needs D = -9.98 mm, outside the arm's range"]
    frame.to_csv(ctl / "margins.csv", index=False)
    _png(ctl / "envelope.png", 240, 150)
    page = build_html(stage_outputs)
    assert "1 meets_specs, 1 meets_with_limits" in page
    assert "outside the arm&#x27;s range" in page or "outside the arm's range" in page
    assert "Operating envelope" in page
