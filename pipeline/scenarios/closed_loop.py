"""Stage ``lapcam closed-loop``: the force controller against the open-loop alternative.

Every scenario file in ``experiments/closed_loop/`` (except ``system.yaml``) is a
co-simulation experiment (``lapcam.pipeline.cosim``: Plant.fmu, the FlexiForce block and the
:class:`lapcam.pipeline.control.force_control.ForceControlLoop` block). Each runs twice: ``closed`` (as
written) and ``open`` (the loop block's ``hold_gap``: D held at its start value, no interlock,
no stop of the motion plan).

The stage runs every scenario x mode on a pool of ``closed_loop.workers`` processes (spawned,
one BLAS thread each, longest scenarios first), prints each run's wall time and the total, and
writes ONE ``summary.csv`` (every scenario x {closed, open}, rewritten after each finished run
so an interrupted stage keeps what ran), ``<scenario>_<mode>.h5`` and ``<scenario>.png``. A run
that fails (the master raising) is reported and the stage exits with an error after the
others have finished. For every closed run it prints whether the acceptance holds: no fall, no
overload, at most ``max_outside_band_fraction`` (2 %) of the time outside [F_min, F_max].

Scenarios (``experiments/closed_loop/``): the thickness scenarios are set so that the held
stator fails (the issue's own check that a scenario is not too easy): the wall thinning by
10 mm over 0.5 s (thickness_step, tissue_soft, tissue_stiff) overloads it, and the traverses
into the thickest wall (20 -> 46 mm) lose the capsule (the pull no longer carries the
weight beyond H = 44.6 mm at D = 16 mm).

Initial state: the plant starts at rest (``lapcam.models.plant.rest_state``) for the
scenario's own start: the wall thickness at t = 0, the loop's initial gap ``D0_m`` and the
tissue parameters the scenario sets (``start_values`` of ``tissue.E1..4``/``tissue.eta1..4``),
so a stiffer tissue or a thinner wall does not begin with a jump.

Metrics (``summary.csv``, one row per run; the contact force is the plant's F_c, the truth,
not the sensor's reading)::

    min_Fc_N, max_Fc_N          extremes of F_c
    time_outside_band_s         time with F_c outside [F_min, F_max] (output grid)
    fall                        F_c below fall_force_N (contact lost: the pull no longer carries
                                the weight) or decoupled
    overload                    F_c above F_max
    decoupled                   |x_s - x| above the decoupling offset at any time
    settling_s                  time after which |F_c - F_final| <= tolerance (F_final: median
                                of the last 0.5 s); inf if it never settles
    rms_error_N                 RMS of F_c - set point
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, ParameterError
from lapcam.models.parameters import VoigtChain
from lapcam.models.plant_statics import PlantCase
from lapcam.models.tissue import chain_parameter_names, chain_start_values
from lapcam.pipeline.config import load_section
from lapcam.pipeline.control.design_config import DesignConfig

SUMMARY_COLUMNS = ["scenario", "mode", "duration_s", "min_Fc_N", "max_Fc_N",
                   "time_outside_band_s", "fall", "overload", "decoupled", "settling_s",
                   "rms_error_N"]


@dataclass(frozen=True)
class ClosedLoopConfig:
    """The ``closed_loop:`` section of params.yaml (SI). ``workers``: processes running the
    scenarios in parallel (1: in this process); ``max_outside_band_fraction``: the closed
    loop's acceptance bound on time outside [F_min, F_max] (2 %), reported per run."""

    set_point_N: float = 2.0
    F_min_N: float = 0.5
    F_max_N: float = 5.0
    fall_force_N: float = 0.01
    decoupling_offset_m: float = 0.010
    settling_tolerance_N: float = 0.1
    loop_block: str = "loop"
    workers: int = 2
    max_outside_band_fraction: float = 0.02

    @classmethod
    def from_params(cls, path) -> "ClosedLoopConfig":
        """The ``closed_loop:`` section of ``path`` with the force band (set point, F_min,
        F_max) of its ``design:`` section: the loop is judged on the band it was designed for."""
        design = load_section(path, "design", DesignConfig)
        band = {k: ("design", getattr(design, k)) for k in ("set_point_N", "F_min_N", "F_max_N")}
        return load_section(path, "closed_loop", cls, inherited=band)

    def __post_init__(self):
        if not (isinstance(self.workers, int) and not isinstance(self.workers, bool)
                and self.workers >= 1):
            raise ParameterError(f"closed_loop.workers must be an integer >= 1, got "
                                 f"{self.workers!r}")
        for name in ("F_min_N", "F_max_N", "set_point_N", "settling_tolerance_N",
                     "decoupling_offset_m", "max_outside_band_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ParameterError(f"closed_loop.{name} must be a finite number > 0, got "
                                     f"{v!r}")
        if not self.F_min_N < self.set_point_N < self.F_max_N:
            raise ParameterError(f"closed_loop: need F_min_N < set_point_N < F_max_N, got "
                                 f"{self.F_min_N}, {self.set_point_N}, {self.F_max_N}")


