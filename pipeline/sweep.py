"""Stage ``lapcam sweep``: virtual-patient cohort sweeps of the closed loop on dask.distributed.

``lapcam sweep experiments/cohort.yaml --out DIR [--scheduler ADDRESS] [--workers N]``

One *run* is one patient x one closed-loop scenario x one controller variant: the scenario
file (``experiments/closed_loop/*.yaml``: Plant.fmu, the FlexiForce block and the
:class:`~lapcam.pipeline.controller.ForceControlLoop` block) run through
:func:`lapcam.pipeline.closed_loop.run_scenario` and summarised by
:func:`~lapcam.pipeline.closed_loop.summarise`, with the patient put in:

* tissue: the patient's true chain (``Patient.plant_start_values()``: ``tissue.E1..4``,
  ``tissue.eta1..4``) in ``start_values`` (``run_scenario`` then starts the plant at rest on
  that tissue);
* wall (``wall: shift``, the default): the scenario's ``plant.H`` profile shifted so that
  ``H(0)`` is the patient's wall thickness (a constant wall becomes the patient's; a 10 mm step
  stays a 10 mm step, from the patient's wall); ``wall: scenario`` keeps the scenario's
  profile (a traverse over a given 20 -> 46 mm wall);
* initial gap (``start: set_point``, the default): the loop starts at the gap D0 at which this
  patient's capsule rests at the set point on its wall (:func:`set_point_gap_m`, clipped to
  the arm's range [D_min, D_max]: on a thick wall 2 N may need D < 0, the stator then starts
  on the skin); ``start: scenario`` keeps the scenario's D0 (anchoring from light contact);
* sensors: every ``ForceSensor`` block gets the patient's noise, gain error and hysteresis
  (``noise_sigma_N, gain_error, hysteresis_N``) and seed (``Patient.seed``), the loop's Hall
  sensor the patient's ``hall_noise_m`` and seed + 1: the variants of one patient see the same
  noise, so they are compared on equal terms;
* controller (the loop block's ``controller.design``): ``default`` is the cohort file's
  design (``results/controller/controller.json``), ``retuned`` the controller
  :func:`lapcam.pipeline.estimation.estimate_patient` retunes from the patient's simulated
  insertion measurement, ``open`` the default design with D held (``closed_loop``'s open mode).
  Gains the scenario gives explicitly are dropped so the variant's design is what runs.

Cohort file (YAML; paths relative to the file; unknown keys are errors)::

    description: text
    cohort: {n_patients: 200, seed: 8, config: {...}}   # sample_cohort(n, seed, CohortConfig(..))
    # or: patients: [patients/p01.yaml, ...]           # explicit patient files (load_patient)
    scenarios:
      - closed_loop/thickness_step.yaml                # a scenario file as it is
      - {path: closed_loop/thickness_step.yaml, name: step_short,   # or a template:
         overrides: {run: {stop_time_s: 0.5}},         # merged like an experiment file
         start: set_point, wall: shift}                # (defaults; see above)
    controllers: [default, retuned]                    # any of default, retuned, open
    default_controller: ../results/controller/controller.json

Execution. The client plans every run, skips the finished ones (``DIR/runs/<key>.json`` whose
``spec_sha256`` matches: patient, scenario with its FMUs' hashes, controller, metric settings),
and submits the rest to a dask cluster: a ``LocalCluster`` (processes, one thread each, nannies
that restart a dead worker) or ``Client(--scheduler)``. The FMUs reach the workers as bytes in
a worker plugin (:class:`FmuShipment`: the scheduler hands it to every worker, also to
workers that join or restart later); each worker caches them in a temporary folder under
their SHA-256 and checks the hash of the cached file before every use (:func:`cached_fmu`).
A retuned run depends on its patient's estimation task (one per patient; its controller is
saved to ``DIR/controllers/<patient>.json`` and reused on a rerun). Results are gathered with a
tqdm bar over ``as_completed``; each is written on arrival, atomically, to its own file, by
the client alone. A task whose worker dies is rescheduled by the scheduler
(``allowed_failures`` times); since a run's file is named by its key, a result can be neither
lost (the file is written only from a finished task) nor duplicated. A retuned run whose
controller has the default's gains, set point and limits (:func:`effective_controller_sha256`)
would repeat the default run bit for bit: it takes that run's result instead. A run that cannot
be made (a ``LapcamError``: no rest state at the start, a solver failure) is a row with
``error`` set: counted in ``n_errors``, left out of the rates; a task that raises anything
else (or outlives ``allowed_failures``) is reported and retried on the next rerun.

Outputs in ``DIR``: ``runs/*.json`` (one per run), ``controllers/*.json``, ``runs.h5`` (HDF5,
one row per finished run, units as attributes: :func:`write_runs_table`; rewritten atomically
while results arrive, at most every ``table_interval_s``, attribute ``complete`` False until
the sweep ends) and ``runs.csv`` (the same rows: patient parameters, ``scenario``,
``controller``, ``mode``, the closed-loop metrics), ``summary.csv`` and ``summary.json`` (per controller and scenario, and over all
scenarios: fall, overload and band-violation rates with Wilson intervals, mean time outside the
band with a percentile-bootstrap interval, percentiles; default against retuned, paired by
patient), ``outcome_vs_patient.png`` (outcome against wall thickness and stiffness scale).
:func:`sweep_report_section` turns ``DIR`` into an HTML section for the tuning report.
"""

from __future__ import annotations

import argparse
import base64
import copy
import dataclasses
import hashlib
import json
import logging
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from lapcam.pipeline.closed_loop import ClosedLoopConfig
from lapcam.pipeline.config import load_section
from lapcam.models.errors import DataError, LapcamError, ParameterError
from lapcam.pipeline.files import atomic_write

log = logging.getLogger(__name__)

VARIANTS = ("default", "retuned", "open")
COHORT_KEYS = {"description", "cohort", "patients", "scenarios", "controllers",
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


class FmuCacheError(LapcamError):
    """A cached or shipped FMU whose bytes do not have the SHA-256 they were sent under."""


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


# --------------------------------------------------------------------------------------------
# FMU shipping and the per-worker cache
# --------------------------------------------------------------------------------------------

def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def cached_fmu(cache_dir: str | Path, sha256: str, data: bytes | None = None) -> Path:
    """Path of the FMU with SHA-256 ``sha256`` in ``cache_dir``, its hash checked now.

    A missing or corrupt cached file is (re)written from ``data`` (atomically: workers on one
    machine share the folder), after checking that ``data`` itself has that hash. Without
    ``data`` a missing or corrupt file is a :class:`FmuCacheError`.
    """
    path = Path(cache_dir) / f"{sha256}.fmu"
    if path.is_file():
        actual = sha256_file(path)
        if actual == sha256:
            return path
        if data is None:
            raise FmuCacheError(f"{path}: cached FMU has SHA-256 {actual}, expected {sha256} "
                                f"(corrupt or replaced); delete it and rerun")
        log.warning("%s: SHA-256 %s, expected %s: rewriting it from the shipped bytes", path,
                    actual, sha256)
    elif data is None:
        raise FmuCacheError(f"{path}: FMU {sha256} is not in the cache and no bytes were "
                            f"shipped for it")
    actual = sha256_bytes(data)
    if actual != sha256:
        raise FmuCacheError(f"shipped FMU bytes have SHA-256 {actual}, not the {sha256} they "
                            f"were sent under")
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))
    actual = sha256_file(path)
    if actual != sha256:
        raise FmuCacheError(f"{path}: SHA-256 {actual} right after writing, expected {sha256}")
    return path


