"""Stage ``lapcam estimate``: tissue estimation at insertion and controller retuning (issue 6).

The paper's Section VI.A: after anchoring, hold the stator and let the capsule sink into the
wall -- an in-vivo creep test. Read the indentation from the contact length of two ribbon
potentiometers, the force from the FlexiForce sensors, fit the tissue model, retune.

Measurement window (the truth)
------------------------------
The true plant (``models.plant``, the patient's chain and wall) starts with the capsule just
touching the undeformed wall, at rest, and the stator held at a gap D chosen from the wall
seen by the Hall sensor at first touch (the gap that gives ``anchoring_force_N`` on the
template tissue). It is integrated natively (CVODES) for ``window_s``. The plant's two pan
slices are merged into one for this: with the stator coaxial (x = psi = v = omega = 0) both
slices carry identical states, so the vertical motion is the same (checked in the tests).
Sensors: contact force through ``controller.ForceSensor`` (DESIGN.md 2.5: noise, gain error,
play-operator hysteresis, 100 Hz), stator-rotor distance through ``controller.HallSensor``
(0.5 mm, 7 ms), and ``n_potentiometers`` ribbon potentiometers each reading the contact arc
``r (theta_F + theta_B)`` with noise sigma; their mean is used.

Estimation model (exact for a rigid cylinder on the Winkler bed while the indentation grows)
------------------------------------------------------------------------------------------
Every point of the bed that the capsule touches at time tau is pushed down by the same
increment d delta from then on, so with the bed's relaxation modulus G the normal force is
``F(t) = L int G(t - tau) 2 a(tau) d delta(tau) = L (G * dA_seg)(t)``: the area of the
circular segment under the wall surface, ``A_seg(delta)``, creeps exactly like a specimen.
With ``A0`` the specimen area (DESIGN.md 1) the *specimen-equivalent displacement*
``d_eq = L A_seg / A0`` obeys Eq. (1)'s chain under the measured force::

    d d_i/dt = (F(t) - E_i d_i) / eta_i,     d_eq = sum_i d_i,     d_i(0) = 0.

(In the static limit this is the closed form ``F = L A_seg / sum(1/k_i)`` of tissue_steady.)
Contact length and indentation from the geometry (theta_F = theta_B = phi at rest):
``arc = 2 r phi``, ``delta = r (1 - cos phi)``, ``A_seg = r^2 (phi - sin(2 phi) / 2)``. The
model predicts the arc: A_seg -> phi by six Newton steps from ``(3 A / 2 r^2)^(1/3)``.

The force is held over each sample interval at the *next* sample (the contact force jumps to
nearly its final value within milliseconds of touch; holding the previous sample would miss
the first interval's load), and the chain is stepped exactly over each interval
(``d_i <- d_i e^{-dt/tau_i} + F/E_i (1 - e^{-dt/tau_i})``, the exact flow of the linear ODE),
so the sensitivities through this integrator are exact (CasADi algorithmic differentiation).
Parameters: what a few-second window identifies, the log stiffness scale and log time scale
of the template row (``E_i = s_E E_i^0``, ``tau_i = s_t tau_i^0``). Gauss-Newton with
Levenberg damping on the arc residuals; covariance ``s^2 (J^T J)^-1`` with ``s^2 = RSS / (n-2)``
gives the 95 % intervals. The CasADi functions are built once per window layout and reused.

Force calibration: the FlexiForce reading on a monotone loading lags by half its hysteresis
(up to 0.2 N at 2 N) and carries a gain error (up to 3 %). With ``force_calibration: hall``
the reading is shifted by the mean difference to the Hall-sensor force ``F_my(h) - m g``
(the safety layer's fallback estimate, exact at rest) over the quasi-static part of the window
(t >= ``calibration_start_s``). ``none`` uses the raw reading. The wall thickness follows from
the same readings: ``H = h - D - e_s - e_r + delta``.

Retuning (``pipeline.controller_design``, its public functions): the operating point of the
estimated plant at the estimated wall and the set point, the loop, the gain search, and
controller.json's schema. Where no gap in the arm's range gives the set point with
``D_margin_m`` to spare (a thick wall: the stator would have to sit below the skin), the
retune lowers the set point to the force at ``D_min + D_margin_m`` (rounded down to
``set_point_step_N``), never below ``F_min + settling tolerance``: a set point the arm can hold,
still inside [F_min, F_max]. Both controllers are judged on the *true* patient plant with the
design stage's rules (margins, linear settling after the wall step, no overshoot above F_max,
the operating point reachable).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from lapcam.models.base import simulate
from lapcam.models.parameters import SPECIMEN_AREA_M2, VoigtChain, chain_for_load, table1
from lapcam.models.plant import PlantParams, build_plant, default_plant_tissue
from lapcam.models.tissue import TissueParams, build_tissue
from lapcam.models.magnet import build_magnet
from lapcam.models.tissue_steady import delta_for_normal_force
from lapcam.pipeline.config import load_section
from lapcam.models.errors import DataError, FitError, LapcamError, ParameterError
from lapcam.pipeline.files import atomic_write
from lapcam.pipeline.patients import CohortConfig, Patient, load_patient, load_patients, \
    sample_cohort, save_patient

log = logging.getLogger(__name__)

FORCE_CALIBRATIONS = ("hall", "none")


@dataclass(frozen=True)
class EstimationConfig:
    """The ``estimation:`` section of params.yaml (SI units; module docstring).

    Window: length [s], sample time of force sensor and potentiometers [s], number of
    potentiometers, the force the hold gap aims at on the template tissue [N], the number of
    Hall readings averaged at first touch to see the wall, CVODES tolerances of the truth.
    Estimator: template Table I row [N], force calibration ("hall" or "none") and the time it
    starts [s], samples before ``fit_start_s`` are left out (contact still forming), Gauss-Newton
    iterations, tolerance on the step, initial Levenberg damping, bounds on |log scale|, the
    interval's z (1.96: 95 %). Truth checks: normal force [N] and sliding speed [m/s]. Retune:
    gain grid size, the range of D kept in reserve [m], the set-point rounding [N].
    """

    window_s: float = 3.0
    sample_time_s: float = 0.01
    n_potentiometers: int = 2
    anchoring_force_N: float = 2.0
    n_hall_at_touch: int = 10
    hall_sample_time_s: float = 0.007
    truth_rtol: float = 1e-6
    truth_atol: float = 1e-8
    template_load_N: float = 2.0
    force_calibration: str = "hall"
    calibration_start_s: float = 1.0
    fit_start_s: float = 0.02
    gn_max_iterations: int = 40
    gn_step_tolerance: float = 1e-9
    gn_initial_damping: float = 1e-3
    max_abs_log_scale: float = 3.0
    ci_z: float = 1.959963984540054
    check_force_N: float = 2.0
    check_speed_m_per_s: float = 0.020
    retune_n_grid: int = 20
    D_margin_m: float = 0.002
    set_point_step_N: float = 0.05
    cohort: dict = field(default_factory=dict)
    cohort_size: int = 20           # `--cohort` without a number: this many patients ...
    cohort_seed: int = 0            # ... sampled with this seed (unless --seed)
    workers: int = 2                # processes estimating patients in parallel (1: in-process)

    def __post_init__(self):
        for name, value in asdict(self).items():
            if name in ("force_calibration", "cohort"):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ParameterError(f"estimation.{name} must be a finite number, got {value!r}")
        for name in ("window_s", "sample_time_s", "hall_sample_time_s", "anchoring_force_N",
                 "truth_rtol",
                     "truth_atol", "template_load_N", "gn_step_tolerance", "max_abs_log_scale",
                     "ci_z", "check_force_N", "check_speed_m_per_s", "set_point_step_N"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"estimation.{name} must be > 0, got {getattr(self, name)}")
        for name, least in (("n_potentiometers", 1), ("n_hall_at_touch", 1),
                            ("gn_max_iterations", 1), ("retune_n_grid", 2), ("cohort_size", 1),
                            ("cohort_seed", 0), ("workers", 1)):
            v = getattr(self, name)
            if not (float(v).is_integer() and v >= least):
                raise ParameterError(f"estimation.{name} must be an integer >= {least}, got {v}")
        if self.force_calibration not in FORCE_CALIBRATIONS:
            raise ParameterError(f"estimation.force_calibration must be one of "
                                 f"{FORCE_CALIBRATIONS}, got {self.force_calibration!r}")
        if not 0 <= self.fit_start_s < self.calibration_start_s < self.window_s:
            raise ParameterError(f"estimation: need 0 <= fit_start_s < calibration_start_s < "
                                 f"window_s, got {self.fit_start_s}, {self.calibration_start_s}, "
                                 f"{self.window_s}")
        if self.window_s / self.sample_time_s < 20:
            raise ParameterError(f"estimation: the window ({self.window_s} s) must hold at least "
                                 f"20 samples of {self.sample_time_s} s")
        if self.D_margin_m < 0 or self.gn_initial_damping < 0:
            raise ParameterError("estimation.D_margin_m and gn_initial_damping must be >= 0")
        if not isinstance(self.cohort, dict):
            raise ParameterError(f"estimation.cohort must be a mapping of CohortConfig fields, "
                                 f"got {self.cohort!r}")
        try:
            CohortConfig(**self.cohort)
        except TypeError as exc:
            raise ParameterError(f"estimation.cohort: {exc}") from None

    @property
    def n_samples(self) -> int:
        return int(round(self.window_s / self.sample_time_s)) + 1

    def cohort_config(self) -> CohortConfig:
        return CohortConfig(**self.cohort)


# --------------------------------------------------------------------------------------------
# Plants (built once; a chain is swapped in through the parameter start values)
# --------------------------------------------------------------------------------------------

_PLANTS: dict = {}


def _base_case(n_slices: int):
    """The controller-design PlantCase on the plant's default mesh with ``n_slices`` slices
    (built once per process)."""
    from lapcam.pipeline.controller_design import PlantCase
    if n_slices not in _PLANTS:
        params = PlantParams(tissue=replace(default_plant_tissue(), n_slices=n_slices))
        _PLANTS[n_slices] = PlantCase(params, build_plant(params), build_tissue(params.tissue),
                                      build_magnet(params.magnet))
    return _PLANTS[n_slices]


def plant_case(chain: VoigtChain, n_slices: int = 2):
    """A PlantCase with ``chain`` as the tissue: the same composed model (no rebuild), its
    tissue parameters' start values (hence ``p0()``) and ``params.tissue.chain`` replaced."""
    base = _base_case(n_slices)
    values = {f"tissue.E{i}": E for i, E in enumerate(chain.stiffness_N_per_m, start=1)}
    values.update({f"tissue.eta{i}": eta for i, eta in enumerate(chain.viscosity_Ns_per_m, 1)})
    if chain.n_elements != base.params.tissue.chain.n_elements:
        raise ParameterError(f"plant_case: the plant has {base.params.tissue.chain.n_elements} "
                             f"Voigt elements, the chain {chain.n_elements}")

    def swap(model):
        return replace(model, parameters=tuple(replace(v, start=float(values[v.name]))
                                               if v.name in values else v
                                               for v in model.parameters))
    params = replace(base.params, tissue=replace(base.params.tissue, chain=chain))
    return type(base)(params, swap(base.plant), swap(base.tissue), base.magnet)


