"""Stage ``lapcam fe``: the open finite-element study (DESIGN.md 2.7) against the bed and the
paper's closed form (DESIGN.md 2.8).

``lapcam fe --out results/fe [--parameters results/fit/parameters.csv] [--only GROUP ...]
[--interaction results/interaction/summary.csv] [--params params.yaml]``

Run groups (``--only``; default all): ``creep`` (the specimen creep test at every load row),
``linear_speed`` (Fig. 4a: 5 N at 10-100 mm/s), ``normal_force`` (Fig. 4b: 1-5 N at 50 mm/s),
``thickness`` (2 N at 50 mm/s on the study's wall thicknesses), ``verification`` (Hertz, mesh,
time-step and domain-length checks). Fig. 4 runs are made under both readings of eta
(experiments ``linear_speed``/``normal_force`` with the project's reading: the fitted file if
given, else Table I; ``*_tau_s``: Table I with eta read as tau). A group's rows replace that
group's rows in the output files; the other groups' rows are kept.

Outputs in ``--out`` (all through atomic_write):
    summary.csv          the bed's summary columns plus wall_thickness_mm, one row per run
                         (settled values; creep: the specimen's compression at the test's end)
    runs.csv             per run: settle time, settled flag, drift, penetration, wall time
    verification.csv     check, quantity, fe, reference, relative_error
    comparison.csv       per Fig. 4 run and reading: FE, bed and closed-form depth and forces
    calibration.csv      the bed's stiffness factor fitted to the FE, per reading
    closed_form_choices.csv  each alternative reading of Eqs. 2-4 against the decided one
    timeseries.h5        /<experiment>/<run>/time_s and the recorded signals (unit attributes)
    fig4a.png, fig4b.png, thickness.png, creep.png
"""

from __future__ import annotations

import argparse
import base64
import csv
import dataclasses
import html
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lapcam.models.errors import DataError, LapcamError, ParameterError
from lapcam.models.parameters import VoigtChain, chain_for_load, read_fitted_parameters, table1
from lapcam.pipeline.files import atomic_write

log = logging.getLogger(__name__)

GROUPS = ("creep", "linear_speed", "normal_force", "thickness", "verification")
SUMMARY_COLUMNS = ("experiment", "normal_force_N", "speed_m_per_s", "omega_rad_per_s",
                   "depth_mm", "pressure_drag_N", "friction_N", "viscous_N",
                   "horizontal_force_N", "torque_Nm", "theta_F_deg", "theta_B_deg",
                   "wall_thickness_mm")
RUN_COLUMNS = ("experiment", "run", "eta_reading", "settle_time_s", "settled",
               "drift_horizontal_force", "max_penetration_over_depth", "steps", "wall_s")
VERIFICATION_COLUMNS = ("check", "quantity", "fe", "reference", "relative_error")
COMPARISON_COLUMNS = ("experiment", "eta_reading", "normal_force_N", "speed_m_per_s",
                      "fe_depth_mm", "bed_depth_mm", "cf_depth_mm",
                      "fe_horizontal_force_N", "bed_horizontal_force_N",
                      "cf_horizontal_force_N", "cf_plus_friction_horizontal_force_N",
                      "bed_over_fe_horizontal", "cf_over_fe_horizontal",
                      "bed_over_fe_depth", "fe_pressure_drag_N", "bed_pressure_drag_N",
                      "cf_pressure_drag_N", "cf_normal_force_at_fe_geometry_N",
                      "cf_normal_force_at_bed_geometry_N", "cf_horizontal_at_bed_geometry_N",
                      "fe_theta_F_deg", "fe_theta_B_deg", "bed_theta_F_deg", "bed_theta_B_deg",
                      "bed_rig_horizontal_force_N", "bed_rig_depth_mm")
SPEEDS = (0.010, 0.020, 0.050, 0.100)
FORCES = (1.0, 2.0, 3.0, 4.0, 5.0)
EXPERIMENT_GROUP = {"linear_speed": "linear_speed", "linear_speed_tau_s": "linear_speed",
                    "normal_force": "normal_force", "normal_force_tau_s": "normal_force",
                    "creep": "creep", "thickness": "thickness"}
CHECK_GROUP = {"hertz": "verification", "mesh_refinement": "verification",
               "time_step_refinement": "verification", "domain_length": "verification"}


def _check_group(check: str) -> str:
    return "creep" if check.startswith("creep_") else CHECK_GROUP.get(check, "verification")