def _fmu_tissue_starts(system) -> dict:
    """The tissue parameters the scenario's FMU carries (``tissue.E1..4``, ``tissue.eta1..4``
    start values: Table I, or the fit when the FMUs were exported with ``--fit-table``), so
    the rest state is computed for the tissue the FMU will simulate. Falls back to the plant's
    default tissue if no FMU declares them."""
    from lapcam.models.plant import default_plant_tissue
    chain = default_plant_tissue(_fmu_tissue_model(system)).chain
    out = chain_start_values(chain)
    for path in system.fmus.values():
        key = str(Path(path).resolve())
        if key not in _FMU_STARTS:
            from fmpy import read_model_description
            md = read_model_description(key)
            _FMU_STARTS[key] = {v.name: float(v.start) for v in md.modelVariables
                                if v.name in out and v.start is not None}
        found = _FMU_STARTS[key]
        if len(found) == len(out):
            return dict(found)
    return out


def _fmu_tissue_model(system) -> str:
    """The tissue model ("bed" or "layer") of the scenario's plant FMU, from its model
    description's annotation (:func:`lapcam.fmus.model_description.fmu_tissue_model`), so the
    rest state is computed on the tissue the FMU simulates whatever params.yaml says."""
    from lapcam.fmus.model_description import fmu_tissue_model
    models = {fmu_tissue_model(path) for path in system.fmus.values()}
    if len(models) > 1:
        raise DataError(f"the scenario's FMUs carry different tissue models: "
                        f"{', '.join(sorted(models))}", file=system.source)
    return models.pop() if models else "bed"


def _initial_rest_states(system, loop_name: str) -> dict:
    """State start values of the plant at rest for the scenario's start (module docstring)."""
    loop = next((b for b in system.blocks if b.name == loop_name), None)
    if loop is None:
        raise DataError(f"scenario has no block named {loop_name!r}", file=system.source)
    sv = system.start_values
    base = _fmu_tissue_starts(system)
    E_names, eta_names = chain_parameter_names(4)
    E = tuple(float(sv.get(n, base[n])) for n in E_names)
    eta = tuple(float(sv.get(n, base[n])) for n in eta_names)
    H0 = float(system.inputs["plant.H"](0.0)) if "plant.H" in system.inputs \
        else float(sv.get("plant.H", 0.026))
    D0 = loop.arm.D0
    model = _fmu_tissue_model(system)
    key = (model, E, eta, D0, H0)
    if key not in _REST_CACHE:
        x = plant_rest_state(E, eta, D0, H0, model)
        if x is None:
            raise DataError(f"no rest state at D = {D0 * 1e3:.1f} mm, H = {H0 * 1e3:.1f} mm: "
                            f"the capsule would fall at the start", file=system.source)
        plant = PlantCase.build(model=model).plant
        _REST_CACHE[key] = {v.name: float(xi) for v, xi in zip(plant.states, x)}
    return dict(_REST_CACHE[key])


