"""The insertion test on a virtual patient: the held gap, the truth (FE or simulated plant) and the noisy sensor window.

With the FE as the truth (:func:`measure_window_fe`) the held gap D maps onto the FE's
load-controlled press as follows: the FE capsule is pressed from t = 0 by the force the gap
gives at rest on the patient's layer (:func:`held_gap_force_N`) and held over the window. In
the real test the force starts at the pull at touch (delta = 0) and rises with the magnet's
stiffness (about 4 F / h) as the capsule sinks; the held force is reached once the depth is.
The FE's step therefore loads the wall a little early: by ``hold_force_N - touch_force_N``
(both in summary.csv; 0.04-0.15 N, mean 0.076 N, of about 2 N on the pipeline's cohort) over the first tenth of a second,
while the depth forms. The estimator reads the FE's force record, so it fits what the wall
received; what the approximation leaves out is the slower loading of the first 0.1 s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from lapcam.models.base import simulate
from lapcam.models.errors import FitError, ParameterError
from lapcam.models.geometry import centre_distance_m, stator_gap_m, wall_thickness_m
from lapcam.models.parameters import VoigtChain
from lapcam.models.plant_statics import PlantCase
from lapcam.models.tissue import TissueParams
from lapcam.models.tissue_steady import delta_for_normal_force
from lapcam.pipeline.estimation.config import EstimationConfig, estimator_template
from lapcam.pipeline.estimation.patients import Patient


def plant_case(chain: VoigtChain, n_slices: int = 2, model: str = "layer"):
    """A PlantCase with ``chain`` as the tissue ``model`` ("layer" or "bed"): the same composed
    model (no rebuild), its tissue parameters' start values (hence ``p0()``) and
    ``params.tissue.chain`` replaced."""
    base = PlantCase.build(n_slices=n_slices, model=model)
    if chain.n_elements != base.params.tissue.chain.n_elements:
        raise ParameterError(f"plant_case: the plant has {base.params.tissue.chain.n_elements} "
                             f"Voigt elements, the chain {chain.n_elements}")
    return PlantCase.build(chain, n_slices=n_slices, model=model)


def _plant_params():
    """The plant's magnet and capsule parameters (the same for either tissue model)."""
    from lapcam.models.plant import PlantParams
    return PlantParams()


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
    wall_seen_m: float = math.nan      # the wall the Hall sensor saw at first touch [m]
    hold_force_N: float = math.nan     # FE truth: the force held over the window [N]
    touch_force_N: float = math.nan    # the held gap's force at touch (delta = 0) [N]
    fe_truth: dict | None = None       # FE truth: its record and checks (fe_truth.py)


def hold_gap(patient: Patient, config: EstimationConfig, rng, D_range_m=None) -> \
        tuple[float, float]:
    """(D [m], wall seen [m]): the gap D the arm holds during the window and the wall the Hall
    sensor sees at first touch (mean of ``n_hall_at_touch`` readings, delta = 0). D gives
    ``anchoring_force_N`` on the template tissue at the wall seen (its static indentation: the
    bed's closed form, or the layer's static contact at that wall), clipped to the arm's range
    ``D_range_m`` (default: the design stage's defaults)."""
    from lapcam.models.magnet_statics import MagnetModel
    if D_range_m is None:
        from lapcam.pipeline.control.design_config import DesignConfig
        D_range_m = (DesignConfig().D_min_m, DesignConfig().D_max_m)
    mp, cp = _plant_params().magnet, _plant_params().capsule
    h_touch = centre_distance_m(patient.wall_thickness_m, 0.0, mp.e_s_m, mp.e_r_m, 0.0)
    seen = h_touch + patient.hall_noise_m * rng.standard_normal(config.n_hall_at_touch).mean()
    wall_seen = wall_thickness_m(seen, 0.0, mp.e_s_m, mp.e_r_m, 0.0)
    template = estimator_template(config)
    if config.tissue_model == "layer":
        from lapcam.pipeline.estimation.layer_map import estimator_map
        lmap = estimator_map(config, wall_seen)
        delta = float(lmap.delta_of_unit(config.anchoring_force_N
                                         * template.static_compliance_m_per_N))
    else:
        delta = delta_for_normal_force(TissueParams(chain=template), config.anchoring_force_N,
                                       0.0).delta_m
    h = MagnetModel(mp).distance_for_pull_m(config.anchoring_force_N + cp.mass_kg * cp.g_m_per_s2)
    D = stator_gap_m(h, wall_seen, mp.e_s_m, mp.e_r_m, delta)
    return float(min(max(D, D_range_m[0]), D_range_m[1])), float(wall_seen)


def hold_gap_m(patient: Patient, config: EstimationConfig, rng, D_range_m=None) -> float:
    """The held gap D [m] of :func:`hold_gap`."""
    return hold_gap(patient, config, rng, D_range_m)[0]


