"""The discrete-time force controller, safety layer, sensor, arm and plan blocks (DESIGN 2.5-2.6).

Everything here is a ``DiscreteBlock`` of the co-simulation master (``lapcam.pipeline.cosim``):
``name``, ``sample_time_s``, ``inputs`` (signals read: FMU variables such as ``plant.F_c`` or
other blocks' outputs), ``outputs`` (``"<block>.<signal>"``, held between steps), ``reset()``
and ``step(t_s, inputs) -> {output: value}``. SI units throughout.

Control law (:class:`PidLaw`, the law the design stage analyses). With the force excess
``e_k = F_meas,k - F_ref`` [N] (the plant's gain dF_c/dD is negative, so a positive error
opens the gap), a PID in velocity (incremental) form::

    v_k  = Kp e_k + I_k + Dd_k
    I_k  = I_{k-1} + Ki Ts e_{k-1}                                  (forward Euler)
    Dd_k = (Tf Dd_{k-1} + Kd (e_k - e_{k-1})) / (Tf + Ts)          (filtered derivative)
    u_k  = sat_[u_lo, u_hi]( u_{k-1} + clip(s_k (v_k - v_{k-1}), +-rate Ts) )

In z: ``u = s C(z) e`` with ``C(z) = Kp + Ki Ts/(z - 1) + Kd (z - 1)/((Tf + Ts) z - Tf)``.
The velocity form is its own anti-windup: the held command ``u_{k-1}`` is the saturated one,
so range and rate limits never wind anything up. The gain schedule ``s_k = k_m(h_ref) /
k_m(h_k)`` divides by the magnetic stiffness ``k_m = -dF_my/dh`` at the measured distance h
(the plant's gain is nearly k_m: DESIGN.md 2.6), which keeps the loop gain the same from 0.5
to 6 N. In velocity form the schedule multiplies increments only, so at an equilibrium (e = 0)
the linearised loop is exactly ``s C(z)`` with s frozen.

Safety layer (:class:`SafetyLayer`), applied to every command, in this order of priority:
  1. range: D in [D_min, D_max] = [0, 60] mm, always;
  2. fall prevention: the pull predicted by the magnet model at the measured h, moved by the
     commanded change of D (``h' = h + D_cmd - D_now``), must stay >= m g + F_min: D is bounded
     from above by ``D_now + h_fall - h_meas - margin`` with ``F_my(h_fall) = m g + F_min``;
  3. damage prevention: if the contact force (measured, or estimated) exceeds F_max the gap
     opens at the arm's full rate, overriding the controller (and the controller's held
     command follows);
  4. sensor fallback: a force reading that is NaN, stale (older than ``stale_after_s``) or
     outside the sensor's physical range [-tol, full scale) is replaced by the estimate from the
     Hall-sensor distance, ``F_c ~= F_my(h) - m g`` (exact at rest), low-pass filtered, and the
     block outputs ``force_fallback = 1``;
  5. lateral decoupling: ``|x_s - x| > decoupling_offset_m`` or the offset beyond
     ``decoupling_peak_fraction`` of the offset of peak lateral pull at the current h (beyond
     that peak the lateral pull falls as the capsule lags: it is left behind) raises
     ``decoupled = 1`` (latched) and the motion-plan block stops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.optimize import brentq, minimize_scalar

from lapcam.models.capsule import CapsuleParams
from lapcam.models.magnet import MagnetParams, build_magnet
from lapcam.models.errors import ParameterError


# --------------------------------------------------------------------------------------------
# Magnet model helpers: pull, stiffness, inverse, lateral peak
# --------------------------------------------------------------------------------------------

class MagnetModel:
    """The plant's magnet model (``lapcam.models.magnet.build_magnet``) evaluated numerically.

    ``pull_N(h)``: coaxial vertical pull F_my(h) [N]; ``stiffness_N_per_m(h)``: ``-dF_my/dh``
    (CasADi derivative); ``distance_for_pull_m(F)``: h with F_my(h) = F (brentq, F_my falls
    monotonically with h); ``lateral_peak_offset_m(h)``: the offset |x_s - x| of greatest lateral
    pull at distance h.
    """

    def __init__(self, params: MagnetParams | None = None):
        self.params = MagnetParams() if params is None else params
        model = build_magnet(self.params)
        dx, h = ca.SX.sym("dx"), ca.SX.sym("h")
        u = ca.SX.zeros(model.u.numel())
        u[model.index("inputs", "magnet.dx")] = dx
        u[model.index("inputs", "magnet.h")] = h
        _, y = model.function()(ca.SX(0, 1), u, ca.DM(model.p0()))
        F_y = y[model.index("outputs", "magnet.F_y")]
        F_x = y[model.index("outputs", "magnet.F_x")]
        self._pull = ca.Function("pull", [h], [ca.substitute(F_y, dx, 0)])
        self._stiff = ca.Function("stiffness", [h], [-ca.substitute(ca.jacobian(F_y, h), dx, 0)])
        self._lateral = ca.Function("lateral", [dx, h], [F_x])
        self.h_min_m, self.h_max_m = self.params.h_min_m, self.params.h_max_m

    def pull_N(self, h_m: float) -> float:
        return float(self._pull(h_m))

    def stiffness_N_per_m(self, h_m: float) -> float:
        return float(self._stiff(h_m))

    def distance_for_pull_m(self, F_N: float) -> float:
        lo, hi = self.h_min_m * (1 + 1e-9), min(self.h_max_m, 1.0) * (1 - 1e-9)
        if not self.pull_N(hi) < F_N < self.pull_N(lo):
            raise ParameterError(f"MagnetModel: no distance in [{lo}, {hi}] m gives a pull of "
                                 f"{F_N} N")
        return brentq(lambda h: self.pull_N(h) - F_N, lo, hi, xtol=1e-12, rtol=1e-12)

    def lateral_peak_offset_m(self, h_m: float) -> float:
        """Offset dx > 0 [m] at which the lateral pull towards the stator is greatest."""
        res = minimize_scalar(lambda d: -abs(float(self._lateral(d, h_m))), bounds=(1e-6, 2 * h_m),
                              method="bounded", options={"xatol": 1e-7})
        return float(res.x)


# --------------------------------------------------------------------------------------------
# Control law
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PidGains:
    """PID gains on the force excess: Kp [m/N], Ki [m/(N.s)], Kd [m.s/N], filter Tf [s], Ts [s]."""

    kp_m_per_N: float
    ki_m_per_Ns: float
    kd_m_s_per_N: float = 0.0
    derivative_filter_s: float = 0.02
    sample_time_s: float = 0.01

    def __post_init__(self):
        for name in ("kp_m_per_N", "ki_m_per_Ns", "kd_m_s_per_N"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"PidGains.{name} must be finite and >= 0, got {v}")
        for name in ("derivative_filter_s", "sample_time_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"PidGains.{name} must be finite and > 0, got {v}")

    def transfer_function(self):
        """``C(z)`` of the law (module docstring) as a python-control discrete TransferFunction."""
        import control as ct
        Ts, Tf = self.sample_time_s, self.derivative_filter_s
        z = ct.tf([1.0, 0.0], [1.0], Ts)
        C = self.kp_m_per_N + self.ki_m_per_Ns * Ts / (z - 1)
        if self.kd_m_s_per_N > 0:
            C = C + self.kd_m_s_per_N * (z - 1) / ((Tf + Ts) * z - Tf)
        return C

    def frequency_response(self, omega_rad_per_s) -> np.ndarray:
        """``C(e^{j w Ts})`` evaluated directly (complex array)."""
        z = np.exp(1j * np.asarray(omega_rad_per_s) * self.sample_time_s)
        Ts, Tf = self.sample_time_s, self.derivative_filter_s
        return (self.kp_m_per_N + self.ki_m_per_Ns * Ts / (z - 1)
                + self.kd_m_s_per_N * (z - 1) / ((Tf + Ts) * z - Tf))


class PidLaw:
    """The velocity-form PID with gain schedule, range and rate limits (module docstring).

    ``update(e, s, u_lo, u_hi)`` returns the new command u [m]; ``u_prev`` is the held (limited)
    command, ``track(u)`` makes the law continue from an externally imposed command (safety
    override) without a bump.
    """

    def __init__(self, gains: PidGains, u0_m: float, rate_limit_m_per_s: float):
        self.gains = gains
        self.rate_limit_m_per_s = float(rate_limit_m_per_s)
        self.u0_m = float(u0_m)
        self.reset()

    def reset(self):
        self.u_prev = self.u0_m
        self.e_prev = 0.0
        self.I = 0.0
        self.Dd = 0.0
        self.v_prev = 0.0

    def update(self, e_N: float, schedule: float = 1.0, u_lo_m: float = -math.inf,
               u_hi_m: float = math.inf) -> float:
        g = self.gains
        Ts, Tf = g.sample_time_s, g.derivative_filter_s
        self.I += g.ki_m_per_Ns * Ts * self.e_prev
        self.Dd = (Tf * self.Dd + g.kd_m_s_per_N * (e_N - self.e_prev)) / (Tf + Ts)
        v = g.kp_m_per_N * e_N + self.I + self.Dd
        du = schedule * (v - self.v_prev)
        step = self.rate_limit_m_per_s * Ts
        du = min(max(du, -step), step)
        u = min(max(self.u_prev + du, u_lo_m), u_hi_m)
        self.u_prev, self.e_prev, self.v_prev = u, e_N, v
        return u

    def track(self, u_m: float):
        self.u_prev = float(u_m)


# --------------------------------------------------------------------------------------------
# Safety layer
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SafetyConfig:
    """Interlock settings (SI). ``weight_N`` is the capsule's m g; ``fall_margin_m`` is kept
    between the predicted distance and the fall distance (Hall noise 0.5 mm: 4 sigma);
    ``sensor_min_N``/``sensor_full_scale_N`` the force sensor's physical range (two FlexiForce
    A101 of 4.4 N summed; a reading at or above full scale is saturated, below the minimum is
    impossible); ``stale_after_s`` the age at which a force sample is stale; ``fallback_filter_s``
    the low-pass time constant of the Hall distance used for the estimate and the schedule;
    ``backoff_above_N`` the force above which the gap opens at full rate (default F_max)."""

    F_min_N: float = 0.5
    F_max_N: float = 5.0
    D_min_m: float = 0.0
    D_max_m: float = 0.060
    rate_limit_m_per_s: float = 0.030
    weight_N: float = CapsuleParams().weight_N
    fall_margin_m: float = 0.002
    sensor_min_N: float = -0.1
    sensor_full_scale_N: float = 8.8
    stale_after_s: float = 0.025
    fallback_filter_s: float = 0.05
    backoff_above_N: float | None = None
    decoupling_offset_m: float = 0.010
    decoupling_peak_fraction: float = 0.8

    def __post_init__(self):
        for name in ("F_min_N", "F_max_N", "rate_limit_m_per_s", "weight_N", "sensor_full_scale_N",
                     "stale_after_s", "fallback_filter_s", "decoupling_offset_m",
                     "decoupling_peak_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ParameterError(f"SafetyConfig.{name} must be a finite number > 0, got {v!r}")
        if not self.F_min_N < self.F_max_N:
            raise ParameterError(f"SafetyConfig: F_min_N ({self.F_min_N}) must be below F_max_N "
                                 f"({self.F_max_N})")
        if not 0 <= self.D_min_m < self.D_max_m:
            raise ParameterError(f"SafetyConfig: need 0 <= D_min_m < D_max_m, got "
                                 f"{self.D_min_m}, {self.D_max_m}")
        if self.fall_margin_m < 0:
            raise ParameterError(f"SafetyConfig.fall_margin_m must be >= 0, got "
                                 f"{self.fall_margin_m}")

    @property
    def backoff_N(self) -> float:
        return self.F_max_N if self.backoff_above_N is None else float(self.backoff_above_N)


@dataclass
class SafetyDecision:
    """One step's result: the command [m], the force used [N] and which interlocks acted."""

    D_cmd_m: float
    force_used_N: float
    fallback: bool
    fall_limited: bool
    damage_limited: bool
    backoff: bool
    range_limited: bool
    D_upper_m: float
    D_lower_m: float