try:
    from distributed.diagnostics.plugin import WorkerPlugin as _WorkerPlugin
except ImportError:                                   # pragma: no cover (distributed is pinned)
    _WorkerPlugin = object


class FmuShipment(_WorkerPlugin):
    """Worker plugin carrying the sweep's FMUs as bytes ({sha256: bytes}).

    ``client.register_plugin`` stores it on the scheduler, which installs it on every worker,
    including those that start later (a nanny's restart after a crash): ``setup`` writes the
    FMUs to the worker's cache, ``path(sha)`` returns a cached file after checking its hash.
    """

    name = "lapcam-fmus"

    def __init__(self, files: dict[str, bytes], cache_dir: str):
        for sha, data in files.items():
            if sha256_bytes(data) != sha:
                raise FmuCacheError(f"FMU bytes sent under {sha} have another SHA-256")
        self.files, self.cache_dir = dict(files), str(cache_dir)

    def setup(self, worker=None):
        for sha, data in self.files.items():
            cached_fmu(self.cache_dir, sha, data)

    def path(self, sha256: str) -> Path:
        return cached_fmu(self.cache_dir, sha256, self.files.get(sha256))


def _worker_fmu_path(sha256: str, cache_dir: str) -> Path:
    try:
        from distributed import get_worker
        plugin = get_worker().plugins.get(FmuShipment.name)
    except (ImportError, ValueError):                 # not on a dask worker: in-process run
        plugin = None
    if plugin is not None:
        return plugin.path(sha256)
    return cached_fmu(cache_dir, sha256)


# --------------------------------------------------------------------------------------------
# Cohort file
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ScenarioSpec:
    """One scenario, flattened (system file merged in), FMUs named by their SHA-256."""

    name: str
    source: str
    system: dict               # the merged experiment (``fmus``/``initial_states_from``: sha256)
    start: str = "set_point"   # initial gap: the patient's set-point gap, or the scenario's D0
    wall: str = "shift"        # plant.H: the profile shifted to the patient's wall, or as is

    def sha256(self) -> str:
        return _hash(self.system)


@dataclass(frozen=True)
class Cohort:
    source: str
    description: str
    patients: tuple
    scenarios: tuple
    controllers: tuple
    default_controller: dict
    default_controller_path: str
    fmus: dict                 # sha256 -> path on the client


def _hash(obj) -> str:
    return sha256_bytes(json.dumps(obj, sort_keys=True, default=_json_default).encode())


def _json_default(o):
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, (tuple, set)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not serialisable: {o!r}")


def _read_yaml(path: Path, what: str) -> dict:
    if not path.is_file():
        raise DataError(f"{what} not found", file=str(path))
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DataError(f"not valid YAML: {exc}", file=str(path)) from None
    if not isinstance(data, dict):
        raise DataError(f"a {what} must be a mapping", file=str(path))
    return data


