"""Small discrete blocks for the co-simulation master (see
:class:`lapcam.pipeline.cosim.system.DiscreteBlock`).

* :class:`SampleHold`: samples signals every ``sample_time_s`` and holds them (an ideal
  sensor: output ``<name>.<signal>`` for each input signal, zero-order hold).
* :class:`ProportionalForceController`: ``D_k = clip(D_0 + K_p (F_k - F_set), D_min, D_max)``
  [m] from the sampled contact force F_k [N] (a force above the set point pulls the stator
  away: D grows). The benchmark's closed-loop-sized block, not the designed controller.
  With ``arm`` the command drives a robot arm (:class:`lapcam.pipeline.control.arm.Arm`) and
  the output is the arm's position, handed to the master as its continuous trajectory.
"""

from __future__ import annotations

import math

from lapcam.models.errors import ParameterError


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
    """``D = clip(D_0 + gain_m_per_N (F - F_set), D_min, D_max)``, output ``<name>.D`` [m].

    ``arm``: None (D jumps to the command at every sample), or the keyword arguments of an
    :class:`~lapcam.pipeline.control.arm.Arm` (``{}``: 4 Hz, damping 0.8, 30 mm/s) that the
    command drives; ``<name>.D`` is then the arm's position as a trajectory between samples,
    and ``<name>.D_cmd`` [m] and ``<name>.D_rate`` [m/s] are outputs too."""

    def __init__(self, name: str = "controller", sample_time_s: float = 0.01,
                 force_input: str = "plant.F_c", set_point_N: float = 2.0,
                 gain_m_per_N: float = 0.002, D0_m: float = 0.010, D_min_m: float = 0.0,
                 D_max_m: float = 0.060, arm: dict | None = None):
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
        self.arm = None
        if arm is not None:
            from lapcam.pipeline.control.arm import Arm
            if not isinstance(arm, dict):
                raise ParameterError(f"ProportionalForceController.arm must be a mapping of "
                                     f"Arm parameters, got {arm!r}")
            self.arm = Arm(name=f"{name}_arm", sample_time_s=self.sample_time_s,
                           command_input=f"{name}.D_cmd", D0_m=self.D0,
                           **{"D_min_m": self.D_min, "D_max_m": self.D_max, **arm})
            self.outputs += (f"{name}.D_cmd", f"{name}.D_rate")
            self.units.update({f"{name}.D_cmd": "m", f"{name}.D_rate": "m/s"})

    def reset(self) -> None:
        if self.arm is not None:
            self.arm.reset()

    def step(self, t_s: float, inputs: dict[str, float]) -> dict:
        F = inputs[self.inputs[0]]
        D = min(max(self.D0 + self.gain * (F - self.set_point_N), self.D_min), self.D_max)
        if self.arm is None:
            return {self.outputs[0]: D}
        n = self.name
        self.arm.step(t_s, {f"{n}.D_cmd": D})
        position, speed = self.arm.trajectory()
        return {f"{n}.D": position, f"{n}.D_cmd": D, f"{n}.D_rate": speed}