# --------------------------------------------------------------------------------------------
# Geometry of the contact (rigid cylinder, theta_F = theta_B = phi)
# --------------------------------------------------------------------------------------------

def indentation_from_arc_m(arc_m, radius_m: float):
    """delta = r (1 - cos(arc / 2r)) [m]."""
    return radius_m * (1.0 - np.cos(np.asarray(arc_m, dtype=float) / (2.0 * radius_m)))


def segment_area_from_arc_m2(arc_m, radius_m: float):
    """A_seg = r^2 (phi - sin(2 phi)/2), phi = arc / 2r [m^2]."""
    phi = np.asarray(arc_m, dtype=float) / (2.0 * radius_m)
    return radius_m ** 2 * (phi - 0.5 * np.sin(2.0 * phi))


def _phi_of_area(A, r):
    """phi with r^2 (phi - sin(2 phi)/2) = A: six Newton steps from the small-angle cube root
    (works on floats and CasADi symbols; A >= 0)."""
    cbrt = (1.5 * A / r ** 2 + 1e-30) ** (1.0 / 3.0)
    phi = cbrt
    for _ in range(6):
        g = phi - 0.5 * ca.sin(2 * phi) - A / r ** 2
        phi = phi - g / (1.0 - ca.cos(2 * phi) + 1e-30)
    return phi


