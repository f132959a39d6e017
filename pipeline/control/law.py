"""The PID law in velocity form and its gains (the law the design analyses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from lapcam.models.errors import ParameterError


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