@dataclass(frozen=True)
class FEConfig:
    """The ``fe:`` section of params.yaml (SI units; see DESIGN.md 2.7 and docs/fe_study.md)."""

    specimen_height_m: float = 0.030
    nu: float = 0.45
    thickness_m: float = 0.030
    thickness_study_m: tuple = (0.018, 0.030, 0.046)
    radius_m: float = 0.0125
    length_m: float = 0.080
    mu_static: float = 0.1
    mu_dynamic: float = 0.075
    indentation_s: float = 1.0
    travel_m: float = 0.040
    h_surface_m: float = 0.00025
    h_max_m: float = 0.004
    mesh_ratio: float = 1.2
    end_distance_m: float = 0.060
    travel_step_m: float = 0.000025
    dt_first_s: float = 0.0005
    dt_growth: float = 1.15
    dt_max_s: float = 0.02
    creep_duration_s: float = 40.0
    settle_tolerance: float = 0.01
    refinement_factor: float = 2.0
    hertz_h_surface_m: float = 0.0001
    fig4a_force_N: float = 5.0
    fig4a_speeds_m_per_s: tuple = SPEEDS
    fig4b_speed_m_per_s: float = 0.050
    fig4b_forces_N: tuple = FORCES
    thickness_force_N: float = 2.0
    thickness_speed_m_per_s: float = 0.050

    def __post_init__(self):
        lists = ("thickness_study_m", "fig4a_speeds_m_per_s", "fig4b_forces_N")
        for key in lists:
            value = getattr(self, key)
            if not isinstance(value, (list, tuple)) or not value:
                raise ParameterError(f"fe.{key} must be a non-empty list, got {value!r}")
            object.__setattr__(self, key, tuple(value))
            for i, x in enumerate(value):
                if isinstance(x, bool) or not isinstance(x, (int, float)) \
                        or not math.isfinite(x) or x <= 0:
                    what = ("a motion run's speed must be > 0 m/s (the capsule moves in +x)"
                            if "speed" in key else "each value must be a finite number > 0")
                    raise ParameterError(f"fe.{key}[{i}]: {what}, got {x!r}")
        positive = [f.name for f in dataclasses.fields(self)
                    if f.name not in lists + ("nu", "mu_static", "mu_dynamic")]
        for key in positive:
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0:
                raise ParameterError(f"fe.{key} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.nu, (int, float)) and 0 <= self.nu < 0.5):
            raise ParameterError(f"fe.nu must be in [0, 0.5), got {self.nu!r}")
        if not 0 <= self.mu_dynamic <= self.mu_static:
            raise ParameterError(f"fe.mu_dynamic must be in [0, mu_static], got "
                                 f"{self.mu_dynamic!r}")
        if self.refinement_factor <= 1:
            raise ParameterError(f"fe.refinement_factor must be > 1, got "
                                 f"{self.refinement_factor!r}")
        self.discretisation()          # its own checks (mesh sizes, steps)

    def discretisation(self, mesh_scale: float = 1.0, step_scale: float = 1.0,
                       end_scale: float = 1.0):
        from lapcam.models.fe.study import Discretisation
        return Discretisation(h_surface_m=self.h_surface_m * mesh_scale,
                              h_max_m=max(self.h_max_m, self.h_surface_m * mesh_scale),
                              mesh_ratio=self.mesh_ratio,
                              end_distance_m=self.end_distance_m * end_scale,
                              travel_step_m=self.travel_step_m * step_scale,
                              dt_first_s=self.dt_first_s * step_scale,
                              dt_growth=self.dt_growth,
                              dt_max_s=self.dt_max_s * step_scale)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="results folder")
    parser.add_argument("--parameters", type=Path, default=None,
                        help="a fit's parameters.csv for the project's reading of eta "
                             "(default: Table I)")
    parser.add_argument("--only", nargs="+", default=None, metavar="GROUP",
                        help=f"run groups, any of {', '.join(GROUPS)} (default: all)")
    parser.add_argument("--interaction", type=Path,
                        default=Path("results/interaction/summary.csv"),
                        help="the bed's interaction summary (figures and report; optional)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="parameter file; its `fe:` section")


# ---- inputs ---------------------------------------------------------------------------------

def load_chains(parameters: Path | None, config: FEConfig) -> dict[str, dict[float, VoigtChain]]:
    """{reading: {load: chain}}; the fitted file replaces Table I for the project's reading."""
    chains = {"kNs_per_m": table1("kNs_per_m"), "tau_s": table1("tau_s")}
    if parameters is not None:
        path = Path(parameters)
        fitted = read_fitted_parameters(path)
        needed = sorted(set(config.fig4b_forces_N) | {config.fig4a_force_N,
                                                        config.thickness_force_N})
        loads = sorted(fitted)
        missing = [F for F in needed if not loads or not loads[0] <= F <= loads[-1]]
        if missing:
            raise DataError(f"no 4-element rows covering the normal force(s) {missing} N: the "
                            f"file has loads {loads}; expected rows spanning "
                            f"{needed[0]}-{needed[-1]} N", file=path)
        chains["kNs_per_m"] = fitted
    return chains


def parse_groups(only) -> tuple[str, ...]:
    if only is None:
        return GROUPS
    bad = [g for g in only if g not in GROUPS]
    if bad:
        import difflib
        hints = {g: difflib.get_close_matches(g, GROUPS, 1) for g in bad}
        raise ParameterError(f"--only: unknown run group(s) {bad}"
                             + "".join(f" ({g!r}: did you mean {h[0]!r}?)"
                                       for g, h in hints.items() if h)
                             + f"; expected some of {list(GROUPS)}")
    return tuple(g for g in GROUPS if g in only)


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


# ---- the bed's numbers ----------------------------------------------------------------------

def bed_steady(chain: VoigtChain, F: float, v: float, config: FEConfig, stiffness=1.0) -> dict:
    """The bed's steady state (independent steady solver) for a normal force and speed, with
    its chain's stiffnesses and viscosities scaled by ``stiffness`` (1: the bed as it is)."""
    from lapcam.models.tissue import TissueParams, friction_coefficient
    from lapcam.models.tissue_steady import delta_for_normal_force
    scaled = VoigtChain(tuple(stiffness * E for E in chain.stiffness_N_per_m),
                        tuple(stiffness * e for e in chain.viscosity_Ns_per_m))
    params = TissueParams(chain=scaled, radius_m=config.radius_m, length_m=config.length_m,
                          mu_static=config.mu_static, mu_dynamic=config.mu_dynamic)
    c = delta_for_normal_force(params, F, v)
    mu = float(friction_coefficient(v, params.mu_static, params.mu_dynamic,
                                    params.friction_smoothing_speed_m_per_s))
    return {"depth_m": c.delta_m, "pressure_drag_N": c.F_p_N, "friction_N": mu * F,
            "horizontal_force_N": c.F_p_N + mu * F, "theta_F_rad": c.theta_F_rad,
            "theta_B_rad": c.theta_B_rad}


# ---- computing ------------------------------------------------------------------------------

def run_capsules(runs, config: FEConfig, kernels, disc=None, progress=True):
    from lapcam.models.fe.material import ContinuumChain
    from lapcam.models.fe.study import simulate_capsule, steady_values
    disc = disc or config.discretisation()
    results = []
    for run_ in runs:
        material = ContinuumChain.from_specimen(run_.chain, config.specimen_height_m, config.nu)
        t0 = time.perf_counter()
        try:
            series = simulate_capsule(run_, material, disc, kernels)
        except LapcamError:
            raise
        except Exception as exc:  # name the run
            raise LapcamError(f"fe {run_.experiment}/{run_.label}: {exc}") from exc
        wall = time.perf_counter() - t0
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


def _order(values, factor):
    """Observed order from three levels refined by ``factor`` (coarse, medium, fine)."""
    a, b, c = values
    if abs(b - c) < 1e-9 * max(abs(c), 1e-30) or (a - b) * (b - c) <= 0:
        return float("nan")
    return math.log(abs(a - b) / abs(b - c)) / math.log(factor)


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
    # 5 N: the Fig. 4 runs' largest contact; 1 N under tau_s: the smallest (0.02 mm deep, a
    # line contact at the front one or two nodes wide at any mesh), refined one level beyond
    # the shipped mesh
    for reading, F, v, finest in (("kNs_per_m", 5.0, 0.050, 1.0), ("tau_s", 5.0, 0.050, 1.0),
                                  ("tau_s", 1.0, 0.050, 1.0 / k)):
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
                               "fe": _order(vals, k), "reference": float("nan"),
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


# ---- comparison, calibration, closed form ---------------------------------------------------

def closed_form_at(row_geometry, chain, config: FEConfig, run_time_s, speed, thickness,
                   choices=None):
    from lapcam.models import paper_contact as pc
    g = pc.Geometry(theta_F_rad=row_geometry["theta_F_rad"],
                    theta_B_rad=row_geometry["theta_B_rad"], delta_m=row_geometry["depth_m"],
                    time_since_load_s=run_time_s, indentation_s=config.indentation_s,
                    speed_m_per_s=speed, wall_thickness_m=thickness)
    kwargs = dict(radius_m=config.radius_m, length_m=config.length_m,
                  specimen_height_m=config.specimen_height_m)
    return g, pc.forces(g, chain, choices or pc.Choices(), **kwargs), kwargs


def comparison_rows(summary: list[dict], config: FEConfig, chains, rig=()):
    """comparison.csv rows and closed_form_choices rows for the Fig. 4 runs in ``summary``.

    The bed's numbers are its steady state for the run's own chain (the steady solver); ``rig``
    (the interaction stage's summary rows, optional) adds the bed's time-domain rig runs, which
    use Table I."""
    from lapcam.models import paper_contact as pc
    rows, choice_rows, bed_cache = [], [], {}

    def rig_value(exp, F, v, key):
        for r in rig:
            if r["experiment"] == exp and abs(float(r["normal_force_N"]) - F) < 1e-9 \
                    and abs(float(r["speed_m_per_s"]) - v) < 1e-12:
                return float(r[key])
        return float("nan")
    for s in summary:
        if s["experiment"] not in ("linear_speed", "linear_speed_tau_s", "normal_force",
                                   "normal_force_tau_s"):
            continue
        reading = "tau_s" if s["experiment"].endswith("_tau_s") else "kNs_per_m"
        F, v = float(s["normal_force_N"]), float(s["speed_m_per_s"])
        chain = chain_for_load(F, chains[reading])
        key = (reading, F, v)
        if key not in bed_cache:
            bed_cache[key] = bed_steady(chain, F, v, config)
        bed = bed_cache[key]
        t_run = config.indentation_s + config.travel_m / v
        fe_geo = {"theta_F_rad": math.radians(float(s["theta_F_deg"])),
                  "theta_B_rad": math.radians(float(s["theta_B_deg"])),
                  "depth_m": 1e-3 * float(s["depth_mm"])}
        g, cf_fe, kw = closed_form_at(fe_geo, chain, config, t_run, v, config.thickness_m)
        _, cf_bed, _ = closed_form_at(bed, chain, config, t_run, v, config.thickness_m)
        fe_fx = float(s["horizontal_force_N"])
        # the closed form's own depth: the indentation at which, with the FE's contact angles,
        # its normal force equals the run's (F_y is affine in delta at fixed angles)
        d1, d2 = fe_geo["depth_m"], 1.5 * fe_geo["depth_m"]
        f1 = closed_form_at(fe_geo, chain, config, t_run, v, config.thickness_m)[1].normal_N
        f2 = closed_form_at(fe_geo | {"depth_m": d2}, chain, config, t_run, v,
                            config.thickness_m)[1].normal_N
        cf_depth = d1 + (F - f1) * (d2 - d1) / (f2 - f1)
        rows.append({
            "experiment": s["experiment"], "eta_reading": reading, "normal_force_N": F,
            "speed_m_per_s": v, "fe_depth_mm": float(s["depth_mm"]),
            "bed_depth_mm": 1e3 * bed["depth_m"], "cf_depth_mm": 1e3 * cf_depth,
            "fe_horizontal_force_N": fe_fx, "bed_horizontal_force_N": bed["horizontal_force_N"],
            "cf_horizontal_force_N": cf_fe.horizontal_N,
            "cf_plus_friction_horizontal_force_N": cf_fe.horizontal_N + config.mu_dynamic * F,
            "bed_over_fe_horizontal": bed["horizontal_force_N"] / fe_fx,
            "cf_over_fe_horizontal": cf_fe.horizontal_N / fe_fx,
            "bed_over_fe_depth": 1e3 * bed["depth_m"] / float(s["depth_mm"]),
            "fe_pressure_drag_N": float(s["pressure_drag_N"]),
            "bed_pressure_drag_N": bed["pressure_drag_N"],
            "cf_pressure_drag_N": cf_fe.F_stress_x_N,
            "cf_normal_force_at_fe_geometry_N": cf_fe.normal_N,
            "cf_normal_force_at_bed_geometry_N": cf_bed.normal_N,
            "cf_horizontal_at_bed_geometry_N": cf_bed.horizontal_N,
            "fe_theta_F_deg": float(s["theta_F_deg"]), "fe_theta_B_deg": float(s["theta_B_deg"]),
            "bed_theta_F_deg": math.degrees(bed["theta_F_rad"]),
            "bed_theta_B_deg": math.degrees(bed["theta_B_rad"]),
            "bed_rig_horizontal_force_N": rig_value(s["experiment"], F, v, "horizontal_force_N"),
            "bed_rig_depth_mm": rig_value(s["experiment"], F, v, "depth_mm")})
        for geo_name, geo in (("fe", fe_geo), ("bed", bed)):
            gg, _, kw = closed_form_at(geo, chain, config, t_run, v, config.thickness_m)
            for eff in pc.choice_effects(gg, chain, **kw):
                choice_rows.append({"experiment": s["experiment"], "normal_force_N": F,
                                    "speed_m_per_s": v, "geometry": geo_name} | eff)
    return rows, choice_rows, bed_cache


class BedCurve:
    """The bed's steady normal force and pressure drag against depth at one speed (steady
    solver on a depth grid), so that a stiffness factor s on every k_i and c_i costs nothing:
    with k and c scaled by s the element deflections are unchanged and the pressure scales by
    s, so ``F_n(delta; s) = s F_n(delta; 1)`` and ``F_p(delta; s) = s F_p(delta; 1)``."""

    def __init__(self, chain: VoigtChain, v: float, config: FEConfig, n: int = 32):
        from lapcam.models.tissue import TissueParams, friction_coefficient
        from lapcam.models.tissue_steady import steady_contact
        params = TissueParams(chain=chain, radius_m=config.radius_m, length_m=config.length_m,
                              mu_static=config.mu_static, mu_dynamic=config.mu_dynamic)
        self.delta = np.geomspace(5e-6, 0.45 * config.radius_m, n)
        cs = [steady_contact(params, d, v) for d in self.delta]
        self.F_n = np.array([c.F_n_N for c in cs])
        self.F_p = np.array([c.F_p_N for c in cs])
        self.mu = float(friction_coefficient(v, params.mu_static, params.mu_dynamic,
                                             params.friction_smoothing_speed_m_per_s))

    def at(self, F: float, s: float = 1.0) -> dict:
        target = math.log(F / s)
        lf = np.log(self.F_n)
        if not lf[0] <= target <= lf[-1]:
            raise ParameterError(f"bed curve: normal force {F} N at stiffness factor {s} is "
                                 f"outside the depth grid")
        depth = math.exp(np.interp(target, lf, np.log(self.delta)))
        F_p = s * math.exp(np.interp(target, lf, np.log(np.maximum(self.F_p, 1e-300))))
        return {"depth_m": depth, "pressure_drag_N": F_p,
                "horizontal_force_N": F_p + self.mu * F}


def calibration_rows(comparison: list[dict], config: FEConfig, chains) -> list[dict]:
    """A stiffness factor s on the bed's k_i and c_i (an effective area A0 / s) fitted to the
    FE per reading: least squares of log(bed/FE) over the Fig. 4 runs, on the horizontal force
    and, separately, on the depth. The bed model itself is not changed."""
    from scipy.optimize import minimize_scalar
    out = []
    for reading in ("kNs_per_m", "tau_s"):
        sel = [c for c in comparison if c["eta_reading"] == reading]
        if not sel:
            continue
        curves = {}
        for c in sel:
            key = (c["normal_force_N"], c["speed_m_per_s"])
            if key not in curves:
                curves[key] = BedCurve(chain_for_load(c["normal_force_N"], chains[reading]),
                                       c["speed_m_per_s"], config)

        def bed_at(log_s, c):
            return curves[(c["normal_force_N"], c["speed_m_per_s"])].at(c["normal_force_N"],
                                                                        math.exp(log_s))

        for target, fe_key, bed_key, scale in (
                ("horizontal_force", "fe_horizontal_force_N", "horizontal_force_N", 1.0),
                ("depth", "fe_depth_mm", "depth_m", 1e3)):
            def cost(log_s):
                return sum(math.log(scale * bed_at(log_s, c)[bed_key] / c[fe_key]) ** 2
                           for c in sel)
            res = minimize_scalar(cost, bounds=(math.log(0.2), math.log(50.0)),
                                  method="bounded", options={"xatol": 1e-4})
            s_fit = math.exp(res.x)
            one = [bed_at(0.0, c) for c in sel]
            fit = [bed_at(res.x, c) for c in sel]
            h_before = [b["horizontal_force_N"] / c["fe_horizontal_force_N"]
                        for b, c in zip(one, sel)]
            h_after = [b["horizontal_force_N"] / c["fe_horizontal_force_N"]
                       for b, c in zip(fit, sel)]
            d_before = [1e3 * b["depth_m"] / c["fe_depth_mm"] for b, c in zip(one, sel)]
            d_after = [1e3 * b["depth_m"] / c["fe_depth_mm"] for b, c in zip(fit, sel)]
            lin = [i for i, c in enumerate(sel) if c["experiment"].startswith("linear")]
            out.append({"eta_reading": reading, "fitted_on": target,
                        "stiffness_factor": s_fit,
                        "effective_area_mm2": 1e6 * 4.0e-4 / s_fit,
                        "horizontal_ratio_min_before": min(h_before),
                        "horizontal_ratio_max_before": max(h_before),
                        "horizontal_ratio_min_after": min(h_after),
                        "horizontal_ratio_max_after": max(h_after),
                        "depth_ratio_min_before": min(d_before),
                        "depth_ratio_max_before": max(d_before),
                        "depth_ratio_min_after": min(d_after),
                        "depth_ratio_max_after": max(d_after),
                        "bed_after_10_to_100_mm_per_s_N": " ".join(
                            f"{fit[i]['horizontal_force_N']:.4f}" for i in lin),
                        "speed_trend_bed_after": _trend([fit[i]["horizontal_force_N"]
                                                         for i in lin]),
                        "speed_trend_fe": _trend([sel[i]["fe_horizontal_force_N"]
                                                  for i in lin])})
    return out


def _trend(values) -> str:
    if len(values) < 2:
        return ""
    d = np.diff(values)
    return "rises" if (d > 0).all() else "falls" if (d < 0).all() else "mixed"


def _describe(values, xs, unit) -> str:
    """'rises', 'falls' or 'rises to its peak at X then falls' (for the report)."""
    t = _trend(values)
    if t != "mixed":
        return t
    k = int(np.argmax(values))
    if 0 < k < len(values) - 1 and (np.diff(values[:k + 1]) > 0).all() \
            and (np.diff(values[k:]) < 0).all():
        return f"rises to a peak at {xs[k]:g} {unit}, then falls"
    return "is not monotonic"


# ---- files ----------------------------------------------------------------------------------

def _fmt(v):
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.9g}"
    return v


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def write_rows(path: Path, rows: list[dict], columns) -> None:
    def write(tmp):
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(columns))
            w.writeheader()
            for row in rows:
                w.writerow({k: _fmt(row.get(k, "")) for k in columns})
    atomic_write(path, write)


