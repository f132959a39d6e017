"""JSON Schema (draft 2020-12) of every hand-written file format, made from the definitions its
reader checks with; written to docs/schemas/ (docs/schemas.md: which file is which, and how an
editor uses them).

| schema | files | made from |
| --- | --- | --- |
| ``params.schema.json`` | ``params.yaml`` | each section's frozen dataclass (:func:`params_sections`): fields, annotated types, defaults, the fields' comments and docstring entries, units from the names |
| ``system.schema.json`` | system, scenario and co-simulation experiment files | ``system_file.KEYS``, ``RUN_KEYS``, ``TIME_FUNCTION_KEYS``; the block registry and each block class's signature (``argument_kinds``, the kinds ``check_block_arguments`` accepts) |
| ``cohort.schema.json`` | cohort files | ``sweep.config.COHORT_KEYS``, ``SCENARIO_KEYS``, ``STARTS``, ``WALLS``, ``VARIANTS``; ``CohortConfig``; a scenario's overrides as in a system file |
| ``patient.schema.json`` | patient files | the ``Patient`` dataclass |
| ``controller.schema.json`` | ``controller.json`` | the key tables of ``control.controller_file`` |
| ``interaction.schema.json`` | interaction experiment files | ``scenarios.interaction``'s key sets of a file and of a run, ``MOTIONS``, ``ETA_READINGS`` |

Where a reader has key names but no types for them (system, cohort and interaction files),
the types and descriptions are in this module's tables, and making the schemas fails when a
table's keys and the reader's differ. A schema says what the reader accepts key by key; the
reader checks more, which no schema file holds: relations between keys
(``F_min_N < set_point_N < F_max_N``), the ranges a dataclass's ``__post_init__`` checks,
finite numbers (YAML's ``.nan`` is a number to JSON Schema), files that exist, signal names the
FMUs have.

A registered block type spelt another way (its class name, a ``lapcam`` import path, the
``class:`` key) validates, as the reader reads it with a notice: those alternatives are marked
``deprecated`` and say the ``type:`` line to write. A Python block class of the user's own
(``--allow-python-blocks``) does not validate.

    python -m lapcam.pipeline.schemas [--out docs/schemas]

``tests/test_schemas.py`` fails when a file in docs/schemas/ is not what this module makes.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import io
import json
import re
import sys
import textwrap
import tokenize
from pathlib import Path

from lapcam.fmus.export import ExportFmusConfig
from lapcam.models.fe.config import LAYER_GRIDS, FEConfig
from lapcam.models.parameters import ETA_READINGS
from lapcam.models.tissue_models import TISSUE_MODELS
from lapcam.pipeline import config
from lapcam.pipeline.control import controller_file
from lapcam.pipeline.control.design_config import CONTROLLER_TYPES, DesignConfig
from lapcam.pipeline.control.safety import SafetyConfig
from lapcam.pipeline.cosim import block_docs, system_file
from lapcam.pipeline.cosim.block_types import BLOCK_TYPES, FORMAT_VERSION, class_name
from lapcam.pipeline.creep.fit import FitConfig
from lapcam.pipeline.creep.synthetic import CreepDataConfig
from lapcam.pipeline.estimation.config import FORCE_CALIBRATIONS, EstimationConfig
from lapcam.pipeline.estimation.patients import CohortConfig, Patient
from lapcam.pipeline.scenarios import interaction
from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
from lapcam.pipeline.sweep import config as sweep_config
from lapcam.pipeline.sweep.config import SweepConfig

DRAFT = "https://json-schema.org/draft/2020-12/schema"
OUT = Path(__file__).resolve().parents[1] / "docs" / "schemas"


def params_sections() -> dict:
    """params.yaml section -> the dataclass its stage reads it into (``load_section``)."""
    return {"make_creep_data": CreepDataConfig, "fit": FitConfig,
            "tissue": config.TissueConfig, "export_fmus": ExportFmusConfig,
            "design": DesignConfig, "closed_loop": ClosedLoopConfig, "sweep": SweepConfig,
            "estimation": EstimationConfig, "interaction": interaction.InteractionConfig,
            "fe": FEConfig}

#: Fields of a section's dataclass whose value comes from another section (``load_section``'s
#: ``inherited``): a key in this section is an error.
INHERITED = {"design": ("tissue_model",), "estimation": ("tissue_model",),
             "closed_loop": ("set_point_N", "F_min_N", "F_max_N")}

#: Mapping fields and block arguments that are the keyword arguments of a dataclass.
NESTED_DATACLASSES = {("EstimationConfig", "cohort"): CohortConfig,
                      ("force_controller", "safety"): SafetyConfig}

#: Text fields that take one of a few names: the tuple the class checks them against.
ENUM_FIELDS = {("TissueConfig", "model"): TISSUE_MODELS,
               ("DesignConfig", "controller_type"): CONTROLLER_TYPES,
               ("EstimationConfig", "force_calibration"): FORCE_CALIBRATIONS,
               ("FEConfig", "layer_grid"): LAYER_GRIDS}

#: Unit suffixes of names (block_docs's, and those of the other formats), the longest first.
UNIT_SUFFIXES = tuple(sorted(block_docs.SUFFIXES + (
    ("_mm", "mm"), ("_deg", "deg"), ("_dB", "dB"), ("_Nm", "N m"), ("_rad_per_s", "rad/s"),
    ("_N_per_m", "N/m"), ("_pct_of_final", "% of the final value")),
    key=lambda s: -len(s[0])))

#: Names ending in a unit suffix that are no quantity in that unit.
NO_UNIT = {"bootstrap_samples"}

_JSON_TYPES = {"float": "number", "int": "integer", "str": "string", "bool": "boolean",
               "tuple": "array", "list": "array", "dict": "object", "None": "null"}


def unit_of(name: str) -> str | None:
    """The unit a key's name carries (``duration_s``: s), or None."""
    if name in NO_UNIT:
        return None
    return next((unit for suffix, unit in UNIT_SUFFIXES if name.endswith(suffix)), None)