# --------------------------------------------------------------------------------------------
# The measurement window (truth)
# --------------------------------------------------------------------------------------------

@dataclass
class Window:
    """Sensor readings of one insertion test (SI): force and potentiometer samples at
    ``time_s``, Hall samples at ``hall_time_s``, the held gap, and the truth behind them."""

    time_s: np.ndarray
    force_N: np.ndarray
    arc_m: np.ndarray
    hall_time_s: np.ndarray
    hall_h_m: np.ndarray
    D_m: float
    true_force_N: np.ndarray
    true_arc_m: np.ndarray
    true_delta_m: np.ndarray
    simulate_s: float


def hold_gap_m(patient: Patient, config: EstimationConfig, rng, D_range_m=None) -> float:
    """The gap D the arm holds during the window: the wall seen by the Hall sensor at first
    touch (mean of ``n_hall_at_touch`` readings, delta = 0) and the template tissue's static
    indentation at ``anchoring_force_N`` give D for that force; clipped to the arm's range
    ``D_range_m`` (default: the design stage's defaults)."""
    from lapcam.pipeline.controller import MagnetModel
    if D_range_m is None:
        from lapcam.pipeline.controller_design import DesignConfig
        D_range_m = (DesignConfig().D_min_m, DesignConfig().D_max_m)
    case = _base_case(1)
    mp, cp = case.params.magnet, case.params.capsule
    h_touch = patient.wall_thickness_m + mp.e_s_m + mp.e_r_m
    seen = h_touch + patient.hall_noise_m * rng.standard_normal(config.n_hall_at_touch).mean()
    wall_seen = seen - mp.e_s_m - mp.e_r_m
    template = TissueParams(chain=estimator_template(config))
    delta = delta_for_normal_force(template, config.anchoring_force_N, 0.0).delta_m
    h = MagnetModel(mp).distance_for_pull_m(config.anchoring_force_N + cp.mass_kg * cp.g_m_per_s2)
    D = h - wall_seen - mp.e_s_m - mp.e_r_m + delta
    return float(min(max(D, D_range_m[0]), D_range_m[1]))


def measure_window(patient: Patient, config: EstimationConfig, D_range_m=None) -> Window:
    """Simulate the insertion test on the patient's true plant and read the sensors
    (``D_range_m``: the arm's range of D [m], see :func:`hold_gap_m`)."""
    from lapcam.pipeline.controller import ForceSensor, HallSensor
    rng = np.random.default_rng(patient.seed)
    case = plant_case(patient.chain(), n_slices=1)
    pl = case.plant
    D = hold_gap_m(patient, config, rng, D_range_m)
    u = case.inputs(D, patient.wall_thickness_m)
    dt, T = config.sample_time_s, config.window_s
    t_force = np.arange(config.n_samples) * dt
    hall_dt = config.hall_sample_time_s
    t_hall = np.arange(int(math.floor(T / hall_dt + 1e-9)) + 1) * hall_dt
    grid = np.unique(np.round(np.concatenate([t_force, t_hall]), 12))
    started = time.perf_counter()
    out = simulate(pl, grid, lambda _t: u, x0=np.zeros(pl.x.numel()), rtol=config.truth_rtol,
                   atol=config.truth_atol)
    sim_s = time.perf_counter() - started
    idx = {round(t, 12): i for i, t in enumerate(grid)}
    fi = np.array([idx[round(t, 12)] for t in t_force])
    hi = np.array([idx[round(t, 12)] for t in t_hall])
    F_true, arc_true = out["plant.F_c"][fi], out["plant.contact_length"][fi]
    sensor = ForceSensor(sample_time_s=dt, noise_sigma_N=patient.force_noise_N,
                         gain_error=patient.force_gain_error,
                         hysteresis_N=patient.force_hysteresis_N, seed=patient.seed + 1)
    F_meas = np.array([sensor.step(t, {"plant.F_c": F})["force_sensor.F_c"]
                       for t, F in zip(t_force, F_true)])
    hall = HallSensor(sample_time_s=hall_dt, noise_sigma_m=patient.hall_noise_m,
                      seed=patient.seed + 2)
    h_meas = np.array([hall.step(t, {"plant.h": h})["hall.h"]
                       for t, h in zip(t_hall, out["plant.h"][hi])])
    noise = patient.contact_length_noise_m * rng.standard_normal(
        (config.n_potentiometers, len(t_force)))
    arc_meas = np.mean(arc_true[None, :] + noise, axis=0)
    return Window(t_force, F_meas, arc_meas, t_hall, h_meas, D, F_true, arc_true,
                  out["plant.delta"][fi], sim_s)