def merge(old: list[dict], new: list[dict], group_of, groups) -> list[dict]:
    """Old rows of other groups, then the new ones, in group order (stable within a group)."""
    kept = [r for r in old if group_of(r) not in groups]
    merged = kept + new
    order = {g: i for i, g in enumerate(GROUPS)}
    return sorted(merged, key=lambda r: order.get(group_of(r), len(GROUPS)))


def write_timeseries(path: Path, items, replace_experiments) -> None:
    """Merge: experiments in ``replace_experiments`` are rewritten, others copied over."""
    import h5py

    def write(tmp):
        with h5py.File(tmp, "w", track_order=True) as out:
            if path.exists():
                with h5py.File(path, "r") as old:
                    for name in old:
                        if name not in replace_experiments:
                            old.copy(old[name], out, name=name)
            for experiment, label, series, attrs in items:
                g = out.require_group(experiment).create_group(label, track_order=True)
                for k, v in attrs.items():
                    g.attrs[k] = v
                for k, v in series.items():
                    if k.startswith("_"):
                        continue
                    ds = g.create_dataset(k, data=np.asarray(v), track_times=False)
                    ds.attrs["unit"] = _unit(k)
    atomic_write(path, write)


def _unit(name: str) -> str:
    from lapcam.models.fe.study import RECORDED_UNITS
    return RECORDED_UNITS.get(name, "m" if name.endswith("_m") else "s" if name.endswith("_s")
                              else "1")


