"""Cohort files: patients, scenarios and their overrides, resolved into run specifications.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lapcam.models.errors import DataError, LapcamError
from lapcam.pipeline.cosim.block_types import FORMAT_VERSION
from lapcam.pipeline.cosim.system_file import (
    canonical_blocks,
    check_format,
    merge_documents,
    merged_document,
)
from lapcam.pipeline.files import check_name, read_yaml
from lapcam.pipeline.sweep.config import (
    COHORT_KEYS,
    SCENARIO_KEYS,
    STARTS,
    VARIANTS,
    WALLS,
)
from lapcam.pipeline.sweep.fmu_cache import sha256_bytes, sha256_file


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
    data = read_yaml(path, what)
    if not isinstance(data, dict):
        raise DataError(f"a {what} must be a mapping", file=str(path))
    return data


def flatten_scenario(path: Path) -> dict:
    """A scenario file with its ``system:`` chain merged in and FMU paths made absolute."""
    return merged_document(path)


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
    try:
        check_name(name, f"{where}: scenario name")
    except LapcamError as exc:
        raise DataError(str(exc), file=str(cohort_file)) from None
    system = flatten_scenario(path)
    overrides = entry.get("overrides") or {}
    if not isinstance(overrides, dict):
        raise DataError(f"{where}: overrides must be a mapping (keys of a system file)",
                        file=str(cohort_file))
    system = merge_documents(system, overrides)
    if isinstance(system.get("blocks"), list):     # an override's blocks, spelt as in a file
        system["blocks"] = canonical_blocks(system["blocks"], f"{cohort_file}: {where}")
    # validate it as the master will read it (fmus, blocks, inputs), on the client, now; a
    # design path in the scenario is relative to the working directory: the run replaces it
    from lapcam.pipeline.cosim import System
    probe_system = copy.deepcopy(system)
    for block in probe_system.get("blocks") or []:
        if isinstance(block, dict) and isinstance(block.get("controller"), dict):
            block["controller"]["design"] = design_path
    try:
        # the signal graph resolves every name against the FMUs (a misspelt override such
        # as plant.HH is an error here, not a free signal in every run of the sweep)
        from lapcam.pipeline.cosim import Master
        Master(System.from_document(probe_system, name)).close()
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


#: The patients of the shipped cohort file (experiments/cohort.yaml): the unit of a sweep's
#: cost estimate.
SHIPPED_COHORT_PATIENTS = 200


def load_cohort(path: str | Path, allow_long_run: bool = False) -> Cohort:
    """Read and check a cohort file (module docstring); sample or load its patients. A cohort
    of more than a thousand times the shipped file's patients is refused before sampling
    unless ``allow_long_run`` (:func:`lapcam.pipeline.cost.check_work`)."""
    from lapcam.pipeline.cost import check_work
    from lapcam.pipeline.estimation import patients as patients_mod
    path = Path(path)
    data = _read_yaml(path, "cohort file")
    file = str(path)
    unknown = set(data) - COHORT_KEYS
    if unknown:
        raise DataError(f"unknown keys {sorted(unknown)}; expected some of {sorted(COHORT_KEYS)}",
                        file=file)
    check_format(data.pop("format", FORMAT_VERSION), file)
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
        check_work(f"{file}: cohort.n_patients = {n}", "patients to sample and run", n,
                   SHIPPED_COHORT_PATIENTS, "the shipped experiments/cohort.yaml's",
                   allow_long_run)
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
        try:
            check_name(n, "patient name")
        except LapcamError as exc:
            raise DataError(str(exc), file=file) from None

    ctl = data.get("controllers", ["default", "retuned"])
    if not isinstance(ctl, list) or not ctl or any(c not in VARIANTS for c in ctl) \
            or len(set(ctl)) != len(ctl):
        raise DataError(f"controllers must be a list of distinct names out of {list(VARIANTS)}, "
                        f"got {ctl!r}", file=file)
    dc = (path.parent / str(data.get("default_controller",
                                     "../results/controller/controller.json"))).resolve()
    if not dc.is_file():
        raise DataError(f"default_controller {dc} not found (run `lapcam design`)", file=file)
    from lapcam.pipeline.control.controller_file import read_controller_file
    doc = read_controller_file(dc)          # checked against its schema, file and key named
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

