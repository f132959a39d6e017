"""The robot arm on the stator gap D and the stator's motion plan, as discrete-time blocks (docs/models.md 2.5).
"""

from __future__ import annotations

import math

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.pipeline.control.arguments import positive


class Arm:
    """Robot arm on the stator gap (docs/models.md 2.5): ``D'' = w^2 (D_cmd - D) - 2 zeta w D'``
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
        self.sample_time_s = positive("Arm", "sample_time_s", sample_time_s)
        self.inputs = (command_input,)
        self.outputs = (f"{name}.D", f"{name}.D_rate")
        self.units = {self.outputs[0]: "m", self.outputs[1]: "m/s"}
        self.wn = 2 * math.pi * positive("Arm", "natural_frequency_Hz", natural_frequency_Hz)
        self.zeta = positive("Arm", "damping", damping)
        self.rate = positive("Arm", "rate_limit_m_per_s", rate_limit_m_per_s)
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
        self.sample_time_s = positive("MotionPlan", "sample_time_s", sample_time_s)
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

