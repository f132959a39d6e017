"""Stage ``lapcam estimation``: tissue estimation at insertion and controller retuning.

The paper's Section VI.A: after anchoring, hold the stator and let the capsule sink into the
wall -- an in-vivo creep test. Read the indentation from the contact length of two ribbon
potentiometers, the force from the FlexiForce sensors, fit the tissue model, retune.

Measurement window (the truth)
------------------------------
Tissue model "layer" (params.yaml ``tissue: model``, the default) with ``fe_truth``: the truth
is the finite-element study's (:mod:`.fe_truth`): the patient's chain and wall in the FE, the
capsule pressed by the force the held gap gives at rest and held over the window; the depth
record of that run, with the arc of the layer's elastic contact at that depth, is what the
sensors read (:func:`insertion.measure_window_fe`). The held gap D is chosen from the wall
the Hall sensor sees at first touch (the gap that gives ``anchoring_force_N`` on the template
tissue). Otherwise (the bed, or ``fe_truth: false``) the true plant (``models.plant``, the
patient's chain and wall) starts with the capsule just touching the undeformed wall, at rest,
with the stator held at D, and is integrated natively (CVODES) for ``window_s``; its two pan
slices are merged into one (with the stator coaxial, x = psi = v = omega = 0, both slices
carry identical states; checked in the tests). Sensors: contact force through
``controller.ForceSensor`` (docs/models.md 2.5: noise, gain error, play-operator hysteresis,
100 Hz), stator-rotor distance through ``controller.HallSensor`` (0.5 mm, 7 ms), and
``n_potentiometers`` ribbon potentiometers each reading the contact arc
``r (theta_F + theta_B)`` with noise sigma; their mean is used.

Estimation model on the layer (exact for a rigid cylinder on the bonded viscoelastic layer
while the contact grows, by the correspondence principle; :mod:`.layer_map`)
-------------------------------------------------------------------------------------------
The specimen-equivalent displacement ``u_H(delta) = F_static(delta) sum 1/E_i`` of the layer's
static contact on wall H creeps like a specimen under the measured force; the arc is the
elastic contact's, ``arc_H(delta)``. Both are precomputed on an indentation grid at the wall
the Hall sensor saw at first touch (interpolated from the layer's thickness grid, well under
the compute limit), and the CasADi model takes ``log arc`` against ``log u`` as a linear
interpolant whose points are inputs (one function for every wall). Measured depth from the
arc: the inverse map.

Estimation model on the bed (exact for a rigid cylinder on the Winkler bed while the indentation grows)
------------------------------------------------------------------------------------------
Every point of the bed that the capsule touches at time tau is pushed down by the same
increment d delta from then on, so with the bed's relaxation modulus G the normal force is
``F(t) = L int G(t - tau) 2 a(tau) d delta(tau) = L (G * dA_seg)(t)``: the area of the
circular segment under the wall surface, ``A_seg(delta)``, creeps exactly like a specimen.
With ``A0`` the specimen area (docs/models.md 1) the *specimen-equivalent displacement*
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

Retuning (``pipeline.controller_design``, its public functions) on the plant of the tissue
model (``PlantCase.build(..., model=...)``): the operating point of the estimated plant at the estimated wall and the set point, the loop, the gain search, and
controller.json's schema. Where no gap in the arm's range gives the set point with
``D_margin_m`` to spare (a thick wall: the stator would have to sit below the skin), the
retune lowers the set point to the force at ``D_min + D_margin_m`` (rounded down to
``set_point_step_N``), never below ``F_min + settling tolerance``: a set point the arm can hold,
still inside [F_min, F_max]. Both controllers are judged on the *true* patient plant (the
tissue model's, the patient's chain and wall) with the design stage's rules (margins, linear settling after the wall step, no overshoot above F_max,
the operating point reachable).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from lapcam.models.errors import FitError, ParameterError
from lapcam.models.geometry import wall_thickness_m
from lapcam.models.parameters import (
    SPECIMEN_AREA_M2,
    VoigtChain,
)
from lapcam.models.plant import default_plant_tissue
from lapcam.pipeline.estimation.config import EstimationConfig, estimator_template
from lapcam.pipeline.estimation.insertion import (
    Window,
    _phi_of_area,
    _plant_params,
    indentation_from_arc_m,
)
from lapcam.pipeline.estimation.layer_map import estimator_map


def scaled_chain(template: VoigtChain, stiffness_scale: float, time_scale: float) -> VoigtChain:
    """``E_i = s_E E_i^0``, ``tau_i = s_t tau_i^0``."""
    return VoigtChain.from_tau([E * stiffness_scale for E in template.stiffness_N_per_m],
                               [tau * time_scale for tau in template.retardation_time_s])


#: Points of the layer's maps (the arc against the creep variable) the CasADi model takes.
N_MAP = 40


class CreepWindowModel:
    """The arc predicted from the force samples (module docstring), as CasADi functions built
    once for a window layout and tissue model: ``arc(theta, F, g, V)`` and
    ``residual_jacobian(theta, F, arc, w, g, V)``. ``kind`` "bed": the segment area creeps
    (g, V unused); "layer": u_H creeps and ``log arc`` is the linear interpolant of V on the
    grid g of ``log u`` [log m] (:mod:`.layer_map`, the patient's wall)."""

    def __init__(self, template: VoigtChain, n_samples: int, dt_s: float, radius_m: float,
                 length_m: float, kind: str = "bed"):
        self.template, self.n, self.dt = template, int(n_samples), float(dt_s)
        self.radius_m, self.length_m, self.kind = radius_m, length_m, kind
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
        g = ca.MX.sym("g", N_MAP)
        V = ca.MX.sym("V", N_MAP)
        states = step.mapaccum("creep_window", self.n - 1)(ca.DM.zeros(template.n_elements),
                                                            Fs, ca.repmat(th, 1, self.n - 1))
        d_eq = ca.horzcat(ca.MX(1, 1), ca.sum1(states))   # d_eq at samples 0..n-1 [m]
        if kind == "layer":
            interp = ca.interpolant("arc_map", "linear", [N_MAP], 1)
            log_u = ca.log(ca.fmax(d_eq, 1e-12))
            arc = ca.exp(interp.map(self.n)(log_u, g, V)) * (d_eq > 0)
        else:
            A = d_eq * SPECIMEN_AREA_M2 / length_m
            arc = 2 * radius_m * _phi_of_area(ca.fmax(A, 0), radius_m)
        self.arc = ca.Function("arc", [th, Fs, g, V], [arc.T, d_eq.T])
        meas = ca.MX.sym("arc", self.n)
        weight = ca.MX.sym("w", self.n)                   # 1 where a sample is fitted, else 0
        res = weight * (meas - arc.T)
        self.residual_jacobian = ca.Function("rj", [th, Fs, meas, weight, g, V],
                                             [res, ca.jacobian(res, th)])

    def fit(self, force_N, arc_m, weight, theta0, config: EstimationConfig,
            arc_map=None) -> dict:
        """Gauss-Newton with Levenberg damping on theta = (ln s_E, ln s_t); ``arc_map``:
        (g, V) of the layer (zeros for the bed)."""
        F = np.asarray(force_N, dtype=float)[1:].reshape(1, -1)
        mg, mV = arc_map if arc_map is not None else (np.zeros(N_MAP), np.zeros(N_MAP))
        theta = np.asarray(theta0, dtype=float).copy()
        lam = config.gn_initial_damping
        r, J = (np.array(v, dtype=float)
                for v in self.residual_jacobian(theta, F, arc_m, weight, mg, mV))
        cost = float(r.ravel() @ r.ravel())
        iterations = 0
        for iterations in range(1, int(config.gn_max_iterations) + 1):
            JtJ, g = J.T @ J, J.T @ r.ravel()
            accepted = False
            for _ in range(30):
                step = -np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-300), g)
                trial = np.clip(theta + step, -config.max_abs_log_scale, config.max_abs_log_scale)
                r2, J2 = (np.array(v, dtype=float) for v in
                          self.residual_jacobian(trial, F, arc_m, weight, mg, mV))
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
    """The estimator's CasADi functions for this window layout and tissue model (built once
    per process)."""
    tp = default_plant_tissue(config.tissue_model)
    key = (config.n_samples, config.sample_time_s, config.template_load_N, tp.radius_m,
           tp.length_m, config.tissue_model)
    if key not in _MODELS:
        _MODELS[key] = CreepWindowModel(estimator_template(config), config.n_samples,
                                        config.sample_time_s, tp.radius_m, tp.length_m,
                                        config.tissue_model)
    return _MODELS[key]