# --------------------------------------------------------------------------------------------
# The estimator
# --------------------------------------------------------------------------------------------

def estimator_template(config: EstimationConfig) -> VoigtChain:
    chains = table1()
    if config.template_load_N in chains:
        return chains[config.template_load_N]
    return chain_for_load(config.template_load_N, chains)


def scaled_chain(template: VoigtChain, stiffness_scale: float, time_scale: float) -> VoigtChain:
    """``E_i = s_E E_i^0``, ``tau_i = s_t tau_i^0``."""
    return VoigtChain.from_tau([E * stiffness_scale for E in template.stiffness_N_per_m],
                               [tau * time_scale for tau in template.retardation_time_s])


class CreepWindowModel:
    """The arc predicted from the force samples (module docstring), as CasADi functions built
    once for a window layout: ``arc(theta, F)`` and ``residual_jacobian(theta, F, arc, w)``."""

    def __init__(self, template: VoigtChain, n_samples: int, dt_s: float, radius_m: float,
                 length_m: float):
        self.template, self.n, self.dt = template, int(n_samples), float(dt_s)
        self.radius_m, self.length_m = radius_m, length_m
        theta = ca.SX.sym("theta", 2)
        F = ca.SX.sym("F")
        d = ca.SX.sym("d", template.n_elements)
        E0 = ca.DM(template.stiffness_N_per_m)
        tau0 = ca.DM(template.retardation_time_s)
        E = E0 * ca.exp(theta[0])
        tau = tau0 * ca.exp(theta[1])
        decay = ca.exp(-self.dt / tau)
        d_next = d * decay + F / E * (1 - decay)          # exact flow over one interval
        step = ca.Function("creep_step", [d, F, theta], [d_next])
        Fs = ca.MX.sym("F", 1, self.n - 1)                # force held over interval k: F_{k+1}
        th = ca.MX.sym("theta", 2)
        states = step.mapaccum("creep_window", self.n - 1)(ca.DM.zeros(template.n_elements),
                                                            Fs, ca.repmat(th, 1, self.n - 1))
        d_eq = ca.horzcat(ca.MX(1, 1), ca.sum1(states))   # d_eq at samples 0..n-1 [m]
        A = d_eq * SPECIMEN_AREA_M2 / length_m
        arc = 2 * radius_m * _phi_of_area(ca.fmax(A, 0), radius_m)
        self.arc = ca.Function("arc", [th, Fs], [arc.T, d_eq.T])
        meas = ca.MX.sym("arc", self.n)
        weight = ca.MX.sym("w", self.n)                   # 1 where a sample is fitted, else 0
        res = weight * (meas - arc.T)
        self.residual_jacobian = ca.Function("rj", [th, Fs, meas, weight],
                                             [res, ca.jacobian(res, th)])

    def fit(self, force_N, arc_m, weight, theta0, config: EstimationConfig) -> dict:
        """Gauss-Newton with Levenberg damping on theta = (ln s_E, ln s_t)."""
        F = np.asarray(force_N, dtype=float)[1:].reshape(1, -1)
        theta = np.asarray(theta0, dtype=float).copy()
        lam = config.gn_initial_damping
        r, J = (np.array(v, dtype=float) for v in self.residual_jacobian(theta, F, arc_m, weight))
        cost = float(r.ravel() @ r.ravel())
        iterations = 0
        for iterations in range(1, int(config.gn_max_iterations) + 1):
            JtJ, g = J.T @ J, J.T @ r.ravel()
            accepted = False
            for _ in range(30):
                step = -np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-300), g)
                trial = np.clip(theta + step, -config.max_abs_log_scale, config.max_abs_log_scale)
                r2, J2 = (np.array(v, dtype=float) for v in
                          self.residual_jacobian(trial, F, arc_m, weight))
                cost2 = float(r2.ravel() @ r2.ravel())
                if np.isfinite(cost2) and cost2 <= cost:
                    theta, r, J, cost, accepted = trial, r2, J2, cost2, True
                    lam = max(lam / 10.0, 1e-12)
                    break
                lam *= 10.0
            if not accepted or np.max(np.abs(step)) < config.gn_step_tolerance:
                break
        n_fit = int(np.count_nonzero(weight))
        if n_fit <= 2:
            raise FitError(f"insertion window: only {n_fit} samples to fit two parameters")
        s2 = cost / (n_fit - 2)
        JtJ = J.T @ J
        if not np.all(np.isfinite(JtJ)) or np.linalg.cond(JtJ) > 1e14:
            raise FitError("insertion window: the stiffness and time scales are not identifiable "
                           "from this window (singular Gauss-Newton matrix)")
        cov = s2 * np.linalg.inv(JtJ)
        return {"theta": theta, "cov": cov, "rms_m": math.sqrt(cost / n_fit),
                "iterations": iterations, "n_fit": n_fit}


_MODELS: dict = {}


def window_model(config: EstimationConfig) -> CreepWindowModel:
    """The estimator's CasADi functions for this window layout (built once per process)."""
    tp = default_plant_tissue()
    key = (config.n_samples, config.sample_time_s, config.template_load_N, tp.radius_m,
           tp.length_m)
    if key not in _MODELS:
        _MODELS[key] = CreepWindowModel(estimator_template(config), config.n_samples,
                                        config.sample_time_s, tp.radius_m, tp.length_m)
    return _MODELS[key]


