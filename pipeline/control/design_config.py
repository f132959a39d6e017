"""The design section of params.yaml: force band, sensor, arm, walls, specs and the gain search.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from lapcam.models.errors import ParameterError
from lapcam.models.tissue_models import check_tissue_model

CONTROLLER_TYPES = ("PI", "PID")


@dataclass(frozen=True)
class DesignConfig:
    """The ``design:`` section of params.yaml (SI units; docs/models.md 2.5-2.6).

    Force band and set point [N]; force-sensor sample time [s] and its first-order lag [s]
    (acquisition filter); computation delay in samples; arm natural frequency [Hz], damping,
    rate limit [m/s] and range [m]; walls [m] (default, thinnest, thickest); the wall-thickness
    disturbance step [m]; the settling band [N] and time [s]; margin specs; the controller type
    ("PI" or "PID") and derivative filter time constant [s]; the gain search grid (log-spaced,
    [m/N] and [m/(N.s)], derivative gain as a fraction ``kd_ratios_s`` of Kp in s); the extra
    margin the design keeps beyond the specs; the length of the step simulations [s].
    """

    set_point_N: float = 2.0
    F_min_N: float = 0.5
    F_max_N: float = 5.0
    sample_time_s: float = 0.01
    force_sensor_lag_s: float = 0.005
    computation_delay_samples: int = 1
    arm_natural_frequency_Hz: float = 4.0
    arm_damping: float = 0.8
    arm_rate_limit_m_per_s: float = 0.030
    D_min_m: float = 0.0
    D_max_m: float = 0.060
    default_wall_m: float = 0.026
    thin_wall_m: float = 0.018
    thick_wall_m: float = 0.046
    disturbance_step_m: float = 0.010
    settling_tolerance_N: float = 0.1
    settling_time_spec_s: float = 1.0
    phase_margin_spec_deg: float = 45.0
    gain_margin_spec_dB: float = 6.0
    controller_type: str = "PI"
    derivative_filter_s: float = 0.02
    kp_min_m_per_N: float = 1e-4
    kp_max_m_per_N: float = 0.05
    ki_min_m_per_Ns: float = 1e-4
    ki_max_m_per_Ns: float = 0.5
    n_grid: int = 40
    kd_ratios_s: tuple = (0.0,)
    margin_buffer_deg: float = 3.0
    margin_buffer_dB: float = 1.0
    step_duration_s: float = 3.0
    tissue_model: str = "bed"     # the plant's tissue: params.yaml tissue.model (load_design)

    def __post_init__(self):
        object.__setattr__(self, "kd_ratios_s", tuple(float(v) for v in self.kd_ratios_s))
        check_tissue_model(self.tissue_model, "tissue.model")
        for name, value in asdict(self).items():
            if name in ("controller_type", "kd_ratios_s", "tissue_model"):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ParameterError(f"design.{name} must be a finite number, got {value!r}")
        if self.controller_type not in CONTROLLER_TYPES:
            raise ParameterError(f"design.controller_type must be one of {CONTROLLER_TYPES}, "
                                 f"got {self.controller_type!r}")
        if not 0 < self.F_min_N < self.set_point_N < self.F_max_N:
            raise ParameterError(f"design: need 0 < F_min_N < set_point_N < F_max_N, got "
                                 f"{self.F_min_N}, {self.set_point_N}, {self.F_max_N}")
        if not 0 <= self.D_min_m < self.D_max_m:
            raise ParameterError(f"design: need 0 <= D_min_m < D_max_m, got {self.D_min_m}, "
                                 f"{self.D_max_m}")
        for name in ("sample_time_s", "arm_natural_frequency_Hz", "arm_damping",
                     "arm_rate_limit_m_per_s", "default_wall_m", "thin_wall_m", "thick_wall_m",
                     "disturbance_step_m", "settling_tolerance_N", "settling_time_spec_s",
                     "derivative_filter_s", "kp_min_m_per_N", "kp_max_m_per_N",
                     "ki_min_m_per_Ns", "ki_max_m_per_Ns", "step_duration_s"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"design.{name} must be > 0, got {getattr(self, name)}")
        if self.force_sensor_lag_s < 0:
            raise ParameterError(f"design.force_sensor_lag_s must be >= 0, got "
                                 f"{self.force_sensor_lag_s}")
        if not (float(self.computation_delay_samples).is_integer()
                and self.computation_delay_samples >= 0):
            raise ParameterError(f"design.computation_delay_samples must be an integer >= 0, got "
                                 f"{self.computation_delay_samples}")
        if not (float(self.n_grid).is_integer() and self.n_grid >= 2):
            raise ParameterError(f"design.n_grid must be an integer >= 2, got {self.n_grid}")
        if not 0 < self.phase_margin_spec_deg < 180:
            raise ParameterError(f"design.phase_margin_spec_deg must be in (0, 180) deg, got "
                                 f"{self.phase_margin_spec_deg} (a margin of 0 or less would "
                                 f"accept an unstable loop)")
        if not self.gain_margin_spec_dB > 0:
            raise ParameterError(f"design.gain_margin_spec_dB must be > 0 dB, got "
                                 f"{self.gain_margin_spec_dB} (0 dB or less would accept an "
                                 f"unstable loop)")
        for name in ("margin_buffer_deg", "margin_buffer_dB"):
            if getattr(self, name) < 0:
                raise ParameterError(f"design.{name} must be >= 0, got {getattr(self, name)}")
        for low, high in (("kp_min_m_per_N", "kp_max_m_per_N"),
                          ("ki_min_m_per_Ns", "ki_max_m_per_Ns")):
            if not getattr(self, low) < getattr(self, high):
                raise ParameterError(f"design: the gain grid needs {low} < {high}, got "
                                     f"{getattr(self, low)} and {getattr(self, high)} (swapped?)")
        if any(v < 0 or not math.isfinite(v) for v in self.kd_ratios_s):
            raise ParameterError(f"design.kd_ratios_s must be finite and >= 0, got "
                                 f"{self.kd_ratios_s}")

    @property
    def arm_natural_frequency_rad_per_s(self) -> float:
        return 2.0 * math.pi * self.arm_natural_frequency_Hz


def grid_points(config: "DesignConfig") -> int:
    """Gain sets the design's search evaluates at every operating point: n_grid^2 (Kp x Ki),
    times the derivative ratios of a PID."""
    ratios = len(config.kd_ratios_s) if config.controller_type == "PID" else 1
    return int(config.n_grid) ** 2 * ratios


def load_design(path) -> "DesignConfig":
    """The ``design:`` section of the parameter file ``path`` with the tissue model of its
    ``tissue:`` section (one value for every stage)."""
    from lapcam.pipeline.config import load_section, tissue_model
    return load_section(path, "design", DesignConfig,
                        inherited={"tissue_model": ("tissue", tissue_model(path))})