def _describe(text: str, name: str) -> dict:
    """``description`` (the text and the name's unit), or nothing when there is neither."""
    unit = unit_of(name)
    parts = [text.strip()] if text and text.strip() else []
    if unit and f"[{unit}]" not in text:
        parts.append(f"[{unit}]")
    return {"description": " ".join(parts)} if parts else {}


def _type(types: list[str]) -> dict:
    """``type`` of JSON types (an integer is a number: ``number`` alone then)."""
    types = list(dict.fromkeys(t for t in types if not (t == "integer" and "number" in types)))
    return {"type": types[0] if len(types) == 1 else types}


def _json_value(value):
    """A default as JSON (tuples as lists)."""
    if isinstance(value, (tuple, list)):
        return [_json_value(v) for v in value]
    if isinstance(value, dict):
        return {k: _json_value(v) for k, v in value.items()}
    return value


# -- descriptions from the source: a field's trailing comment, `#:` lines above it, and
# `name: text` or ``name``: text entries of the class docstring

def docstring_notes(doc: str) -> dict[str, str]:
    """{field: text} of a class docstring's entries: lines ``a, b: text`` (continued on more
    indented lines) and ``name``: text (up to the next ``other``: entry)."""
    notes: dict[str, str] = {}
    current: list[str] = []
    for line in doc.splitlines():
        m = re.match(r"^([a-z_]\w*(?:, [a-z_]\w*)*): (.+)$", line)
        if m:
            current = m.group(1).split(", ")
            for name in current:
                notes[name] = m.group(2).strip()
        elif current and line.startswith((" ", "\t")) and line.strip():
            for name in current:
                notes[name] += " " + line.strip()
        else:
            current = []
    for paragraph in doc.split("\n\n"):
        text = " ".join(paragraph.split())
        for m in re.finditer(r"``(\w+)``: (.+?)(?=;\s*``\w+``:|$)", text):
            notes.setdefault(m.group(1), m.group(2).strip())
    return notes