@dataclass
class EstimationResult:
    """What the insertion test gives (SI units; scales relative to the estimator's template).

    ``chain`` the estimated tissue, ``wall_thickness_m`` the estimated wall (used by the
    retune), ``stiffness_scale``/``time_scale`` with 95 % intervals and the standard deviations
    of their logarithms and correlation, ``controller`` the retuned controller.json-style dict,
    ``window_s`` the window used, ``compute_s`` the estimation's compute time (fit, calibration
    and wall; not the truth's simulation, not the retune: ``retune_s``).
    """

    patient: str
    chain: VoigtChain
    stiffness_scale: float
    time_scale: float
    stiffness_scale_ci: tuple[float, float]
    time_scale_ci: tuple[float, float]
    log_scale_std: tuple[float, float]
    log_scale_correlation: float
    wall_thickness_m: float
    force_offset_N: float
    residual_rms_m: float
    iterations: int
    window_s: float
    compute_s: float
    controller: dict | None = None
    set_point_N: float | None = None
    set_point_feasible: bool = True
    retune_note: str = ""
    retune_s: float = math.nan
    D_hold_m: float = math.nan
    window: Window | None = field(default=None, repr=False)
    fitted_arc_m: np.ndarray | None = field(default=None, repr=False)
    fitted_delta_m: np.ndarray | None = field(default=None, repr=False)


def estimate_from_window(window: Window, config: EstimationConfig, name: str = "") -> \
        EstimationResult:
    """Fit the creep model to one window's readings (no truth used) and estimate the wall."""
    from lapcam.pipeline.controller import MagnetModel
    started = time.perf_counter()
    model = window_model(config)
    if len(window.time_s) != model.n:
        raise ParameterError(f"window has {len(window.time_s)} samples, the estimator expects "
                             f"{model.n}")
    case = _base_case(1)
    mp, cp = case.params.magnet, case.params.capsule
    weight_N = cp.mass_kg * cp.g_m_per_s2
    magnet = MagnetModel(mp)
    late_h = window.hall_time_s >= config.calibration_start_s
    late_F = window.time_s >= config.calibration_start_s
    offset = 0.0
    if config.force_calibration == "hall":
        hall_force = np.array([magnet.pull_N(h) for h in window.hall_h_m[late_h]]) - weight_N
        offset = float(np.mean(hall_force) - np.mean(window.force_N[late_F]))
    force = window.force_N + offset
    weight = (window.time_s >= config.fit_start_s).astype(float)
    fit = model.fit(force, window.arc_m, weight, np.zeros(2), config)
    theta, cov = fit["theta"], fit["cov"]
    std = np.sqrt(np.diag(cov))
    z = config.ci_z
    arc_fit, d_eq = (np.array(v, dtype=float).ravel()
                     for v in model.arc(theta, force[1:].reshape(1, -1)))
    r = model.radius_m
    delta_meas = indentation_from_arc_m(window.arc_m, r)
    wall = float(np.mean(window.hall_h_m[late_h]) - window.D_m - mp.e_s_m - mp.e_r_m
                 + np.mean(delta_meas[late_F]))
    s_E, s_t = float(np.exp(theta[0])), float(np.exp(theta[1]))
    compute_s = time.perf_counter() - started
    return EstimationResult(
        patient=name, chain=scaled_chain(model.template, s_E, s_t), stiffness_scale=s_E,
        time_scale=s_t,
        stiffness_scale_ci=(float(np.exp(theta[0] - z * std[0])), float(np.exp(theta[0] + z * std[0]))),
        time_scale_ci=(float(np.exp(theta[1] - z * std[1])), float(np.exp(theta[1] + z * std[1]))),
        log_scale_std=(float(std[0]), float(std[1])),
        log_scale_correlation=float(cov[0, 1] / (std[0] * std[1])),
        wall_thickness_m=wall, force_offset_N=offset, residual_rms_m=fit["rms_m"],
        iterations=fit["iterations"], window_s=float(window.time_s[-1]), compute_s=compute_s,
        D_hold_m=window.D_m, window=window, fitted_arc_m=arc_fit,
        fitted_delta_m=indentation_from_arc_m(arc_fit, r))


# --------------------------------------------------------------------------------------------
# Operating points, retune, judging on the truth
# --------------------------------------------------------------------------------------------

def operating_point(name: str, chain: VoigtChain, wall_m: float, F_target_N: float,
                    design_config, load_row_N: float = 2.0):
    """``controller_design.find_operating_point`` on the one-slice plant (fast; the same
    vertical physics), then the linearisation of the design's two-slice plant at the same rest
    state (both slices' states are the one slice's)."""
    from lapcam.pipeline.controller_design import OperatingPoint, find_operating_point, linearise
    c1, c2 = plant_case(chain, 1), plant_case(chain, 2)
    op1 = find_operating_point(name, c1, load_row_N, wall_m, F_target_N, design_config.D_min_m,
                               design_config.D_max_m)
    nc = c1.plant.x.numel() - c1.tissue.x.numel()      # the capsule's states come first
    x1 = op1.lin.x
    x2 = np.concatenate([x1[:nc], x1[nc:], x1[nc:]])
    u2 = c2.inputs(op1.D_m, wall_m)
    xdot = np.array(c2.plant.function()(x2, u2, c2.plant.p0())[0]).ravel()
    if x2.size != c2.plant.x.numel() or np.max(np.abs(xdot)) > 1e-6:
        raise FitError(f"operating point {name}: the one-slice rest state is not a rest state "
                       f"of the two-slice plant (max |dx/dt| {np.max(np.abs(xdot)):.2e})")
    # the base plant object with the chain's parameter vector: its Jacobian function is cached
    lin = linearise(_base_case(2).plant, x2, u2, p=c2.plant.p0())
    return OperatingPoint(name, load_row_N, wall_m, op1.D_m, F_target_N, op1.F_c_N, op1.h_m,
                          op1.delta_m, op1.reachable, lin, c2)