def _merge(base: dict, over: dict) -> dict:
    """Experiment-file semantics (lapcam.pipeline.cosim_yaml): mappings merged, lists appended."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **copy.deepcopy(value)}
        elif isinstance(value, list) and isinstance(out.get(key), list):
            out[key] = out[key] + copy.deepcopy(value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def flatten_scenario(path: Path, seen: tuple = ()) -> dict:
    """A scenario file with its ``system:`` chain merged in and FMU paths made absolute."""
    path = Path(path).resolve()
    data = _read_yaml(path, "scenario file")
    if isinstance(data.get("fmus"), dict):
        data["fmus"] = {k: str((path.parent / v).resolve()) for k, v in data["fmus"].items()}
    if data.get("initial_states_from"):
        data["initial_states_from"] = str((path.parent / data["initial_states_from"]).resolve())
    if "system" not in data:
        return data
    base_path = (path.parent / str(data.pop("system"))).resolve()
    if base_path in seen:
        raise DataError(f"system files include each other: {base_path}", file=str(path))
    return _merge(flatten_scenario(base_path, seen + (base_path,)), data)


def _load_scenario(entry, index: int, cohort_file: Path, fmus: dict,
                   design_path: str) -> ScenarioSpec:
    where = f"scenarios[{index}]"
    if isinstance(entry, str):
        entry = {"path": entry}
    if not isinstance(entry, dict) or "path" not in entry:
        raise DataError(f"{where}: expected a scenario file path or {{path, name, overrides}}, "
                        f"got {entry!r}", file=str(cohort_file))
    unknown = set(entry) - SCENARIO_KEYS
    if unknown:
        raise DataError(f"{where}: unknown keys {sorted(unknown)}; expected some of "
                        f"{sorted(SCENARIO_KEYS)}", file=str(cohort_file))
    path = (cohort_file.parent / str(entry["path"])).resolve()
    if not path.is_file():
        raise DataError(f"{where}: scenario file {path} not found", file=str(cohort_file))
    name = str(entry.get("name") or path.stem)
    start = entry.get("start", "set_point")
    if start not in STARTS:
        raise DataError(f"{where}: start must be one of {list(STARTS)}, got {start!r}",
                        file=str(cohort_file))
    wall = entry.get("wall", "shift")
    if wall not in WALLS:
        raise DataError(f"{where}: wall must be one of {list(WALLS)}, got {wall!r}",
                        file=str(cohort_file))
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise DataError(f"{where}: scenario name {name!r}: use letters, digits, _ . - only",
                        file=str(cohort_file))
    system = flatten_scenario(path)
    overrides = entry.get("overrides") or {}
    if not isinstance(overrides, dict):
        raise DataError(f"{where}: overrides must be a mapping (keys of a system file)",
                        file=str(cohort_file))
    system = _merge(system, overrides)
    # validate it as the master will read it (fmus, blocks, inputs), on the client, now; a
    # design path in the scenario is relative to the working directory: the run replaces it
    from lapcam.pipeline.cosim_yaml import load_system
    probe_system = copy.deepcopy(system)
    for block in probe_system.get("blocks") or []:
        if isinstance(block, dict) and isinstance(block.get("controller"), dict):
            block["controller"]["design"] = design_path
    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / f"{name}.yaml"
        probe.write_text(yaml.safe_dump(probe_system, sort_keys=False))
        try:
            load_system(probe)
        except LapcamError as exc:
            raise DataError(f"{where} ({path}): {exc}", file=str(cohort_file)) from None
    shipped = dict(system)
    shipped["fmus"] = {}
    for inst, fmu in system["fmus"].items():
        data = Path(fmu).read_bytes()
        sha = sha256_bytes(data)
        fmus[sha] = fmu
        shipped["fmus"][inst] = sha
    if system.get("initial_states_from"):
        p = system["initial_states_from"]
        sha = sha256_file(Path(p))
        fmus[sha] = p
        shipped["initial_states_from"] = sha
    return ScenarioSpec(name=name, source=str(path), system=shipped, start=start, wall=wall)


def load_cohort(path: str | Path) -> Cohort:
    """Read and check a cohort file (module docstring); sample or load its patients."""
    from lapcam.pipeline import patients as patients_mod
    path = Path(path)
    data = _read_yaml(path, "cohort file")
    file = str(path)
    unknown = set(data) - COHORT_KEYS
    if unknown:
        raise DataError(f"unknown keys {sorted(unknown)}; expected some of {sorted(COHORT_KEYS)}",
                        file=file)
    if ("cohort" in data) == ("patients" in data):
        raise DataError("give exactly one of 'cohort: {n_patients, seed, config}' and "
                        "'patients: [files]'", file=file)
    if "cohort" in data:
        spec = data["cohort"]
        if not isinstance(spec, dict):
            raise DataError("cohort must be a mapping {n_patients, seed, config}", file=file)
        bad = set(spec) - {"n_patients", "seed", "config"}
        if bad:
            raise DataError(f"cohort: unknown keys {sorted(bad)}; expected n_patients, seed, "
                            f"config", file=file)
        n, seed = spec.get("n_patients"), spec.get("seed", 0)
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise DataError(f"cohort.n_patients must be a whole number >= 1, got {n!r}",
                            file=file)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise DataError(f"cohort.seed must be a whole number >= 0, got {seed!r}", file=file)
        overrides = spec.get("config") or {}
        if not isinstance(overrides, dict):
            raise DataError("cohort.config must be a mapping of CohortConfig fields", file=file)
        fields = {f.name for f in dataclasses.fields(patients_mod.CohortConfig)}
        bad = set(overrides) - fields
        if bad:
            raise DataError(f"cohort.config: unknown keys {sorted(bad)}; expected some of "
                            f"{sorted(fields)}", file=file)
        try:
            config = patients_mod.CohortConfig(**overrides)
        except (TypeError, ValueError, LapcamError) as exc:
            raise DataError(f"cohort.config: {exc}", file=file) from None
        patients = tuple(patients_mod.sample_cohort(n, seed, config))
    else:
        files = data["patients"]
        if not isinstance(files, list) or not files:
            raise DataError("patients must be a non-empty list of patient files", file=file)
        patients = tuple(patients_mod.load_patient((path.parent / str(f)).resolve())
                         for f in files)
    names = [p.name for p in patients]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise DataError(f"patient names must be unique, repeated: {dup}", file=file)
    for n in names:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", n):
            raise DataError(f"patient name {n!r}: use letters, digits, _ . - only", file=file)

    ctl = data.get("controllers", ["default", "retuned"])
    if not isinstance(ctl, list) or not ctl or any(c not in VARIANTS for c in ctl) \
            or len(set(ctl)) != len(ctl):
        raise DataError(f"controllers must be a list of distinct names out of {list(VARIANTS)}, "
                        f"got {ctl!r}", file=file)
    dc = (path.parent / str(data.get("default_controller",
                                     "../results/controller/controller.json"))).resolve()
    if not dc.is_file():
        raise DataError(f"default_controller {dc} not found (run `lapcam design`)", file=file)
    try:
        doc = json.loads(dc.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"not valid JSON: {exc}", file=str(dc)) from None
    if not isinstance(doc, dict) or "controller" not in doc:
        raise DataError("a controller design needs a 'controller' mapping (lapcam design "
                        "output)", file=str(dc))
    scen = data.get("scenarios")
    if not isinstance(scen, list) or not scen:
        raise DataError("scenarios must be a non-empty list of scenario files", file=file)
    fmus: dict = {}
    scenarios = tuple(_load_scenario(e, i, path, fmus, str(dc)) for i, e in enumerate(scen))
    snames = [s.name for s in scenarios]
    if len(set(snames)) != len(snames):
        raise DataError(f"scenario names must be unique (give 'name:'), got {snames}", file=file)

    return Cohort(source=file, description=str(data.get("description", "")), patients=patients,
                  scenarios=scenarios, controllers=tuple(ctl), default_controller=doc,
                  default_controller_path=str(dc), fmus=fmus)


# --------------------------------------------------------------------------------------------
# One run: a patient put into a scenario (runs on a worker)
# --------------------------------------------------------------------------------------------

def _shifted_wall(spec, wall_m: float, where: str):
    """The ``plant.H`` input spec moved so that H(0) = wall_m (module docstring)."""
    from lapcam.pipeline.cosim_yaml import time_function
    if spec is None:
        return float(wall_m)
    d = float(wall_m) - float(time_function(spec, where)(0.0))
    if isinstance(spec, (int, float)):
        return float(wall_m)
    (kind, p), = spec.items()
    p = dict(p)
    if kind == "step":
        p["before"], p["after"] = float(p["before"]) + d, float(p["after"]) + d
    elif kind == "ramp":
        p["initial"] = float(p.get("initial", 0.0)) + d
    elif kind == "table":
        p["value"] = [float(v) + d for v in p["value"]]
    return {kind: p}


def set_point_gap_m(patient, H_m: float, F_N: float, D_range_m=(0.0, 0.06)) -> float:
    """Stator gap D [m] at which the patient's capsule rests with contact force ``F_N`` on a
    wall ``H_m``, clipped to the arm's range: the static closed form of the bed
    (``tissue_steady.static_normal_force_N(delta) = F``), the magnet's inverse pull
    (``F_my(h) = F + m g``) and ``D = h - H - e_s - e_r + delta`` (DESIGN.md 2.4)."""
    from dataclasses import replace
    from scipy.optimize import brentq
    from lapcam.models.plant import PlantParams, default_plant_tissue
    from lapcam.models.tissue_steady import static_normal_force_N
    from lapcam.pipeline.controller import MagnetModel
    params = PlantParams(tissue=replace(default_plant_tissue(), chain=patient.chain()))
    tp, mp, cp = params.tissue, params.magnet, params.capsule
    delta = brentq(lambda d: static_normal_force_N(tp, d) - F_N, 1e-9, 0.5 * tp.radius_m,
                   xtol=1e-12)
    h = MagnetModel(mp).distance_for_pull_m(F_N + cp.mass_kg * cp.g_m_per_s2)
    D = h - H_m - mp.e_s_m - mp.e_r_m + delta
    return float(min(max(D, D_range_m[0]), D_range_m[1]))


def _set_start_gap(system: dict, loop_block: str, D0_m: float) -> None:
    for block in system.get("blocks") or []:
        if block.get("name") == loop_block:
            block["controller"] = {**(block.get("controller") or {}), "D0_m": float(D0_m)}
            if isinstance(block.get("arm"), dict) and "D0_m" in block["arm"]:
                block["arm"] = {**block["arm"], "D0_m": float(D0_m)}


def patient_system(system: dict, patient, controller_file: str, loop_block: str,
                   D0_m: float | None = None, wall: str = "shift") -> dict:
    """The flattened scenario with the patient's tissue, wall (``wall``: "shift" the profile
    to start at the patient's wall, or keep the "scenario"'s), sensors and the controller;
    ``D0_m``: the initial gap (None: the scenario's)."""
    s = copy.deepcopy(system)
    sv = dict(s.get("start_values") or {})
    sv.update({k: float(v) for k, v in patient.plant_start_values().items()})
    s["start_values"] = sv
    inputs = dict(s.get("inputs") or {})
    if wall == "shift":
        inputs["plant.H"] = _shifted_wall(inputs.get("plant.H"), patient.wall_thickness_m,
                                          "inputs.plant.H")
    elif "plant.H" not in inputs:
        inputs["plant.H"] = float(sv.get("plant.H", 0.026))
    s["inputs"] = inputs
    found = False
    for block in s.get("blocks") or []:
        cls = str(block.get("class", ""))
        if cls.endswith(":ForceSensor"):
            block["noise_sigma_N"] = float(patient.force_noise_N)
            block["seed"] = int(patient.seed)
            block["gain_error"] = getattr(patient, "force_gain_error", None)
            if getattr(patient, "force_hysteresis_N", None) is not None:
                block["hysteresis_N"] = float(patient.force_hysteresis_N)
        if block.get("name") == loop_block:
            found = True
            hall = dict(block.get("hall") or {})
            if getattr(patient, "hall_noise_m", None) is not None:
                hall["noise_sigma_m"] = float(patient.hall_noise_m)
            hall["seed"] = int(patient.seed) + 1
            block["hall"] = hall
            ctl = {k: v for k, v in (block.get("controller") or {}).items()
                   if k not in DESIGN_KEYS}
            ctl["design"] = controller_file
            block["controller"] = ctl
    if not found:
        raise DataError(f"scenario has no block named {loop_block!r} (closed_loop.loop_block)")
    if D0_m is not None:
        _set_start_gap(s, loop_block, D0_m)
    return s


def effective_controller_sha256(doc: dict | None) -> str | None:
    """Hash of what the loop block reads from a design document (ForceController: the
    ``controller`` gains and schedule, ``set_point_N``, ``limits``): equal hashes, equal runs."""
    if not isinstance(doc, dict):
        return None
    return _hash({k: doc.get(k) for k in ("controller", "set_point_N", "limits")})


def run_one(patient, scenario: ScenarioSpec, variant: str, controller: dict | None,
            closed_loop: ClosedLoopConfig, cache_dir: str, estimate: dict | None = None,
            same_doc: dict | None = None, same_result: dict | None = None) -> dict:
    """One run (on a worker): the row, or a row with ``error`` set if the run cannot be made.

    ``controller``: the design document; ``estimate``: the result of :func:`estimate_one`,
    whose controller is used instead when given (a retuned run depending on its estimation).
    ``same_doc``/``same_result``: another run of this patient and scenario (the default
    controller's) and its result: if this run's controller has the same effective content
    (:func:`effective_controller_sha256`), the simulation would be the same, bit for bit, and
    that result is returned instead of simulating again.
    """
    import time
    from lapcam.pipeline.closed_loop import run_scenario
    from lapcam.pipeline.cosim_yaml import time_function
    row = {"error": ""}
    t0, c0 = time.perf_counter(), time.process_time()
    if estimate is not None:
        controller = estimate["controller"]
    if controller is None:
        why = (estimate or {}).get("error") or "the estimation failed"
        row["error"] = f"no retuned controller: {why}"
        return {"row": row, "wall_time_s": time.perf_counter() - t0, "pid": os.getpid()}
    if same_result is not None and effective_controller_sha256(controller) == \
            effective_controller_sha256(same_doc):
        return {"row": dict(same_result["row"]), "wall_time_s": time.perf_counter() - t0,
                "pid": os.getpid(), "reused": True}
    system = dict(scenario.system)
    system["fmus"] = {k: str(_worker_fmu_path(sha, cache_dir))
                      for k, sha in scenario.system["fmus"].items()}
    if system.get("initial_states_from"):
        system["initial_states_from"] = str(_worker_fmu_path(system["initial_states_from"],
                                                             cache_dir))
    with tempfile.TemporaryDirectory(prefix="lapcam-run-") as tmp:
        design = Path(tmp) / "controller.json"
        design.write_text(json.dumps(controller))
        psys = patient_system(system, patient, str(design), closed_loop.loop_block,
                              wall=scenario.wall)
        if scenario.start == "set_point":
            H0 = float(time_function(psys["inputs"]["plant.H"], "plant.H")(0.0))
            lim = controller.get("limits", {})
            D0 = set_point_gap_m(patient, H0, closed_loop.set_point_N,
                                 (float(lim.get("D_min_m", 0.0)),
                                  float(lim.get("D_max_m", 0.06))))
            _set_start_gap(psys, closed_loop.loop_block, D0)
        loop = next(b for b in psys["blocks"] if b.get("name") == closed_loop.loop_block)
        row["D0_m"] = float(loop["controller"].get("D0_m", 0.010))   # ForceControlLoop's default
        path = Path(tmp) / f"{scenario.name}.yaml"
        path.write_text(yaml.safe_dump(psys, sort_keys=False))
        try:
            _, metrics = run_scenario(path, "open" if variant == "open" else "closed",
                                      closed_loop)
            row.update({k: metrics[k] for k in METRIC_COLUMNS})
        except LapcamError as exc:       # e.g. no rest state: the capsule cannot anchor
            row["error"] = str(exc).replace(str(path), scenario.name)
    return {"row": row, "wall_time_s": time.perf_counter() - t0,
            "cpu_time_s": time.process_time() - c0, "pid": os.getpid()}


def estimate_one(patient, estimation_config, design_config=None) -> dict:
    """Insertion test, estimation and retune for one patient (on a worker):
    ``{"controller": controller.json-style dict or None, "error", "estimate": {...}}``."""
    import time
    from lapcam.pipeline.estimation import estimate_patient
    t0 = time.perf_counter()
    try:
        res = estimate_patient(patient, estimation_config, design_config)
    except LapcamError as exc:
        return {"controller": None, "error": str(exc), "estimate": {},
                "wall_time_s": time.perf_counter() - t0}
    error = "" if res.controller is not None else "the retune gave no controller"
    return {"controller": res.controller, "error": error, "estimate": _estimate_fields(res),
            "wall_time_s": time.perf_counter() - t0, "compute_s": getattr(res, "compute_s", None),
            "retune_s": getattr(res, "retune_s", None)}


#: EstimationResult fields copied into the retuned rows as ``est_<field>`` (deterministic ones:
#: no compute times, so rows do not depend on the machine)
ESTIMATE_FIELDS = ("stiffness_scale", "time_scale", "wall_thickness_m", "set_point_N",
                   "set_point_feasible", "force_offset_N", "residual_rms_m", "window_s",
                   "D_hold_m")


def _estimate_fields(res) -> dict:
    out = {}
    for k in ESTIMATE_FIELDS:
        v = getattr(res, k, None)
        if isinstance(v, (bool, np.bool_)):
            out[f"est_{k}"] = bool(v)
        elif isinstance(v, (int, float, np.floating, np.integer)):
            out[f"est_{k}"] = float(v)
    return out


# --------------------------------------------------------------------------------------------
# Plan, resume and the client loop
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RunSpec:
    key: str
    patient: object
    scenario: ScenarioSpec
    variant: str
    spec_sha256: str


def _patient_dict(patient) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(patient), default=_json_default))


