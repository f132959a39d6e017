"""Files written for earlier releases keep working: a block named by its class
(``class: ForceSensor``) or by an import path of the ``lapcam`` package
(``class: lapcam.pipeline.controller:ForceSensor``, tests/data/old_release: the scenario files
of the release whose modules had other paths) is read as its registered type with one notice
line naming the ``type:`` line to write, and gives the same block as the shipped spelling. The
``format:`` key: absent is format 1, any other version one line."""

from __future__ import annotations

import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from lapcam.models.errors import DataError
from lapcam.pipeline.cosim.block_types import BLOCK_TYPES
from lapcam.pipeline.cosim.system_file import make_block, merged_document

ROOT = Path(__file__).resolve().parents[2]
OLD = Path(__file__).resolve().parents[1] / "data" / "old_release"
# The import paths of the registered classes in the release of tests/data/old_release.
OLD_PATHS = {"SampleHold": "lapcam.pipeline.cosim_blocks:SampleHold",
             "ProportionalForceController":
                 "lapcam.pipeline.cosim_blocks:ProportionalForceController",
             **{cls: f"lapcam.pipeline.controller:{cls}"
                for cls in ("ForceSensor", "HallSensor", "Arm", "MotionPlan", "ForceController",
                            "ForceControlLoop")}}
NOTICE = re.compile(r"'(class: \S+)' is read as '(type: \w+)'; write that")
SHIPPED = sorted(p for folder in ("closed_loop", "systems")
                 for p in (ROOT / "experiments" / folder).glob("*.yaml")
                 if "blocks:" in p.read_text())


@pytest.fixture()
def notices(caplog):
    """The notice lines logged while reading (each file's notices are new to the process)."""
    from lapcam.pipeline.cosim import system_file
    system_file._NOTICES.clear()
    caplog.set_level(logging.WARNING, logger="lapcam.pipeline.cosim.system_file")
    return lambda: [r.getMessage() for r in caplog.records]


def _old_tree(tmp_path: Path) -> Path:
    """tests/data/old_release as the experiments folder it was (next to the FMU folder)."""
    shutil.copytree(OLD, tmp_path / "experiments")
    (tmp_path / "fmus").symlink_to(ROOT / "fmus")
    return tmp_path / "experiments"


def _shipped_pair(old: Path) -> Path:
    return ROOT / "experiments" / old.parent.name / old.name


def _blocks(path: Path) -> list | None:
    """The file's blocks without the loop controller's start gap ``D0_m``: the start gap is
    the scenario's data (the default tissue's 2 N gap of its wall), not the blocks' spelling."""
    blocks = merged_document(path).get("blocks")
    for block in blocks or ():
        if isinstance(block.get("controller"), dict):
            block["controller"] = {k: v for k, v in block["controller"].items() if k != "D0_m"}
    return blocks


def test_old_release_files_read_as_the_shipped_ones_with_one_notice_per_block(tmp_path,
                                                                               notices):
    tree = _old_tree(tmp_path)
    files = sorted(p for p in tree.rglob("*.yaml") if "blocks:" in p.read_text())
    assert len(files) == 4
    for file in files:
        before = len(notices())
        blocks = merged_document(file)["blocks"]
        assert _blocks(file) == _blocks(_shipped_pair(file)), file
        lines = notices()[before:]
        assert len(lines) == len(blocks) and all("\n" not in line for line in lines), lines
        for i, line in enumerate(lines):
            assert line.startswith(f"{file}: blocks[{i}] '{blocks[i]['name']}': 'class: "
                                   f"lapcam.pipeline."), line
            assert f"is read as 'type: {blocks[i]['type']}'; write that" in line
        merged_document(file)   # read again (closed and open loop): no second notice
        assert len(notices()) == before + len(lines)


def test_old_release_files_after_the_rewrite_the_notice_names(tmp_path, notices):
    tree = _old_tree(tmp_path)
    for file in sorted(tree.rglob("*.yaml")):
        before = len(notices())
        merged_document(file)
        text = file.read_text()
        for line in notices()[before:]:
            old, new = NOTICE.search(line).groups()
            assert old in text
            text = text.replace(old, new)
        file.write_text(text)
    before = len(notices())
    for file in sorted(tree.rglob("*.yaml")):
        assert _blocks(file) == _blocks(_shipped_pair(file))
    assert notices()[before:] == []


def test_an_old_release_scenario_runs_with_its_notices(tmp_path, capsys, monkeypatch,
                                                        notices, plant_fmu):
    from lapcam.pipeline.cli import main
    if not (ROOT / "results" / "controller" / "controller.json").is_file():
        pytest.skip("results/controller/controller.json not built: run `make test-inputs`")
    scenario = _old_tree(tmp_path) / "closed_loop" / "anchoring.yaml"
    monkeypatch.chdir(ROOT)     # the scenario's controller design, as the stage runs it
    assert main(["cosim", str(scenario), "--out", str(tmp_path / "out"), "--stop-time", "0.05",
                 "--no-progress"]) == 0
    assert "error" not in capsys.readouterr().err
    lines = notices()     # the command's log (pytest holds the logging handlers)
    assert len(lines) == 2 and all(NOTICE.search(line) for line in lines), lines
    assert "'type: force_sensor'" in lines[0] and "'type: force_control_loop'" in lines[1]


def test_an_old_import_path_is_read_as_its_type_also_with_python_blocks_allowed(tmp_path,
                                                                                 notices):
    """--allow-python-blocks does not make lapcam import an old path of its own class."""
    from lapcam.pipeline.cosim import System
    from lapcam.pipeline.cosim.blocks import ProportionalForceController
    file = _old_tree(tmp_path) / "systems" / "plant_arm.yaml"
    system = System.from_yaml(file, allow_python_blocks=True)
    assert [type(b) for b in system.blocks] == [ProportionalForceController]
    assert "'type: proportional_force_controller'" in notices()[0]


