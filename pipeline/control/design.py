"""Stage ``lapcam design``: the contact-force controller, designed on linearised plant models.

Physics (docs/models.md 2.4-2.6, the paper's Section VI)
----------------------------------------------------
The plant (``lapcam.models.plant.build_plant``: capsule Eq. 5, viscoelastic Winkler bed Eqs.
2-4, dipole coupling) is linearised exactly (CasADi Jacobians) at its static rest state
(``rest_state``): ``dx/dt = A dx + B du``, ``dy = C dx + D du`` with inputs the stator gap D
and the wall thickness H [m] and outputs the contact force F_c [N] and the centre distance h
[m]. At rest ``F_c = F_my(h) - m g`` with ``h = H + D + e_s + e_r - delta``; with the magnet's
negative stiffness ``k_m = -dF_my/dh`` (about 4 F_my / h for a dipole) in series with the
tissue's static stiffness ``k_t = dF_n/d delta`` the static gain is
``dF_c/dD = dF_c/dH = -k_m k_t / (k_t - k_m)`` (checked against a finite difference of
``rest_state``). At high frequency the bed's dashpots lock and only the stiff penalty layer
yields, so ``dF_c/dD -> -k_m``: the creep of the wall (tau up to 10 s) is a slow lag-lead.

Loop (continuous parts discretised with a zero-order hold at the force sensor's rate, 100 Hz)::

    F_ref --(+)--> e = F_meas - F_ref --> C(z) --> z^-n (computation) --> ZOH --> arm --> plant
               ^                                                                          |
               +---- sampler <-- sensor lag 1/(tau_s s + 1) <-------------- F_c ---------+

    arm:   D / D_cmd = w_a^2 / (s^2 + 2 zeta w_a s + w_a^2)    (4 Hz, zeta 0.8; rate <= 30 mm/s)
    C(z):  u = Kp e + Ki Ts / (z - 1) e + Kd (z - 1) / ((Tf + Ts) z - Tf) e
           (forward-Euler integrator, backward-Euler filtered derivative: exactly the law
           ``lapcam.pipeline.control.law.PidLaw`` runs).

The plant's gain is negative (a larger gap weakens the pull), so the error is the force
excess ``e = F_meas - F_ref`` and the gains are positive [m/N, m/(N.s), m.s/N]: too much force
opens the gap. The loop transfer function of the negative-feedback convention is
``L = -C z^-n G_d``; margins come from its frequency response on the unit circle. The
disturbance is the wall thickness H (it enters through h exactly like D): a 10 mm step of H
must settle within 1 s (``|F_c - F_ref| <= tolerance`` from then on) without the recovery
overshooting F_max.

Operating points (what "every Table I load row" means for a regulating loop). The loop holds
F_c at the set point whatever the patient, so a Table I row stands for a patient whose wall
behaves like that row's tissue: ``row_<L>N`` is row L's chain AT THE SET POINT on the default
wall, and every spec is judged there. Linearising a row at its own load (the previous reading)
puts the 5 and 6 N rows at or above F_max, where "no overshoot above F_max" cannot hold by
definition, and describes no state the loop regulates to. The loop does pass through the whole
band in transients, so its stability is checked at the band's edges too: ``band_<F>N`` for
F_min and F_max, each with the chain of its own load (quasi-linear viscoelasticity: the row of
the force actually carried), judged on the margins only. The walls: ``wall_<H>mm_default``
(the same point as the set point's row), ``_thinnest`` (18 mm) and ``_thickest`` (46 mm), at
the set point with the set point's row. Where the set point or a band edge lies outside the
fitted loads, the tissue there is the nearest fitted row's chain
(``models.parameters.EXTRAPOLATION_RULE``): the point says so in ``tissue_extrapolated``,
``tissue_from_load_N`` and its note.

D comes from the rest relation (:meth:`PlantCase.gap_for_force_m`): the indentation where the
bed carries F and the distance where the pull is F + m g fix ``D = h - H - e_s - e_r +
delta``. Where that D is outside the arm's range [0, 60] mm the point is taken at the range's
end and flagged: on the 46 mm wall the set point needs D = -10 mm, and at D = 0 the magnet
gives only 0.69 N; the thickest wall with the set point reachable is 36 mm. After the +10 mm
step, the same force needs the same h and delta, so D must move by exactly -10 mm: where that
leaves the range no controller can settle (:func:`step_feasibility`; e.g. the stiff 0.5 N row
needs D = -0.5 mm, and at D = 0 the force stays 0.10 N short). These points are marked
``physically_infeasible`` in controller.json and margins.csv, with the numbers in ``note``;
the gain search judges settling only where it is feasible. A SUDDEN 10 mm thinning raises the
force at once to the pull at h - 10 mm (5.5 N at the default point, above F_max) before any arm
can move: :func:`feasibility_summary` gives the number, and the closed-loop scenarios thin the
wall at a rate the arm can follow.

Settling and overshoot are judged on both the linear sampled loop and the loop with the arm's
rate and range limits (:func:`simulate_rate_limited`); ``settling_s`` is the larger.

Every judged point also gets the operating envelope's verdict (:mod:`.envelope`): meets_specs;
meets_with_limits (the specs missed only where the arm's range ends: the reason gives the
largest rejectable thickening at the set point and the largest set point that rejects the whole
step); outside_envelope (no set point with its settled band inside [F_min, F_max] is reachable on
that wall; the reason gives the stator that would serve); fails_specs (the controller misses a
spec the arm and the magnet could meet). envelope.csv and envelope.png show the reachable band
over walls.

Outputs (``--out``, each written atomically): controller.json, margins.csv, bode.png,
nyquist.png, step_response.png, linearisation_check.png, envelope.csv, envelope.png.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import control as ct
import numpy as np
from lapcam.models.errors import FitError
from lapcam.models.parameters import EXTRAPOLATION_RULE, VoigtChain
from lapcam.models.plant import (
    default_plant_tissue,
)
from lapcam.models.tissue import build_tissue, chain_parameter_names
from lapcam.pipeline.control.design_config import DesignConfig
from lapcam.pipeline.control.envelope import (
    check_magnet_serves,
    envelope_grid,
    point_verdict,
    statics_case,
)
from lapcam.pipeline.control.loop import (
    LoopModel,
    build_loop,
    delay_frequency_response,
    evaluate,
    frequency_grid,
    frequency_response_direct,
    margins_from_response,
    settling_time_s,
    simulate_disturbance,
    simulate_rate_limited,
)
from lapcam.pipeline.control.operating_points import (
    feasibility_summary,
    operating_points,
    step_feasibility,
)

log = logging.getLogger(__name__)


def gains_from(config: DesignConfig, kp: float, ki: float, kd_ratio: float):
    from lapcam.pipeline.control.law import PidGains
    return PidGains(kp, ki, kp * kd_ratio, config.derivative_filter_s, config.sample_time_s)


def design_gains(loops: list[LoopModel], config: DesignConfig):
    """Grid search: the gains meeting the margins (plus the buffer) at every operating point with
    the shortest worst settling time over the reachable points whose force is below F_max (ties:
    larger least phase margin). Margins for the whole grid come from precomputed plant frequency
    responses; settling is simulated for the candidates that pass, best margin-proxy first."""
    omega = frequency_grid(config, 1500)
    z = np.exp(1j * omega * config.sample_time_s)
    plant_fr = []
    for lp in loops:
        Gd = lp.Gd
        G = frequency_response_direct(Gd.A, Gd.B[:, [0]], Gd.C[[0], :],
                                      Gd.D[[0], [0]].reshape(1, 1), z)[:, 0, 0]
        plant_fr.append(-lp.schedule * delay_frequency_response(config, omega) * G)
    kps = np.geomspace(config.kp_min_m_per_N, config.kp_max_m_per_N, int(config.n_grid))
    kis = np.geomspace(config.ki_min_m_per_Ns, config.ki_max_m_per_Ns, int(config.n_grid))
    ratios = config.kd_ratios_s if config.controller_type == "PID" else (0.0,)
    passing = []
    for kd_ratio in ratios:
        for kp in kps:
            for ki in kis:
                g = gains_from(config, kp, ki, kd_ratio)
                C = g.frequency_response(omega)
                worst_pm, worst_gm = math.inf, math.inf
                for P in plant_fr:
                    m = margins_from_response(omega, C * P)
                    worst_pm = min(worst_pm, m["phase_margin_deg"])
                    worst_gm = min(worst_gm, m["gain_margin_db"])
                    if worst_pm < config.phase_margin_spec_deg + config.margin_buffer_deg or \
                            worst_gm < config.gain_margin_spec_dB + config.margin_buffer_dB:
                        break
                else:
                    passing.append((g, worst_pm, worst_gm))
    if not passing:
        raise FitError("design: no gains on the search grid meet the margin specs at every "
                       "operating point; widen the grid or relax design.margin_buffer_*")
    judged = [lp for lp in loops if lp.op.judged == "all" and lp.op.reachable
              and lp.step_feasible]
    best, best_key = None, None
    # most integral action first (disturbance rejection), then judge by settling
    for g, pm, gm in sorted(passing, key=lambda c: -c[0].ki_m_per_Ns)[:400]:
        worst = 0.0
        for lp in judged:
            sim = simulate_disturbance(g, lp.schedule, lp.Gd, config)
            worst = max(worst, settling_time_s(sim["time_s"], sim["F_c_N"],
                                               config.settling_tolerance_N))
            if best_key is not None and worst > best_key[0]:
                break
        key = (worst, -pm)
        if best_key is None or key < best_key:
            best, best_key = g, key
    return best, {"candidates_meeting_margins": len(passing), "worst_settling_s": best_key[0],
                  "grid_points": len(kps) * len(kis) * len(ratios)}


def judge(gains, lp: LoopModel, config: DesignConfig, feas: dict | None = None) -> dict:
    """Everything the design reports for one operating point, and whether its specs hold:
    :func:`evaluate` (margins, linear settling and overshoot), the loop with the arm's rate and
    range limits (:func:`simulate_rate_limited`; settling and overshoot judged on the worse of
    the two), :func:`step_feasibility`, and the notes where no controller can meet a spec.
    ``feas``: a precomputed :func:`step_feasibility` result."""
    op = lp.op
    feas = step_feasibility(op, config) if feas is None else feas
    r = evaluate(gains, lp, config)
    rl = simulate_rate_limited(gains, lp.schedule, lp.plant, config, op.D_m)
    dF = rl["F_c_N"]
    r["settling_linear_s"] = r["settling_s"]
    r["overshoot_linear_N"] = r["overshoot_N"]
    r["settling_rate_limited_s"] = settling_time_s(rl["time_s"], dF,
                                                   config.settling_tolerance_N)
    r["overshoot_rate_limited_N"] = float(max(np.max(dF), 0.0))
    # judged on the arm as it is (rate and range limits) and on the linear loop
    r["settling_s"] = max(r["settling_linear_s"], r["settling_rate_limited_s"])
    r["overshoot_N"] = max(r["overshoot_linear_N"], r["overshoot_rate_limited_N"])
    r["settling_met"] = bool(r["settling_s"] <= config.settling_time_spec_s)
    r["overshoot_met"] = bool(op.F_c_N + r["overshoot_N"] <= config.F_max_N)
    r["max_arm_speed_m_per_s"] = float(np.max(np.abs(rl["D_rate_m_per_s"])))
    r["D_range_m"] = [float(np.min(rl["D_m"])), float(np.max(rl["D_m"]))]
    r.update(feas)
    r["specs_judged"] = op.judged
    r["physically_infeasible"] = False
    notes = []
    if not op.reachable:
        r["settling_met"] = False
        r["physically_infeasible"] = True
        notes.append(f"set point {op.target_F_c_N:g} N needs D = {op.D_needed_m * 1e3:.2f} mm,"
                     f" outside the arm's range [{config.D_min_m * 1e3:g}, "
                     f"{config.D_max_m * 1e3:g}] mm; at D = {op.D_m * 1e3:g} mm the magnet "
                     f"gives {op.F_c_N:.3f} N (the loop saturates there; margins are those "
                     f"of the unsaturated linear loop at that D)")
    elif not r["step_feasible"]:
        r["physically_infeasible"] = not r["settling_met"]
        notes.append(f"after the +{config.disturbance_step_m * 1e3:g} mm wall step "
                     f"{op.target_F_c_N:g} N needs D = "
                     f"{r['D_after_step_needed_m'] * 1e3:.2f} mm; at the "
                     f"range's end the force is {r['F_c_at_range_end_after_step_N']:.3f} N")
    r["tissue_extrapolated"] = bool(op.tissue_extrapolated)
    r["tissue_from_load_N"] = op.tissue_from_load_N
    if op.tissue_extrapolated:
        notes.append(f"tissue at {op.target_F_c_N:g} N: the {op.tissue_from_load_N:g} N row's "
                     f"chain ({EXTRAPOLATION_RULE})")
    if op.judged == "margins":
        r["physically_infeasible"] = False     # settling/overshoot are not specs here
        notes.append("band edge: the loop passes through this force but does not regulate "
                     "to it; only the margins are specs here (settling and overshoot shown "
                     "for information)")
        r["all_met"] = bool(r["margins_met"])
    else:
        r["all_met"] = bool(r["margins_met"] and r["settling_met"] and r["overshoot_met"])
    if notes:
        r["note"] = "; ".join(notes)
    r.update({"op": op.summary(), "reduced_order": lp.plant.nstates,
              "reduction_error_rel": lp.reduction_error_rel,
              "dc_gain_N_per_m": float(ct.dcgain(lp.plant[["F_c"], ["D"]]))})
    return r


def design(config: DesignConfig, chains: dict[float, VoigtChain] | None = None) -> dict:
    """Operating points, loops, gains and their evaluation (everything the outputs show);
    ``chains`` as in :func:`operating_points` (default Table I)."""
    from lapcam.models.magnet_statics import MagnetModel
    magnet = MagnetModel()
    points = operating_points(config, chains)
    ref = next(op for op in points if op.name.endswith("_default"))
    loops, built = [], {}
    for op in points:                  # an alias point (same linearisation) reuses its loop
        lp = built.get(id(op.lin))
        lp = build_loop(op, config, magnet, ref.h_m) if lp is None else replace(lp, op=op)
        built[id(op.lin)] = lp
        loops.append(lp)
    feas = {}
    for lp in loops:
        feas[lp.op.name] = step_feasibility(lp.op, config)
        lp.step_feasible = feas[lp.op.name]["step_feasible"]
        log.info("%s: D = %.3f mm (needed %.3f), F_c = %.3f N, h = %.2f mm, reduced to %d states "
                 "(rel. error %.1e), schedule %.3f, step feasible %s", lp.op.name,
                 lp.op.D_m * 1e3, lp.op.D_needed_m * 1e3, lp.op.F_c_N, lp.op.h_m * 1e3,
                 lp.plant.nstates, lp.reduction_error_rel, lp.schedule, lp.step_feasible)
    nominal = statics_case(ref.case, config.tissue_model)
    check_magnet_serves(nominal, config)      # before the search: one line, not a design
    gains, search = design_gains(loops, config)
    rows = [judge(gains, lp, config, feas[lp.op.name]) for lp in loops]
    feasibility = feasibility_summary(points, config)
    feasibility["envelope"] = add_verdicts(loops, rows, config)
    return {"gains": gains, "loops": loops, "rows": rows, "search": search, "ref": ref,
            "magnet": magnet, "feasibility": feasibility,
            "envelope": envelope_grid(nominal, config)}


def add_verdicts(loops: list[LoopModel], rows: list[dict], config: DesignConfig) -> dict:
    """Each judged row gains the envelope's verdict, its reason, ``max_set_point_N`` and
    ``max_rejectable_step_mm`` (:mod:`lapcam.pipeline.control.envelope`); returns the magnet
    that would serve the thickest wall at the design's step (for controller.json)."""
    cache, thickest = {}, None
    for lp, r in zip(loops, rows):
        columns, env = point_verdict(lp.op.case, lp.op.wall_m, lp.op.target_F_c_N, r, config,
                                     cache)
        r.update(columns)
        if lp.op.name.endswith("_thickest"):
            thickest = env
    return {} if thickest is None else {
        "thickest_wall_m": thickest.wall_m, "disturbance_step_m": thickest.step_m,
        "pull_scale_to_serve_thickest_wall": thickest.pull_scale_needed,
        "stator_moment_to_serve_thickest_wall_A_m2": thickest.stator_moment_needed_A_m2,
        "note": ("the stator moment (or, same volume, remanence) that holds the set point at "
                 "D_min on the thickest wall after the disturbance step; the pull is "
                 "proportional to it")}