def estimation_sha256(patient, estimation_config, design_config=None) -> str:
    est = None if estimation_config is None else dataclasses.asdict(estimation_config)
    des = None if design_config is None else dataclasses.asdict(design_config)
    return _hash({"v": SPEC_VERSION, "patient": _patient_dict(patient), "estimation": est,
                  "design": des})


def plan_runs(cohort: Cohort, closed_loop: ClosedLoopConfig, estimation_config,
              design_config=None) -> list[RunSpec]:
    """Every patient x scenario x controller, with a hash of everything the run depends on."""
    default_sha = _hash(cohort.default_controller)
    runs = []
    for p in cohort.patients:
        est_sha = estimation_sha256(p, estimation_config, design_config)
        for s in cohort.scenarios:
            for v in cohort.controllers:
                ctl = est_sha if v == "retuned" else default_sha
                sha = _hash({"v": SPEC_VERSION, "patient": _patient_dict(p),
                             "scenario": s.name, "system": s.system, "start": s.start,
                             "wall": s.wall,
                             "variant": v,
                             "controller": ctl, "closed_loop": dataclasses.asdict(closed_loop)})
                runs.append(RunSpec(f"{p.name}__{s.name}__{v}", p, s, v, sha))
    return runs


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None                    # unreadable: treated as not done (rewritten atomically)