def held_gap_force_N(patient: Patient, config: EstimationConfig, D_m: float) -> \
        tuple[float, float]:
    """(at rest, at touch) [N]: the contact force the held gap D gives on the patient's layer
    at rest, ``F_my(h(delta)) - m g = u_H(delta) / C_s`` (the layer's static contact at the
    true wall, :mod:`.layer_map`; u_H is the same for every chain), and at first touch
    (delta = 0, the pull alone)."""
    from lapcam.models.magnet_statics import MagnetModel
    from lapcam.pipeline.estimation.layer_map import estimator_map
    from scipy.optimize import brentq
    mp, cp = _plant_params().magnet, _plant_params().capsule
    weight = cp.mass_kg * cp.g_m_per_s2
    magnet = MagnetModel(mp)
    H = patient.wall_thickness_m
    lmap = estimator_map(config, H)
    Cs = patient.chain().static_compliance_m_per_N

    def pull(dl):
        return magnet.pull_N(centre_distance_m(H, D_m, mp.e_s_m, mp.e_r_m, dl)) - weight

    touch = pull(0.0)
    if not touch > 0:
        raise FitError(f"{patient.name}: the held gap {D_m * 1e3:.2f} mm does not lift the "
                       f"capsule (pull {touch + weight:.3f} N <= weight)")
    hi = float(lmap.delta_m[-1])
    if pull(hi) - lmap.unit_of_delta(hi) / Cs > 0:
        raise FitError(f"{patient.name}: the held gap {D_m * 1e3:.2f} mm sinks the capsule "
                       f"beyond {hi * 1e3:g} mm")
    delta = brentq(lambda dl: pull(dl) - lmap.unit_of_delta(dl) / Cs, 0.0, hi, xtol=1e-12)
    return float(pull(delta)), float(touch)


def measure_window_fe(patient: Patient, config: EstimationConfig, D_range_m=None,
                      fe_config=None) -> Window:
    """The insertion test with the FE as the truth (:mod:`.fe_truth`): the capsule pressed by
    the held gap's force at rest, held over the window; the sensors read that record."""
    from lapcam.models.fe.config import FEConfig
    from lapcam.pipeline.estimation.layer_map import estimator_map
    from lapcam.pipeline.estimation.fe_truth import fe_truth
    fe_config = FEConfig() if fe_config is None else fe_config
    rng = np.random.default_rng(patient.seed)
    D, wall_seen = hold_gap(patient, config, rng, D_range_m)
    F_hold, F_touch = held_gap_force_N(patient, config, D)
    started = time.perf_counter()
    truth = fe_truth(patient.chain(), patient.wall_thickness_m, F_hold, config.window_s,
                     config.check_force_N, config.check_speed_m_per_s, fe_config,
                     use_cache=config.fe_truth_cache)
    sim_s = time.perf_counter() - started
    mp = _plant_params().magnet
    dt, T = config.sample_time_s, config.window_s
    t_force = np.arange(config.n_samples) * dt
    hall_dt = config.hall_sample_time_s
    t_hall = np.arange(int(math.floor(T / hall_dt + 1e-9)) + 1) * hall_dt
    delta_true = np.interp(t_force, truth["time_s"], truth["delta_m"])
    F_true = np.interp(t_force, truth["time_s"], truth["F_n_N"])
    arc_true = estimator_map(config, patient.wall_thickness_m).arc_of_delta(delta_true)
    h_true = centre_distance_m(patient.wall_thickness_m, D, mp.e_s_m, mp.e_r_m,
                               np.interp(t_hall, truth["time_s"], truth["delta_m"]))
    F_meas, h_meas, arc_meas = read_sensors(patient, config, rng, t_force, F_true, t_hall,
                                            h_true, arc_true)
    return Window(t_force, F_meas, arc_meas, t_hall, h_meas, D, F_true, arc_true, delta_true,
                  sim_s, wall_seen_m=wall_seen, hold_force_N=F_hold, touch_force_N=F_touch,
                  fe_truth=truth)


def read_sensors(patient: Patient, config: EstimationConfig, rng, t_force, F_true, t_hall,
                 h_true, arc_true):
    """The sensors' readings of a true window: the FlexiForce force, the Hall distance and the
    mean of the potentiometers' arcs (their noise drawn from ``rng`` after the gap's)."""
    from lapcam.pipeline.control.sensors import ForceSensor, HallSensor
    sensor = ForceSensor(sample_time_s=config.sample_time_s, noise_sigma_N=patient.force_noise_N,
                         gain_error=patient.force_gain_error,
                         hysteresis_N=patient.force_hysteresis_N, seed=patient.seed + 1)
    F_meas = np.array([sensor.step(t, {"plant.F_c": F})["force_sensor.F_c"]
                       for t, F in zip(t_force, F_true)])
    hall = HallSensor(sample_time_s=config.hall_sample_time_s,
                      noise_sigma_m=patient.hall_noise_m, seed=patient.seed + 2)
    h_meas = np.array([hall.step(t, {"plant.h": h})["hall.h"] for t, h in zip(t_hall, h_true)])
    noise = patient.contact_length_noise_m * rng.standard_normal(
        (config.n_potentiometers, len(t_force)))
    return F_meas, h_meas, np.mean(arc_true[None, :] + noise, axis=0)


def measure_window(patient: Patient, config: EstimationConfig, D_range_m=None) -> Window:
    """Simulate the insertion test on the patient's true plant and read the sensors
    (``D_range_m``: the arm's range of D [m], see :func:`hold_gap_m`)."""
    rng = np.random.default_rng(patient.seed)
    case = plant_case(patient.chain(), n_slices=1, model=config.tissue_model)
    pl = case.plant
    D, wall_seen = hold_gap(patient, config, rng, D_range_m)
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
    F_meas, h_meas, arc_meas = read_sensors(patient, config, rng, t_force, F_true, t_hall,
                                            out["plant.h"][hi], arc_true)
    return Window(t_force, F_meas, arc_meas, t_hall, h_meas, D, F_true, arc_true,
                  out["plant.delta"][fi], sim_s, wall_seen_m=wall_seen)

