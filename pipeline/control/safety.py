"""The safety layer applied to every command (range, fall and damage prevention, sensor fallback, lateral decoupling).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lapcam.models.capsule import CapsuleParams
from lapcam.models.errors import ParameterError
from lapcam.models.magnet_statics import MagnetModel


@dataclass(frozen=True)
class SafetyConfig:
    """Interlock settings (SI). ``weight_N`` is the capsule's m g; ``fall_margin_m`` is kept
    between the predicted distance and the fall distance (Hall noise 0.5 mm: 4 sigma);
    ``sensor_min_N``/``sensor_full_scale_N`` the force sensor's physical range (two FlexiForce
    A101 of 4.4 N summed; a reading at or above full scale is saturated, below the minimum is
    impossible); ``stale_after_s`` the age at which a force sample is stale; ``fallback_filter_s``
    the low-pass time constant of the Hall distance used for the estimate and the schedule;
    ``backoff_above_N`` the force above which the gap opens at full rate (default F_max).

    Damage cap: the gap is bounded so that the contact force predicted for the command stays
    at or below ``F_max_N - damage_margin_N`` (the margin covers the Hall noise left after
    the filter and the rest relation's error while moving); the prediction leads the wall's
    closing by ``damage_lead_s`` (the time from a Hall reading until the arm has followed a
    command: filter, sampling, computation delay, the arm's lag; set from the controller
    file by the force controller)."""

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
    damage_margin_N: float = 0.0
    damage_lead_s: float = 0.0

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
        for name in ("fall_margin_m", "damage_margin_N", "damage_lead_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise ParameterError(f"SafetyConfig.{name} must be a finite number >= 0, got "
                                     f"{v!r}")
        if not self.damage_margin_N < self.F_max_N - self.F_min_N:
            raise ParameterError(f"SafetyConfig.damage_margin_N ({self.damage_margin_N}) must be "
                                 f"below F_max_N - F_min_N ({self.F_max_N - self.F_min_N})")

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
        self.h_cap_m = self.magnet.distance_for_pull_m(c.weight_N + c.F_max_N
                                                       - c.damage_margin_N)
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

    def D_cap_m(self, h_predicted_m: float, D_now_m: float) -> float:
        """The damage cap: the smallest gap at which the force predicted from the distance
        ``h_predicted_m`` at ``D_now_m`` is at most ``F_max - damage_margin_N``."""
        return D_now_m + self.h_cap_m - h_predicted_m

    def limit(self, D_request_m: float, D_prev_cmd_m: float, D_now_m: float, h_meas_m: float,
              force_N: float, fallback: bool, sample_time_s: float,
              h_damage_est_m: float | None = None) -> SafetyDecision:
        """Apply the interlocks to the controller's request (module docstring, priorities).
        ``h_damage_est_m``: the distance at ``D_now_m`` that the damage cap predicts from
        (the force controller's lag-free, leading estimate; None or NaN: the damage bound
        on ``h_meas_m`` alone)."""
        c = self.config
        D = D_request_m
        hi, lo = self.D_upper_m(h_meas_m, D_now_m), self.D_lower_m(h_meas_m, D_now_m)
        if h_damage_est_m is not None and math.isfinite(h_damage_est_m):
            lo = max(lo, self.D_cap_m(h_damage_est_m, D_now_m))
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