def finished(out: Path, run: RunSpec) -> bool:
    doc = _read_json(Path(out) / "runs" / f"{run.key}.json")
    return isinstance(doc, dict) and doc.get("spec_sha256") == run.spec_sha256


def _row(run: RunSpec, result_row: dict, estimate: dict | None, controller: dict,
         default_controller: dict) -> dict:
    row = {"key": run.key, "patient": run.patient.name, "scenario": run.scenario.name,
           "controller": run.variant, "mode": "open" if run.variant == "open" else "closed"}
    for k, v in _patient_dict(run.patient).items():        # the patient's fields, SI units
        if k == "name":
            continue
        if isinstance(v, list):
            stem = k[:-1] if k.endswith("s") else k            # element_stiffness_scale1..4
            row.update({f"{stem}{i}": float(x) for i, x in enumerate(v, start=1)})
        elif k == "seed":
            row["patient_seed"] = int(v)
        else:
            row[k] = math.nan if v is None else v
    c = controller.get("controller", {}) if isinstance(controller, dict) else {}
    row["controller_is_default"] = effective_controller_sha256(controller) == \
        effective_controller_sha256(default_controller)
    row["kp_m_per_N"] = float(c.get("kp_m_per_N", math.nan))
    row["ki_m_per_Ns"] = float(c.get("ki_m_per_Ns", math.nan))
    row["D0_m"] = float(result_row.get("D0_m", math.nan))
    row.update({k: result_row.get(k, math.nan) for k in METRIC_COLUMNS})
    for k in BOOL_COLUMNS:
        if isinstance(row[k], float) and math.isnan(row[k]):
            row[k] = None
    row["error"] = result_row.get("error", "")
    if estimate:
        row.update(estimate)
    return row


@dataclass
class SweepOutcome:
    rows: list
    n_planned: int
    n_skipped: int
    n_run: int
    n_failed: int
    failures: list = field(default_factory=list)
    wall_time_s: float = math.nan
    n_estimated: int = 0               # estimation tasks run (not reused from controllers/)


def _make_client(scheduler: str | None, workers: int, config: SweepConfig):
    import dask
    from distributed import Client, LocalCluster
    dask.config.set({"distributed.scheduler.allowed-failures": config.allowed_failures})
    if scheduler:
        return Client(scheduler), None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=config.threads_per_worker,
                           processes=True, dashboard_address=None,
                           memory_limit=config.worker_memory_limit)
    return Client(cluster), cluster


def run_sweep(cohort: Cohort, out: str | Path, *, config: SweepConfig = SweepConfig(),
              closed_loop: ClosedLoopConfig = ClosedLoopConfig(), estimation_config=None,
              design_config=None, client=None, scheduler: str | None = None,
              workers: int | None = None, progress: bool = True) -> SweepOutcome:
    """Run every unfinished run of ``cohort`` and write ``out`` (module docstring).

    ``estimation_config``/``design_config``: how retuned controllers are made
    (``estimate_patient``; None: their defaults). ``client``: an existing dask Client; else
    ``scheduler`` (address) or a local cluster of ``workers`` processes (default
    ``config.workers``). A cluster is started only if something is left to run.
    """
    import time
    from distributed import as_completed
    from tqdm import tqdm
    t_start = time.perf_counter()
    out = Path(out)
    if estimation_config is None and "retuned" in cohort.controllers:
        from lapcam.pipeline.estimation import EstimationConfig
        estimation_config = EstimationConfig()
    runs = plan_runs(cohort, closed_loop, estimation_config, design_config)
    todo = [r for r in runs if not finished(out, r)]
    n_skipped = len(runs) - len(todo)
    if n_skipped:
        log.info("%d of %d runs already finished in %s: skipped", n_skipped, len(runs), out)
    failures, n_estimated = [], 0
    todo_keys = {r.key for r in todo}
    done = [r for r in runs if r.key not in todo_keys]      # their rows start runs.h5
    table = _RunsTable(out / RUNS_TABLE, dict(zip((r.key for r in done), collect_rows(out, done))),
                       len(runs), config.table_interval_s)
    if todo:
        own = client is None
        cluster = None
        if own:
            client, cluster = _make_client(scheduler, workers or config.workers, config)
        try:
            failures, n_estimated = _execute(client, cohort, todo, out, config, closed_loop,
                                             (estimation_config, design_config), progress,
                                             as_completed, tqdm, table)
        finally:
            if own:
                client.close()
                if cluster is not None:
                    cluster.close()
    rows = collect_rows(out, runs)
    write_outputs(out, rows, cohort, closed_loop, config, n_planned=len(runs))
    run_failures = [f for f in failures if not f[0].startswith("estimate ")]
    return SweepOutcome(rows=rows, n_planned=len(runs), n_skipped=n_skipped,
                        n_run=len(todo) - len(run_failures), n_failed=len(run_failures),
                        failures=failures, wall_time_s=time.perf_counter() - t_start,
                        n_estimated=n_estimated)


def _execute(client, cohort, todo, out, config, closed_loop, retune_configs, progress,
             as_completed, tqdm, table: _RunsTable) -> tuple[list, int]:
    estimation_config, design_config = retune_configs
    shipment = FmuShipment({sha: Path(p).read_bytes() for sha, p in cohort.fmus.items()},
                           str(config.cache_dir()))
    client.register_plugin(shipment, name=FmuShipment.name)
    cache_dir = str(config.cache_dir())
    est_futures, controllers, estimates = {}, {}, {}
    futures, by_run = {}, {}
    # non-retuned runs first: a retuned run whose controller turns out to be the default one
    # takes the default run's result (run_one's same_doc/same_result) instead of simulating
    for r in sorted(todo, key=lambda r: r.variant == "retuned"):
        p = r.patient
        ctl, est = cohort.default_controller, None
        same = None
        if r.variant == "retuned" and "default" in cohort.controllers:
            key = (p.name, r.scenario.name, "default")
            same = by_run.get(key)
            if same is None:
                done = _read_json(out / "runs" / f"{p.name}__{r.scenario.name}__default.json")
                if isinstance(done, dict) and isinstance(done.get("row"), dict):  # finished
                    same = {"row": {k: done["row"].get(k) for k in
                                    METRIC_COLUMNS + ["error", "D0_m"]}}
        if r.variant == "retuned":
            if p.name not in controllers and p.name not in est_futures:
                est_sha = estimation_sha256(p, estimation_config, design_config)
                doc = _read_json(out / "controllers" / f"{p.name}.json")
                if isinstance(doc, dict) and doc.get("estimation_sha256") == est_sha:
                    controllers[p.name], estimates[p.name] = doc["controller"], doc["estimate"]
                else:
                    est_futures[p.name] = client.submit(
                        estimate_one, p, estimation_config, design_config, pure=False,
                        key=f"lapcam-estimate-{p.name}-{est_sha[:16]}")
            ctl = controllers.get(p.name)
            est = est_futures.get(p.name)       # a future: dask passes its result
        fut = client.submit(run_one, p, r.scenario, r.variant, ctl, closed_loop, cache_dir, est,
                            cohort.default_controller if same is not None else None, same,
                            pure=False, key=f"lapcam-run-{r.spec_sha256[:24]}")
        futures[fut] = r
        by_run[(p.name, r.scenario.name, r.variant)] = fut
    by_future = dict(futures)
    est_by_future = {f: name for name, f in est_futures.items()}
    failures = []
    bar = tqdm(total=len(futures), desc="sweep runs", unit="run", disable=not progress)
    pending_rows = []                     # retuned runs done before their estimate was saved
    try:
        for fut in as_completed(list(futures) + list(est_futures.values())):
            if fut in est_by_future:
                name = est_by_future[fut]
                try:
                    res = fut.result()
                except Exception as exc:   # noqa: BLE001 -- a worker crash or a bug: reported
                    failures.append((f"estimate {name}", repr(exc)))
                    continue
                patient = next(r.patient for r in todo if r.patient.name == name)
                est_sha = estimation_sha256(patient, estimation_config, design_config)
                if res["controller"] is not None:
                    atomic_write(out / "controllers" / f"{name}.json", lambda tmp: Path(tmp)
                                 .write_text(json.dumps({"estimation_sha256": est_sha,
                                                         "patient": _patient_dict(patient),
                                                         **res}, indent=1,
                                                        default=_json_default)))
                controllers[name], estimates[name] = res["controller"], res["estimate"]
                continue
            r = by_future[fut]
            try:
                res = fut.result()
            except Exception as exc:       # noqa: BLE001 -- KilledWorker after allowed_failures
                failures.append((r.key, repr(exc)))
                bar.update(1)
                continue
            if r.variant == "retuned" and r.patient.name not in controllers:
                pending_rows.append((r, res))
            else:
                table.add(r.key, _save_run(out, r, res, controllers, estimates, cohort))
            bar.update(1)
        for r, res in pending_rows:
            table.add(r.key, _save_run(out, r, res, controllers, estimates, cohort))
    finally:
        bar.close()
        table.flush()
    for key, msg in failures:
        log.error("%s failed: %s", key, msg)
    return failures, len(est_futures)


