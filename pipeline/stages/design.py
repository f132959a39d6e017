"""Stage `lapcam design`: the contact-force controller (pipeline.control), its outputs and figures.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd
from lapcam.pipeline.config import add_fit_table_argument, add_params_argument
from lapcam.pipeline.cost import add_allow_long_argument, check_work
from lapcam.pipeline.control.controller_file import (
    MARGIN_COLUMNS,
    MARGIN_FLAG_COLUMNS,
    VERDICT_COLUMNS,
    _finite,
    controller_json,
)
from lapcam.pipeline.control.design import design, within_model_range
from lapcam.pipeline.control.design_config import DesignConfig, grid_points, load_design
from lapcam.pipeline.control.loop import (
    frequency_grid,
    loop_frequency_response,
    simulate_disturbance,
    simulate_rate_limited,
)
from lapcam.pipeline.control.operating_points import dc_gain_check, step_check
from lapcam.pipeline.files import (
    all_or_nothing,
    atomic_write,
    check_output_folder,
    save_png,
    write_metrics_json,
)

log = logging.getLogger(__name__)

#: Seconds per gain set of the search (docs/benchmarks.md, the design rows of 2026-12-17:
#: 29.2 s at n_grid 40, 24.6 s at n_grid 12, i.e. 4.6 s for 1456 more gain sets).
DESIGN_S_PER_GRID_POINT = 3.2e-3


def plot_bode_nyquist(result: dict, config: DesignConfig, bode_path, nyquist_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    omega = frequency_grid(config, 1500)
    f = omega / (2 * math.pi)
    fig, (am, ap) = plt.subplots(2, 1, figsize=(8, 7), dpi=110, sharex=True)
    fig2, ax = plt.subplots(figsize=(6.5, 6.5), dpi=110)
    colours = plt.cm.viridis(np.linspace(0, 0.95, len(result["loops"])))
    for c, lp in zip(colours, result["loops"]):
        L = loop_frequency_response(result["gains"], lp.schedule, lp.Gd, config, omega)
        am.semilogx(f, 20 * np.log10(np.abs(L)), color=c, lw=1, label=lp.op.name)
        ap.semilogx(f, np.degrees(np.unwrap(np.angle(L))), color=c, lw=1)
        ax.plot(L.real, L.imag, color=c, lw=1, label=lp.op.name)
        ax.plot(L.real, -L.imag, color=c, lw=0.6, ls=":")
    am.axhline(0, color="k", lw=0.6)
    am.axhline(-config.gain_margin_spec_dB, color="r", lw=0.6, ls="--")
    ap.axhline(-180, color="k", lw=0.6)
    ap.axhline(-180 + config.phase_margin_spec_deg, color="r", lw=0.6, ls="--")
    am.set_ylabel("|L| [dB]")
    ap.set_ylabel("phase L [deg]")
    ap.set_xlabel("frequency [Hz]")
    am.set_ylim(-60, 60)
    am.legend(fontsize=6, ncol=2)
    for a in (am, ap):
        a.grid(alpha=0.3, which="both")
    am.set_title("Loop transfer L = -s C(z) z^-n G(z) at every operating point "
                 "(red: spec limits)", fontsize=9)
    fig.tight_layout()
    save_png(fig, bode_path)
    th = np.linspace(0, 2 * math.pi, 200)
    ax.plot(np.cos(th), np.sin(th), color="grey", lw=0.5)
    pm = math.radians(config.phase_margin_spec_deg)
    ax.plot([0, -math.cos(pm)], [0, -math.sin(pm)], color="r", lw=0.6, ls="--")
    gm = 10 ** (-config.gain_margin_spec_dB / 20)
    ax.plot([-gm], [0], "r|", ms=12)
    ax.plot([-1], [0], "k+", ms=10)
    ax.set_xlim(-2, 1)
    ax.set_ylim(-2, 1)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.set_title("Nyquist (zoom on -1; red: PM and GM spec limits)", fontsize=9)
    fig2.tight_layout()
    save_png(fig2, nyquist_path)
    plt.close(fig)
    plt.close(fig2)


def plot_steps(result: dict, config: DesignConfig, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (af, ad) = plt.subplots(2, 1, figsize=(8, 7), dpi=110, sharex=True)
    colours = plt.cm.viridis(np.linspace(0, 0.95, len(result["loops"])))
    for c, lp in zip(colours, result["loops"]):
        lin = simulate_disturbance(result["gains"], lp.schedule, lp.Gd, config)
        rl = simulate_rate_limited(result["gains"], lp.schedule, lp.plant, config, lp.op.D_m)
        af.plot(lin["time_s"], lp.op.F_c_N + lin["F_c_N"], color=c, lw=0.8, ls="--")
        af.plot(rl["time_s"], lp.op.F_c_N + rl["F_c_N"], color=c, lw=1.0, label=lp.op.name)
        ad.plot(rl["time_s"], rl["D_m"] * 1e3, color=c, lw=1.0)
    af.axhspan(config.F_min_N, config.F_max_N, color="g", alpha=0.08)
    af.axhline(config.F_min_N, color="r", lw=0.6)
    af.axhline(config.F_max_N, color="r", lw=0.6)
    af.axvline(config.settling_time_spec_s, color="k", lw=0.5, ls=":")
    af.set_ylabel("contact force F_c [N]")
    ad.set_ylabel("stator gap D [mm]")
    ad.set_xlabel("time after the wall-thickness step [s]")
    af.legend(fontsize=6, ncol=2)
    af.set_title(f"+{config.disturbance_step_m * 1e3:g} mm wall step: linear sampled loop "
                 "(dashed), arm rate/range limited (solid); band [F_min, F_max]", fontsize=9)
    for a in (af, ad):
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def plot_linearisation(check: dict, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    t = check["time_s"]
    ax.plot(t, check["nonlinear_dF_N"] * 1e3, label="nonlinear plant (CVODES)")
    ax.plot(t, check["linear_dF_N"] * 1e3, "--", label="reduced linearisation")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("change of F_c [mN]")
    ax.set_title("Small step of D (+0.1 mm) at the default operating point", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


#: envelope.csv: the reachable band over walls (pipeline.control.envelope.envelope_grid)
ENVELOPE_COLUMNS = ["wall_mm", "F_at_D_max_N", "F_at_D_min_N", "max_set_point_for_step_N"]


def envelope_frame(result: dict) -> pd.DataFrame:
    g = result["envelope"]
    return pd.DataFrame({"wall_mm": 1e3 * g["wall_m"], "F_at_D_max_N": g["F_at_D_max_N"],
                         "F_at_D_min_N": g["F_at_D_min_N"],
                         "max_set_point_for_step_N": g["max_set_point_for_step_N"]},
                        columns=ENVELOPE_COLUMNS)


def plot_envelope(result: dict, config: DesignConfig, path):
    """Wall thickness against the contact force the arm reaches (D in its range), the largest
    set point that rejects the design's thickening, the band and the set point; the wall
    operating points marked with their verdicts."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    frame = envelope_frame(result)
    top_y = 1.3 * config.F_max_N
    H = frame["wall_mm"]
    fig, ax = plt.subplots(figsize=(8, 5), dpi=110)
    ax.fill_between(H, frame["F_at_D_max_N"], np.minimum(frame["F_at_D_min_N"], top_y),
                    color="tab:blue", alpha=0.18,
                    label=f"reachable: D in [{config.D_min_m * 1e3:g}, "
                          f"{config.D_max_m * 1e3:g}] mm")
    ax.plot(H, np.minimum(frame["F_at_D_min_N"], top_y), color="tab:blue", lw=1.2,
            label=f"at D = {config.D_min_m * 1e3:g} mm (the most the magnet pulls; "
                  f"clipped at {top_y:g} N)")
    ax.plot(H, frame["max_set_point_for_step_N"], color="tab:orange", lw=1.5,
            label=f"largest set point rejecting a +{config.disturbance_step_m * 1e3:g} mm "
                  f"thickening")
    for F, name in ((config.F_min_N, "F_min"), (config.F_max_N, "F_max")):
        ax.axhline(F, color="r", lw=0.8)
        ax.annotate(name, (H.iloc[-1], F), fontsize=8, color="r", va="bottom", ha="right")
    ax.axhline(config.set_point_N, color="k", lw=0.8, ls="--", label="set point")
    markers = {"meets_specs": "o", "meets_with_limits": "s", "outside_envelope": "X",
               "fails_specs": "v"}
    walls = [r for r in result["rows"] if r["op"]["name"].startswith("wall_")]
    for i, r in enumerate(sorted(walls, key=lambda r: r["op"]["wall_m"])):
        op = r["op"]
        ax.plot(1e3 * op["wall_m"], op["target_F_c_N"], markers[r["verdict"]], ms=8,
                mfc="none", color="k")
        ax.annotate(f"{op['wall_m'] * 1e3:g} mm: {r['verdict']}", (1e3 * op["wall_m"],
                    op["target_F_c_N"]), fontsize=7, xytext=(4, 8 if i % 2 else -14),
                    textcoords="offset points")
    ax.set_xlim(H.iloc[0], H.iloc[-1])
    ax.set_ylim(0, top_y)
    ax.set_xlabel("wall thickness H [mm]")
    ax.set_ylabel("contact force at rest F_c [N]")
    ax.set_title(f"Operating envelope ({config.tissue_model} tissue, the set point's chain)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def write_outputs(result: dict, config: DesignConfig, out_dir: Path) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ref_loop = next(lp for lp in result["loops"] if lp.op is result["ref"])
    dc = dc_gain_check(result["ref"])
    step = step_check(result["ref"], ref_loop.plant)
    checks = {"operating_point": result["ref"].name, "dc_gain": dc,
              "small_step": {"step_m": 1e-4,
                             "max_abs_difference_N": step["max_abs_difference_N"],
                             "step_amplitude_N": step["step_amplitude_N"]}}
    doc = controller_json(result, config, checks)
    cols = MARGIN_COLUMNS + MARGIN_FLAG_COLUMNS + VERDICT_COLUMNS
    frame = pd.DataFrame([{k: r.get(k, "") for k in cols} for r in result["rows"]], columns=cols)
    for c in ("all_met", "physically_infeasible", "tissue_extrapolated"):
        frame[c] = frame[c].map(lambda b: "true" if b else "false")
    with all_or_nothing():      # every output new or every one previous (a full disk)
        atomic_write(out_dir / "margins.csv",
                     lambda tmp: frame.to_csv(tmp, index=False, float_format="%.6g"))
        # The same table for `dvc metrics show/diff` (DVC reads JSON, not CSV).
        write_metrics_json(out_dir / "margins.json", result["rows"], ["operating_point"],
                           [c for c in MARGIN_COLUMNS if c != "operating_point"] + ["all_met"])
        atomic_write(out_dir / "controller.json",
                     lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=2, default=_finite)
                                                       + "\n"))
        # one plot, two files: each its own atomic write, the two nested
        atomic_write(out_dir / "bode.png", lambda bode: atomic_write(
            out_dir / "nyquist.png",
            lambda nyquist: plot_bode_nyquist(result, config, bode, nyquist)))
        atomic_write(out_dir / "step_response.png", lambda tmp: plot_steps(result, config, tmp))
        atomic_write(out_dir / "linearisation_check.png",
                     lambda tmp: plot_linearisation(step, tmp))
        atomic_write(out_dir / "envelope.csv", lambda tmp: envelope_frame(result).to_csv(
            tmp, index=False, float_format="%.6g"))
        atomic_write(out_dir / "envelope.png", lambda tmp: plot_envelope(result, config, tmp))
    return doc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder (created): controller.json, margins.csv, bode.png, "
                             "nyquist.png, step_response.png, linearisation_check.png, "
                             "envelope.csv, envelope.png")
    add_params_argument(parser, "design", "tissue")
    add_fit_table_argument(parser, "fitted tissue parameters (`lapcam fit`'s parameters.csv, "
                                   "its 4-element rows per load) for the load rows; default: "
                                   "Table I")
    add_allow_long_argument(parser)