class SafetyLayer:
    """The interlocks of the module docstring, as pure functions of the measurements.

    Fall prevention: ``F_my(h_pred) >= m g + F_min`` with ``h_pred = h_meas + (D - D_now)``,
    F_my falling with h, is ``D <= D_now + h_fall - h_meas - margin`` where
    ``F_my(h_fall) = m g + F_min``. Damage prevention through the model likewise:
    ``D >= D_now + h_damage - h_meas`` with ``F_my(h_damage) = m g + F_max``. Both assume the
    rest relation ``F_c = F_my(h) - m g`` (the capsule's inertia is negligible at these rates).
    """

    def __init__(self, config: SafetyConfig | None = None, magnet: MagnetModel | None = None):
        self.config = SafetyConfig() if config is None else config
        self.magnet = MagnetModel() if magnet is None else magnet
        c = self.config
        self.h_fall_m = self.magnet.distance_for_pull_m(c.weight_N + c.F_min_N)
        self.h_damage_m = self.magnet.distance_for_pull_m(c.weight_N + c.F_max_N)
        h_ref = 0.05
        # the dipole field's shape scales with h (the table model keeps the dipole's shape)
        self.peak_offset_per_h = self.magnet.lateral_peak_offset_m(h_ref) / h_ref

    # -- sensors ----------------------------------------------------------------------------
    def force_valid(self, F_N: float, age_s: float) -> bool:
        """A force reading is usable if finite, fresh and inside the sensor's physical range."""
        c = self.config
        return bool(math.isfinite(F_N) and math.isfinite(age_s) and age_s <= c.stale_after_s
                    and c.sensor_min_N <= F_N < c.sensor_full_scale_N)

    def hall_force_N(self, h_m: float) -> float:
        """Contact force estimated from the distance at rest: ``F_c = F_my(h) - m g`` [N]."""
        return self.magnet.pull_N(h_m) - self.config.weight_N

    # -- bounds -----------------------------------------------------------------------------
    def D_upper_m(self, h_meas_m: float, D_now_m: float) -> float:
        return D_now_m + self.h_fall_m - h_meas_m - self.config.fall_margin_m

    def D_lower_m(self, h_meas_m: float, D_now_m: float) -> float:
        return D_now_m + self.h_damage_m - h_meas_m

    def limit(self, D_request_m: float, D_prev_cmd_m: float, D_now_m: float, h_meas_m: float,
              force_N: float, fallback: bool, sample_time_s: float) -> SafetyDecision:
        """Apply the interlocks to the controller's request (module docstring, priorities)."""
        c = self.config
        D = D_request_m
        hi, lo = self.D_upper_m(h_meas_m, D_now_m), self.D_lower_m(h_meas_m, D_now_m)
        fall = damage = backoff = False
        if math.isfinite(h_meas_m):
            if D < lo:
                D, damage = lo, True
            if D > hi:                 # fall prevention wins over damage prevention
                D, fall = hi, True
        if force_N > c.backoff_N:
            opened = D_prev_cmd_m + c.rate_limit_m_per_s * sample_time_s
            if D < opened:
                D, backoff = opened, True
        ranged = not c.D_min_m <= D <= c.D_max_m
        D = min(max(D, c.D_min_m), c.D_max_m)
        return SafetyDecision(D, force_N, fallback, fall, damage, backoff, ranged, hi, lo)

    def decoupled(self, x_s_m: float, x_m: float, h_m: float) -> bool:
        """Capsule left behind: offset beyond the fixed threshold or near the peak of the lateral
        pull (beyond it the pull weakens as the offset grows)."""
        off = abs(x_s_m - x_m)
        c = self.config
        return bool(off > c.decoupling_offset_m
                    or (math.isfinite(h_m) and off > c.decoupling_peak_fraction
                        * self.peak_offset_per_h * h_m))