def _state(obj):
    """What a block holds, as nested plain data: its attributes down to numbers and text
    (generators by their state, functions by their name)."""
    if isinstance(obj, np.random.Generator):
        return ["rng", obj.bit_generator.state]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (list, tuple)):
        return [_state(x) for x in obj]
    if isinstance(obj, dict):
        return {str(k): _state(v) for k, v in obj.items()}
    if callable(obj) and not hasattr(obj, "__dict__") or type(obj).__name__ in (
            "function", "method"):
        return getattr(obj, "__qualname__", type(obj).__name__)
    if type(obj).__module__.startswith("casadi"):     # a compiled function: its signature
        return str(obj)
    if hasattr(obj, "__dict__"):
        return [type(obj).__qualname__, _state(vars(obj))]
    return obj


def _respelt(tmp_path: Path, spelling) -> Path:
    """experiments/closed_loop and systems copied with every ``type: <t>`` written as
    ``class: <spelling(t)>``."""
    for folder in ("closed_loop", "systems"):
        (tmp_path / folder).mkdir(parents=True, exist_ok=True)
        for file in (ROOT / "experiments" / folder).glob("*.yaml"):
            text = re.sub(r"\btype: (\w+)$", lambda m: f"class: {spelling(m.group(1))}",
                          file.read_text(), flags=re.MULTILINE)
            (tmp_path / folder / file.name).write_text(text)
    return tmp_path


SPELLINGS = {"class name": lambda t: BLOCK_TYPES[t].partition(":")[2],
             "import path": lambda t: BLOCK_TYPES[t],
             "old import path": lambda t: OLD_PATHS[BLOCK_TYPES[t].partition(":")[2]]}


@pytest.mark.parametrize("spelling", list(SPELLINGS))
def test_every_shipped_block_is_the_same_block_from_every_spelling(tmp_path, monkeypatch,
                                                                   notices, spelling):
    """The closed-loop results cannot change with the spelling: each shipped block, built
    from its ``type:`` and from the other spelling, holds the same parameters and state."""
    if not (ROOT / "results" / "controller" / "controller.json").is_file():
        pytest.skip("results/controller/controller.json not built: run `make test-inputs`")
    monkeypatch.chdir(ROOT)
    other = _respelt(tmp_path, SPELLINGS[spelling])
    compared = 0
    for file in SHIPPED:
        respelt = other / file.parent.name / file.name
        assert "type:" not in respelt.read_text()
        specs = merged_document(file)["blocks"], merged_document(respelt)["blocks"]
        for i, (spec, spec_other) in enumerate(zip(*specs, strict=True)):
            block, block_other = (make_block(s, f"{file}: blocks[{i}]") for s in (spec, spec_other))
            assert type(block) is type(block_other)
            assert repr(_state(block)) == repr(_state(block_other)), (file, i)
            compared += 1
    assert compared == 26 and len(notices()) == compared
    # the comparison sees a parameter: another seed is another block
    spec = dict(merged_document(SHIPPED[0])["blocks"][0], seed=99)
    assert repr(_state(make_block(spec, "x"))) != repr(_state(
        make_block(merged_document(SHIPPED[0])["blocks"][0], "x")))


def test_format_absent_is_1_and_another_version_is_one_line(tmp_path, notices):
    base = "fmus: {plant: Plant.fmu}\nblocks:\n  - {type: sample_hold, name: s, " \
           "sample_time_s: 0.01, signals: [plant.F_c]}\n"
    for head in ("", "format: 1\n"):
        (tmp_path / "ok.yaml").write_text(head + base)
        assert merged_document(tmp_path / "ok.yaml")["blocks"][0]["type"] == "sample_hold"
    assert notices() == []
    for version in ("2", "'1'", "0", "true", "1.5"):
        path = tmp_path / "v.yaml"
        path.write_text(f"format: {version}\n" + base)
        with pytest.raises(DataError) as info:
            merged_document(path)
        message = str(info.value)
        assert message.startswith(f"{path}: format: ") and "'format: 1'" in message, message
        assert "\n" not in message


def test_a_cohort_file_of_another_format_is_one_line(tmp_path):
    from lapcam.pipeline.sweep.cohort import load_cohort
    path = tmp_path / "cohort.yaml"
    path.write_text("format: 3\ncohort: {n_patients: 1, seed: 0}\nscenarios: [x.yaml]\n")
    with pytest.raises(DataError, match=r"format: 3 is not a file format this lapcam reads"):
        load_cohort(path)


def test_a_misspelt_class_name_lists_the_nearest_type(tmp_path):
    from lapcam.pipeline.cosim import System
    path = tmp_path / "typo.yaml"
    path.write_text("fmus: {plant: Plant.fmu}\nblocks:\n  - {type: ForceSensr, name: f}\n")
    with pytest.raises(DataError, match=r"blocks\[0\] 'f': unknown block type 'ForceSensr'; "
                                        r"close matches: force_sensor, .*; "
                                        r"the registered types are arm, "):
        System.from_yaml(path)


def test_type_and_class_together_is_one_line(tmp_path):
    path = tmp_path / "both.yaml"
    path.write_text("fmus: {plant: Plant.fmu}\nblocks:\n"
                    "  - {type: force_sensor, class: ForceSensor, name: f}\n")
    with pytest.raises(DataError, match=r"blocks\[0\] 'f': give the block's type once"):
        merged_document(path)