def _save_run(out, r: RunSpec, res: dict, controllers, estimates, cohort) -> dict:
    """Write the run's file (atomically) and return its row."""
    ctl = controllers.get(r.patient.name) if r.variant == "retuned" else cohort.default_controller
    est = estimates.get(r.patient.name) if r.variant == "retuned" else None
    doc = {"spec_sha256": r.spec_sha256,
           "row": _row(r, res["row"], est, ctl or {}, cohort.default_controller),
           "wall_time_s": res["wall_time_s"], "cpu_time_s": res.get("cpu_time_s"),
           "pid": res["pid"],
           "reused_default_run": bool(res.get("reused", False))}
    atomic_write(Path(out) / "runs" / f"{r.key}.json",
                 lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=1,
                                                             default=_json_default)))
    return doc["row"]


def collect_rows(out: str | Path, runs: list[RunSpec]) -> list[dict]:
    """The rows of the planned runs that have finished (one per key, in plan order)."""
    rows = []
    for r in runs:
        doc = _read_json(Path(out) / "runs" / f"{r.key}.json")
        if isinstance(doc, dict) and doc.get("spec_sha256") == r.spec_sha256:
            rows.append(doc["row"])
    return rows


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------

def _z(confidence: float) -> float:
    from scipy.stats import norm
    return float(norm.ppf(0.5 + confidence / 2.0))


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (Wilson 1927; Newcombe 1998)."""
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= k <= n:
        raise ParameterError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    z = _z(confidence)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_mean_interval(x, confidence: float = 0.95, samples: int = 2000,
                            seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``x`` (seeded, so reproducible)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return (math.nan, math.nan)
    if x.size == 1 or np.all(x == x[0]):
        return (float(x[0]), float(x[0]))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(samples, x.size))].mean(axis=1)
    a = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [a, 1.0 - a])
    return (float(lo), float(hi))


def _median(x) -> float:
    """Median that allows +inf (np.percentile computes inf - inf between neighbours)."""
    x = np.sort(np.asarray(x, dtype=float))
    if x.size == 0:
        return math.nan
    a, b = x[(x.size - 1) // 2], x[x.size // 2]
    return float(a if a == b else 0.5 * (a + b))


def _group_summary(df: pd.DataFrame, config: SweepConfig) -> dict:
    cl = config.confidence_level
    ok = df[df["error"].fillna("") == ""]
    n = len(ok)
    out = {"n_runs": int(len(df)), "n_errors": int(len(df) - n),
           "n_patients": int(df["patient"].nunique())}
    band_violation = ok["time_outside_band_s"].astype(float) > 0.0
    for name, flags in (("fall", ok["fall"].astype(bool)),
                        ("overload", ok["overload"].astype(bool)),
                        ("band_violation", band_violation)):
        k = int(flags.sum())
        lo, hi = wilson_interval(k, n, cl)
        out.update({f"{name}_count": k, f"{name}_rate": k / n if n else math.nan,
                    f"{name}_rate_ci_low": lo, f"{name}_rate_ci_high": hi})
    for col in ("time_outside_band_s", "min_Fc_N", "max_Fc_N", "rms_error_N"):
        x = ok[col].astype(float).to_numpy()
        fin = x[np.isfinite(x)]
        lo, hi = bootstrap_mean_interval(fin, cl, config.bootstrap_samples, config.bootstrap_seed)
        out.update({f"{col}_mean": float(fin.mean()) if fin.size else math.nan,
                    f"{col}_mean_ci_low": lo, f"{col}_mean_ci_high": hi})
        for q in config.percentiles:
            out[f"{col}_p{q:g}"] = float(np.percentile(fin, q)) if fin.size else math.nan
    frac = ok["time_outside_band_s"].astype(float) / ok["duration_s"].astype(float)
    out["fraction_outside_band_mean"] = float(frac.mean()) if n else math.nan
    s = ok["settling_s"].astype(float).to_numpy()
    out["settled_count"] = int(np.isfinite(s).sum())
    out["settling_s_p50"] = _median(s)                                  # inf: never settled
    return out


def summarise_rows(rows: list[dict], config: SweepConfig = SweepConfig()) -> tuple[list, dict]:
    """(summary rows per controller x scenario and per controller over all scenarios,
    paired comparison default vs retuned)."""
    df = pd.DataFrame(rows)
    table = []
    if df.empty:
        return table, {}
    for ctl in [c for c in VARIANTS if c in set(df["controller"])]:
        d = df[df["controller"] == ctl]
        for scen in sorted(set(d["scenario"])) + ["all"]:
            g = d if scen == "all" else d[d["scenario"] == scen]
            table.append({"controller": ctl, "scenario": scen, **_group_summary(g, config)})
    comparison = {}
    if {"default", "retuned"} <= set(df["controller"]):
        ok = df[df["error"].fillna("") == ""]
        bad = ok.assign(bad=ok["fall"].astype(bool) | ok["overload"].astype(bool)
                        | (ok["time_outside_band_s"].astype(float) > 0))
        piv = bad.pivot_table(index=["patient", "scenario"], columns="controller", values="bad",
                              aggfunc="first").dropna(subset=["default", "retuned"])
        piv = piv.astype(bool)
        comparison = {
            "pairs": int(len(piv)),
            "outcome": "fall or overload or any time outside [F_min, F_max]",
            "default_only_bad": int((piv["default"] & ~piv["retuned"]).sum()),
            "retuned_only_bad": int((~piv["default"] & piv["retuned"]).sum()),
            "both_bad": int((piv["default"] & piv["retuned"]).sum()),
            "neither_bad": int((~piv["default"] & ~piv["retuned"]).sum()),
            "default_bad_patients": sorted({p for (p, _), v in piv["default"].items() if v}),
        }
        if "controller_is_default" in df:
            ret = df[df["controller"] == "retuned"]
            same = ret["controller_is_default"].map(lambda v: v is True or v == "true")
            comparison["retuned_equal_to_default_patients"] = int(ret[same]["patient"].nunique())
            comparison["retuned_patients"] = int(ret["patient"].nunique())
    return table, comparison


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------

def _csv_frame(rows: list[dict]) -> pd.DataFrame:
    frame = pd.DataFrame(rows)
    for c in BOOL_COLUMNS:
        if c in frame:
            frame[c] = frame[c].map(lambda b: "" if b is None else ("true" if b else "false"))
    return frame


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


#: unit attribute of a runs.h5 column from its name's suffix (longest suffix first)
_UNIT_SUFFIXES = (("_m_per_Ns", "m/(N s)"), ("_m_per_N", "m/N"), ("_m_per_s", "m/s"),
                  ("_N_per_m", "N/m"), ("_Ns_per_m", "N s/m"), ("_pct", "%"), ("_N", "N"),
                  ("_m", "m"), ("_s", "s"))


def _column_unit(name: str) -> str:
    for suffix, unit in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return ""


def write_runs_table(path: str | Path, rows: list[dict], *, n_planned: int,
                     complete: bool) -> None:
    """``runs.h5``: one row per finished run, as runs.csv, in HDF5 (h5py), written atomically.

    Group ``runs``: one 1-D dataset per column, in row order, with attributes ``unit`` (from
    the column name's suffix: ``_m``, ``_N``, ``_s``, ``_m_per_N`` ...; "" for counts, flags,
    text) and ``kind`` (``float``, ``int``, ``bool`` stored as 1.0/0.0 with NaN for "not
    applicable", ``text``). File attributes: ``n_rows``, ``n_planned``, ``complete`` (False
    while the sweep is still running). :func:`read_runs_table` reads it back."""
    import h5py
    frame = pd.DataFrame(rows)

    def kind_of(values) -> str:
        present = [v for v in values if v is not None and not (isinstance(v, float)
                                                                and math.isnan(v))]
        if present and all(isinstance(v, (bool, np.bool_)) for v in present):
            return "bool"
        if all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))
               for v in present) and len(present) == len(values) and present:
            return "int"
        if all(isinstance(v, (int, float, np.integer, np.floating))
               and not isinstance(v, (bool, np.bool_)) for v in present):
            return "float"
        return "text"

    def write(tmp):
        with h5py.File(tmp, "w") as f:
            f.attrs["n_rows"], f.attrs["n_planned"] = len(frame), int(n_planned)
            f.attrs["complete"] = bool(complete)
            f.attrs["description"] = ("lapcam sweep: one row per finished run (runs.csv in "
                                      "HDF5); SI units, see each column's 'unit'")
            g = f.create_group("runs")
            g.attrs["columns"] = [str(c) for c in frame.columns]   # HDF5 lists names sorted
            for c in frame.columns:
                values = list(frame[c])
                kind = kind_of(values)
                if kind == "text":
                    data = np.array(["" if v is None or (isinstance(v, float) and math.isnan(v))
                                     else str(v) for v in values], dtype=object)
                    ds = g.create_dataset(c, data=data, dtype=h5py.string_dtype())
                elif kind == "int":
                    ds = g.create_dataset(c, data=np.array(values, dtype=np.int64))
                else:
                    data = np.array([math.nan if v is None else float(v) for v in values],
                                    dtype=np.float64)
                    ds = g.create_dataset(c, data=data)
                ds.attrs["unit"], ds.attrs["kind"] = _column_unit(c), kind
    atomic_write(Path(path), write)


def read_runs_table(path: str | Path) -> pd.DataFrame:
    """The rows of a ``runs.h5`` (:func:`write_runs_table`); flags as True/False/None."""
    import h5py
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DataError(f"not a readable runs table ({exc})", file=path) from exc
    with f:
        if "runs" not in f:
            raise DataError("no group 'runs': not a lapcam sweep table", file=path)
        columns = {}
        g = f["runs"]
        for c in g.attrs.get("columns", sorted(g)):
            ds = g[c]
            kind = ds.attrs.get("kind", "float")
            if kind == "text":
                columns[c] = [v.decode() if isinstance(v, bytes) else v for v in ds[()]]
            elif kind == "bool":
                columns[c] = [None if math.isnan(v) else bool(v) for v in ds[()]]
            else:
                columns[c] = ds[()]
        return pd.DataFrame(columns)


class _RunsTable:
    """runs.h5 kept up to date while results arrive: rewritten (atomically) when a row arrived
    and ``interval_s`` passed since the last write; :meth:`flush` writes what is pending."""

    def __init__(self, path: Path, rows: dict, n_planned: int, interval_s: float):
        import time
        self.path, self.rows, self.n_planned, self.interval_s = path, dict(rows), n_planned, \
            interval_s
        self._clock, self._last, self._pending, self.writes = time.monotonic, -math.inf, \
            False, 0

    def add(self, key: str, row: dict) -> None:
        self.rows[key] = row
        self._pending = True
        if self._clock() - self._last >= self.interval_s:
            self.flush()

    def flush(self) -> None:
        if self._pending:
            write_runs_table(self.path, list(self.rows.values()), n_planned=self.n_planned,
                             complete=False)
            self._last, self._pending = self._clock(), False
            self.writes += 1


def write_outputs(out: Path, rows: list[dict], cohort: Cohort, closed_loop: ClosedLoopConfig,
                  config: SweepConfig, n_planned: int | None = None) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_runs_table(out / RUNS_TABLE, rows, n_planned=len(rows) if n_planned is None
                     else n_planned, complete=n_planned is None or len(rows) == n_planned)
    if rows:
        frame = _csv_frame(rows)
        atomic_write(out / "runs.csv",
                     lambda tmp: frame.to_csv(tmp, index=False, float_format="%.6g"))
    table, comparison = summarise_rows(rows, config)
    if table:
        st = pd.DataFrame(table)
        atomic_write(out / "summary.csv",
                     lambda tmp: st.to_csv(tmp, index=False, float_format="%.6g"))
    doc = {"cohort_file": cohort.source, "description": cohort.description,
           "n_patients": len(cohort.patients), "scenarios": [s.name for s in cohort.scenarios],
           "controllers": list(cohort.controllers),
           "default_controller": cohort.default_controller_path,
           "band_N": [closed_loop.F_min_N, closed_loop.F_max_N],
           "confidence_level": config.confidence_level,
           "intervals": "rates: Wilson score; means: percentile bootstrap "
                        f"({config.bootstrap_samples} resamples, seed {config.bootstrap_seed})",
           "n_runs_finished": len(rows), "summary": table, "default_vs_retuned": comparison}
    atomic_write(out / "summary.json",
                 lambda tmp: Path(tmp).write_text(json.dumps(_clean(doc), indent=1)))
    if rows:
        plot_outcomes(rows, closed_loop, out / FIGURE)


def plot_outcomes(rows: list[dict], closed_loop: ClosedLoopConfig, path: Path) -> None:
    """Extremes of F_c and time outside the band against wall thickness and stiffness scale."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    df = pd.DataFrame(rows)
    df = df[df["error"].fillna("") == ""]
    colours = {"default": "tab:blue", "retuned": "tab:green", "open": "tab:red"}
    markers = {"default": "o", "retuned": "^", "open": "s"}       # retuned often = default
    fig, axes = plt.subplots(3, 2, figsize=(9, 8.5), dpi=100, sharex="col")
    ys = (("min_Fc_N", "min F_c [N]"), ("max_Fc_N", "max F_c [N]"),
          ("time_outside_band_s", "time outside band [s]"))
    xs = (("wall_thickness_m", 1e3, "wall thickness H(0) [mm]"),
          ("stiffness_scale", 1.0, "stiffness scale [-]"))
    for i, (ycol, ylabel) in enumerate(ys):
        for j, (xcol, xk, xlabel) in enumerate(xs):
            ax = axes[i, j]
            for ctl, g in df.groupby("controller"):
                bad = g["fall"].astype(bool) | g["overload"].astype(bool)
                ax.scatter(g[xcol] * xk, g[ycol].astype(float), s=22, alpha=0.8,
                           marker=markers.get(ctl, "o"), facecolors="none",
                           edgecolors=colours.get(ctl, "k"), label=ctl)
                if bad.any():
                    ax.scatter(g[xcol][bad] * xk, g[ycol][bad].astype(float), s=40,
                               marker="x", color=colours.get(ctl, "k"))
            if ycol != "time_outside_band_s":
                ax.axhline(closed_loop.F_min_N, color="k", lw=0.6, ls="--")
                ax.axhline(closed_loop.F_max_N, color="k", lw=0.6, ls="--")
            if xcol == "stiffness_scale":
                ax.set_xscale("log")
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(ylabel)
            if i == 2:
                ax.set_xlabel(xlabel)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"cohort sweep: {df['patient'].nunique()} patients, band "
                 f"[{closed_loop.F_min_N:g}, {closed_loop.F_max_N:g}] N (dashed), x = fall or "
                 f"overload", fontsize=9)
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)


