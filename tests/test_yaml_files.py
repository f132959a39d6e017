"""The YAML files lapcam reads (params.yaml, system and scenario files, cohort, patient and
experiment files) all go through one reader, ``pipeline/files.py:read_yaml``: a key given twice
in one mapping is an error naming the file, both lines and the key (YAML itself keeps the last
value in silence). And a property of params.yaml: whatever is done to one key of a section
(a second copy, a value of another type, NaN or infinity, an unknown key), reading the section
ends either with the configuration the unchanged file gives (when the change keeps the
meaning) or with one ParameterError naming the file, never another exception and never a
configuration holding what the change put in."""

from __future__ import annotations

import dataclasses
import math
import re

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lapcam.models.errors import DataError, ParameterError
from lapcam.pipeline.cli import main

from tests.test_failure_modes import ROOT, one_line_error

DUPLICATE_SECTION = """\
fit:
  n_tau_starts: 4
closed_loop:
  workers: 1
fit:
  n_tau_starts: 8
"""


def test_a_whole_second_section_in_params_is_one_line_naming_both_lines(tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text(DUPLICATE_SECTION)
    out = tmp_path / "o"
    assert main(["closed-loop", "--out", str(out), "--params", str(params)]) == 2
    one_line_error(capsys, str(params), "line 5, column 1", "key 'fit' is given twice",
                   "first at line 1, column 1", "remove one")
    assert not out.exists()


def test_a_nested_duplicate_names_its_place(tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text("closed_loop:\n  workers: 1\n  workers: 2\n")
    assert main(["closed-loop", "--out", str(tmp_path / "o"), "--params", str(params)]) == 2
    one_line_error(capsys, str(params), "line 3, column 3", "'closed_loop.workers' is given twice",
                   "first at line 2, column 3")


def test_a_duplicate_in_a_system_file_is_one_line_before_any_fmu_is_read(tmp_path, capsys):
    system = tmp_path / "system.yaml"
    system.write_text("fmus: {plant: nothere.fmu}\nrun:\n  stop_time_s: 1\n"
                      "  rtol: 1.0e-6\n  stop_time_s: 2\n")
    out = tmp_path / "o"
    assert main(["cosim", str(system), "--out", str(out)]) == 2
    one_line_error(capsys, str(system), "line 5, column 3", "'run.stop_time_s' is given twice",
                   "first at line 3, column 3")
    assert not out.exists()


@pytest.mark.parametrize("loader, text, place", [
    ("patient", "name: p1\nname: p2\n", "'name'"),
    ("cohort", "cohort: {n_patients: 2, seed: 1, seed: 2}\n", "'cohort.seed'"),
    ("experiment", "runs:\n  - {name: a, name: b}\n", "'runs[0].name'"),
])
def test_every_yaml_reader_refuses_a_duplicate(tmp_path, loader, text, place):
    from lapcam.pipeline.estimation.patients import load_patient
    from lapcam.pipeline.scenarios.interaction import load_experiment
    from lapcam.pipeline.sweep.cohort import load_cohort
    read = {"patient": load_patient, "cohort": load_cohort, "experiment": load_experiment}
    path = tmp_path / f"{loader}.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=rf"{re.escape(str(path))}: line \d+, column \d+: key {re.escape(place)} is given twice"):
        read[loader](path)


def test_a_merge_may_override_the_keys_it_brings_in(tmp_path):
    """``<<: *base`` followed by one of base's keys is YAML's way to override: not a duplicate."""
    from lapcam.pipeline.files import read_yaml
    path = tmp_path / "merge.yaml"
    path.write_text("base: &b {a: 1, b: 2}\nx:\n  <<: *b\n  a: 3\n")
    assert read_yaml(path, "test file")["x"] == {"a": 3, "b": 2}


def test_the_shipped_yaml_files_have_no_duplicate_keys():
    from lapcam.pipeline.files import read_yaml
    files = [ROOT / "params.yaml", *sorted((ROOT / "experiments").rglob("*.yaml"))]
    assert len(files) > 5
    for path in files:
        read_yaml(path, "shipped file")


# ---- property: one key of params.yaml changed ----------------------------------------------

def _sections():
    """{section: (config class, inherited, the shipped file's values)} for every section of
    params.yaml a stage reads with load_section."""
    from lapcam.models.fe.config import FEConfig
    from lapcam.pipeline.config import TissueConfig
    from lapcam.pipeline.control.design_config import DesignConfig
    from lapcam.pipeline.creep.fit import FitConfig
    from lapcam.pipeline.creep.synthetic import CreepDataConfig
    from lapcam.pipeline.estimation.config import EstimationConfig
    from lapcam.pipeline.scenarios.interaction import InteractionConfig
    from lapcam.pipeline.sweep.config import SweepConfig
    shipped = yaml.safe_load((ROOT / "params.yaml").read_text())
    classes = {"make_creep_data": CreepDataConfig, "fit": FitConfig, "tissue": TissueConfig,
               "design": DesignConfig, "sweep": SweepConfig, "estimation": EstimationConfig,
               "interaction": InteractionConfig, "fe": FEConfig}
    return {name: (cls, shipped.get(name) or {}) for name, cls in classes.items()}


SECTIONS = _sections()

#: Values a hand edit may put in place of a key's value, and whether the change could ever
#: keep the file's meaning (a value of another type never does; an int for a float may).
ODD_VALUES = st.sampled_from([
    float("nan"), float("inf"), -float("inf"), "0.5", "text", None, True, [1.0], {"a": 1},
    [float("nan")], [float("inf"), 1.0],
])


def _contains_non_finite(value) -> bool:
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, (list, tuple)):
        return any(_contains_non_finite(v) for v in value)
    if isinstance(value, dict):
        return any(_contains_non_finite(v) for v in value.values())
    return False


def _to_yaml(value) -> str:
    """``value`` as YAML flow text (NaN and infinity in YAML's own spelling)."""
    if isinstance(value, float) and not math.isfinite(value):
        return ".nan" if math.isnan(value) else (".inf" if value > 0 else "-.inf")
    if isinstance(value, list):
        return "[" + ", ".join(_to_yaml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_to_yaml(v)}" for k, v in value.items()) + "}"
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