def run(args: argparse.Namespace) -> int:
    from lapcam.models.parameters import (
        EXTRAPOLATION_RULE,
        read_fitted_parameters,
        table1,
        warn_extrapolated,
    )
    config = load_design(args.params)
    check_output_folder(args.out)   # before the gain search, not after it
    ratios = (f", {len(config.kd_ratios_s)} design.kd_ratios_s"
              if config.controller_type == "PID" else "")
    check_work(f"{args.params}: design.n_grid = {config.n_grid}{ratios}",
               "gain sets to judge at every operating point", grid_points(config),
               grid_points(DesignConfig()), "whose design takes 20-60 s",
               getattr(args, "allow_long_run", False),
               seconds_per_unit=DESIGN_S_PER_GRID_POINT)
    chains = None
    if args.fit_table:
        chains, notes = within_model_range(read_fitted_parameters(args.fit_table))
        for n in notes:
            log.warning("%s: %s", args.fit_table, n)
    rows = table1() if chains is None else chains
    outside = warn_extrapolated(log, "operating points (F_min, set point, F_max)",
                                (config.F_min_N, config.set_point_N, config.F_max_N), rows)
    result = design(config, rows)
    result["tissue_parameters"] = str(args.fit_table) if args.fit_table else "Table I"
    result["tissue_extrapolation"] = {"loads_N": outside, "fitted_loads_N": sorted(rows),
                                      "rule": EXTRAPOLATION_RULE}
    doc = write_outputs(result, config, args.out)
    g = result["gains"]
    log.info("gains: Kp = %.4g m/N, Ki = %.4g m/(N.s), Kd = %.4g m.s/N (%s, Ts = %g s)",
             g.kp_m_per_N, g.ki_m_per_Ns, g.kd_m_s_per_N, config.controller_type,
             g.sample_time_s)
    for r in result["rows"]:
        log.info("%-22s PM %6.1f deg  GM %5.1f dB  fc %5.2f Hz  settle %.2f s (rate-limited "
                 "%.2f s)  overshoot %.3f N  %s", r["operating_point"], r["phase_margin_deg"],
                 r["gain_margin_db"], r["crossover_hz"], r["settling_s"],
                 r["settling_rate_limited_s"], r["overshoot_N"],
                 "met" if r["all_met"] else "NOT met")
        log.info("%-22s %s: %s", r["operating_point"], r["verdict"], r["verdict_reason"])
    log.info("all specs met: %s; wrote %s", doc["achieved"]["all_met"], args.out)
    return 0