def sweep_report_section(directory: str | Path) -> str:
    """An HTML section (figure embedded) from a sweep's ``summary.json`` and figure."""
    import html
    directory = Path(directory)
    doc = _read_json(directory / "summary.json")
    if not isinstance(doc, dict):
        raise DataError("no sweep summary (run `lapcam sweep`)", file=str(directory /
                                                                         "summary.json"))
    e = html.escape
    parts = [f"<section id='cohort-sweep'><h2>Virtual-patient cohort sweep</h2>",
             f"<p>Cohort <i>{e(str(doc.get('description', '')))}</i>: "
             f"{doc.get('n_patients')} patients, "
             f"scenarios {e(', '.join(doc.get('scenarios', [])))}, "
             f"{doc.get('n_runs_finished')} runs. Intervals: {e(doc.get('intervals', ''))}, "
             f"{100 * doc.get('confidence_level', 0.95):g} %.</p>",
             "<table><tr><th>controller</th><th>scenario</th><th>runs</th><th>fall rate</th>"
             "<th>overload rate</th><th>runs outside band</th><th>time outside band, mean [s]"
             "</th><th>min F_c p5 [N]</th><th>max F_c p95 [N]</th></tr>"]

    def rate(r, name):
        v, lo, hi = (r.get(f"{name}_rate"), r.get(f"{name}_rate_ci_low"),
                     r.get(f"{name}_rate_ci_high"))
        if v is None:
            return "-"
        return f"{100 * v:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"

    def num(v, fmt=".3f"):
        return "-" if v is None or isinstance(v, str) else format(v, fmt)

    one_scenario = len(doc.get("scenarios", [])) == 1
    for r in doc.get("summary", []):
        if one_scenario and r["scenario"] == "all":
            continue                                      # the same numbers as its scenario
        parts.append(
            f"<tr><td>{e(r['controller'])}</td><td>{e(r['scenario'])}</td>"
            f"<td>{r['n_runs'] - r['n_errors']}</td><td>{rate(r, 'fall')}</td>"
            f"<td>{rate(r, 'overload')}</td><td>{rate(r, 'band_violation')}</td>"
            f"<td>{num(r.get('time_outside_band_s_mean'))} "
            f"[{num(r.get('time_outside_band_s_mean_ci_low'))}, "
            f"{num(r.get('time_outside_band_s_mean_ci_high'))}]</td>"
            f"<td>{num(r.get('min_Fc_N_p5'))}</td><td>{num(r.get('max_Fc_N_p95'))}</td></tr>")
    parts.append("</table>")
    c = doc.get("default_vs_retuned") or {}
    if c:
        parts.append(f"<p>Default against retuned, paired by patient and scenario "
                     f"({c['pairs']} pairs; bad = {e(c['outcome'])}): only the default bad "
                     f"{c['default_only_bad']}, only the retuned bad {c['retuned_only_bad']}, "
                     f"both {c['both_bad']}, neither {c['neither_bad']}.</p>")
        if "retuned_patients" in c:
            parts.append(f"<p>The retune kept the default controller on "
                         f"{c['retuned_equal_to_default_patients']} of "
                         f"{c['retuned_patients']} patients (same gains, set point and "
                         f"limits: their retuned runs are the default runs).</p>")
        if c.get("default_bad_patients"):
            parts.append("<p>Patients on which the default controller leaves the band: "
                         f"{e(', '.join(c['default_bad_patients']))}.</p>")
    fig = directory / FIGURE
    if fig.is_file():
        b64 = base64.b64encode(fig.read_bytes()).decode()
        parts.append(f"<figure><img alt='outcome against wall thickness and stiffness' "
                     f"src='data:image/png;base64,{b64}'><figcaption>Outcome against the "
                     f"patient's wall thickness and stiffness scale.</figcaption></figure>")
    parts.append("</section>")
    return "\n".join(parts)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cohort", type=Path, help="cohort file (experiments/cohort.yaml)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder: runs/, controllers/, runs.csv, summary.csv/json, "
                             f"{FIGURE}")
    parser.add_argument("--scheduler", default=None,
                        help="address of a running `dask scheduler` (tcp://host:8786); "
                             "default: a local cluster")
    parser.add_argument("--workers", type=int, default=None,
                        help="local cluster size (default: params.yaml sweep.workers)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help="parameter file: sections sweep, closed_loop, estimation")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_stage(args: argparse.Namespace) -> int:
    config = load_section(args.params, "sweep", SweepConfig)
    closed_loop = load_section(args.params, "closed_loop", ClosedLoopConfig)
    if args.workers is not None and args.workers < 1:
        raise ParameterError(f"--workers must be >= 1, got {args.workers}")
    cohort = load_cohort(args.cohort)
    estimation_config = design_config = None
    if "retuned" in cohort.controllers:
        from lapcam.pipeline.controller_design import DesignConfig
        from lapcam.pipeline.estimation import EstimationConfig
        estimation_config = load_section(args.params, "estimation", EstimationConfig)
        design_config = load_section(args.params, "design", DesignConfig)
    if not getattr(args, "verbose", False):
        for name in ("distributed", "tornado"):
            logging.getLogger(name).setLevel(logging.WARNING)
    res = run_sweep(cohort, args.out, config=config, closed_loop=closed_loop,
                    estimation_config=estimation_config, design_config=design_config,
                    scheduler=args.scheduler,
                    workers=args.workers, progress=not args.no_progress)
    log.info("%d runs planned, %d already finished, %d run now, %d failed (%.1f s wall)",
             res.n_planned, res.n_skipped, res.n_run, res.n_failed, res.wall_time_s)
    if res.n_failed:
        raise LapcamError(f"{res.n_failed} runs failed (first: {res.failures[0][0]}: "
                          f"{res.failures[0][1]}); rerun to retry only those")
    return 0


run = run_stage