@st.composite
def edits(draw):
    """(section, key, kind, value): one change to one key of the shipped params.yaml."""
    section = draw(st.sampled_from(sorted(SECTIONS)))
    cls, values = SECTIONS[section]
    fields = [f.name for f in dataclasses.fields(cls)]
    key = draw(st.sampled_from(fields))
    kind = draw(st.sampled_from(["duplicate", "odd value", "unknown key"]))
    value = draw(ODD_VALUES)
    return section, key, kind, value


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits())
def test_one_changed_key_gives_the_shipped_config_or_one_error_naming_the_file(tmp_path, edit):
    from lapcam.pipeline.config import load_section
    section, key, kind, value = edit
    cls, values = SECTIONS[section]
    lines = [f"{section}:"] + [f"  {k}: {_to_yaml(v)}" for k, v in values.items()]
    if kind == "duplicate":
        lines.append(f"  {key}: {_to_yaml(values.get(key, 1))}")
    elif kind == "odd value":
        lines = [line for line in lines if not line.startswith(f"  {key}:")]
        lines.append(f"  {key}: {_to_yaml(value)}")
    else:
        lines.append(f"  {key}_x: 1")
    params = tmp_path / "params.yaml"
    params.write_text("\n".join(lines) + "\n")
    try:
        config = load_section(params, section, cls)
    except ParameterError as exc:
        message = str(exc)
        assert message.startswith(str(params)), message
        assert "\n" not in message, message
        return
    # accepted: only a change that a config of this type can hold, never a non-finite number
    assert kind == "odd value", f"{kind} of {section}.{key} was accepted"
    held = getattr(config, key)
    assert not _contains_non_finite(held if not isinstance(held, tuple) else list(held)), \
        f"{section}.{key} = {value!r} was accepted as {held!r}"
    assert not isinstance(value, (dict, str)) or isinstance(held, (dict, str)), \
        f"{section}.{key} = {value!r} was accepted as {held!r}"


