"""Small discrete blocks for the co-simulation master (see ``cosim.DiscreteBlock``).

* :class:`SampleHold`: samples signals every ``sample_time_s`` and holds them (an ideal
  sensor: output ``<name>.<signal>`` for each input signal, zero-order hold).
* :class:`ProportionalForceController`: ``D_k = clip(D_0 + K_p (F_k - F_set), D_min, D_max)``
  [m] from the sampled contact force F_k [N] (a force above the set point pulls the stator
  away: D grows). The benchmark's closed-loop-sized block; the real controller is issue 5's.
"""

from __future__ import annotations

import math

from lapcam.pipeline.errors import ParameterError


class SampleHold:
    """Ideal sampler: ``<name>.<last part of the signal>`` = the signal at the last instant."""

    def __init__(self, name: str, sample_time_s: float, signals: list[str], units=None):
        if not signals:
            raise ParameterError(f"SampleHold {name!r}: needs at least one signal")
        self.name, self.sample_time_s = name, float(sample_time_s)
        self.inputs = tuple(signals)
        self.outputs = tuple(f"{name}.{s.split('.')[-1]}" for s in signals)
        if len(set(self.outputs)) != len(self.outputs):
            raise ParameterError(f"SampleHold {name!r}: signals {signals} end in the same name")
        self.units = dict(zip(self.outputs, units)) if units else {}

    def reset(self) -> None:
        pass

    def step(self, t_s: float, inputs: dict[str, float]) -> dict[str, float]:
        return {o: inputs[i] for i, o in zip(self.inputs, self.outputs)}


class ProportionalForceController:
    """``D = clip(D_0 + gain_m_per_N (F - F_set), D_min, D_max)``, output ``<name>.D`` [m]."""

    def __init__(self, name: str = "controller", sample_time_s: float = 0.01,
                 force_input: str = "plant.F_c", set_point_N: float = 2.0,
                 gain_m_per_N: float = 0.002, D0_m: float = 0.010, D_min_m: float = 0.0,
                 D_max_m: float = 0.060):
        for key, value in (("sample_time_s", sample_time_s), ("D0_m", D0_m)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ParameterError(f"ProportionalForceController.{key} must be > 0, got "
                                     f"{value!r}")
        if not D_min_m <= D0_m <= D_max_m:
            raise ParameterError(f"ProportionalForceController: need D_min_m <= D0_m <= "
                                 f"D_max_m, got {D_min_m}, {D0_m}, {D_max_m}")
        self.name, self.sample_time_s = name, float(sample_time_s)
        self.inputs = (force_input,)
        self.outputs = (f"{name}.D",)
        self.units = {f"{name}.D": "m"}
        self.set_point_N, self.gain = float(set_point_N), float(gain_m_per_N)
        self.D0, self.D_min, self.D_max = float(D0_m), float(D_min_m), float(D_max_m)

    def reset(self) -> None:
        pass

    def step(self, t_s: float, inputs: dict[str, float]) -> dict[str, float]:
        F = inputs[self.inputs[0]]
        D = self.D0 + self.gain * (F - self.set_point_N)
        return {self.outputs[0]: min(max(D, self.D_min), self.D_max)}
