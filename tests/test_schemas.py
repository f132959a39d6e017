"""docs/schemas/: the JSON Schema files are what ``lapcam.pipeline.schemas`` makes now, every
shipped example validates against its format's schema, and a wrong file is rejected by the
schema and by the format's reader alike (a valid but unusual one accepted by both)."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import jsonschema
import pytest
import yaml
from lapcam.models.errors import LapcamError
from lapcam.pipeline import schemas

ROOT = Path(__file__).resolve().parents[1]

#: The shipped examples of each format (glob patterns under the repository).
EXAMPLES = {
    "params.schema.json": ["params.yaml"],
    "system.schema.json": ["experiments/systems/*.yaml", "experiments/closed_loop/*.yaml",
                           "experiments/cosimulation/*.yaml", "tests/data/old_release/**/*.yaml"],
    "interaction.schema.json": ["experiments/interaction/*.yaml"],
    "patient.schema.json": ["experiments/patients/*.yaml"],
    "cohort.schema.json": ["experiments/cohort*.yaml"],
    "controller.schema.json": ["results/controller/controller.json"],
}


def _examples() -> list[tuple[str, Path]]:
    return [(name, path) for name, patterns in EXAMPLES.items() for pattern in patterns
            for path in sorted(ROOT.glob(pattern))]


def _read(path: Path):
    from lapcam.pipeline.files import read_yaml
    return json.loads(path.read_text()) if path.suffix == ".json" else \
        read_yaml(path, "example")


@functools.cache
def validator(name: str) -> jsonschema.Draft202012Validator:
    """The validator of the shipped schema file ``name`` (docs/schemas/)."""
    return jsonschema.Draft202012Validator(json.loads((schemas.OUT / name).read_text()))


@pytest.mark.parametrize("name", sorted(schemas.SCHEMAS))
def test_the_schema_files_are_what_the_generator_makes(name):
    path = schemas.OUT / name
    assert path.is_file() and path.read_text() == schemas.schema_text(name), (
        f"{path} is out of date: run python -m lapcam.pipeline.schemas")


def test_docs_schemas_holds_the_generated_files_and_no_other():
    assert sorted(p.name for p in schemas.OUT.glob("*.json")) == sorted(schemas.SCHEMAS)
    assert sorted(EXAMPLES) == sorted(schemas.SCHEMAS)


@pytest.mark.parametrize("name", sorted(schemas.SCHEMAS))
def test_every_schema_is_a_draft_2020_12_schema(name):
    schema = json.loads((schemas.OUT / name).read_text())
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)


def test_every_shipped_yaml_file_has_its_schema():
    covered = {path for _, path in _examples()}
    files = {ROOT / "params.yaml", *(ROOT / "experiments").rglob("*.yaml"),
             *(ROOT / "tests" / "data" / "old_release").rglob("*.yaml")}
    assert sorted(map(str, files - covered)) == []
    assert len(covered) > 30


@pytest.mark.parametrize("name, path", _examples(),
                         ids=[str(p.relative_to(ROOT)) for _, p in _examples()])
def test_every_shipped_example_validates(name, path):
    errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
              for e in validator(name).iter_errors(_read(path))]
    assert errors == []


def test_the_built_controller_file_validates():
    """results/controller/controller.json is the design stage's output, not in git: with the
    pipeline's outputs present it is one of the examples above."""
    path = ROOT / "results" / "controller" / "controller.json"
    if not path.is_file():
        pytest.skip("results/controller/controller.json not built: run `make test-inputs`")
    assert validator("controller.schema.json").is_valid(_read(path))


# ---- wrong files: the schema and the reader refuse them -----------------------------------

def read_params_file(path: Path) -> None:
    """Every section of a parameter file, read as the stages read them."""
    from lapcam.pipeline.config import load_section, tissue_model
    from lapcam.pipeline.control.design_config import load_design
    from lapcam.pipeline.estimation.config import EstimationConfig
    from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
    for name, cls in schemas.params_sections().items():
        if name == "design":
            load_design(path)
        elif name == "closed_loop":
            ClosedLoopConfig.from_params(path)
        elif name == "estimation":      # as lapcam estimation reads it
            load_section(path, name, EstimationConfig,
                         inherited={"tissue_model": ("tissue", tissue_model(path))})
        else:
            load_section(path, name, cls)


