"""The FE study's runs: the specimen creep test, the capsule runs of Fig. 4 and the wall thickness, and the verification checks, as rows of the study's tables.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np
from lapcam.models.errors import LapcamError
from lapcam.models.fe.config import FEConfig, reading_of
from lapcam.models.parameters import (
    VoigtChain,
    chain_for_load,
    read_fitted_parameters,
    table1,
    tissue_at_load,
)

log = logging.getLogger(__name__)

SUMMARY_COLUMNS = ("experiment", "normal_force_N", "speed_m_per_s", "omega_rad_per_s",
                   "depth_mm", "pressure_drag_N", "friction_N", "viscous_N",
                   "horizontal_force_N", "torque_Nm", "theta_F_deg", "theta_B_deg",
                   "wall_thickness_mm", "tissue_extrapolated", "tissue_from_load_N")


RUN_COLUMNS = ("experiment", "run", "eta_reading", "settle_time_s", "settled",
               "drift_horizontal_force", "max_penetration_over_depth", "steps")


VERIFICATION_COLUMNS = ("check", "quantity", "fe", "reference", "relative_error")


def load_chains(parameters: Path | None, config: FEConfig) -> dict[str, dict[float, VoigtChain]]:
    """{reading: {load: chain}}; the fitted file replaces Table I for the project's reading.

    The fit may cover any loads: a run at a force outside them takes the nearest fitted row's
    chain (``models.parameters.tissue_at_load``) and its rows say so (:func:`tissue_flags`)."""
    chains = {"kNs_per_m": table1("kNs_per_m"), "tau_s": table1("tau_s")}
    if parameters is not None:
        chains["kNs_per_m"] = read_fitted_parameters(Path(parameters))
    return chains


def tissue_flags(experiment: str, normal_force_N: float, chains) -> dict:
    """The columns that say where a row's tissue comes from: ``tissue_extrapolated`` ("true"
    when the force is outside the loads of the row's parameter table) and
    ``tissue_from_load_N`` (the load whose chain was used: the force itself inside the table,
    the nearest row outside it)."""
    t = tissue_at_load(float(normal_force_N), chains[reading_of(experiment)])
    return {"tissue_extrapolated": "true" if t.extrapolated else "false",
            "tissue_from_load_N": t.from_load_N}


def needed_loads(runs, groups) -> list[float]:
    """Forces at which the selected groups use the project's reading's table."""
    loads = {r.normal_force_N for r in runs if r.eta_reading == "kNs_per_m"}
    if "verification" in groups:
        loads |= {F for reading, F, _, _ in VERIFICATION_RUNS if reading == "kNs_per_m"}
    return sorted(loads)


def capsule_runs(config: FEConfig, chains, groups) -> list:
    """The capsule runs of the selected groups, in output order."""
    from lapcam.models.fe.study import CapsuleRun
    common = dict(indentation_s=config.indentation_s, travel_m=config.travel_m,
                  radius_m=config.radius_m, length_m=config.length_m,
                  mu_static=config.mu_static, mu_dynamic=config.mu_dynamic)
    runs = []
    for reading, suffix in (("kNs_per_m", ""), ("tau_s", "_tau_s")):
        if "linear_speed" in groups:
            F = config.fig4a_force_N
            runs += [CapsuleRun("linear_speed" + suffix, F, v,
                                chain_for_load(F, chains[reading]), reading,
                                thickness_m=config.thickness_m, **common)
                     for v in config.fig4a_speeds_m_per_s]
        if "normal_force" in groups:
            runs += [CapsuleRun("normal_force" + suffix, F, config.fig4b_speed_m_per_s,
                                chain_for_load(F, chains[reading]), reading,
                                thickness_m=config.thickness_m, **common)
                     for F in config.fig4b_forces_N]
    if "thickness" in groups:
        F = config.thickness_force_N
        runs += [CapsuleRun("thickness", F, config.thickness_speed_m_per_s,
                            chain_for_load(F, chains["kNs_per_m"]), "kNs_per_m", thickness_m=H,
                            **common)
                 for H in config.thickness_study_m]
    return runs


#: The speed and travel of an indentation run's one motion step after the press (the capsule
#: run's machinery needs a motion; that step is not part of the run's record).
REST_SPEED_M_PER_S = 1.0


def indentation_runs(config: FEConfig, chains) -> list:
    """The indentation group: the capsule pressed at rest by each of ``fe.indentation_forces_N``
    for ``fe.indentation_duration_s`` (project's reading of eta), as capsule runs whose press
    lasts the whole duration; :func:`run_indentation` drops the one motion step after it."""
    from lapcam.models.fe.study import CapsuleRun
    disc = config.discretisation()
    return [CapsuleRun("indentation", F, REST_SPEED_M_PER_S,
                       chain_for_load(F, chains["kNs_per_m"]), "kNs_per_m",
                       thickness_m=config.thickness_m, indentation_s=config.indentation_duration_s,
                       travel_m=disc.travel_step_m, radius_m=config.radius_m,
                       length_m=config.length_m, mu_static=config.mu_static,
                       mu_dynamic=config.mu_dynamic)
            for F in config.indentation_forces_N]


def indentation_sample_times(run_, disc) -> np.ndarray:
    """The FE's samples of an indentation run [s]: 0 and the ends of its press's steps."""
    from lapcam.models.fe.study import indentation_times
    return np.concatenate([[0.0], indentation_times(run_.indentation_s, disc)])


def simulate_run(run_, config: FEConfig, kernels, disc) -> tuple[dict, float]:
    """One capsule run of the FE (its chain as the continuum): (series, wall time [s]); an
    unexpected failure is a LapcamError naming the run."""
    from lapcam.models.fe.material import ContinuumChain
    from lapcam.models.fe.study import simulate_capsule
    material = ContinuumChain.from_specimen(run_.chain, config.specimen_height_m, config.nu)
    t0 = time.perf_counter()
    try:
        series = simulate_capsule(run_, material, disc, kernels)
    except LapcamError:
        raise
    except Exception as exc:  # name the run
        raise LapcamError(f"fe {run_.experiment}/{run_.label}: {exc}") from exc
    return series, time.perf_counter() - t0


def run_indentation(run_, config: FEConfig, kernels, disc=None) -> tuple[dict, float]:
    """One indentation run: (its series up to the end of the press, wall time [s])."""
    series, wall = simulate_run(run_, config, kernels, disc or config.discretisation())
    keep = series["time_s"] <= run_.indentation_s * (1 + 1e-12)
    return {k: v[keep] for k, v in series.items()}, wall


def indentation_summary_row(run_, series) -> dict:
    """summary.csv's row of an indentation run: the depth at the end of the press (at rest:
    no horizontal force; the contact angles of the last step)."""
    return {"experiment": run_.experiment, "normal_force_N": run_.normal_force_N,
            "speed_m_per_s": 0.0, "omega_rad_per_s": 0.0,
            "depth_mm": 1e3 * float(series["delta_m"][-1]), "pressure_drag_N": 0.0,
            "friction_N": 0.0, "viscous_N": 0.0, "horizontal_force_N": 0.0, "torque_Nm": 0.0,
            "theta_F_deg": math.degrees(float(series["theta_F_rad"][-1])),
            "theta_B_deg": math.degrees(float(series["theta_B_rad"][-1])),
            "wall_thickness_mm": 1e3 * run_.thickness_m}


def indentation_run_row(run_, series, wall) -> dict:
    pen = series["penetration_m"][1:] / np.maximum(series["delta_m"][1:], 1e-12)
    return {"experiment": run_.experiment, "run": run_.label, "eta_reading": run_.eta_reading,
            "settle_time_s": float("nan"), "settled": "",
            "drift_horizontal_force": float("nan"),
            "max_penetration_over_depth": float(np.max(pen)),
            "steps": len(series["time_s"]) - 1, "wall_s": wall}


def run_capsules(runs, config: FEConfig, kernels, disc=None, progress=True):
    from lapcam.models.fe.study import steady_values
    disc = disc or config.discretisation()
    results = []
    for run_ in runs:
        series, wall = simulate_run(run_, config, kernels, disc)
        steady = steady_values(run_, series, config.settle_tolerance)
        if progress:
            log.info("%s/%s: F_x %.4f N, depth %.4f mm, settled at %.3f s; %.1f s wall",
                     run_.experiment, run_.label, steady["F_x_N"], 1e3 * steady["delta_m"],
                     steady["settle_time_s"], wall)
        results.append((run_, series, steady, wall))
    return results


def summary_row(run_, steady) -> dict:
    return {"experiment": run_.experiment, "normal_force_N": run_.normal_force_N,
            "speed_m_per_s": run_.speed_m_per_s, "omega_rad_per_s": 0.0,
            "depth_mm": 1e3 * steady["delta_m"], "pressure_drag_N": steady["pressure_drag_N"],
            "friction_N": steady["friction_N"], "viscous_N": 0.0,
            "horizontal_force_N": steady["F_x_N"], "torque_Nm": 0.0,
            "theta_F_deg": math.degrees(steady["theta_F_rad"]),
            "theta_B_deg": math.degrees(steady["theta_B_rad"]),
            "wall_thickness_mm": 1e3 * run_.thickness_m}


def run_row(run_, series, steady, wall) -> dict:
    return {"experiment": run_.experiment, "run": run_.label, "eta_reading": run_.eta_reading,
            "settle_time_s": steady["settle_time_s"], "settled": steady["settled"],
            "drift_horizontal_force": steady["drift_F_x"],
            "max_penetration_over_depth": steady["max_penetration_ratio"],
            "steps": len(series["time_s"]) - 1, "wall_s": wall}


def creep_group(config: FEConfig, chains):
    """The specimen creep test at every load row, both readings: (summary rows, checks,
    series)."""
    from lapcam.models.fe.study import specimen_creep
    summary, checks, series = [], [], []
    for reading in ("kNs_per_m", "tau_s"):
        for load, chain in sorted(chains[reading].items()):
            t0 = time.perf_counter()
            res = specimen_creep(chain, load, config.specimen_height_m, config.nu,
                                 config.creep_duration_s, dt_growth=1.05)
            t, d = res["time_s"], res["displacement_m"]
            ref = chain.creep_m(load, t)
            rel = d[1:] / ref[1:] - 1
            worst = int(np.argmax(np.abs(rel))) + 1
            name = f"creep_{load:g}N"
            checks += [
                {"check": name, "quantity": f"displacement_end_mm_{reading}", "fe": 1e3 * d[-1],
                 "reference": 1e3 * ref[-1], "relative_error": d[-1] / ref[-1] - 1},
                {"check": name, "quantity": f"displacement_worst_mm_{reading}",
                 "fe": 1e3 * d[worst], "reference": 1e3 * ref[worst],
                 "relative_error": rel[worst - 1]}]
            if reading == "kNs_per_m":
                summary.append({"experiment": "creep", "normal_force_N": load,
                                "speed_m_per_s": 0.0, "omega_rad_per_s": 0.0,
                                "depth_mm": 1e3 * d[-1], "pressure_drag_N": 0.0,
                                "friction_N": 0.0, "viscous_N": 0.0,
                                "horizontal_force_N": 0.0, "torque_Nm": 0.0,
                                "theta_F_deg": 0.0, "theta_B_deg": 0.0,
                                "wall_thickness_mm": 1e3 * config.specimen_height_m})
            series.append((("creep" if reading == "kNs_per_m" else "creep_tau_s"),
                           f"F{load:g}N".replace(".", "p"),
                           {"time_s": t, "displacement_m": d, "eq1_displacement_m": ref},
                           {"normal_force_N": load, "eta_reading": reading,
                            "wall_s": time.perf_counter() - t0}))
    return summary, checks, series


def run_order(values, factor):
    """Observed order from three levels refined by ``factor`` (coarse, medium, fine)."""
    a, b, c = values
    if abs(b - c) < 1e-9 * max(abs(c), 1e-30) or (a - b) * (b - c) <= 0:
        return float("nan")
    return math.log(abs(a - b) / abs(b - c)) / math.log(factor)


#: The refinement runs of the verification group: (reading, normal force [N], speed [m/s],
#: levels of the finest mesh beyond the shipped one). 5 N: the Fig. 4 runs' largest contact;
#: 1 N under tau_s: the smallest (0.02 mm deep, a line contact at the front one or two nodes
#: wide at any mesh), refined one level beyond the shipped mesh.
VERIFICATION_RUNS = (("kNs_per_m", 5.0, 0.050, 0), ("tau_s", 5.0, 0.050, 0),
                     ("tau_s", 1.0, 0.050, 1))


def verification_group(config: FEConfig, chains, kernels):
    from lapcam.models.fe.study import CapsuleRun, hertz_check
    checks, runs_out = [], []
    h = hertz_check(radius_m=config.radius_m, nu=config.nu,
                    h_surface_m=config.hertz_h_surface_m)
    checks += [{"check": "hertz", "quantity": "half_width_mm", "fe": 1e3 * h["a_fe_m"],
                "reference": 1e3 * h["a_hertz_m"],
                "relative_error": h["a_fe_m"] / h["a_hertz_m"] - 1},
               {"check": "hertz", "quantity": "peak_pressure_Pa", "fe": h["p0_fe_Pa"],
                "reference": h["p0_hertz_Pa"],
                "relative_error": h["p0_fe_Pa"] / h["p0_hertz_Pa"] - 1}]
    log.info("hertz: a %+.2f %%, p0 %+.2f %%", 100 * checks[0]["relative_error"],
             100 * checks[1]["relative_error"])
    k = config.refinement_factor
    for reading, F, v, levels_beyond in VERIFICATION_RUNS:
        finest = k ** -levels_beyond
        run_ = CapsuleRun("verification", F, v, chain_for_load(F, chains[reading]), reading,
                          thickness_m=config.thickness_m, indentation_s=config.indentation_s,
                          travel_m=config.travel_m, radius_m=config.radius_m,
                          length_m=config.length_m, mu_static=config.mu_static,
                          mu_dynamic=config.mu_dynamic)
        for check, label, kw in (("mesh_refinement", "h_surface_mm", "mesh_scale"),
                                 ("time_step_refinement", "travel_step_mm", "step_scale")):
            top = finest if kw == "mesh_scale" else 1.0
            scales = (k * k * top, k * top, top)
            values = []
            for sc in scales:
                disc = config.discretisation(**{kw: sc})
                (_, series, steady, wall), = run_capsules([run_], config, kernels, disc,
                                                          progress=False)
                size = disc.h_surface_m if kw == "mesh_scale" else disc.travel_step_m
                values.append((size, steady))
                runs_out.append({"experiment": check, "run": f"{run_.label}_{reading}_"
                                 f"{label}{1e3 * size:g}", "eta_reading": reading,
                                 "settle_time_s": steady["settle_time_s"],
                                 "settled": steady["settled"],
                                 "drift_horizontal_force": steady["drift_F_x"],
                                 "max_penetration_over_depth": steady["max_penetration_ratio"],
                                 "steps": len(series["time_s"]) - 1, "wall_s": wall})
            for q, key, scale in (("depth_mm", "delta_m", 1e3),
                                  ("horizontal_force_N", "F_x_N", 1.0)):
                vals = [scale * s[key] for _, s in values]
                finest = vals[-1]
                for (size, _), val in zip(values, vals):
                    checks.append({"check": check,
                                   "quantity": f"{q}_{reading}_{F:g}N_{label}{1e3 * size:g}",
                                   "fe": val, "reference": finest,
                                   "relative_error": val / finest - 1})
                checks.append({"check": check,
                               "quantity": f"{q}_{reading}_{F:g}N_observed_order",
                               "fe": run_order(vals, k), "reference": float("nan"),
                               "relative_error": float("nan")})
            log.info("%s (%s, %g N): depth %s mm, F_x %s N", check, reading, F,
                     [round(1e3 * s["delta_m"], 5) for _, s in values],
                     [round(s["F_x_N"], 5) for _, s in values])
        if F != 5.0:
            continue
        # domain length: the ends twice as far
        vals = []
        for end_scale in (1.0, 2.0):
            disc = config.discretisation(end_scale=end_scale)
            (_, series, steady, wall), = run_capsules([run_], config, kernels, disc,
                                                      progress=False)
            vals.append(steady)
        for q, key, scale in (("depth_mm", "delta_m", 1e3), ("horizontal_force_N", "F_x_N", 1)):
            checks.append({"check": "domain_length",
                           "quantity": f"{q}_{reading}_{F:g}N_end_distance"
                                       f"{1e3 * config.end_distance_m:g}mm_vs_double",
                           "fe": scale * vals[0][key], "reference": scale * vals[1][key],
                           "relative_error": vals[0][key] / vals[1][key] - 1})
    return checks, runs_out

