"""The sampled force loop: actuator, sensor, delay, frequency responses, margins and step responses.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import control as ct
import numpy as np
from lapcam.pipeline.control.design_config import DesignConfig
from lapcam.pipeline.control.linearisation import balanced_truncation
from lapcam.pipeline.control.operating_points import OperatingPoint

log = logging.getLogger(__name__)


def frequency_response_direct(A, B, C, D, s_values) -> np.ndarray:
    """``C (s I - A)^-1 B + D`` at each complex s, by a dense solve (shape (len(s), ny, nu))."""
    A, B, C, D = (np.asarray(m, dtype=float) for m in (A, B, C, D))
    eye = np.eye(A.shape[0])
    return np.array([C @ np.linalg.solve(s * eye - A, B) + D for s in np.atleast_1d(s_values)])


def actuator_and_sensor(config: DesignConfig) -> tuple[ct.StateSpace, ct.StateSpace]:
    """Arm (D_cmd -> D, D_rate: 2nd order) and force sensor lag (F_c -> F_meas) models."""
    wn, zeta = config.arm_natural_frequency_rad_per_s, config.arm_damping
    arm = ct.ss([[0.0, 1.0], [-wn ** 2, -2 * zeta * wn]], [[0.0], [wn ** 2]], np.eye(2),
                np.zeros((2, 1)), inputs="D_cmd", outputs=["D", "D_rate"], name="arm")
    tau = config.force_sensor_lag_s
    if tau > 0:
        sensor = ct.ss([[-1.0 / tau]], [[1.0 / tau]], [[1.0]], [[0.0]], inputs="F_c",
                       outputs="F_meas", name="sensor")
    else:
        sensor = ct.ss(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[1.0]],
                       inputs="F_c", outputs="F_meas", name="sensor")
    return arm, sensor


def discrete_loop_plant(plant: ct.StateSpace, config: DesignConfig) -> ct.StateSpace:
    """The sampled plant seen by the controller: ZOH -> arm -> plant -> sensor lag -> sampler.

    Inputs D_cmd (after the computation delay) and H [m]; outputs F_meas, F_c [N], D [m],
    D_rate [m/s]. ``plant`` has inputs D, H and output F_c (deviation variables).
    """
    arm, sensor = actuator_and_sensor(config)
    G = ct.interconnect([arm, plant[["F_c"], :], sensor], inputs=["D_cmd", "H"],
                        outputs=["F_meas", "F_c", "D", "D_rate"], name="G")
    return ct.c2d(G, config.sample_time_s, method="zoh")


def delay_frequency_response(config: DesignConfig, omega) -> np.ndarray:
    return np.exp(-1j * np.asarray(omega) * config.sample_time_s * config.computation_delay_samples)


def loop_frequency_response(gains, schedule: float, Gd: ct.StateSpace, config: DesignConfig,
                            omega) -> np.ndarray:
    """``L(e^{jwTs}) = -s C z^-n G_d,F_meas<-D_cmd`` (negative-feedback convention)."""
    z = np.exp(1j * np.asarray(omega) * config.sample_time_s)
    G = frequency_response_direct(Gd.A, Gd.B[:, [0]], Gd.C[[0], :], Gd.D[[0], [0]].reshape(1, 1),
                                  z)[:, 0, 0]
    return -schedule * gains.frequency_response(omega) * delay_frequency_response(config, omega) * G


def margins_from_response(omega, L) -> dict:
    """Phase and gain margins of a loop sampled densely at ``omega`` [rad/s] (increasing).

    Gain crossover: where |L| falls through 1 (linear interpolation in log|L|); the phase
    margin is 180 deg + the unwrapped phase there (the least over crossovers). Phase
    crossovers: where the unwrapped phase passes -180 deg (mod 360); the gain margin is
    -20 log10 |L| there (the least over crossovers; +inf if there is none).
    """
    omega = np.asarray(omega, dtype=float)
    mag = np.abs(L)
    logm = np.log(mag)
    phase = np.unwrap(np.angle(L))
    pm, wc = math.inf, math.nan
    for i in np.nonzero((logm[:-1] >= 0) & (logm[1:] < 0))[0]:
        f = logm[i] / (logm[i] - logm[i + 1])
        ph = phase[i] + f * (phase[i + 1] - phase[i])
        w = omega[i] + f * (omega[i + 1] - omega[i])
        margin = math.degrees(ph) + 180.0
        margin = (margin + 180.0) % 360.0 - 180.0
        if margin < pm:
            pm, wc = margin, w
    gm, w180 = math.inf, math.nan
    shifted = (phase + math.pi) / (2 * math.pi)      # integer at every -180 deg (mod 360)
    k = np.floor(shifted)
    for i in np.nonzero(k[1:] != k[:-1])[0]:
        target = max(k[i], k[i + 1])
        f = (target - shifted[i]) / (shifted[i + 1] - shifted[i])
        m = math.exp(logm[i] + f * (logm[i + 1] - logm[i]))
        g = -20.0 * math.log10(m)
        if g < gm:
            gm, w180 = g, omega[i] + f * (omega[i + 1] - omega[i])
    return {"phase_margin_deg": pm, "gain_margin_db": gm, "crossover_rad_per_s": wc,
            "phase_crossover_rad_per_s": w180}


def simulate_disturbance(gains, schedule: float, Gd: ct.StateSpace, config: DesignConfig,
                         step_m: float | None = None, duration_s: float | None = None,
                         u_lo_m: float = -math.inf, u_hi_m: float = math.inf) -> dict:
    """Sampled closed loop after a wall-thickness step (deviation variables, exact at samples).

    The controller is :class:`lapcam.pipeline.control.law.PidLaw` itself (its rate limit off
    here: the arm's rate limit acts in :func:`simulate_rate_limited`); the command reaches the
    arm ``computation_delay_samples`` later. Returns time [s] and F_c, F_meas [N], D [m].
    """
    from lapcam.pipeline.control.law import PidLaw
    step = config.disturbance_step_m if step_m is None else step_m
    n = int(round((config.step_duration_s if duration_s is None else duration_s)
                  / config.sample_time_s)) + 1
    A, B, C, D = (np.asarray(m) for m in (Gd.A, Gd.B, Gd.C, Gd.D))
    law = PidLaw(gains, 0.0, math.inf)
    x = np.zeros(A.shape[0])
    queue = [0.0] * config.computation_delay_samples
    out = np.zeros((n, 3))
    for k in range(n):
        u_applied = queue[0] if queue else None
        if u_applied is None:        # no computation delay: the command acts at once
            y_pre = C @ x + D @ np.array([0.0, step])
            u_applied = law.update(float(y_pre[0]), schedule, u_lo_m, u_hi_m)
        w = np.array([u_applied, step])
        y = C @ x + D @ w
        out[k] = (y[1], y[0], y[2])
        if queue:
            queue = queue[1:] + [law.update(float(y[0]), schedule, u_lo_m, u_hi_m)]
        x = A @ x + B @ w
    t = np.arange(n) * config.sample_time_s
    return {"time_s": t, "F_c_N": out[:, 0], "F_meas_N": out[:, 1], "D_m": out[:, 2]}


def settling_time_s(t, dF, tolerance_N: float) -> float:
    """Time after which |dF| stays within the tolerance (inf if it never does by the end)."""
    outside = np.nonzero(np.abs(dF) > tolerance_N)[0]
    if outside.size == 0:
        return 0.0
    if outside[-1] == len(t) - 1:
        return math.inf
    return float(t[outside[-1] + 1])


def simulate_rate_limited(gains, schedule: float, plant: ct.StateSpace, config: DesignConfig,
                          D_op_m: float, dt_s: float = 1e-3) -> dict:
    """Time-domain check with the arm's nonlinearities: 2nd-order arm whose speed is clipped to
    the rate limit and whose position stays in [D_min, D_max], integrated at ``dt_s`` (ZOH-exact
    for the linear plant and sensor), the controller at its sample time with range and rate
    limits (anti-windup), after the wall step. Absolute D; plant in deviation variables."""
    from lapcam.pipeline.control.law import PidLaw
    _, sensor = actuator_and_sensor(config)
    ps = ct.c2d(ct.interconnect([plant[["F_c"], :], sensor], inputs=["D", "H"],
                                outputs=["F_meas", "F_c"]), dt_s, method="zoh")
    A, B, C, D = (np.asarray(m) for m in (ps.A, ps.B, ps.C, ps.D))
    wn, zeta = config.arm_natural_frequency_rad_per_s, config.arm_damping
    ratio = int(round(config.sample_time_s / dt_s))
    n = int(round(config.step_duration_s / dt_s)) + 1
    law = PidLaw(gains, D_op_m, config.arm_rate_limit_m_per_s)
    x = np.zeros(A.shape[0])
    D_arm, v_arm = D_op_m, 0.0
    queue = [D_op_m] * config.computation_delay_samples
    cmd = D_op_m
    step = config.disturbance_step_m
    rec = np.zeros((n, 4))
    for k in range(n):
        w = np.array([D_arm - D_op_m, step])
        y = C @ x + D @ w
        if k % ratio == 0:
            new = law.update(float(y[0]), schedule, config.D_min_m, config.D_max_m)
            if queue:
                cmd, queue = queue[0], queue[1:] + [new]
            else:
                cmd = new
        rec[k] = (y[1], D_arm, v_arm, cmd)
        x = A @ x + B @ w
        a = wn ** 2 * (cmd - D_arm) - 2 * zeta * wn * v_arm     # semi-implicit Euler, dt << 1/wn
        v_arm = min(max(v_arm + a * dt_s, -config.arm_rate_limit_m_per_s),
                    config.arm_rate_limit_m_per_s)
        D_arm = min(max(D_arm + v_arm * dt_s, config.D_min_m), config.D_max_m)
        if D_arm in (config.D_min_m, config.D_max_m):
            v_arm = 0.0
    return {"time_s": np.arange(n) * dt_s, "F_c_N": rec[:, 0], "D_m": rec[:, 1],
            "D_rate_m_per_s": rec[:, 2], "D_cmd_m": rec[:, 3]}


@dataclass
class LoopModel:
    """One operating point's loop: reduced plant, sampled plant, schedule factor."""

    op: OperatingPoint
    plant: ct.StateSpace          # reduced, inputs D, H; output F_c
    Gd: ct.StateSpace
    schedule: float
    hankel_sigma: np.ndarray
    reduction_error_rel: float
    step_feasible: bool = True    # can any controller settle here after the wall step


def frequency_grid(config: DesignConfig, n: int = 3000) -> np.ndarray:
    """Log-spaced [rad/s] from 1e-3 rad/s to just below the Nyquist frequency pi/Ts."""
    return np.logspace(-3, math.log10(math.pi / config.sample_time_s * 0.9999), n)


def build_loop(op: OperatingPoint, config: DesignConfig, magnet, h_ref_m: float) -> LoopModel:
    full = op.lin.ss(inputs=("plant.D", "plant.H"), outputs=("plant.F_c",))
    red, sigma = balanced_truncation(full)
    w = np.logspace(-3, math.log10(math.pi / config.sample_time_s), 25)
    Gf = frequency_response_direct(full.A, full.B, full.C, full.D, 1j * w)[:, 0, 0]
    Gr = frequency_response_direct(red.A, red.B, red.C, red.D, 1j * w)[:, 0, 0]
    err = float(np.max(np.abs(Gf - Gr) / np.abs(Gf)))
    schedule = magnet.stiffness_N_per_m(h_ref_m) / magnet.stiffness_N_per_m(op.h_m)
    return LoopModel(op, red, discrete_loop_plant(red, config), schedule, sigma, err)


def evaluate(gains, loop: LoopModel, config: DesignConfig, omega=None) -> dict:
    """Margins (frequency response on the unit circle), settling and overshoot after the wall
    step, and which specs hold, for one operating point."""
    omega = frequency_grid(config) if omega is None else omega
    L = loop_frequency_response(gains, loop.schedule, loop.Gd, config, omega)
    m = margins_from_response(omega, L)
    sim = simulate_disturbance(gains, loop.schedule, loop.Gd, config)
    dF = sim["F_c_N"]
    op = loop.op
    result = {
        "operating_point": op.name,
        "phase_margin_deg": m["phase_margin_deg"],
        "gain_margin_db": m["gain_margin_db"],
        "crossover_hz": m["crossover_rad_per_s"] / (2 * math.pi),
        "phase_crossover_hz": m["phase_crossover_rad_per_s"] / (2 * math.pi),
        "settling_s": settling_time_s(sim["time_s"], dF, config.settling_tolerance_N),
        "overshoot_N": float(max(np.max(dF), 0.0)),
        "peak_drop_N": float(-np.min(dF)),
        "schedule": loop.schedule,
    }
    result["margins_met"] = bool(result["phase_margin_deg"] >= config.phase_margin_spec_deg
                                 and result["gain_margin_db"] >= config.gain_margin_spec_dB)
    result["settling_met"] = bool(result["settling_s"] <= config.settling_time_spec_s)
    result["overshoot_met"] = bool(op.F_c_N + result["overshoot_N"] <= config.F_max_N)
    result["reachable"] = op.reachable
    return result