def field_notes(cls) -> dict[str, str]:
    """{field: what the source says of it} for a dataclass (the module comment above)."""
    source = textwrap.dedent(inspect.getsource(cls))
    lines = source.splitlines()
    comments = {tok.start[0]: tok.string.lstrip("#").strip()
                for tok in tokenize.generate_tokens(io.StringIO(source).readline)
                if tok.type == tokenize.COMMENT}
    notes = docstring_notes(inspect.getdoc(cls) or "")
    for node in ast.parse(source).body[0].body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        above, n = [], node.lineno - 1
        while n >= 1 and lines[n - 1].strip().startswith("#:"):
            above.insert(0, lines[n - 1].strip()[2:].strip())
            n -= 1
        trailing = comments.get(node.end_lineno)
        parts = [notes.get(node.target.id, ""), *above, trailing or ""]
        notes[node.target.id] = " ".join(p for p in parts if p)
    return {f.name: notes.get(f.name, "") for f in dataclasses.fields(cls)}


def _summary(cls) -> str:
    """The first paragraph of a class's docstring, on one line."""
    return " ".join((inspect.getdoc(cls) or "").split("\n\n")[0].split())


# -- dataclasses (params.yaml sections, patients, cohort configuration, safety settings)

def annotation_schema(annotation: str, default) -> dict:
    """The JSON types of a field annotated ``float``, ``float | None``, ``tuple[float, ...]``
    (items and length from the annotation, else from the default's items); {} for an
    annotation no YAML value has (the class's own checks decide)."""
    types, out = [], {}
    for alt in str(annotation).split("|"):
        base, _, args = alt.strip().partition("[")
        json_type = _JSON_TYPES.get(base.strip())
        if json_type is None:
            return {}
        types.append(json_type)
        if json_type == "array":
            items = [a.strip() for a in args.rstrip("]").split(",")] if args else []
            item_type = _JSON_TYPES.get(items[0]) if items else None
            if item_type is None and isinstance(default, (tuple, list)) and default and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in default):
                item_type = "number"
            if item_type:
                out["items"] = _type([item_type])
            if base.strip() == "tuple" and items and "..." not in items:
                out["minItems"] = out["maxItems"] = len(items)
    return {**_type(types), **out}


def _field_default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def dataclass_schema(cls, exclude=(), nullable: bool = False) -> dict:
    """The mapping a dataclass is made from: its fields (but ``exclude``), none required
    (a missing key takes the default), no other key; ``nullable``: an empty YAML mapping
    (``fit:`` with nothing under it) too."""
    notes = field_notes(cls)
    properties = {}
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        default = _field_default(f)
        nested = NESTED_DATACLASSES.get((cls.__name__, f.name))
        schema = dataclass_schema(nested) if nested else annotation_schema(f.type, default)
        if (cls.__name__, f.name) in ENUM_FIELDS:
            schema["enum"] = list(ENUM_FIELDS[cls.__name__, f.name])
        schema = {**_describe(notes[f.name], f.name), **schema}
        if default is not dataclasses.MISSING:
            schema["default"] = _json_value(default)
        properties[f.name] = schema
    return {"type": ["object", "null"] if nullable else "object",
            "description": _summary(cls), "properties": properties,
            "additionalProperties": False}


def params_schema() -> dict:
    sections = params_sections()
    if set(sections) != set(config.SECTIONS):
        raise ValueError(f"params_sections() {sorted(sections)} is not config.SECTIONS "
                         f"{sorted(config.SECTIONS)}")
    return {"$schema": DRAFT, "title": "lapcam params.yaml",
            "description": "Parameters of the pipeline stages, one section per stage; a "
                           "missing section or key takes the built-in default.",
            "type": "object",
            "properties": {name: dataclass_schema(cls, INHERITED.get(name, ()), nullable=True)
                           for name, cls in sections.items()},
            "additionalProperties": False}


def patient_schema() -> dict:
    schema = dataclass_schema(Patient)
    schema["properties"]["name"]["description"] = (
        "the patient's name, which names its output files (default: the file's name without "
        ".yaml)")
    return {"$schema": DRAFT, "title": "lapcam patient file", **schema}


# -- blocks: the registry and each class's signature

