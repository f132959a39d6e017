"""The estimation section of params.yaml: the insertion test, the estimator and the retune.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from lapcam.models.errors import ParameterError
from lapcam.models.tissue_models import check_tissue_model
from lapcam.models.parameters import (
    VoigtChain,
    chain_for_load,
    table1,
)
from lapcam.pipeline.estimation.patients import CohortConfig

FORCE_CALIBRATIONS = ("hall", "none")


@dataclass(frozen=True)
class EstimationConfig:
    """The ``estimation:`` section of params.yaml (SI units; module docstring).

    Window: length [s], sample time of force sensor and potentiometers [s], number of
    potentiometers, the force the hold gap aims at on the template tissue [N], the number of
    Hall readings averaged at first touch to see the wall, CVODES tolerances of the truth.
    Estimator: template Table I row [N], force calibration ("hall" or "none") and the time it
    starts [s], samples before ``fit_start_s`` are left out (contact still forming), Gauss-Newton
    iterations, tolerance on the step, initial Levenberg damping, bounds on |log scale|, the
    interval's z (1.96: 95 %). Truth checks: normal force [N] and sliding speed [m/s]. Retune:
    gain grid size, the range of D kept in reserve [m], the set-point rounding [N].
    """

    window_s: float = 3.0
    sample_time_s: float = 0.01
    n_potentiometers: int = 2
    anchoring_force_N: float = 2.0
    n_hall_at_touch: int = 10
    hall_sample_time_s: float = 0.007
    truth_rtol: float = 1e-6
    truth_atol: float = 1e-8
    template_load_N: float = 2.0
    force_calibration: str = "hall"
    calibration_start_s: float = 1.0
    fit_start_s: float = 0.02
    gn_max_iterations: int = 40
    gn_step_tolerance: float = 1e-9
    gn_initial_damping: float = 1e-3
    max_abs_log_scale: float = 3.0
    ci_z: float = 1.959963984540054
    check_force_N: float = 2.0
    check_speed_m_per_s: float = 0.020
    retune_n_grid: int = 20
    D_margin_m: float = 0.002
    set_point_step_N: float = 0.05
    cohort: dict = field(default_factory=dict)
    cohort_size: int = 20           # `--cohort` without a number: this many patients ...
    cohort_seed: int = 0            # ... sampled with this seed (unless --seed)
    workers: int = 2                # processes estimating patients in parallel (1: in-process)
    fe_truth: bool = True           # layer: the truth from the FE study's runs (else the plant)
    fe_truth_cache: bool = True     # keep FE truth runs in LAPCAM_BUILD_CACHE/fe-truth/
    #: the tissue model of the plant the estimator fits, the retune uses and the judge runs:
    #: not a key of this section; the stage sets it from params.yaml's ``tissue: model``
    tissue_model: str = "bed"    # params.yaml tissue.model (the stage passes it)

    def __post_init__(self):
        for name, value in asdict(self).items():
            if name in ("force_calibration", "cohort", "tissue_model"):
                continue
            if name in ("fe_truth", "fe_truth_cache"):
                if not isinstance(value, bool):
                    raise ParameterError(f"estimation.{name} must be true or false, got "
                                         f"{value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ParameterError(f"estimation.{name} must be a finite number, got {value!r}")
        for name in ("window_s", "sample_time_s", "hall_sample_time_s", "anchoring_force_N",
                 "truth_rtol",
                     "truth_atol", "template_load_N", "gn_step_tolerance", "max_abs_log_scale",
                     "ci_z", "check_force_N", "check_speed_m_per_s", "set_point_step_N"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"estimation.{name} must be > 0, got {getattr(self, name)}")
        for name, least in (("n_potentiometers", 1), ("n_hall_at_touch", 1),
                            ("gn_max_iterations", 1), ("retune_n_grid", 2), ("cohort_size", 1),
                            ("cohort_seed", 0), ("workers", 1)):
            v = getattr(self, name)
            if not (float(v).is_integer() and v >= least):
                raise ParameterError(f"estimation.{name} must be an integer >= {least}, got {v}")
        check_tissue_model(self.tissue_model, "estimation: tissue model")
        if self.force_calibration not in FORCE_CALIBRATIONS:
            raise ParameterError(f"estimation.force_calibration must be one of "
                                 f"{FORCE_CALIBRATIONS}, got {self.force_calibration!r}")
        if not 0 <= self.fit_start_s < self.calibration_start_s < self.window_s:
            raise ParameterError(f"estimation: need 0 <= fit_start_s < calibration_start_s < "
                                 f"window_s, got {self.fit_start_s}, {self.calibration_start_s}, "
                                 f"{self.window_s}")
        if self.window_s / self.sample_time_s < 20:
            raise ParameterError(f"estimation: the window ({self.window_s} s) must hold at least "
                                 f"20 samples of {self.sample_time_s} s")
        if self.D_margin_m < 0 or self.gn_initial_damping < 0:
            raise ParameterError("estimation.D_margin_m and gn_initial_damping must be >= 0")
        if not isinstance(self.cohort, dict):
            raise ParameterError(f"estimation.cohort must be a mapping of CohortConfig fields, "
                                 f"got {self.cohort!r}")
        try:
            CohortConfig(**self.cohort)
        except TypeError as exc:
            raise ParameterError(f"estimation.cohort: {exc}") from None

    @property
    def n_samples(self) -> int:
        return int(round(self.window_s / self.sample_time_s)) + 1

    def cohort_config(self) -> CohortConfig:
        return CohortConfig(**self.cohort)


def estimator_template(config: EstimationConfig) -> VoigtChain:
    chains = table1()
    if config.template_load_N in chains:
        return chains[config.template_load_N]
    return chain_for_load(config.template_load_N, chains)