def judge(gains, loop, design_config) -> dict:
    """``controller_design.evaluate`` plus the design stage's rules (unreachable operating
    point: settling not met; operating force at or above F_max: overshoot not met)."""
    from lapcam.pipeline.controller_design import evaluate
    r = evaluate(gains, loop, design_config)
    if not loop.op.reachable:
        r["settling_met"] = False
        r["note"] = "set point unreachable with D in the arm's range"
    if loop.op.F_c_N >= design_config.F_max_N:
        r["overshoot_met"] = False
        r["note"] = "operating force at or above F_max"
    r["all_met"] = bool(r["margins_met"] and r["settling_met"] and r["overshoot_met"])
    r["op"] = loop.op.summary()
    return r


def _feasible_set_point(chain, wall_m, design_config, config) -> tuple[float, bool]:
    """The set point the retune uses: the design's, unless the arm cannot hold it with
    ``D_margin_m`` of its range to spare (module docstring)."""
    c1 = plant_case(chain, 1)
    F = design_config.set_point_N
    lo, hi = design_config.D_min_m + config.D_margin_m, design_config.D_max_m - config.D_margin_m
    F_at_lo, F_at_hi = c1.rest_force_N(lo, wall_m), c1.rest_force_N(hi, wall_m)
    step = config.set_point_step_N
    floor = design_config.F_min_N + design_config.settling_tolerance_N
    if F_at_lo < F:                       # even the smallest gap gives too little force
        F_new = math.floor(F_at_lo / step + 1e-9) * step
        return (max(F_new, floor), F_new >= floor)
    if F_at_hi > F:                       # even the largest gap gives too much force
        F_new = math.ceil(F_at_hi / step - 1e-9) * step
        ceiling = design_config.F_max_N - design_config.settling_tolerance_N
        return (min(F_new, ceiling), F_new <= ceiling)
    return F, True


def retune(result: EstimationResult, design_config, config: EstimationConfig) -> dict:
    """Design the controller for the estimated plant (fills ``result.controller``)."""
    from lapcam.pipeline.controller import MagnetModel
    from lapcam.pipeline.controller_design import build_loop, controller_json, design_gains
    started = time.perf_counter()
    magnet = MagnetModel()
    F_set, feasible = design_config.set_point_N, True
    op = operating_point("estimated", result.chain, result.wall_thickness_m, F_set,
                         design_config, config.template_load_N)
    lo = design_config.D_min_m + config.D_margin_m
    hi = design_config.D_max_m - config.D_margin_m
    if not (op.reachable and lo <= op.D_m <= hi):
        F_set, feasible = _feasible_set_point(result.chain, result.wall_thickness_m,
                                              design_config, config)
        op = operating_point("estimated", result.chain, result.wall_thickness_m, F_set,
                             replace(design_config, set_point_N=F_set), config.template_load_N)
    cfg = replace(design_config, set_point_N=F_set)
    note = ""
    if F_set != design_config.set_point_N:
        note = (f"set point {F_set:g} N: {design_config.set_point_N:g} N needs D outside "
                f"[{lo * 1e3:g}, {hi * 1e3:g}] mm on this wall")
    if not feasible:
        note = (f"no set point >= F_min + settling tolerance is reachable with D in "
                f"[{lo * 1e3:g}, {hi * 1e3:g}] mm: this magnet cannot anchor the capsule with "
                f"a margin on this wall; kept at {F_set:g} N")
    loop = build_loop(op, cfg, magnet, op.h_m)
    gains, search = design_gains([loop], replace(cfg, n_grid=int(config.retune_n_grid)))
    row = judge(gains, loop, cfg)
    doc = controller_json({"gains": gains, "rows": [row], "search": search, "ref": op,
                           "magnet": magnet}, cfg,
                          {"note": "retuned on the plant estimated at insertion "
                                   "(lapcam estimate); judged on the estimated plant"})
    doc["estimation"] = {"patient": result.patient,
                         "stiffness_scale": result.stiffness_scale,
                         "time_scale": result.time_scale,
                         "wall_thickness_m": result.wall_thickness_m,
                         "template_load_N": config.template_load_N,
                         "set_point_feasible": feasible,
                         "design_set_point_N": design_config.set_point_N}
    result.controller, result.set_point_N, result.set_point_feasible = doc, F_set, feasible
    result.retune_note = note
    doc["estimation"]["note"] = note
    result.retune_s = time.perf_counter() - started
    return doc


def gains_of(controller: dict):
    """PidGains and the schedule's h_ref [m] of a controller.json-style dict."""
    from lapcam.pipeline.controller import PidGains
    c = controller["controller"]
    return (PidGains(float(c["kp_m_per_N"]), float(c["ki_m_per_Ns"]), float(c["kd_m_s_per_N"]),
                     float(c["derivative_filter_s"]), float(c["sample_time_s"])),
            float(c["gain_schedule"]["h_ref_m"]))


def judge_on_truth(patient: Patient, controllers: dict, design_config,
                   config: EstimationConfig) -> dict:
    """Each controller (name -> controller.json dict) on the patient's true plant at the
    controller's own set point: the design stage's spec verdict and its figures."""
    from lapcam.pipeline.controller import MagnetModel
    from lapcam.pipeline.controller_design import build_loop
    magnet = MagnetModel()
    loops, out = {}, {}
    for name, doc in controllers.items():
        gains, h_ref = gains_of(doc)
        F_set = float(doc["set_point_N"])
        if F_set not in loops:
            op = operating_point(f"{patient.name}_true", patient.chain(), patient.wall_thickness_m,
                                 F_set, replace(design_config, set_point_N=F_set),
                                 patient.template_load_N)
            loops[F_set] = build_loop(op, design_config, magnet, op.h_m)
        lp = loops[F_set]
        lp = replace(lp, schedule=magnet.stiffness_N_per_m(h_ref)
                     / magnet.stiffness_N_per_m(lp.op.h_m))
        out[name] = judge(gains, lp, replace(design_config, set_point_N=F_set))
    return out


