"""The sweep section of params.yaml, and the names shared by the sweep's modules.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

from lapcam.models.errors import ParameterError

VARIANTS = ("default", "retuned", "open")


COHORT_KEYS = {"format", "description", "cohort", "patients", "scenarios", "controllers",
               "default_controller"}


SCENARIO_KEYS = {"path", "name", "overrides", "start", "wall"}


STARTS = ("set_point", "scenario")


WALLS = ("shift", "scenario")


# controller keys a design file provides: a scenario's own values would override the variant's
DESIGN_KEYS = {"design", "sample_time_s", "set_point_N", "kp_m_per_N", "ki_m_per_Ns",
               "kd_m_s_per_N", "derivative_filter_s", "h_ref_m", "computation_delay_samples"}


METRIC_COLUMNS = ["duration_s", "min_Fc_N", "max_Fc_N", "time_outside_band_s", "fall",
                  "overload", "decoupled", "settling_s", "rms_error_N"]


BOOL_COLUMNS = ("fall", "overload", "decoupled", "controller_is_default")


FIGURE = "outcome_vs_patient.png"


RUNS_TABLE = "runs.h5"


SPEC_VERSION = 1              # part of every run's hash: bump when a run's meaning changes


@dataclass(frozen=True)
class SweepConfig:
    """The ``sweep:`` section of params.yaml."""

    workers: int = 2                   # local cluster size without --workers
    threads_per_worker: int = 1        # the master is single-threaded Python: 1 per process
    allowed_failures: int = 3          # reschedules of a task whose worker died, then it fails
    worker_memory_limit: str = "auto"  # dask's memory_limit per local worker ("auto", "2GB")
    fmu_cache_dir: str = ""            # worker FMU cache; "" = <system temp>/lapcam-fmu-cache
    confidence_level: float = 0.95     # of every interval in the summary
    bootstrap_samples: int = 2000      # percentile bootstrap of means
    bootstrap_seed: int = 0
    percentiles: tuple = (5.0, 50.0, 95.0)
    table_interval_s: float = 2.0      # runs.h5 is rewritten at most this often while runs arrive

    def __post_init__(self):
        for name in ("workers", "threads_per_worker", "bootstrap_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ParameterError(f"sweep.{name} must be a whole number >= 1, got {v!r}")
        if isinstance(self.allowed_failures, bool) or not isinstance(self.allowed_failures, int) \
                or self.allowed_failures < 0:
            raise ParameterError(f"sweep.allowed_failures must be a whole number >= 0, got "
                                 f"{self.allowed_failures!r}")
        if isinstance(self.table_interval_s, bool) or \
                not isinstance(self.table_interval_s, (int, float)) or \
                not self.table_interval_s >= 0.0:
            raise ParameterError(f"sweep.table_interval_s must be a number of seconds >= 0, got "
                                 f"{self.table_interval_s!r}")
        if not 0.5 <= float(self.confidence_level) < 1.0:
            raise ParameterError(f"sweep.confidence_level must be in [0.5, 1), got "
                                 f"{self.confidence_level!r}")
        try:
            p = tuple(float(v) for v in self.percentiles)
        except (TypeError, ValueError):
            p = ()
        if not p or any(not 0.0 <= v <= 100.0 for v in p):
            raise ParameterError(f"sweep.percentiles must be numbers in [0, 100], got "
                                 f"{self.percentiles!r}")
        object.__setattr__(self, "percentiles", p)

    def cache_dir(self) -> Path:
        return Path(self.fmu_cache_dir) if self.fmu_cache_dir else \
            Path(tempfile.gettempdir()) / "lapcam-fmu-cache"