def _savefig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt
    try:
        atomic_write(path, lambda tmp: fig.savefig(
            tmp, dpi=110, format="png", metadata={"Software": None}))
    finally:
        plt.close(fig)


def plot_fig4(path: Path, h5path: Path, experiments, comparison, title, label_of) -> None:
    """Horizontal force against time, FE solid; the bed's steady value dashed, same colour."""
    import h5py
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(experiments), figsize=(6.0 * len(experiments), 4.0),
                             squeeze=False)
    with h5py.File(h5path, "r") as h5:
        for ax, exp in zip(axes[0], experiments):
            if exp not in h5:
                ax.set_visible(False)
                continue
            labels = sorted(h5[exp], key=lambda k: (h5[exp][k].attrs["normal_force_N"],
                                                    h5[exp][k].attrs["speed_m_per_s"],
                                                    h5[exp][k].attrs["thickness_m"]))
            for label in labels:
                g = h5[exp][label]
                t, fx = g["time_s"][()], g["F_x_N"][()]
                # the nodal contact edges jump from node to node (about 1 % of F_x): the
                # running mean over 1 mm of travel, as the settle criterion uses, is drawn
                moving = t > g.attrs["indentation_s"]
                steps = max(1, int(round(0.001 / (g.attrs["travel_m"] / max(moving.sum(), 1)))))
                smooth = fx.copy()
                if moving.sum() > steps:
                    kernel = np.ones(steps) / steps
                    m = np.convolve(fx[moving], kernel, mode="valid")
                    smooth = np.concatenate([fx[~moving], m])
                    t = np.concatenate([t[~moving], t[moving][steps - 1:]])
                line, = ax.plot(t, smooth, lw=1.1, label=label_of(g.attrs))
                bed = [c for c in comparison if c["experiment"] == exp
                       and abs(float(c["normal_force_N"]) - g.attrs["normal_force_N"]) < 1e-9
                       and abs(float(c["speed_m_per_s"]) - g.attrs["speed_m_per_s"]) < 1e-12]
                if bed:
                    t = g["time_s"][()]
                    ax.hlines(float(bed[0]["bed_horizontal_force_N"]), g.attrs["indentation_s"],
                              t[-1], colors=line.get_color(), linestyles="--", lw=0.9)
                    rig_fx = float(bed[0].get("bed_rig_horizontal_force_N", "nan") or "nan")
                    if math.isfinite(rig_fx):
                        ax.plot([t[-1]], [rig_fx], "o", mfc="none", color=line.get_color(),
                                ms=5)
            has_bed = any(c["experiment"] == exp for c in comparison)
            ax.set_title(f"{exp}: FE (solid, 1 mm running mean)"
                         + (", bed steady (dashed),\nbed rig run's end (circle)" if has_bed
                            else "\n(the bed has no wall thickness)"), fontsize=8)
            ax.set_xlabel("time [s]")
            ax.set_ylabel("horizontal force [N]")
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _savefig(fig, path)