def _block_parameter(type_name: str, cls, param: inspect.Parameter) -> dict:
    """One keyword parameter of a block class: the kinds ``check_block_arguments`` accepts
    (``argument_kinds``), a group as the parameters of the type it configures, its default,
    and its unit or meaning (``block_docs.unit_of``)."""
    group = system_file.NESTED_BLOCK_ARGUMENTS.get((type_name, param.name))
    nested = NESTED_DATACLASSES.get((type_name, param.name))
    if group is not None:
        schema = {"anyOf": [{"$ref": f"#/$defs/parameters_{group}"}, {"type": "null"}]}
    elif nested is not None:
        schema = {"anyOf": [dataclass_schema(nested), {"type": "null"}]}
    else:
        kinds = system_file.argument_kinds(cls, param.name)
        schema = _type([_JSON_TYPES[k] for k in sorted(kinds)]) if kinds else {}
    meaning = block_docs.unit_of(type_name, param.name)
    text = f"[{meaning}]" if unit_of(param.name) == meaning else meaning
    out = {"description": text, **schema}
    if param.default is not inspect.Parameter.empty:
        out["default"] = _json_value(param.default)
    return out


def _block_parameters(type_name: str) -> tuple[dict, list[str]]:
    """({parameter: schema}, the required parameters) of a registered type's class."""
    cls = block_docs.block_class(type_name)
    params = [p for p in inspect.signature(cls).parameters.values()
              if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    return ({p.name: _block_parameter(type_name, cls, p) for p in params},
            [p.name for p in params if p.default is inspect.Parameter.empty])


def _other_spellings(type_name: str) -> str:
    """A pattern of the other spellings of a type that ``block_types.resolve_type`` reads as it:
    its class name, alone or after an import path inside the ``lapcam`` package."""
    return f"^(lapcam(\\..*)?:)?{re.escape(class_name(type_name))}$"


def block_defs() -> dict:
    """``$defs`` of the blocks: ``block`` (one of the registered types, each also in its other
    spellings, deprecated) and ``parameters_<type>`` (a group's mapping)."""
    defs, variants = {}, []
    for name in sorted(BLOCK_TYPES):
        properties, required = _block_parameters(name)
        summary = _summary(block_docs.block_class(name))
        defs[f"parameters_{name}"] = {"type": "object", "description": summary,
                                      "properties": properties, "additionalProperties": False}
        variants.append({
            "title": name, "description": summary, "type": "object",
            "properties": {"type": {"const": name}, **properties},
            "required": ["type", *required], "additionalProperties": False})
        write = f"read as 'type: {name}' with a notice; write that (docs/block_types.md)"
        variants.append({
            "title": f"{name} (other spelling)", "description": write, "deprecated": True,
            "type": "object",
            "properties": {"type": {"pattern": _other_spellings(name), "deprecated": True},
                           "class": {"anyOf": [{"const": name},
                                               {"pattern": _other_spellings(name)}],
                                     "deprecated": True},
                           **properties},
            "oneOf": [{"required": ["type"]}, {"required": ["class"]}],
            "required": required, "additionalProperties": False})
    defs["block"] = {"description": "a discrete block: a registered type and its parameters "
                                    "(docs/block_types.md)", "oneOf": variants}
    return defs


# -- system, scenario and experiment files (pipeline/cosim/system_file.py)

_NUMBER = {"type": "number"}

#: The parameters of each kind of time function that have no default.
TIME_FUNCTION_REQUIRED = {"step": ("time_s", "before", "after"), "ramp": ("slope_per_s",),
                          "table": ("time_s", "value")}

#: What each parameter of a time function is (units written out: ``slope_per_s`` is in the
#: signal's unit per second, not in seconds).
TIME_FUNCTION_TEXT = {
    ("step", "time_s"): "the step's time [s]", ("step", "before"): "the value before it",
    ("step", "after"): "the value from it on",
    ("ramp", "start_s"): "the ramp's start [s] (default 0)",
    ("ramp", "slope_per_s"): "its slope [the signal's unit per s]",
    ("ramp", "initial"): "the value up to the start (default 0)",
    ("ramp", "stop_s"): "the ramp's end [s], held after it (default .inf: no end)",
    ("table", "time_s"): "the times [s], increasing",
    ("table", "value"): "the values at them (linear interpolation)"}


def time_function_schema() -> dict:
    variants = [{"type": "number", "description": "a constant"}]
    for kind in sorted(system_file.TIME_FUNCTION_KEYS):
        keys = sorted(system_file.TIME_FUNCTION_KEYS[kind])
        array = {"type": "array", "items": _NUMBER, "minItems": 1}
        parameters = {key: {"description": TIME_FUNCTION_TEXT[kind, key],
                            **(array if kind == "table" else _NUMBER)} for key in keys}
        variants.append({"type": "object", "title": kind, "properties": {kind: {
            "type": "object", "properties": parameters,
            "required": list(TIME_FUNCTION_REQUIRED[kind]), "additionalProperties": False}},
            "required": [kind], "additionalProperties": False})
    return {"description": "an external input as a function of time [s]", "oneOf": variants}


#: The ``run:`` settings (check_run_settings: times > 0 s, rtol in (0, 1)).
RUN_SETTINGS = {
    "stop_time_s": {"description": "end of the simulation [s]", **_NUMBER,
                    "exclusiveMinimum": 0},
    "output_interval_s": {"description": "the record's interval [s]", **_NUMBER,
                          "exclusiveMinimum": 0},
    "rtol": {"description": "the solver's relative tolerance", **_NUMBER,
             "exclusiveMinimum": 0, "exclusiveMaximum": 1}}


def system_properties() -> dict:
    """{key: schema} of a system file (system_file.KEYS; check_document_shapes's shapes)."""
    names = {"type": "object", "additionalProperties": {"type": "string"}}
    properties = {
        "format": {"description": f"the file format's version (absent: {FORMAT_VERSION})",
                   "const": FORMAT_VERSION},
        "system": {"description": "the system file this file adds to or overrides (path "
                                  "relative to this file; mappings merged, lists appended)",
                   "type": "string"},
        "description": {"description": "what the system or scenario is", "type": "string"},
        "fmus": {**names, "description": "instance name -> .fmu file (relative to this file)"},
        "initial_states_from": {"description": "start the states at this FMU's start values "
                                               "(states of the same name)", "type": "string"},
        "start_values": {"description": "FMU variable -> start value (parameters, input "
                                        "starts, states)",
                         "type": "object", "additionalProperties": _NUMBER},
        "inputs": {"description": "external signals: FMU input -> function of time",
                   "type": "object",
                   "additionalProperties": {"$ref": "#/$defs/time_function"}},
        "connections": {"description": "[source, FMU input]; source a signal or a linear "
                                       "combination (`a.x + 0.016 - b.y`)",
                        "type": "array", "items": {"type": "array", "items": {"type": "string"},
                                                   "minItems": 2, "maxItems": 2}},
        "blocks": {"description": "discrete blocks (docs/block_types.md)", "type": "array",
                   "items": {"$ref": "#/$defs/block"}},
        "run": {"description": "defaults of the run", "type": "object",
                "properties": RUN_SETTINGS, "additionalProperties": False},
        "record": {"description": "the signals to record (default: the connected signals, "
                                  "and with `lapcam cosim` every FMU output)",
                   "type": "array", "items": {"type": "string", "minLength": 1},
                   "minItems": 1}}
    _same_keys("system file", properties, system_file.KEYS)
    _same_keys("run:", RUN_SETTINGS, system_file.RUN_KEYS)
    _same_keys("time functions", TIME_FUNCTION_REQUIRED, system_file.TIME_FUNCTION_KEYS)
    return properties


def _same_keys(what: str, table, keys) -> None:
    """A table of this module names the keys its reader accepts, no more and no fewer."""
    if set(table) != set(keys):
        raise ValueError(f"schemas: the {what} keys {sorted(table)} are not the reader's "
                         f"{sorted(keys)}; update lapcam.pipeline.schemas")


def system_defs() -> dict:
    return {"time_function": time_function_schema(), **block_defs()}


def system_schema() -> dict:
    return {"$schema": DRAFT, "title": "lapcam system, scenario or co-simulation experiment file",
            "description": "FMUs, inputs, connections and blocks of a co-simulation "
                           "(pipeline/cosim/system_file.py); a file with `system:` adds to "
                           "the file it names, and needs no `fmus:` of its own.",
            "type": "object", "properties": system_properties(),
            "anyOf": [{"required": ["fmus"]}, {"required": ["system"]}],
            "additionalProperties": False, "$defs": system_defs()}


# -- cohort files (pipeline/sweep/cohort.py)

def cohort_schema() -> dict:
    overrides = {"description": "keys of a system file laid over the scenario's (mappings "
                                "merged, lists appended)",
                 "type": "object", "properties": system_properties(),
                 "additionalProperties": False}
    scenario = {"type": "object", "properties": {
        "path": {"description": "the scenario file (relative to the cohort file)",
                 "type": "string"},
        "name": {"description": "the scenario's name in the results (default: the file's "
                                "name)", "type": "string"},
        "overrides": overrides,
        "start": {"description": "initial gap: the patient's set-point gap, or the "
                                 "scenario's D0", "enum": list(sweep_config.STARTS),
                  "default": "set_point"},
        "wall": {"description": "plant.H: the profile shifted to the patient's wall, or as "
                                "written", "enum": list(sweep_config.WALLS), "default": "shift"}},
        "required": ["path"], "additionalProperties": False}
    _same_keys("cohort scenario", scenario["properties"], sweep_config.SCENARIO_KEYS)
    sampled = {"description": "patients sampled from a distribution", "type": "object",
               "properties": {
                   "n_patients": {"description": "how many", "type": "integer", "minimum": 1},
                   "seed": {"description": "seed of the sample", "type": "integer",
                            "minimum": 0, "default": 0},
                   "config": dataclass_schema(CohortConfig)},
               "required": ["n_patients"], "additionalProperties": False}
    properties = {
        "format": system_properties()["format"],
        "description": {"description": "what the cohort is", "type": "string"},
        "cohort": sampled,
        "patients": {"description": "patient files (relative to the cohort file)",
                     "type": "array", "items": {"type": "string"}, "minItems": 1},
        "scenarios": {"description": "scenario files, or {path, name, overrides, start, wall}",
                      "type": "array", "minItems": 1,
                      "items": {"anyOf": [{"type": "string"}, scenario]}},
        "controllers": {"description": "the controller variants each patient runs with",
                        "type": "array", "items": {"enum": list(sweep_config.VARIANTS)},
                        "minItems": 1, "uniqueItems": True, "default": ["default", "retuned"]},
        "default_controller": {"description": "the design's controller.json (relative to the "
                                              "cohort file)", "type": "string",
                               "default": "../results/controller/controller.json"}}
    _same_keys("cohort file", properties, sweep_config.COHORT_KEYS)
    return {"$schema": DRAFT, "title": "lapcam cohort file",
            "description": "virtual patients x scenarios x controllers of `lapcam sweep` "
                           "(pipeline/sweep/cohort.py); exactly one of `cohort:` and "
                           "`patients:`.",
            "type": "object", "properties": properties, "required": ["scenarios"],
            "oneOf": [{"required": ["cohort"]}, {"required": ["patients"]}],
            "additionalProperties": False, "$defs": system_defs()}


# -- controller files (pipeline/control/controller_file.py)

#: The JSON Schema of each kind of value of controller_file's key tables.
_CONTROLLER_KINDS = {
    ">=0": {**_NUMBER, "minimum": 0}, ">0": {**_NUMBER, "exclusiveMinimum": 0},
    "int>=0": {"type": "integer", "minimum": 0}, "text": {"type": "string"},
    "mapping": {"type": "object"},
    "type": {"enum": list(controller_file.CONTROLLER_TYPES)},
    "schedule": {"enum": list(controller_file.SCHEDULE_KINDS)}}


def _controller_section(table: dict, nested: dict | None = None) -> dict:
    """A section of a controller file from controller_file's table {key: (required, kind)}."""
    properties = {key: {**_describe("", key), **(nested or {}).get(key, _CONTROLLER_KINDS[kind])}
                  for key, (_, kind) in table.items()}
    return {"type": "object", "properties": properties,
            "required": [key for key, (required, _) in table.items() if required],
            "additionalProperties": False}


def controller_schema() -> dict:
    schedule = _controller_section(controller_file.SCHEDULE_KEYS)
    properties = {key: {"description": "the design's record of how it was found (not read "
                                       "by the controller)"}
                  for key in sorted(controller_file.DOCUMENT_KEYS)}
    properties.update({
        "controller": _controller_section(controller_file.CONTROLLER_KEYS,
                                          {"gain_schedule": schedule}),
        "set_point_N": {**_describe("the contact-force set point, inside [limits.F_min_N, "
                                    "limits.F_max_N]", "set_point_N"), **_NUMBER},
        "limits": _controller_section(controller_file.LIMIT_KEYS),
        "loop": _controller_section(controller_file.LOOP_KEYS)})
    return {"$schema": DRAFT, "title": "lapcam controller file (controller.json)",
            "description": "the force controller `lapcam design` writes "
                           "(pipeline/control/controller_file.py)",
            "type": "object", "properties": properties,
            "required": ["controller", "set_point_N", "limits"],
            "additionalProperties": False}


# -- interaction experiment files (pipeline/scenarios/interaction.py)

def interaction_schema() -> dict:
    """The reader's key sets are module-private names (``_FILE_KEYS``, ``_RUN_KEYS``): read
    here so that a key added there without a schema entry fails :func:`_same_keys`."""
    run = {"type": "object", "properties": {
        "normal_force_N": {"description": "the dead weight pressing the capsule [N]", **_NUMBER,
                           "exclusiveMinimum": 0},
        "speed_m_per_s": {"description": "tissue speed of a linear run [m/s]", **_NUMBER,
                          "minimum": -1, "maximum": 1, "default": 0.0},
        "omega_rad_per_s": {"description": "pan rate of a pan run [rad/s]", **_NUMBER,
                            "minimum": -20, "maximum": 20, "default": 0.0},
        "motion_s": {"description": "length of the motion phase [s]", **_NUMBER,
                     "exclusiveMinimum": 0}},
        "required": ["normal_force_N", "motion_s"], "additionalProperties": False}
    _same_keys("interaction run", run["properties"], interaction._RUN_KEYS)
    properties = {
        "experiment": {"description": "the experiment's name", "type": "string",
                       "pattern": "^[A-Za-z0-9_]+$"},
        "motion": {"description": "linear (speed_m_per_s), pan (omega_rad_per_s) or creep "
                                  "(neither)", "enum": list(interaction.MOTIONS)},
        "tissue_parameters": {"description": "table1, or the path of a `lapcam fit` "
                                             "parameters.csv", "type": "string",
                              "default": "table1"},
        "eta_reading": {"description": "how Table I's eta is read (Table I only)",
                        "enum": list(ETA_READINGS), "default": "kNs_per_m"},
        "indentation_s": {"description": "indentation phase before the motion [s]",
                          **_NUMBER, "minimum": 0, "default": 1.0},
        "output_interval_s": {"description": "the record's interval [s]", **_NUMBER,
                              "exclusiveMinimum": 0, "default": 0.01},
        "runs": {"description": "the runs of the balance rig", "type": "array",
                 "items": run, "minItems": 1}}
    _same_keys("interaction experiment", properties, interaction._FILE_KEYS)
    return {"$schema": DRAFT, "title": "lapcam interaction experiment file",
            "description": "runs of the paper's balance rig (pipeline/scenarios/interaction.py)",
            "type": "object", "properties": properties,
            "required": ["experiment", "motion", "runs"], "additionalProperties": False}


#: Schema file -> the function that makes it.
SCHEMAS = {"params.schema.json": params_schema, "system.schema.json": system_schema,
           "cohort.schema.json": cohort_schema, "patient.schema.json": patient_schema,
           "controller.schema.json": controller_schema,
           "interaction.schema.json": interaction_schema}


def schema_text(name: str) -> str:
    """The text of the schema file ``name`` (JSON, two-space indent, newline at the end)."""
    return json.dumps(SCHEMAS[name](), indent=2, allow_nan=False) + "\n"


def main(argv=None) -> int:
    from lapcam.pipeline.files import atomic_write
    parser = argparse.ArgumentParser(prog="python -m lapcam.pipeline.schemas",
                                     description="write the JSON Schema of every file format")
    parser.add_argument("--out", type=Path, default=OUT,
                        help="folder of the schema files (default: docs/schemas)")
    args = parser.parse_args(argv)
    for name in SCHEMAS:
        text = schema_text(name)
        atomic_write(args.out / name, lambda tmp, text=text: Path(tmp).write_text(text))
    print(f"{args.out}: {len(SCHEMAS)} schema files written ({', '.join(SCHEMAS)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
