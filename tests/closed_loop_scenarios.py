"""Closed-loop scenario files for the tests: short runs on the pipeline's Plant.fmu."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tiny_scenario(path: Path, H_after_m: float | None = None, *, H_input: str | None = None,
                  tick_s: float = 0.005, loop_extra: str = "", ramp_s=(0.1, 0.3),
                  stop_time_s: float = 0.3) -> Path:
    """A short closed-loop scenario on Plant.fmu: the wall ramps from 26 mm to ``H_after_m``
    over ``ramp_s`` (or ``H_input``, a YAML input spec), explicit controller gains, run to
    ``stop_time_s``."""
    fmu = ROOT / "fmus" / "Plant.fmu"
    H = H_input or (f"{{table: {{time_s: [0.0, {ramp_s[0]}, {ramp_s[1]}], "
                    f"value: [0.026, 0.026, {H_after_m}]}}}}")
    path.write_text(f"""
system: {ROOT / 'experiments' / 'closed_loop' / 'system.yaml'}
fmus: {{plant: {fmu}}}
inputs:
  plant.H: {H}
blocks:
  - type: force_sensor
    name: force_sensor
    force_input: plant.F_c
    seed: 1
  - type: force_control_loop
    name: loop
    tick_s: {tick_s}
    {loop_extra}
    controller: {{sample_time_s: 0.01, set_point_N: 2.0, kp_m_per_N: 0.0024, ki_m_per_Ns: 0.045,
                  h_ref_m: 0.051, computation_delay_samples: 1, D0_m: 0.010}}
run:
  stop_time_s: {stop_time_s}
""")
    return path