def read_system_file(path: Path) -> None:
    from lapcam.pipeline.cosim.system_file import system_arguments
    system_arguments(path)


def read_cohort_file(path: Path) -> None:
    from lapcam.pipeline.sweep.cohort import load_cohort
    load_cohort(path)


def read_patient_file(path: Path) -> None:
    from lapcam.pipeline.estimation.patients import load_patient
    load_patient(path)


def read_controller(path: Path) -> None:
    from lapcam.pipeline.control.controller_file import read_controller_file
    read_controller_file(path)


def read_interaction_file(path: Path) -> None:
    from lapcam.pipeline.scenarios.interaction import load_experiment
    load_experiment(path)


READERS = {"params.schema.json": read_params_file, "system.schema.json": read_system_file,
           "cohort.schema.json": read_cohort_file, "patient.schema.json": read_patient_file,
           "controller.schema.json": read_controller,
           "interaction.schema.json": read_interaction_file}

FMUS = {"fmus": {"plant": "Plant.fmu"}}    # not opened by the reader of these cases


def system(**keys) -> dict:
    return {**FMUS, **keys}


def blocks(*entries) -> dict:
    return system(blocks=list(entries))


SENSOR = {"type": "force_sensor", "name": "force_sensor", "force_input": "plant.F_c"}
PROPORTIONAL = {"type": "proportional_force_controller", "name": "controller",
                "sample_time_s": 0.01, "force_input": "plant.F_c"}
CONTROLLER = {
    "controller": {"type": "PI", "kp_m_per_N": 0.003, "ki_m_per_Ns": 0.05, "kd_m_s_per_N": 0.0,
                   "derivative_filter_s": 0.02, "sample_time_s": 0.01,
                   "computation_delay_samples": 1,
                   "gain_schedule": {"kind": "magnet_stiffness", "h_ref_m": 0.051}},
    "set_point_N": 2.0,
    "limits": {"F_min_N": 0.5, "F_max_N": 5.0, "D_min_m": 0.0, "D_max_m": 0.06,
               "arm_rate_limit_m_per_s": 0.03}}
COHORT = {"cohort": {"n_patients": 2, "seed": 1}, "scenarios": ["scenario.yaml"]}
RUN = {"normal_force_N": 2.0, "speed_m_per_s": 0.05, "motion_s": 1.5}
EXPERIMENT = {"experiment": "slide", "motion": "linear", "runs": [RUN]}


def changed(doc: dict, path: str, value) -> dict:
    """A copy of ``doc`` with the key at ``path`` (dotted) set to ``value`` (None: removed)."""
    out = json.loads(json.dumps(doc))
    *parents, last = path.split(".")
    inner = out
    for key in parents:
        inner = inner[key]
    if value is None:
        del inner[last]
    else:
        inner[last] = value
    return out