def plot_creep(path: Path, h5path: Path) -> None:
    import h5py
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    with h5py.File(h5path, "r") as h5:
        if "creep" in h5:
            for label in h5["creep"]:
                g = h5["creep"][label]
                line, = ax.plot(g["time_s"][()], 1e3 * g["displacement_m"][()], lw=1.2,
                                label=f"{g.attrs['normal_force_N']:g} N")
                ax.plot(g["time_s"][()], 1e3 * g["eq1_displacement_m"][()], "k:", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("specimen compression [mm]")
    ax.set_title("Specimen creep test, FE (uniaxial stress; solid) and Eq. (1) (dotted)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    _savefig(fig, path)


# ---- the stage ------------------------------------------------------------------------------

def run(args: argparse.Namespace) -> int:
    from lapcam.pipeline.config import load_section
    logging.getLogger("skfem").setLevel(logging.WARNING)     # one line per assembly otherwise
    from lapcam.models.fe.study import KernelCache
    started = time.perf_counter()
    config = load_section(args.params, "fe", FEConfig)
    groups = parse_groups(args.only)
    if args.parameters is not None and not Path(args.parameters).exists():
        raise DataError("parameter file not found; run `lapcam fit` first or leave out "
                        "--parameters", file=args.parameters)
    chains = load_chains(args.parameters, config)
    runs = capsule_runs(config, chains, groups)      # validates every run before computing
    out = Path(args.out)
    kernels = KernelCache()
    summary_new, checks_new, runs_new, h5_items = [], [], [], []
    if "creep" in groups:
        s, c, series = creep_group(config, chains)
        summary_new += s
        checks_new += c
        h5_items += [(e, lab, ser, attrs) for e, lab, ser, attrs in series]
        runs_new += [{"experiment": e, "run": lab, "eta_reading": attrs["eta_reading"],
                      "steps": len(ser["time_s"]) - 1, "wall_s": attrs["wall_s"]}
                     for e, lab, ser, attrs in series]
        worst = max(abs(r["relative_error"]) for r in c)
        log.info("creep: %d loads x 2 readings, largest deviation from Eq. (1) %.3f %%",
                 len(c) // 4, 100 * worst)
    for run_, series, steady, wall in run_capsules(runs, config, kernels):
        summary_new.append(summary_row(run_, steady))
        runs_new.append(run_row(run_, series, steady, wall))
        h5_items.append((run_.experiment, run_.label, series,
                         {"normal_force_N": run_.normal_force_N,
                          "speed_m_per_s": run_.speed_m_per_s,
                          "indentation_s": run_.indentation_s, "travel_m": run_.travel_m,
                          "thickness_m": run_.thickness_m, "eta_reading": run_.eta_reading,
                          "E_N_per_m": np.array(run_.chain.stiffness_N_per_m),
                          "eta_Ns_per_m": np.array(run_.chain.viscosity_Ns_per_m)}))
    if "verification" in groups:
        c, r = verification_group(config, chains, kernels)
        checks_new += c
        runs_new += r
    # merge with the other groups' rows and write
    summary = merge(read_rows(out / "summary.csv"), summary_new,
                    lambda r: EXPERIMENT_GROUP.get(r["experiment"], "?"), groups)
    runs_rows = merge(read_rows(out / "runs.csv"), runs_new,
                      lambda r: EXPERIMENT_GROUP.get(r["experiment"].replace("_tau_s", ""),
                                                     "verification"), groups)
    checks = merge(read_rows(out / "verification.csv"), checks_new,
                   lambda r: _check_group(r["check"]), groups)
    rig = read_rows(Path(args.interaction)) if args.interaction is not None else []
    if not rig:
        log.warning("no bed rig summary at %s: comparison.csv without the rig columns",
                    args.interaction)
    comparison, choice_rows, _ = comparison_rows(summary, config, chains, rig)
    calibration = calibration_rows(comparison, config, chains) if comparison else []
    write_rows(out / "summary.csv", summary, SUMMARY_COLUMNS)
    write_rows(out / "runs.csv", runs_rows, RUN_COLUMNS)
    write_rows(out / "verification.csv", checks, VERIFICATION_COLUMNS)
    write_rows(out / "comparison.csv", comparison, COMPARISON_COLUMNS)
    if calibration:
        write_rows(out / "calibration.csv", calibration, tuple(calibration[0]))
    if choice_rows:
        write_rows(out / "closed_form_choices.csv", choice_rows, tuple(choice_rows[0]))
    replaced = {e for e, group in EXPERIMENT_GROUP.items() if group in groups}
    if "creep" in groups:
        replaced.add("creep_tau_s")
    write_timeseries(out / "timeseries.h5", h5_items, replaced)
    h5 = out / "timeseries.h5"
    plot_fig4(out / "fig4a.png", h5, ("linear_speed", "linear_speed_tau_s"), comparison,
              "Fig. 4(a) layout: 5 N, 10-100 mm/s; left: eta in kN s/m, right: eta read as tau",
              lambda a: f"v = {1e3 * a['speed_m_per_s']:g} mm/s")
    plot_fig4(out / "fig4b.png", h5, ("normal_force", "normal_force_tau_s"), comparison,
              "Fig. 4(b) layout: 50 mm/s, 1-5 N; left: eta in kN s/m, right: eta read as tau",
              lambda a: f"F_n = {a['normal_force_N']:g} N")
    plot_fig4(out / "thickness.png", h5, ("thickness",), [],
              "Wall thickness: 2 N at 50 mm/s", lambda a: f"H = {1e3 * a['thickness_m']:g} mm")
    plot_creep(out / "creep.png", h5)
    print(f"lapcam fe: groups {', '.join(groups)}: {len(runs)} capsule runs; kernels "
          f"{kernels.build_s:.1f} s; wrote {out / 'summary.csv'}, verification.csv, "
          f"comparison.csv, timeseries.h5 and figures in {time.perf_counter() - started:.1f} s")
    return 0


# ---- report ---------------------------------------------------------------------------------

def _table(rows, columns, digits=4) -> str:
    def cell(v):
        try:
            f = float(v)
            return f"{f:.{digits}g}" if math.isfinite(f) else "-"
        except (TypeError, ValueError):
            return html.escape(str(v))
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{cell(r.get(c, ''))}</td>" for c in columns)
                   + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _img(path: Path) -> str:
    if not path.exists():
        return ""
    data = base64.b64encode(path.read_bytes()).decode()
    return (f'<figure><img alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(path.name)}</figcaption></figure>")


def report_section(folder) -> str:
    """The tuning report's FE section: the answer, the verification, the comparison."""
    folder = Path(folder)
    comp = read_rows(folder / "comparison.csv")
    checks = read_rows(folder / "verification.csv")
    cal = read_rows(folder / "calibration.csv")
    if not comp and not checks:
        return ('<h2 id="fe">Finite-element study</h2><p>No results in '
                f"{html.escape(str(folder))} (run <code>lapcam fe</code>).</p>")
    parts = ['<h2 id="fe">Finite-element study (continuum reference, Section IV)</h2>']
    answers = []
    for reading, exp_s, exp_f in (("kNs_per_m", "linear_speed", "normal_force"),
                                  ("tau_s", "linear_speed_tau_s", "normal_force_tau_s")):
        lin = sorted((r for r in comp if r["experiment"] == exp_s),
                     key=lambda r: float(r["speed_m_per_s"]))
        nf = sorted((r for r in comp if r["experiment"] == exp_f),
                    key=lambda r: float(r["normal_force_N"]))
        if lin:
            fe = [float(r["fe_horizontal_force_N"]) for r in lin]
            bed = [float(r["bed_horizontal_force_N"]) for r in lin]
            v = [1e3 * float(r["speed_m_per_s"]) for r in lin]
            answers.append(
                f"<li>eta read as <b>{html.escape(reading)}</b>: from {v[0]:g} to {v[-1]:g} mm/s "
                f"the FE horizontal force {_describe(fe, v, 'mm/s')} ("
                + ", ".join(f"{x:.3f}" for x in fe) + " N; the bed "
                + _describe(bed, v, "mm/s") + ": " + ", ".join(f"{x:.3f}" for x in bed)
                + " N). The paper says it falls: "
                + ("reproduced." if _trend(fe) == "falls" else "not reproduced"
                   + (" over the whole range." if _trend(fe) != "mixed" else
                      "; it falls only above the peak.")))
        if nf:
            fe = [float(r["fe_horizontal_force_N"]) for r in nf]
            answers.append(
                f" With the normal force it {_describe(fe, [], 'N')} ("
                + ", ".join(f"{x:.3f}" for x in fe) + " N from "
                + f"{float(nf[0]['normal_force_N']):g} to {float(nf[-1]['normal_force_N']):g} N; "
                  "the paper: rises).</li>")
    parts.append("<p>Does the FE reproduce the paper's statements?</p><ul>" + "".join(answers)
                 + "</ul>")
    if comp:
        ratios = [float(r["bed_over_fe_horizontal"]) for r in comp]
        dr = [float(r["bed_over_fe_depth"]) for r in comp]
        parts.append(f"<p>The bed departs from the FE by a factor {min(ratios):.2f}-"
                     f"{max(ratios):.2f} on the horizontal force and {min(dr):.2f}-{max(dr):.2f} "
                     f"on the depth over the Fig. 4 runs (bed/FE).</p>")
        parts.append(_table(comp, ("experiment", "normal_force_N", "speed_m_per_s",
                                   "fe_depth_mm", "bed_depth_mm", "fe_horizontal_force_N",
                                   "bed_horizontal_force_N", "cf_horizontal_force_N",
                                   "bed_over_fe_horizontal", "cf_over_fe_horizontal")))
    if cal:
        parts.append("<h3>A calibrated bed (not adopted: the lead decides)</h3>"
                     + _table(cal, ("eta_reading", "fitted_on", "stiffness_factor",
                                    "effective_area_mm2", "horizontal_ratio_min_after",
                                    "horizontal_ratio_max_after", "depth_ratio_min_after",
                                    "depth_ratio_max_after", "speed_trend_bed_after",
                                    "speed_trend_fe")))
    if checks:
        parts.append("<h3>Verification</h3>" + _table(checks, VERIFICATION_COLUMNS))
    parts.append('<div class="grid2">' + "".join(_img(folder / f) for f in (
        "fig4a.png", "fig4b.png", "thickness.png", "creep.png")) + "</div>")
    return "".join(parts)