# ---- property: one key of a closed-loop scenario's block changed -----------------------------

SCENARIOS = sorted(p.stem for p in (ROOT / "experiments" / "closed_loop").glob("*.yaml")
                   if p.stem != "system")


def _scenario(name: str) -> dict:
    """A shipped closed-loop scenario with its paths made absolute (it is written elsewhere)."""
    doc = yaml.safe_load((ROOT / "experiments" / "closed_loop" / f"{name}.yaml").read_text())
    doc["system"] = str(ROOT / "experiments" / "closed_loop" / "system.yaml")
    for block in doc["blocks"]:
        if isinstance(block.get("controller"), dict) and "design" in block["controller"]:
            block["controller"]["design"] = str(ROOT / "results" / "controller" /
                                                "controller.json")
    return doc


@st.composite
def block_edits(draw):
    """(scenario, block index, key path, kind, value): one change to one argument of one block
    of a shipped scenario, or to one key of a block's group (``controller: {D0_m: ...}``)."""
    scenario = draw(st.sampled_from(SCENARIOS))
    blocks = _scenario(scenario)["blocks"]
    index = draw(st.integers(0, len(blocks) - 1))
    block = blocks[index]
    paths = [(k,) for k in block if k != "type"] + [
        (k, sub) for k, v in block.items() if isinstance(v, dict) for sub in v if sub != "design"]
    path = draw(st.sampled_from(paths))
    kind = draw(st.sampled_from(["duplicate", "odd value", "unknown key"]))
    return scenario, index, path, kind, draw(ODD_VALUES)


def _flow(mapping: dict) -> str:
    return "{" + ", ".join(f"{k}: {_to_yaml(v)}" for k, v in mapping.items()) + "}"


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(block_edits())
def test_one_changed_block_argument_is_taken_as_meant_or_one_error_naming_the_file(tmp_path,
                                                                                   edit):
    """Whatever is done to one argument of one block of a shipped closed-loop scenario (a
    value of another kind, NaN or infinity, a second copy, an unknown key), reading the file
    gives one error naming it, never another exception, or a system that holds only what the
    argument's kind allows (never a non-finite number, never text or a list where the shipped
    file has a number)."""
    from lapcam.models.errors import LapcamError
    from lapcam.pipeline.cosim import System
    scenario, index, path, kind, value = edit
    doc = _scenario(scenario)
    block = doc["blocks"][index]
    target = block if len(path) == 1 else block[path[0]]
    key, shipped = path[-1], target[path[-1]]
    if kind == "odd value":
        target[key] = value
    elif kind == "unknown key":
        target[f"{key}_x"] = 1
    blocks_text = []
    for i, b in enumerate(doc["blocks"]):
        items = [f"{k}: {_flow(v) if isinstance(v, dict) else _to_yaml(v)}" for k, v in b.items()]
        if i == index and kind == "duplicate" and len(path) == 1:
            items.append(f"{key}: {_to_yaml(shipped)}")
        if i == index and kind == "duplicate" and len(path) == 2:
            group = path[0]
            items = [f"{group}: {_flow(b[group])[:-1]}, {key}: {_to_yaml(shipped)}}}"
                     if item.startswith(f"{group}:") else item for item in items]
        blocks_text.append("  - " + "\n    ".join(items))
    rest = {k: v for k, v in doc.items() if k != "blocks"}
    file = tmp_path / f"{scenario}.yaml"
    file.write_text(yaml.safe_dump(rest) + "blocks:\n" + "\n".join(blocks_text) + "\n")
    try:
        System.from_yaml(file)
    except LapcamError as exc:
        message = str(exc)
        assert str(file) in message and "\n" not in message, message
        return
    where = f"{scenario} blocks[{index}].{'.'.join(path)}"
    assert kind == "odd value", f"{kind} of {where} was accepted"
    assert not _contains_non_finite(value), f"{where} = {value!r} was accepted"
    for kind_of in (str, dict, list, bool):
        assert not isinstance(value, kind_of) or isinstance(shipped, kind_of), \
            f"{where} = {value!r} was accepted where the shipped file has {shipped!r}"