WRONG = [
    ("params.schema.json", "unknown section", {"fitt": {"max_elements": 3}}),
    ("params.schema.json", "unknown key", {"fit": {"max_element": 3}}),
    ("params.schema.json", "quoted number", {"fit": {"min_duration_s": "5.0"}}),
    ("params.schema.json", "true for a count", {"sweep": {"workers": True}}),
    ("params.schema.json", "a key of another section", {"closed_loop": {"set_point_N": 2.0}}),
    ("params.schema.json", "tissue model in design", {"design": {"tissue_model": "bed"}}),
    ("params.schema.json", "unknown controller type", {"design": {"controller_type": "PD"}}),
    ("params.schema.json", "unknown tissue model", {"tissue": {"model": "gel"}}),
    ("params.schema.json", "a list for a number", {"fe": {"nu": [0.45]}}),
    ("params.schema.json", "unknown cohort key",
     {"estimation": {"cohort": {"stiffness_spread": 2.0}}}),
    ("system.schema.json", "unknown key", system(inputz={})),
    ("system.schema.json", "format 2", system(format=2)),
    ("system.schema.json", "neither fmus nor system", {"description": "nothing to run"}),
    ("system.schema.json", "unknown block type", blocks({**SENSOR, "type": "force_sensr"})),
    ("system.schema.json", "a Python class without the option",
     blocks({**SENSOR, "type": "my_package.blocks:MyBlock"})),
    ("system.schema.json", "misspelt block parameter", blocks({**SENSOR, "seeed": 1})),
    ("system.schema.json", "a fraction for a seed", blocks({**SENSOR, "seed": 1.5})),
    ("system.schema.json", "text for a number", blocks({**SENSOR, "noise_sigma_N": "0.02"})),
    ("system.schema.json", "type and class", blocks({**SENSOR, "class": "ForceSensor"})),
    ("system.schema.json", "a required parameter missing",
     blocks({"type": "sample_hold", "name": "hold", "sample_time_s": 0.01})),
    ("system.schema.json", "misspelt key of a group",
     blocks({**PROPORTIONAL, "arm": {"rate_limit": 0.03}})),
    ("system.schema.json", "step without after",
     system(inputs={"plant.D": {"step": {"time_s": 1.0, "before": 0.01}}})),
    ("system.schema.json", "misspelt ramp key", system(inputs={"plant.D": {"ramp": {"slope": 1}}})),
    ("system.schema.json", "a connection of three", system(connections=[["a.y", "b.u", "c.u"]])),
    ("system.schema.json", "rtol 1.5", system(run={"rtol": 1.5})),
    ("system.schema.json", "quoted stop time", system(run={"stop_time_s": "2"})),
    ("system.schema.json", "text start value", system(start_values={"plant.H": "thin"})),
    ("system.schema.json", "empty record", system(record=[])),
    ("cohort.schema.json", "cohort and patients", {**COHORT, "patients": ["p.yaml"]}),
    ("cohort.schema.json", "unknown key", {**COHORT, "controler": ["default"]}),
    ("cohort.schema.json", "no patient", changed(COHORT, "cohort.n_patients", 0)),
    ("cohort.schema.json", "unknown config key",
     changed(COHORT, "cohort.config", {"wall_mean": 0.03})),
    ("cohort.schema.json", "unknown variant", {**COHORT, "controllers": ["default", "tuned"]}),
    ("cohort.schema.json", "format 2", {**COHORT, "format": 2}),
    ("patient.schema.json", "unknown key", {"wall_thickness": 0.03}),
    ("patient.schema.json", "text for a scale", {"stiffness_scale": "soft"}),
    ("patient.schema.json", "three element scales", {"element_stiffness_scales": [1, 1, 1]}),
    ("patient.schema.json", "a fraction for a seed", {"seed": 1.5}),
    ("controller.schema.json", "no limits", changed(CONTROLLER, "limits", None)),
    ("controller.schema.json", "negative gain", changed(CONTROLLER, "controller.kp_m_per_N", -1)),
    ("controller.schema.json", "unknown type", changed(CONTROLLER, "controller.type", "PD")),
    ("controller.schema.json", "unknown key", {**CONTROLLER, "limit": {}}),
    ("controller.schema.json", "unknown schedule",
     changed(CONTROLLER, "controller.gain_schedule.kind", "none")),
    ("controller.schema.json", "a fractional delay",
     changed(CONTROLLER, "controller.computation_delay_samples", 1.5)),
    ("interaction.schema.json", "unknown motion", {**EXPERIMENT, "motion": "slide"}),
    ("interaction.schema.json", "no runs", changed(EXPERIMENT, "runs", None)),
    ("interaction.schema.json", "unknown run key", {**EXPERIMENT, "runs": [{**RUN, "v": 1}]}),
    ("interaction.schema.json", "no force", {**EXPERIMENT, "runs": [{**RUN, "normal_force_N": 0}]}),
    ("interaction.schema.json", "too fast", {**EXPERIMENT, "runs": [{**RUN, "speed_m_per_s": 2}]}),
]