# --------------------------------------------------------------------------------------------
# Blocks for the co-simulation master
# --------------------------------------------------------------------------------------------

def _positive(owner, name, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value <= 0:
        raise ParameterError(f"{owner}.{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _intervals(owner, name, spec):
    """[[t_start_s, t_end_s], ...] (or with a third entry) validated."""
    out = []
    for i, item in enumerate(spec or ()):
        if not isinstance(item, (list, tuple)) or len(item) < 2 or not item[0] < item[1]:
            raise ParameterError(f"{owner}.{name}[{i}] must be [t_start_s, t_end_s, ...] with "
                                 f"t_start_s < t_end_s, got {item!r}")
        out.append((float(item[0]), float(item[1])) + tuple(item[2:]))
    return tuple(out)


class ForceSensor:
    """Two FlexiForce A101 on the shell, summed (DESIGN.md 2.5), sampled every ``sample_time_s``.

    Reading = play-operator hysteresis of the gain-scaled, drifting force, plus white noise,
    clipped to the physical range [0, full scale]::

        F_g = F (1 + gain_error) (1 + drift_per_decade log10(1 + t / 1 s))
        p   = clip(p, F_g - w, F_g + w),   w = hysteresis_N / 2     (lagging branch)
        y   = clip(p + N(0, sigma^2), 0, full_scale)

    ``gain_error=None`` draws it uniformly from +-max_gain_error with the seed. ``dropouts``:
    [[t0, t1, "nan"|"stale"], ...] (NaN output, or the last value and its time held);
    ``noise_bursts``: [[t0, t1, sigma_N], ...]. Outputs ``<name>.F_c`` [N] and ``<name>.t_sample``
    [s] (time of the reading: held during a stale dropout).
    """

    def __init__(self, name: str = "force_sensor", sample_time_s: float = 0.01,
                 force_input: str = "plant.F_c", noise_sigma_N: float = 0.02,
                 gain_error: float | None = None, max_gain_error: float = 0.03,
                 hysteresis_N: float = 0.045 * 8.8, drift_per_decade: float = 0.0,
                 full_scale_N: float = 8.8, seed: int = 1, dropouts=(), noise_bursts=()):
        self.name = name
        self.sample_time_s = _positive("ForceSensor", "sample_time_s", sample_time_s)
        self.inputs = (force_input,)
        self.outputs = (f"{name}.F_c", f"{name}.t_sample")
        self.units = {self.outputs[0]: "N", self.outputs[1]: "s"}
        for key, v in (("noise_sigma_N", noise_sigma_N), ("max_gain_error", max_gain_error),
                       ("hysteresis_N", hysteresis_N), ("drift_per_decade", drift_per_decade)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise ParameterError(f"ForceSensor.{key} must be a finite number >= 0, got {v!r}")
        self.sigma, self.max_gain_error = float(noise_sigma_N), float(max_gain_error)
        self.hysteresis_N, self.drift = float(hysteresis_N), float(drift_per_decade)
        self.full_scale_N = _positive("ForceSensor", "full_scale_N", full_scale_N)
        self._gain_error_arg = gain_error
        self.seed = int(seed)
        self.dropouts = _intervals("ForceSensor", "dropouts", dropouts)
        for d in dropouts or ():
            if len(d) > 2 and d[2] not in ("nan", "stale"):
                raise ParameterError(f"ForceSensor.dropouts: mode must be 'nan' or 'stale', "
                                     f"got {d[2]!r}")
        self._modes = tuple((d[2] if len(d) > 2 else "nan") for d in dropouts or ())
        self.noise_bursts = _intervals("ForceSensor", "noise_bursts", noise_bursts)
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.gain_error = float(self.rng.uniform(-self.max_gain_error, self.max_gain_error)) \
            if self._gain_error_arg is None else float(self._gain_error_arg)
        self._play = None
        self._last = (math.nan, math.nan)

    def step(self, t_s: float, inputs: dict[str, float]) -> dict[str, float]:
        F = float(inputs[self.inputs[0]])
        Fg = F * (1.0 + self.gain_error) * (1.0 + self.drift * math.log10(1.0 + t_s))
        w = 0.5 * self.hysteresis_N
        self._play = Fg if self._play is None else min(max(self._play, Fg - w), Fg + w)
        sigma = self.sigma
        for (t0, t1, *rest) in self.noise_bursts:
            if t0 <= t_s < t1:
                sigma = float(rest[0]) if rest else sigma
        y = min(max(self._play + sigma * self.rng.standard_normal(), 0.0), self.full_scale_N)
        for (t0, t1, *_), mode in zip(self.dropouts, self._modes):
            if t0 <= t_s < t1:
                if mode == "nan":
                    return {self.outputs[0]: math.nan, self.outputs[1]: t_s}
                return {self.outputs[0]: self._last[0], self.outputs[1]: self._last[1]}
        self._last = (y, t_s)
        return {self.outputs[0]: y, self.outputs[1]: t_s}


class HallSensor:
    """Stator-rotor distance h from the Hall-effect sensors: ``h + N(0, sigma^2)`` every 7 ms
    (DESIGN.md 2.5: sigma 0.5 mm). Output ``<name>.h`` [m]."""

    def __init__(self, name: str = "hall", sample_time_s: float = 0.007,
                 distance_input: str = "plant.h", noise_sigma_m: float = 0.5e-3, seed: int = 2):
        self.name = name
        self.sample_time_s = _positive("HallSensor", "sample_time_s", sample_time_s)
        self.inputs = (distance_input,)
        self.outputs = (f"{name}.h",)
        self.units = {self.outputs[0]: "m"}
        if not (isinstance(noise_sigma_m, (int, float)) and noise_sigma_m >= 0):
            raise ParameterError(f"HallSensor.noise_sigma_m must be >= 0, got {noise_sigma_m!r}")
        self.sigma, self.seed = float(noise_sigma_m), int(seed)
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def step(self, t_s, inputs):
        return {self.outputs[0]: float(inputs[self.inputs[0]])
                + self.sigma * self.rng.standard_normal()}


class Arm:
    """Robot arm on the stator gap (DESIGN.md 2.5): ``D'' = w^2 (D_cmd - D) - 2 zeta w D'``
    (4 Hz, zeta 0.8), the command held between steps: the exact linear response (closed form
    of the matrix exponential), the move since the step clipped to the rate limit, the speed
    to +-rate and D kept in [D_min, D_max] (the limits act from each step: keep
    ``sample_time_s`` short against 1/w = 40 ms). Outputs ``<name>.D`` [m] and
    ``<name>.D_rate`` [m/s] at the steps; :meth:`trajectory` gives them in between."""

    def __init__(self, name: str = "arm", sample_time_s: float = 0.001,
                 command_input: str = "controller.D_cmd", D0_m: float = 0.010,
                 natural_frequency_Hz: float = 4.0, damping: float = 0.8,
                 rate_limit_m_per_s: float = 0.030, D_min_m: float = 0.0, D_max_m: float = 0.060):
        self.name = name
        self.sample_time_s = _positive("Arm", "sample_time_s", sample_time_s)
        self.inputs = (command_input,)
        self.outputs = (f"{name}.D", f"{name}.D_rate")
        self.units = {self.outputs[0]: "m", self.outputs[1]: "m/s"}
        self.wn = 2 * math.pi * _positive("Arm", "natural_frequency_Hz", natural_frequency_Hz)
        self.zeta = _positive("Arm", "damping", damping)
        self.rate = _positive("Arm", "rate_limit_m_per_s", rate_limit_m_per_s)
        if not D_min_m <= D0_m <= D_max_m:
            raise ParameterError(f"Arm: need D_min_m <= D0_m <= D_max_m, got {D_min_m}, {D0_m}, "
                                 f"{D_max_m}")
        self.D0, self.D_min, self.D_max = float(D0_m), float(D_min_m), float(D_max_m)
        self.reset()

    def reset(self):
        self.D, self.v, self._t, self._cmd = self.D0, 0.0, None, self.D0

    def _free_response(self, e0: float, v0: float, s: float) -> tuple[float, float]:
        """``(e(s), e'(s))`` of ``e'' + 2 zeta w e' + w^2 e = 0`` from ``(e0, v0)``: the closed
        form (under-, critically or over-damped) of the matrix exponential of the arm's linear
        dynamics, e = D - D_cmd with the command held."""
        w, z = self.wn, self.zeta
        decay = math.exp(-z * w * s)
        if z < 1.0:
            wd = w * math.sqrt(1.0 - z * z)
            c, sn = math.cos(wd * s), math.sin(wd * s) / wd
        elif z > 1.0:
            wd = w * math.sqrt(z * z - 1.0)
            c, sn = math.cosh(wd * s), math.sinh(wd * s) / wd
        else:
            c, sn = 1.0, s
        return (decay * (e0 * c + (v0 + z * w * e0) * sn),
                decay * (v0 * c - (w * w * e0 + z * w * v0) * sn))

    def state_after(self, s: float, D: float | None = None, v: float | None = None,
                    cmd: float | None = None) -> tuple[float, float]:
        """``(D, D')`` a time ``s`` >= 0 after a step at state ``(D, v)`` (default: the last
        step's) under the command ``cmd`` held since (default: the last one): the linear
        response, its move clipped to +-rate * s and its speed to +-rate, D kept in
        [D_min, D_max] (speed 0 there). Continuous in s (at s = 0 it is the state at the step),
        so :meth:`trajectory` is a continuous signal; at s = the sample interval it is the
        state the next step starts from."""
        D = self.D if D is None else D
        v = self.v if v is None else v
        cmd = self._cmd if cmd is None else cmd
        e, v = self._free_response(D - cmd, v, s)
        move = min(max(cmd + e - D, -self.rate * s), self.rate * s)
        D, v = D + move, min(max(v, -self.rate), self.rate)
        if not self.D_min <= D <= self.D_max:
            D, v = min(max(D, self.D_min), self.D_max), 0.0
        return D, v

    def trajectory(self) -> tuple:
        """The arm's position [m] and speed [m/s] as functions of time ``t`` >= the last step,
        under the command taken there, for the co-simulation master to evaluate until the next
        step (the arm's exact continuous motion instead of a jump of D at every step, which
        would make the stiff solver resolve a contact transient after every step)."""
        t0 = self._t if self._t is not None else 0.0
        D, v, cmd = self.D, self.v, self._cmd          # frozen: the arm steps on later
        last = [None, None]

        def state(t):
            if last[0] != t:
                last[0], last[1] = t, self.state_after(max(t - t0, 0.0), D, v, cmd)
            return last[1]
        return (lambda t: state(t)[0]), (lambda t: state(t)[1])

    def step(self, t_s, inputs):
        if self._t is not None and t_s > self._t:
            # the command held since the last step drives the arm over [t_prev, t]
            self.D, self.v = self.state_after(t_s - self._t)
        cmd = float(inputs[self.inputs[0]])
        if math.isfinite(cmd):
            self._cmd = cmd
        self._t = t_s
        return {self.outputs[0]: self.D, self.outputs[1]: self.v}


class MotionPlan:
    """Stator lateral position and yaw against time (linear interpolation of tables), frozen
    where it is when ``stop_input`` (the controller's ``decoupled`` flag) becomes 1.
    Outputs ``<name>.x_s`` [m] and ``<name>.psi_s`` [rad]."""

    def __init__(self, name: str = "plan", sample_time_s: float = 0.01,
                 time_s=(0.0,), x_s_m=(0.0,), psi_s_rad=(0.0,),
                 stop_input: str | None = "controller.decoupled"):
        self.name = name
        self.sample_time_s = _positive("MotionPlan", "sample_time_s", sample_time_s)
        self.t = np.asarray(time_s, dtype=float)
        self.x = np.asarray(x_s_m, dtype=float)
        self.psi = np.asarray(psi_s_rad, dtype=float)
        if not (self.t.ndim == 1 and self.t.size == self.x.size == self.psi.size
                and np.all(np.diff(self.t) > 0)):
            raise ParameterError("MotionPlan: time_s, x_s_m and psi_s_rad must be lists of the "
                                 "same length with increasing times")
        self.inputs = (stop_input,) if stop_input else ()
        self.outputs = (f"{name}.x_s", f"{name}.psi_s")
        self.units = {self.outputs[0]: "m", self.outputs[1]: "rad"}
        self.reset()

    def reset(self):
        self.stopped_at = None

    def step(self, t_s, inputs):
        if self.inputs and inputs.get(self.inputs[0], 0.0) >= 0.5 and self.stopped_at is None:
            self.stopped_at = t_s
        tt = t_s if self.stopped_at is None else self.stopped_at
        return {self.outputs[0]: float(np.interp(tt, self.t, self.x)),
                self.outputs[1]: float(np.interp(tt, self.t, self.psi))}

    def trajectory(self) -> tuple:
        """x_s [m] and psi_s [rad] as functions of time until the next step: the tables
        themselves (the stator moves continuously), or constants once stopped."""
        if self.stopped_at is not None:
            x, psi = (float(np.interp(self.stopped_at, tab_t, tab)) for tab_t, tab in
                      ((self.t, self.x), (self.t, self.psi)))
            return (lambda t: x), (lambda t: psi)
        tab_t, tab_x, tab_psi = self.t, self.x, self.psi
        return (lambda t: float(np.interp(t, tab_t, tab_x))), \
            (lambda t: float(np.interp(t, tab_t, tab_psi)))


def _load_design(path) -> dict:
    import json
    from pathlib import Path
    p = Path(path)
    if not p.is_file():
        from lapcam.models.errors import DataError
        raise DataError("controller design not found; run `lapcam design` first", file=str(p))
    return json.loads(p.read_text())


class ForceController:
    """The force controller with its safety layer as one block (module docstring).

    Gains, set point, limits and schedule come from ``design`` (``results/controller/
    controller.json``) unless given. Inputs: the force sensor's reading and sample time, the
    Hall distance, the arm's position D, the stator's and capsule's lateral positions.
    Outputs (``<name>.``): ``D_cmd`` [m] (applied ``computation_delay_samples`` later),
    ``F_used`` [N], ``fallback``, ``fall_limited``, ``damage_limited``, ``backoff``,
    ``decoupled`` (0/1 flags).
    """

    FLAGS = ("fallback", "fall_limited", "damage_limited", "backoff", "decoupled")

    def __init__(self, name: str = "controller", design: str | None = None,
                 sample_time_s: float | None = None, set_point_N: float | None = None,
                 kp_m_per_N: float | None = None, ki_m_per_Ns: float | None = None,
                 kd_m_s_per_N: float = 0.0, derivative_filter_s: float = 0.02,
                 h_ref_m: float | None = None, computation_delay_samples: int | None = None,
                 D0_m: float = 0.010, schedule_limits=(0.2, 5.0),
                 force_input: str = "force_sensor.F_c",
                 force_time_input: str = "force_sensor.t_sample", hall_input: str = "hall.h",
                 arm_input: str = "arm.D", x_s_input: str | None = "plan.x_s",
                 x_input: str | None = "plant.x", safety: dict | None = None,
                 magnet: MagnetModel | None = None):
        doc = _load_design(design) if design else {}
        ctl = doc.get("controller", {})
        lim = doc.get("limits", {})

        def pick(value, key, where=ctl):
            if value is not None:
                return value
            if key not in where:
                raise ParameterError(f"ForceController: {key} is needed (give it, or a design "
                                     f"file that has it)")
            return where[key]

        Ts = float(pick(sample_time_s, "sample_time_s"))
        self.gains = PidGains(float(pick(kp_m_per_N, "kp_m_per_N")),
                              float(pick(ki_m_per_Ns, "ki_m_per_Ns")),
                              float(ctl.get("kd_m_s_per_N", kd_m_s_per_N)),
                              float(ctl.get("derivative_filter_s", derivative_filter_s)), Ts)
        self.set_point_N = float(pick(set_point_N, "set_point_N", doc if design else {}))
        self.delay = int(pick(computation_delay_samples, "computation_delay_samples"))
        sched = ctl.get("gain_schedule", {})
        self.h_ref_m = float(h_ref_m if h_ref_m is not None else sched.get("h_ref_m", 0.051))
        safety_kw = {k: lim[k] for k in ("F_min_N", "F_max_N", "D_min_m", "D_max_m") if k in lim}
        if "arm_rate_limit_m_per_s" in lim:
            safety_kw["rate_limit_m_per_s"] = lim["arm_rate_limit_m_per_s"]
        safety_kw.update(safety or {})
        self.safety = SafetyLayer(SafetyConfig(**safety_kw), magnet)
        c = self.safety.config
        if not c.D_min_m <= D0_m <= c.D_max_m:
            raise ParameterError(f"ForceController: D0_m {D0_m} outside [{c.D_min_m}, "
                                 f"{c.D_max_m}]")
        self.D0_m = float(D0_m)
        self.schedule_limits = tuple(float(v) for v in schedule_limits)
        self.k_ref = self.safety.magnet.stiffness_N_per_m(self.h_ref_m)
        self.name, self.sample_time_s = name, Ts
        ins = [force_input, force_time_input, hall_input, arm_input]
        if x_s_input and x_input:
            ins += [x_s_input, x_input]
        self.inputs = tuple(ins)
        self.outputs = tuple(f"{name}.{s}" for s in ("D_cmd", "F_used") + self.FLAGS)
        self.units = {o: "1" for o in self.outputs}
        self.units[f"{name}.D_cmd"], self.units[f"{name}.F_used"] = "m", "N"
        self.law = PidLaw(self.gains, self.D0_m, c.rate_limit_m_per_s)
        self.reset()

    def reset(self):
        self.law.reset()
        self._h_f = math.nan
        self._t_prev = None
        self._queue = [self.D0_m] * self.delay
        self._decoupled = False

    def step(self, t_s, inputs):
        F, t_F, h, D_now = (float(inputs[n]) for n in self.inputs[:4])
        dt = self.sample_time_s if self._t_prev is None else t_s - self._t_prev
        self._t_prev = t_s
        if math.isfinite(h):
            a = dt / (self.safety.config.fallback_filter_s + dt)
            self._h_f = h if not math.isfinite(self._h_f) else self._h_f + a * (h - self._h_f)
        h_use = self._h_f
        valid = self.safety.force_valid(F, t_s - t_F)
        if valid:
            F_used = F
        elif math.isfinite(h_use):
            F_used = self.safety.hall_force_N(h_use)
        else:
            F_used = math.nan
        lo_s, hi_s = self.schedule_limits
        s = 1.0
        if math.isfinite(h_use):
            s = min(max(self.k_ref / self.safety.magnet.stiffness_N_per_m(h_use), lo_s), hi_s)
        prev = self.law.u_prev
        if math.isfinite(F_used):
            request = self.law.update(F_used - self.set_point_N, s,
                                      self.safety.config.D_min_m, self.safety.config.D_max_m)
        else:                    # nothing to go on: hold the last command
            request = prev
        decision = self.safety.limit(request, prev, D_now, h_use,
                                     F_used if math.isfinite(F_used) else 0.0, not valid,
                                     self.sample_time_s)
        self.law.track(decision.D_cmd_m)
        if len(self.inputs) == 6:
            x_s, x = float(inputs[self.inputs[4]]), float(inputs[self.inputs[5]])
            if self.safety.decoupled(x_s, x, h_use):
                self._decoupled = True
        if self._queue:
            out_cmd = self._queue[0]
            self._queue = self._queue[1:] + [decision.D_cmd_m]
        else:
            out_cmd = decision.D_cmd_m
        n = self.name
        return {f"{n}.D_cmd": out_cmd, f"{n}.F_used": F_used,
                f"{n}.fallback": float(decision.fallback),
                f"{n}.fall_limited": float(decision.fall_limited),
                f"{n}.damage_limited": float(decision.damage_limited),
                f"{n}.backoff": float(decision.backoff),
                f"{n}.decoupled": float(self._decoupled)}


class ForceControlLoop:
    """Hall sensor, force controller with safety layer, arm and motion plan as ONE block.

    The co-simulation master orders blocks by what they read at the same instant, through the
    FMUs' direct feedthrough, and rejects cycles. Here every path is a cycle: the Hall distance
    ``plant.h = H + D + e_s + e_r - delta`` depends directly on the arm's D, the controller
    reads the Hall distance and the arm reads the controller, and the plan reads the
    controller's decoupling flag while the controller reads the plan's x_s. Physically there is
    no loop (the arm's position and the plan's output are states: they depend on past
    commands only), so this block runs the four at their own rates inside, on a base tick:
    at each tick, in this order, the plan (with the flag of the last controller step), the Hall
    sensor, the controller (with the arm's current D) and the arm (integrating the command it
    held over the last tick, then taking the new one). A sub-block is due when ``t`` reaches its
    next sample instant (instants quantised to the tick: the Hall's 7 ms become ticks).

    Keyword groups are passed to the parts: ``hall``, ``controller``, ``arm``, ``plan`` (dicts
    of their constructor arguments; the names and the signals between them are set here).
    Outputs: the controller's, ``<name>.h_meas``, ``<name>.D``, ``<name>.D_rate``,
    ``<name>.x_s``, ``<name>.psi_s``. With ``continuous_motion`` (default) ``<name>.D``,
    ``<name>.D_rate``, ``<name>.x_s`` and ``<name>.psi_s`` are trajectories until the next
    tick (:meth:`Arm.trajectory`, :meth:`MotionPlan.trajectory`; the master evaluates them at
    every solver stage), so the plant sees the arm and the stator move continuously, as they
    do; without, they are held from tick to tick (D and x_s jump at every tick, and the stiff
    solver resolves a contact transient after each jump: ~5x the steps).
    """

    def __init__(self, name: str = "loop", tick_s: float = 0.001, hall: dict | None = None,
                 controller: dict | None = None, arm: dict | None = None,
                 plan: dict | None = None, force_input: str = "force_sensor.F_c",
                 force_time_input: str = "force_sensor.t_sample",
                 distance_input: str = "plant.h", x_input: str = "plant.x",
                 hold_gap: bool = False, continuous_motion: bool = True):
        self.name = name
        if not isinstance(continuous_motion, bool):
            raise ParameterError(f"ForceControlLoop: continuous_motion must be true or false, "
                                 f"got {continuous_motion!r}")
        self.continuous_motion = continuous_motion
        self.sample_time_s = _positive("ForceControlLoop", "tick_s", tick_s)
        n = name
        self.hall = HallSensor(name=f"{n}_hall", distance_input=distance_input, **(hall or {}))
        ctl = dict(controller or {})
        D0 = ctl.get("D0_m", 0.010)
        self.controller = ForceController(
            name=n, force_input=force_input, force_time_input=force_time_input,
            hall_input=f"{n}_hall.h", arm_input=f"{n}_arm.D", x_s_input=f"{n}_plan.x_s",
            x_input=x_input, **ctl)
        arm_kw = dict(arm or {})
        arm_kw.setdefault("D0_m", D0)
        self.arm = Arm(name=f"{n}_arm", command_input=f"{n}.D_cmd", **arm_kw)
        self.plan = MotionPlan(name=f"{n}_plan", stop_input=f"{n}.decoupled", **(plan or {}))
        self.hold_gap = bool(hold_gap)      # open loop: D held at D0, no interlock, no plan stop
        self.inputs = (force_input, force_time_input, distance_input, x_input)
        self.outputs = self.controller.outputs + tuple(
            f"{n}.{s}" for s in ("h_meas", "D", "D_rate", "x_s", "psi_s"))
        self.units = dict(self.controller.units)
        self.units.update({f"{n}.h_meas": "m", f"{n}.D": "m", f"{n}.D_rate": "m/s",
                           f"{n}.x_s": "m", f"{n}.psi_s": "rad"})
        self.reset()

    def reset(self):
        for b in (self.hall, self.controller, self.arm, self.plan):
            b.reset()
        self._due = {b.name: 0.0 for b in (self.hall, self.controller, self.plan)}
        self._sig = {f"{self.name}.decoupled": 0.0, f"{self.name}.D_cmd": self.arm.D0}
        self._ctl_out = {o: 0.0 for o in self.controller.outputs}
        self._ctl_out[f"{self.name}.D_cmd"] = self.arm.D0
        self._ctl_out[f"{self.name}.F_used"] = math.nan

    def _is_due(self, block, t):
        if t + 1e-9 * self.sample_time_s >= self._due[block.name]:
            while self._due[block.name] <= t + 1e-9 * self.sample_time_s:
                self._due[block.name] += block.sample_time_s
            return True
        return False

    def step(self, t_s, inputs):
        sig = self._sig
        sig.update(inputs)
        if self._is_due(self.plan, t_s):
            plan_in = {f"{self.name}.decoupled": 0.0} if self.hold_gap else sig
            sig.update(self.plan.step(t_s, plan_in))
        if self._is_due(self.hall, t_s):
            sig.update(self.hall.step(t_s, sig))
        sig[f"{self.name}_arm.D"] = self.arm.D
        if self._is_due(self.controller, t_s):
            self._ctl_out = self.controller.step(t_s, sig)
            if self.hold_gap:
                self._ctl_out[f"{self.name}.D_cmd"] = self.arm.D0
            sig.update(self._ctl_out)
        sig.update(self.arm.step(t_s, sig))
        n = self.name
        out = dict(self._ctl_out)
        out.update({f"{n}.h_meas": sig.get(f"{n}_hall.h", math.nan),
                    f"{n}.D": sig[f"{n}_arm.D"], f"{n}.D_rate": sig[f"{n}_arm.D_rate"],
                    f"{n}.x_s": sig[f"{n}_plan.x_s"], f"{n}.psi_s": sig[f"{n}_plan.psi_s"]})
        if self.continuous_motion:
            out[f"{n}.D"], out[f"{n}.D_rate"] = self.arm.trajectory()
            out[f"{n}.x_s"], out[f"{n}.psi_s"] = self.plan.trajectory()
        return out