def map_arrays(lmap) -> tuple[np.ndarray, np.ndarray]:
    """(g, V) of the CasADi model: log u and log arc at the map's N_MAP points."""
    if len(lmap.unit_m) != N_MAP:
        raise ParameterError(f"layer map has {len(lmap.unit_m)} points, the model {N_MAP}")
    return np.log(lmap.unit_m), np.log(lmap.arc_m)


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
    measured_delta_m: np.ndarray | None = field(default=None, repr=False)


def estimate_from_window(window: Window, config: EstimationConfig, name: str = "") -> \
        EstimationResult:
    """Fit the creep model to one window's readings (no truth used) and estimate the wall."""
    from lapcam.models.magnet_statics import MagnetModel
    started = time.perf_counter()
    model = window_model(config)
    if len(window.time_s) != model.n:
        raise ParameterError(f"window has {len(window.time_s)} samples, the estimator expects "
                             f"{model.n}")
    mp, cp = _plant_params().magnet, _plant_params().capsule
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
    r = model.radius_m
    lmap, arrays = None, None
    if model.kind == "layer":
        # the maps at the wall seen at first touch (the late wall needs the depth first)
        lmap = estimator_map(config, window.wall_seen_m)
        arrays = map_arrays(lmap)
    fit = model.fit(force, window.arc_m, weight, np.zeros(2), config, arrays)
    theta, cov = fit["theta"], fit["cov"]
    std = np.sqrt(np.diag(cov))
    z = config.ci_z
    arc_fit, d_eq = (np.array(v, dtype=float).ravel()
                     for v in model.arc(theta, force[1:].reshape(1, -1),
                                        *(arrays or (np.zeros(N_MAP), np.zeros(N_MAP)))))
    if lmap is None:
        delta_meas = indentation_from_arc_m(window.arc_m, r)
        delta_fit = indentation_from_arc_m(arc_fit, r)
    else:
        delta_meas = lmap.delta_of_arc(window.arc_m)
        delta_fit = np.where(d_eq > 0, lmap.delta_of_unit(d_eq), 0.0)
    wall = float(wall_thickness_m(np.mean(window.hall_h_m[late_h]), window.D_m, mp.e_s_m,
                                  mp.e_r_m, np.mean(delta_meas[late_F])))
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
        fitted_delta_m=delta_fit, measured_delta_m=delta_meas)