#: Unusual files both accept: other spellings of a block type, an empty section, a whole
#: number for a float, no end of a ramp, a gain error left to be drawn.
ACCEPTED = [
    ("params.schema.json", "empty section", {"fit": None}),
    ("params.schema.json", "whole number for a float", {"design": {"set_point_N": 2}}),
    ("system.schema.json", "class name", blocks({**SENSOR, "type": "ForceSensor"})),
    ("system.schema.json", "class key", blocks({**changed(SENSOR, "type", None),
                                                "class": "force_sensor"})),
    ("system.schema.json", "old import path",
     blocks({**changed(SENSOR, "type", None), "class": "lapcam.pipeline.controller:ForceSensor"})),
    ("system.schema.json", "ramp without end",
     system(inputs={"plant.x_s": {"ramp": {"slope_per_s": 0.01, "stop_s": math.inf}}})),
    ("system.schema.json", "scenario on a system", {"system": "base.yaml"}),
    ("patient.schema.json", "gain error drawn", {"force_gain_error": None}),
    ("controller.schema.json", "the design's record", {**CONTROLLER, "specs": {"any": 1}}),
]


def _write(tmp_path: Path, name: str, doc: dict) -> Path:
    if name == "controller.schema.json":
        path = tmp_path / "controller.json"
        path.write_text(json.dumps(doc))
        return path
    path = tmp_path / "file.yaml"
    path.write_text(yaml.safe_dump(doc))
    if name == "system.schema.json":        # the base of "scenario on a system"
        (tmp_path / "base.yaml").write_text(yaml.safe_dump(system()))
    return path


@pytest.mark.parametrize("name, case, doc", WRONG, ids=[f"{n.split('.')[0]}: {c}"
                                                        for n, c, _ in WRONG])
def test_a_wrong_file_is_refused_by_the_schema_and_the_reader(tmp_path, name, case, doc):
    path = _write(tmp_path, name, doc)
    assert not validator(name).is_valid(_read(path)), f"the schema accepts: {case}"
    with pytest.raises(LapcamError):
        READERS[name](path)


@pytest.mark.parametrize("name, case, doc", ACCEPTED,
                         ids=[f"{n.split('.')[0]}: {c}" for n, c, _ in ACCEPTED])
def test_an_unusual_but_right_file_is_accepted_by_the_schema_and_the_reader(tmp_path, name,
                                                                            case, doc):
    path = _write(tmp_path, name, doc)
    errors = [e.message for e in validator(name).iter_errors(_read(path))]
    assert errors == [], case
    READERS[name](path)


def _block_variants(block: dict) -> list[dict]:
    """The alternatives of the system schema's ``block`` that ``block`` matches."""
    schema = json.loads((schemas.OUT / "system.schema.json").read_text())
    return [v for v in schema["$defs"]["block"]["oneOf"]
            if jsonschema.Draft202012Validator({**v, "$defs": schema["$defs"]}).is_valid(block)]


def test_an_old_spelling_matches_the_deprecated_alternative_that_names_the_type():
    old = {**changed(SENSOR, "type", None), "class": "lapcam.pipeline.controller:ForceSensor"}
    [variant] = _block_variants(old)
    assert variant["deprecated"] is True
    assert "'type: force_sensor'" in variant["description"]
    [variant] = _block_variants(SENSOR)
    assert variant["title"] == "force_sensor" and "deprecated" not in variant


def test_a_reader_key_without_a_schema_entry_stops_the_generator(monkeypatch):
    from lapcam.pipeline.cosim import system_file
    from lapcam.pipeline.sweep import config as sweep_config
    monkeypatch.setattr(system_file, "KEYS", system_file.KEYS | {"solver"})
    with pytest.raises(ValueError, match=r"the system file keys .* are not the reader's .*'solver'"):
        schemas.system_schema()
    monkeypatch.undo()
    monkeypatch.setattr(sweep_config, "COHORT_KEYS", sweep_config.COHORT_KEYS - {"patients"})
    with pytest.raises(ValueError, match=r"the cohort file keys .*'patients'.* are not the "
                                         r"reader's"):
        schemas.cohort_schema()
