"""The insertion test on a virtual patient: the held gap, the simulated truth and the noisy sensor window.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from lapcam.models.base import simulate
from lapcam.models.errors import ParameterError
from lapcam.models.geometry import centre_distance_m, stator_gap_m, wall_thickness_m
from lapcam.models.parameters import VoigtChain
from lapcam.models.plant_statics import PlantCase
from lapcam.models.tissue import TissueParams
from lapcam.models.tissue_steady import delta_for_normal_force
from lapcam.pipeline.estimation.config import EstimationConfig, estimator_template
from lapcam.pipeline.estimation.patients import Patient


def plant_case(chain: VoigtChain, n_slices: int = 2):
    """A PlantCase with ``chain`` as the tissue: the same composed model (no rebuild), its
    tissue parameters' start values (hence ``p0()``) and ``params.tissue.chain`` replaced."""
    base = PlantCase.build(n_slices=n_slices)
    if chain.n_elements != base.params.tissue.chain.n_elements:
        raise ParameterError(f"plant_case: the plant has {base.params.tissue.chain.n_elements} "
                             f"Voigt elements, the chain {chain.n_elements}")
    return PlantCase.build(chain, n_slices=n_slices)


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


def hold_gap_m(patient: Patient, config: EstimationConfig, rng, D_range_m=None) -> float:
    """The gap D the arm holds during the window: the wall seen by the Hall sensor at first
    touch (mean of ``n_hall_at_touch`` readings, delta = 0) and the template tissue's static
    indentation at ``anchoring_force_N`` give D for that force; clipped to the arm's range
    ``D_range_m`` (default: the design stage's defaults)."""
    from lapcam.models.magnet_statics import MagnetModel
    if D_range_m is None:
        from lapcam.pipeline.control.design_config import DesignConfig
        D_range_m = (DesignConfig().D_min_m, DesignConfig().D_max_m)
    case = PlantCase.build(n_slices=1)
    mp, cp = case.params.magnet, case.params.capsule
    h_touch = centre_distance_m(patient.wall_thickness_m, 0.0, mp.e_s_m, mp.e_r_m, 0.0)
    seen = h_touch + patient.hall_noise_m * rng.standard_normal(config.n_hall_at_touch).mean()
    wall_seen = wall_thickness_m(seen, 0.0, mp.e_s_m, mp.e_r_m, 0.0)
    template = TissueParams(chain=estimator_template(config))
    delta = delta_for_normal_force(template, config.anchoring_force_N, 0.0).delta_m
    h = MagnetModel(mp).distance_for_pull_m(config.anchoring_force_N + cp.mass_kg * cp.g_m_per_s2)
    D = stator_gap_m(h, wall_seen, mp.e_s_m, mp.e_r_m, delta)
    return float(min(max(D, D_range_m[0]), D_range_m[1]))


def measure_window(patient: Patient, config: EstimationConfig, D_range_m=None) -> Window:
    """Simulate the insertion test on the patient's true plant and read the sensors
    (``D_range_m``: the arm's range of D [m], see :func:`hold_gap_m`)."""
    from lapcam.pipeline.control.sensors import ForceSensor, HallSensor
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