def within_model_range(chains: dict[float, VoigtChain]) -> tuple[dict, list[str]]:
    """Fitted chains made valid for the tissue model's declared parameter ranges.

    A 4-element fit where the data support 3 elements holds one very stiff element (README,
    "How many elements?": E up to about 1e12 N/m); the model declares E_i, eta_i in
    [min, max]. Such an element is effectively rigid: it is replaced by E = E_max with
    eta = min(E_max tau, eta_max), which changes the chain's static compliance by 1/E_max
    (1e-9 m/N against about 1e-4 m/N: 1e-5 relative). Returns (chains, messages)."""
    t = build_tissue(default_plant_tissue())
    rng = {v.name: (v.min, v.max) for v in t.parameters}
    out, notes = {}, []
    for load, c in chains.items():
        E, eta = list(c.stiffness_N_per_m), list(c.viscosity_Ns_per_m)
        E_names, eta_names = chain_parameter_names(len(E))
        for i in range(len(E)):
            (E_lo, E_hi), (n_lo, n_hi) = rng[E_names[i]], rng[eta_names[i]]
            if not (E_lo <= E[i] <= E_hi and n_lo <= eta[i] <= n_hi):
                tau = eta[i] / E[i]
                newE = min(max(E[i], E_lo), E_hi)
                newEta = min(max(newE * tau, n_lo), n_hi)
                notes.append(f"{load:g} N row, element {i + 1}: E {E[i]:.4g} N/m, eta "
                             f"{eta[i]:.4g} N.s/m outside the model's range; set to "
                             f"{newE:.4g} N/m, {newEta:.4g} N.s/m (compliance change "
                             f"{abs(1 / newE - 1 / E[i]):.2g} m/N of {sum(1 / e for e in E):.3g})")
                E[i], eta[i] = newE, newEta
        out[load] = VoigtChain(tuple(E), tuple(eta))
    return out, notes

