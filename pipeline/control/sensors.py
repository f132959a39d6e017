"""Sensor blocks: the FlexiForce contact-force sensor and the Hall-effect distance estimate (docs/models.md 2.5).
"""

from __future__ import annotations

import math

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.pipeline.control.arguments import intervals, positive


class ForceSensor:
    """Two FlexiForce A101 on the shell, summed (docs/models.md 2.5), sampled every ``sample_time_s``.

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
        self.sample_time_s = positive("ForceSensor", "sample_time_s", sample_time_s)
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
        self.full_scale_N = positive("ForceSensor", "full_scale_N", full_scale_N)
        self._gain_error_arg = gain_error
        self.seed = int(seed)
        self.dropouts = intervals("ForceSensor", "dropouts", dropouts)
        for d in dropouts or ():
            if len(d) > 2 and d[2] not in ("nan", "stale"):
                raise ParameterError(f"ForceSensor.dropouts: mode must be 'nan' or 'stale', "
                                     f"got {d[2]!r}")
        self._modes = tuple((d[2] if len(d) > 2 else "nan") for d in dropouts or ())
        self.noise_bursts = intervals("ForceSensor", "noise_bursts", noise_bursts)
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
    (docs/models.md 2.5: sigma 0.5 mm). Output ``<name>.h`` [m]."""

    def __init__(self, name: str = "hall", sample_time_s: float = 0.007,
                 distance_input: str = "plant.h", noise_sigma_m: float = 0.5e-3, seed: int = 2):
        self.name = name
        self.sample_time_s = positive("HallSensor", "sample_time_s", sample_time_s)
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