def truth_checks(true_chain: VoigtChain, est_chain: VoigtChain, config: EstimationConfig) -> dict:
    """Static indentation at ``check_force_N`` (closed form) and steady pressure drag at
    ``check_speed_m_per_s`` (tissue_steady's marching solver) with the true and estimated chains."""
    out = {}
    for label, chain in (("true", true_chain), ("estimated", est_chain)):
        tp = TissueParams(chain=chain)
        out[f"indentation_{label}_m"] = delta_for_normal_force(tp, config.check_force_N,
                                                               0.0).delta_m
        out[f"drag_{label}_N"] = delta_for_normal_force(tp, config.check_force_N,
                                                        config.check_speed_m_per_s).F_p_N
    out["indentation_error_pct"] = 100 * (out["indentation_estimated_m"]
                                          / out["indentation_true_m"] - 1)
    out["drag_error_pct"] = 100 * (out["drag_estimated_N"] / out["drag_true_N"] - 1)
    return out


def estimate_patient(patient: Patient, config: EstimationConfig, design_config=None) -> \
        EstimationResult:
    """Insertion test on ``patient`` (simulated truth, noisy sensors), estimation, retune."""
    if design_config is None:
        from lapcam.pipeline.controller_design import DesignConfig
        design_config = DesignConfig()
    window = measure_window(patient, config, (design_config.D_min_m, design_config.D_max_m))
    result = estimate_from_window(window, config, patient.name)
    retune(result, design_config, config)
    return result


# --------------------------------------------------------------------------------------------
# The stage
# --------------------------------------------------------------------------------------------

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
    "drag_error_pct", "window_s", "compute_s", "retune_s", "hold_gap_mm", "default_set_point_N",
    "retuned_set_point_N", "set_point_feasible", "default_phase_margin_deg",
    "default_gain_margin_db", "default_settling_s", "default_reachable", "retuned_phase_margin_deg",
    "retuned_gain_margin_db", "retuned_settling_s", "retuned_reachable", "default_meets_specs",
    "retuned_meets_specs", "default_fails_because", "retune_note", "error"]


BOOL_COLUMNS = ["set_point_feasible", "default_reachable", "retuned_reachable",
                "default_meets_specs", "retuned_meets_specs"]


def _why(r: dict) -> str:
    why = [k.replace("_met", "") for k in ("margins_met", "settling_met", "overshoot_met")
           if not r[k]]
    if not r["reachable"]:
        why.append("unreachable")
    return "+".join(dict.fromkeys(why))


def summary_row(patient: Patient, result: EstimationResult, checks: dict, verdicts: dict) -> dict:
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
                "retune_note": result.retune_note})
    return row


def run_patient(patient: Patient, config: EstimationConfig, design_config,
                default_controller: dict) -> tuple[dict, EstimationResult]:
    """Estimate, retune, and judge both controllers on the truth: (summary row, result)."""
    result = estimate_patient(patient, config, design_config)
    checks = truth_checks(patient.chain(), result.chain, config)
    verdicts = judge_on_truth(patient, {"default": default_controller,
                                        "retuned": result.controller}, design_config, config)
    return summary_row(patient, result, checks, verdicts), result


