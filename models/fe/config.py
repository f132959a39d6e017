"""The fe section of params.yaml (SI units; docs/fe_study.md), the run groups and the Fig. 4 runs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from lapcam.models.errors import ParameterError

GROUPS = ("creep", "linear_speed", "normal_force", "thickness", "indentation", "verification")


SPEEDS = (0.010, 0.020, 0.050, 0.100)


FORCES = (1.0, 2.0, 3.0, 4.0, 5.0)


EXPERIMENT_GROUP = {"linear_speed": "linear_speed", "linear_speed_tau_s": "linear_speed",
                    "normal_force": "normal_force", "normal_force_tau_s": "normal_force",
                    "creep": "creep", "thickness": "thickness", "indentation": "indentation"}


#: The layer model's grids (models/tissue_layer.py), by the name ``fe.layer_grid`` gives;
#: ``none``: the layer model is not run (comparison.csv's model columns stay empty).
LAYER_GRIDS = ("plant", "fmu", "none")


CHECK_GROUP = {"hertz": "verification", "mesh_refinement": "verification",
               "time_step_refinement": "verification", "domain_length": "verification"}


def check_group(check: str) -> str:
    return "creep" if check.startswith("creep_") else CHECK_GROUP.get(check, "verification")


@dataclass(frozen=True)
class FEConfig:
    """The ``fe:`` section of params.yaml (SI units; see docs/models.md 2.7 and docs/fe_study.md)."""

    specimen_height_m: float = 0.030
    nu: float = 0.45
    thickness_m: float = 0.030
    thickness_study_m: tuple = (0.018, 0.030, 0.046)
    radius_m: float = 0.0125
    length_m: float = 0.080
    mu_static: float = 0.1
    mu_dynamic: float = 0.075
    indentation_s: float = 1.0
    travel_m: float = 0.040
    h_surface_m: float = 0.00025
    h_max_m: float = 0.004
    mesh_ratio: float = 1.2
    end_distance_m: float = 0.060
    travel_step_m: float = 0.000025
    dt_first_s: float = 0.0005
    dt_growth: float = 1.15
    dt_max_s: float = 0.02
    creep_duration_s: float = 40.0
    settle_tolerance: float = 0.01
    refinement_factor: float = 2.0
    hertz_h_surface_m: float = 0.0001
    fig4a_force_N: float = 5.0
    fig4a_speeds_m_per_s: tuple = SPEEDS
    fig4b_speed_m_per_s: float = 0.050
    fig4b_forces_N: tuple = FORCES
    thickness_force_N: float = 2.0
    thickness_speed_m_per_s: float = 0.050
    indentation_forces_N: tuple = (0.5, 1.0, 2.0, 4.0, 6.0)
    indentation_duration_s: float = 20.0
    indentation_sample_times_s: tuple = (1.0, 5.0, 20.0)
    layer_grid: str = "plant"
    layer_workers: int = 1

    def __post_init__(self):
        lists = ("thickness_study_m", "fig4a_speeds_m_per_s", "fig4b_forces_N",
                 "indentation_forces_N", "indentation_sample_times_s")
        for key in lists:
            value = getattr(self, key)
            if not isinstance(value, (list, tuple)) or not value:
                raise ParameterError(f"fe.{key} must be a non-empty list, got {value!r}")
            object.__setattr__(self, key, tuple(value))
            for i, x in enumerate(value):
                if isinstance(x, bool) or not isinstance(x, (int, float)) \
                        or not math.isfinite(x) or x <= 0:
                    what = ("a motion run's speed must be > 0 m/s (the capsule moves in +x)"
                            if "speed" in key else
                            "a pressing force must be a finite number > 0 N"
                            if key == "indentation_forces_N" else
                            "each value must be a finite number > 0")
                    raise ParameterError(f"fe.{key}[{i}]: {what}, got {x!r}")
        positive = [f.name for f in dataclasses.fields(self)
                    if f.name not in lists + ("nu", "mu_static", "mu_dynamic", "layer_grid",
                                              "layer_workers")]
        for key in positive:
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0:
                raise ParameterError(f"fe.{key} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.nu, (int, float)) and 0 <= self.nu < 0.5):
            raise ParameterError(f"fe.nu must be in [0, 0.5), got {self.nu!r}")
        if not 0 <= self.mu_dynamic <= self.mu_static:
            raise ParameterError(f"fe.mu_dynamic must be in [0, mu_static], got "
                                 f"{self.mu_dynamic!r}")
        if self.refinement_factor <= 1:
            raise ParameterError(f"fe.refinement_factor must be > 1, got "
                                 f"{self.refinement_factor!r}")
        latest = max(self.indentation_sample_times_s)
        if self.indentation_duration_s < latest * (1 - 1e-12):
            raise ParameterError(f"fe.indentation_duration_s ({self.indentation_duration_s!r} s) "
                                 f"is shorter than the latest of fe.indentation_sample_times_s "
                                 f"({latest!r} s); the press must last until every sample time")
        if self.layer_grid not in LAYER_GRIDS:
            raise ParameterError(f"fe.layer_grid must be one of {list(LAYER_GRIDS)}, got "
                                 f"{self.layer_grid!r}")
        if isinstance(self.layer_workers, bool) or not isinstance(self.layer_workers, int) \
                or self.layer_workers < 0:
            raise ParameterError(f"fe.layer_workers must be an integer >= 0 (0: the layer "
                                 f"model's runs in the stage's process), got "
                                 f"{self.layer_workers!r}")
        self.discretisation()          # its own checks (mesh sizes, steps)

    def discretisation(self, mesh_scale: float = 1.0, step_scale: float = 1.0,
                       end_scale: float = 1.0):
        from lapcam.models.fe.study import Discretisation
        return Discretisation(h_surface_m=self.h_surface_m * mesh_scale,
                              h_max_m=max(self.h_max_m, self.h_surface_m * mesh_scale),
                              mesh_ratio=self.mesh_ratio,
                              end_distance_m=self.end_distance_m * end_scale,
                              travel_step_m=self.travel_step_m * step_scale,
                              dt_first_s=self.dt_first_s * step_scale,
                              dt_growth=self.dt_growth,
                              dt_max_s=self.dt_max_s * step_scale)


def reading_of(experiment: str) -> str:
    """The eta reading of an FE experiment's name (``*_tau_s``: eta read as tau)."""
    return "tau_s" if experiment.endswith("_tau_s") else "kNs_per_m"