def plant_rest_state(E, eta, D0_m: float, H0_m: float, model: str = "bed"):
    """The plant's rest state (state vector) on a tissue chain (E1..4 [N/m], eta1..4 [N s/m])
    at gap D0 and wall H0, or None if the capsule falls.

    The tissue's E and eta are run-time parameters of the plant (symbols, as in its FMU), so
    one plant build per process serves every tissue (:meth:`PlantCase.build`): a sweep does
    not rebuild the plant per patient."""
    rest = PlantCase.build(VoigtChain(E, eta), model=model).rest(D0_m, H0_m)
    return None if rest is None else rest[0]


# per process: the closed and open runs of a scenario, and scenarios sharing a tissue and
# start, share the rest state (a worker runs many scenarios)
_REST_CACHE: dict = {}


_FMU_STARTS: dict = {}


def run_scenario(scenario, mode: str, config: ClosedLoopConfig, progress: bool = False,
                 allow_python_blocks: bool = False):
    """One run of a scenario in ``mode`` "closed" or "open"; returns (CosimResult, row).
    ``scenario``: a scenario file, or a System built from one (named by its source);
    ``allow_python_blocks``: the user's opt-in to blocks named by a Python import path."""
    from lapcam.pipeline.cosim import System, run
    if isinstance(scenario, System):
        system, name = scenario, scenario.source
    else:
        system = System.from_yaml(scenario, allow_python_blocks=allow_python_blocks)
        name = Path(scenario).stem
    loop = next((b for b in system.blocks if b.name == config.loop_block), None)
    if loop is None:
        raise DataError(f"no block named {config.loop_block!r}", file=str(system.source))
    loop.hold_gap = mode == "open"
    system.start_values.update(_initial_rest_states(system, config.loop_block))
    settings = system.run_settings
    stop = float(settings.get("stop_time_s", 2.0))
    result = run(system, stop, output_interval_s=float(settings.get("output_interval_s", 0.01)),
                 rtol=float(settings.get("rtol", 1e-6)), progress=progress)
    return result, summarise(name, mode, result, config)


def summarise(scenario: str, mode: str, result, config: ClosedLoopConfig) -> dict:
    t = np.asarray(result.time_s)
    F = np.asarray(result["plant.F_c"])
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2] if len(t) > 1 else 0.0))
    outside = (F < config.F_min_N) | (F > config.F_max_N)
    offset = np.abs(np.asarray(result[f"{config.loop_block}.x_s"]) - np.asarray(result["plant.x"]))
    decoupled = bool(np.any(offset > config.decoupling_offset_m))
    final = float(np.median(F[t >= t[-1] - 0.5]))
    bad = np.nonzero(np.abs(F - final) > config.settling_tolerance_N)[0]
    settling = 0.0 if bad.size == 0 else (math.inf if bad[-1] == len(t) - 1 else float(t[bad[-1] + 1]))
    return {"scenario": scenario, "mode": mode, "duration_s": float(t[-1] - t[0]),
            "min_Fc_N": float(np.min(F)), "max_Fc_N": float(np.max(F)),
            "time_outside_band_s": float(np.sum(dt[outside])),
            "fall": bool(np.min(F) < config.fall_force_N or decoupled),
            "overload": bool(np.max(F) > config.F_max_N), "decoupled": decoupled,
            "settling_s": settling,
            "rms_error_N": float(np.sqrt(np.mean((F - config.set_point_N) ** 2)))}


def scenario_files(folder: Path) -> list[Path]:
    if not Path(folder).is_dir():
        raise DataError("scenario folder not found" if not Path(folder).exists() else
                        "is a file; expected the folder of scenario files", file=str(folder))
    files = sorted(p for p in Path(folder).glob("*.yaml") if p.name != "system.yaml")
    if not files:
        raise DataError("no scenario files (*.yaml besides system.yaml)", file=str(folder))
    return files


def load_trace(path: Path):
    """A run's HDF5 file (``CosimResult.to_hdf5`` layout) back as a CosimResult."""
    import h5py
    from lapcam.pipeline.cosim import CosimResult
    with h5py.File(path, "r") as f:
        t = np.asarray(f["time_s"])
        signals = {k: np.asarray(f[k]) for k in f.keys() if k != "time_s"}
        units = {k: str(f[k].attrs.get("unit", "")) for k in signals}
    return CosimResult(t, signals, units)