def write_summary(rows: list[dict], path) -> pd.DataFrame:
    """summary.csv (atomic), booleans written as true/false (the issue's format)."""
    frame = pd.DataFrame(rows, columns=SUMMARY_COLUMNS)
    out = frame.copy()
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
    ax.plot(w.time_s, 1e3 * indentation_from_arc_m(w.arc_m, r), ".", ms=2,
            label="measured (potentiometers)")
    ax.plot(w.time_s, 1e3 * example.fitted_delta_m, "-", lw=1.2, label="fitted model")
    ax.plot(w.time_s, 1e3 * w.true_delta_m, "--", lw=1.0, label="true indentation (plant)")
    ax.set_xlabel("time after touch [s]")
    ax.set_ylabel("indentation [mm]")
    ax.set_title(f"insertion test, patient {example.patient}", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--patient", type=Path, help="one patient file (experiments/patients/*.yaml)")
    what.add_argument("--patients", type=Path, help="a folder of patient files")
    what.add_argument("--cohort", type=int, nargs="?", const=0, metavar="N",
                      help="a sampled cohort of N patients (without N: estimation.cohort_size)")
    parser.add_argument("--seed", type=int, default=None,
                        help="cohort seed (default: estimation.cohort_seed)")
    parser.add_argument("--workers", type=int, default=None,
                        help="parallel processes (default: estimation.workers)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder: summary.csv, estimation.png, controllers/*.json "
                             "(and patients/*.yaml for a sampled cohort)")
    parser.add_argument("--controller", type=Path,
                        default=Path("results/controller/controller.json"),
                        help="the default controller (lapcam design's controller.json)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="parameter file: its `estimation:` and `design:` sections")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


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
           "compute_s_max": worst("compute_s"), "window_s": worst("window_s"),
           "default_meets_specs": count("default_meets_specs"),
           "retuned_meets_specs": count("retuned_meets_specs")}
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=2) + "\n"))


def _patient_outcome(patient, config, design_config, default):
    """run_patient, with a LapcamError returned (not raised) so the pool keeps going."""
    try:
        return run_patient(patient, config, design_config, default)
    except LapcamError as exc:
        return exc


def _each_patient(patients, config, design_config, default, workers):
    """(patient, (row, result) or LapcamError) in the patients' order; a process pool if workers > 1.

    Each patient is independent (its own truth simulation, estimate and retune), so the
    cohort splits over processes; results are taken in order, so the summary does not depend
    on the number of workers.
    """
    if workers == 1:
        for p in patients:
            yield p, _patient_outcome(p, config, design_config, default)
        return
    from lapcam.pipeline.parallel import process_pool
    with process_pool(workers) as pool:
        futures = [pool.submit(_patient_outcome, p, config, design_config, default)
                   for p in patients]
        for p, fut in zip(patients, futures):
            yield p, fut.result()


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm
    from lapcam.pipeline.controller_design import DesignConfig
    config = load_section(args.params, "estimation", EstimationConfig)
    design_config = load_section(args.params, "design", DesignConfig)
    if not args.controller.is_file():
        raise DataError("default controller not found; run `lapcam design` first",
                        file=args.controller)
    try:
        default = json.loads(args.controller.read_text())
        gains_of(default)
        float(default["set_point_N"])
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"not a controller.json of `lapcam design` ({exc})",
                        file=args.controller) from None
    if args.patient is not None:
        patients = [load_patient(args.patient)]
    elif args.patients is not None:
        patients = load_patients(args.patients)
    else:
        patients = sample_cohort(args.cohort or config.cohort_size,
                                 config.cohort_seed if args.seed is None else args.seed,
                                 config.cohort_config())
    started = time.perf_counter()
    rows, results = [], []
    failed = []
    workers = max(1, min(args.workers or config.workers, len(patients)))
    for p, outcome in tqdm(_each_patient(patients, config, design_config, default, workers),
                           total=len(patients), desc="patients", unit="patient",
                           disable=args.no_progress):
        try:
            if isinstance(outcome, BaseException):
                raise outcome
            row, result = outcome
        except LapcamError as exc:      # one patient's failure is a row, not the end of the run
            log.error("%s: %s", p.name, exc)
            failed.append(p.name)
            rows.append({"patient": p.name, "true_stiffness_scale": p.stiffness_scale,
                         "true_time_scale": p.time_scale,
                         "true_wall_thickness_mm": 1e3 * p.wall_thickness_m,
                         "default_meets_specs": False, "retuned_meets_specs": False,
                         "error": str(exc)})
            continue
        row["error"] = ""
        rows.append(row)
        results.append(result)
        log.info("%s: s_E %.3f (true %.3f), s_t %.3f (true %.3f), wall %.1f mm (true %.1f), "
                 "indentation %+.1f %%, drag %+.1f %%, compute %.3f s, default %s, retuned %s",
                 p.name, row["est_stiffness_scale"], p.stiffness_scale, row["est_time_scale"],
                 p.time_scale, row["est_wall_thickness_mm"], row["true_wall_thickness_mm"],
                 row["indentation_error_pct"], row["drag_error_pct"], row["compute_s"],
                 row["default_meets_specs"], row["retuned_meets_specs"])
    out = Path(args.out)
    if args.patient is None and args.patients is None:   # the sampled patients, as files
        for p in patients:
            save_patient(p, out / "patients" / f"{p.name}.yaml")
    frame = write_summary(rows, out / "summary.csv")
    write_cohort_metrics(frame, out / "metrics.json")
    if not results:
        raise FitError(f"every patient failed ({', '.join(failed)}); see summary.csv")
    for r in results:
        atomic_write(out / "controllers" / f"{r.patient}.json",
                     lambda tmp, r=r: Path(tmp).write_text(json.dumps(r.controller, indent=2,
                                                                      default=_json) + "\n"))
    example = max(results, key=lambda r: abs(r.stiffness_scale - 1) + abs(r.time_scale - 1)) \
        if len(results) > 1 else results[0]
    atomic_write(out / "estimation.png", lambda tmp: plot_results(frame, example, tmp))
    log.info("%d patients in %.1f s; |indentation error| max %.1f %%, |drag error| max %.1f %%, "
             "compute max %.3f s; default meets the specs on %d, retuned on %d",
             len(rows), time.perf_counter() - started, frame["indentation_error_pct"].abs().max(),
             frame["drag_error_pct"].abs().max(), frame["compute_s"].max(),
             int(frame["default_meets_specs"].sum()), int(frame["retuned_meets_specs"].sum()))
    if failed:
        log.error("%d patient(s) failed: %s", len(failed), ", ".join(failed))
        return 1
    return 0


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
        raise DataError("no estimation summary; run `lapcam estimate`", file=path)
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
    comp, win = column("compute_s"), column("window_s")
    n = len(frame)
    parts = ["<h2>Online tissue estimation and retuning (Section VI.A)</h2>",
             f"<p>{n} virtual patients. Static indentation at 2 N: worst |error| "
             f"{ind.max():.2f} % (limit 10 %); steady drag at 20 mm/s: worst {drag.max():.2f} % "
             f"(limit 15 %); window {win.max():g} s (limit 3 s); estimation compute worst "
             f"{comp.max():.3f} s (limit 0.5 s).</p>",
             f"<p><b>Default controller meets the specs on {int(default_ok.sum())} of {n} "
             f"patients; the retuned one on {int(retuned_ok.sum())} of {n}.</b></p>"]
    failing = frame[~default_ok]
    if len(failing):
        cols = [c for c in ("patient", "true_wall_thickness_mm", "true_stiffness_scale",
                            "true_time_scale", "default_fails_because", "retuned_meets_specs",
                            "retune_note") if c in failing]
        rows = "".join("<tr>" + "".join(f"<td>{e(str(r[c]))}</td>" for c in cols) + "</tr>"
                       for _, r in failing.iterrows())
        parts.append("<h3>Patients on which the default controller fails</h3><table><tr>"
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
