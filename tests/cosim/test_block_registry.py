"""Blocks are built from registered types only: a system, scenario, SSP or cohort file that
names Python code (``subprocess:run``, ``os:system``, ``builtins:eval``, a module whose import
has side effects) runs nothing and is one line naming the file, the block and the types to
use; a Python block class of the user's own only with ``--allow-python-blocks``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from lapcam.models.errors import DataError
from lapcam.pipeline.cli import main
from lapcam.pipeline.cosim import System
from lapcam.pipeline.cosim.block_types import BLOCK_TYPES

ROOT = Path(__file__).resolve().parents[2]
PROBE_MODULE = "lapcam_block_probe_side_effects"


@pytest.fixture()
def probe(tmp_path, monkeypatch):
    """A module on sys.path whose import writes a file, and the files that would show that
    something ran: (marker of a command, marker of the import)."""
    ran, imported = tmp_path / "ran", tmp_path / "imported"
    (tmp_path / "mods").mkdir()
    (tmp_path / "mods" / f"{PROBE_MODULE}.py").write_text(
        f"open({str(imported)!r}, 'w').close()\n\n"
        "class Block:\n"
        "    def __init__(self, name='probe', sample_time_s=0.01, **kw):\n"
        "        self.name, self.sample_time_s = name, sample_time_s\n"
        "        self.inputs, self.outputs = (), (name + '.y',)\n"
        "    def reset(self):\n        pass\n"
        "    def step(self, t_s, inputs):\n        return {self.outputs[0]: 1.0}\n")
    monkeypatch.syspath_prepend(str(tmp_path / "mods"))
    monkeypatch.delitem(sys.modules, PROBE_MODULE, raising=False)
    yield ran, imported
    sys.modules.pop(PROBE_MODULE, None)


def _code_blocks(ran: Path) -> dict:
    """Block entries that, imported and called with their keys, would create ``ran``."""
    return {
        "subprocess:run": {"args": ["touch", str(ran)]},
        "os:system": {"command": f"touch {ran}"},
        "builtins:eval": {"source": f"open({str(ran)!r}, 'w')"},
        f"{PROBE_MODULE}:Block": {},
    }


def _system_file(path: Path, block: dict, fmu="Plant.fmu") -> Path:
    lines = [f"fmus: {{plant: {fmu}}}", "blocks:"]
    lines.append("  - " + json.dumps(block))
    path.write_text("\n".join(lines) + "\n")
    return path


def _assert_one_line(capsys, *needles) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


@pytest.mark.parametrize("target", list(_code_blocks(Path("x"))))
def test_a_system_file_naming_python_code_runs_nothing(tmp_path, capsys, probe, target):
    ran, imported = probe
    block = {"type": target, "name": "evil", **_code_blocks(ran)[target]}
    path = _system_file(tmp_path / "evil.yaml", block)
    assert main(["cosim", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    line = _assert_one_line(capsys, str(path), "blocks[0] 'evil'", repr(target),
                            "not a registered block type", "force_control_loop",
                            "--allow-python-blocks")
    assert "lapcam cosim: error:" in line
    assert not ran.exists() and not imported.exists()
    assert PROBE_MODULE not in sys.modules
    assert not (tmp_path / "out").exists()


def test_every_block_is_checked_before_any_is_built(tmp_path, probe):
    """A registered block first, the code after it: nothing is built or imported."""
    ran, imported = probe
    path = tmp_path / "two.yaml"
    path.write_text(f"fmus: {{plant: Plant.fmu}}\nblocks:\n"
                    f"  - {{type: sample_hold, name: s, sample_time_s: 0.01, "
                    f"signals: [plant.F_c]}}\n"
                    f"  - {{type: '{PROBE_MODULE}:Block', name: later}}\n")
    with pytest.raises(DataError, match=r"blocks\[1\] 'later'"):
        System.from_yaml(path)
    assert not imported.exists() and PROBE_MODULE not in sys.modules


def test_an_unknown_type_lists_close_matches_and_the_types(tmp_path):
    path = _system_file(tmp_path / "typo.yaml", {"type": "force_control_lop", "name": "loop"})
    with pytest.raises(DataError, match="unknown block type 'force_control_lop'; close matches: "
                                        "force_control_loop") as info:
        System.from_yaml(path)
    assert "the registered types are arm, force_control_loop" in str(info.value)
    assert "docs/block_types.md" in str(info.value) and "\n" not in str(info.value)


def test_the_registry_holds_the_project_blocks_and_the_bundled_files_use_it():
    import importlib
    import re
    for name, path in BLOCK_TYPES.items():
        module, _, cls = path.partition(":")
        block = getattr(importlib.import_module(module), cls)
        # the type is the class's name in snake case
        assert re.sub(r"(?<!^)(?=[A-Z])", "_", block.__name__).lower() == name
        assert callable(getattr(block, "step"))
    used = set()
    for yaml_file in sorted((ROOT / "experiments").rglob("*.yaml")):
        from lapcam.pipeline.files import read_yaml
        data = read_yaml(yaml_file, "file")
        for block in (data.get("blocks") or []) if isinstance(data, dict) else []:
            assert "class" not in block, yaml_file
            used.add(block["type"])
    assert used and used <= set(BLOCK_TYPES), used - set(BLOCK_TYPES)


def test_stage_deps_count_the_modules_of_the_named_types():
    from lapcam.pipeline.stage_deps import experiment_block_modules
    text = ("blocks:\n  - type: hall_sensor\n  - {type: 'sample_hold', name: s}\n"
            "  - type: x:Y\n  - class: ForceControlLoop\n"
            "  - class: lapcam.pipeline.controller:Arm\n")
    assert experiment_block_modules(text) == ["lapcam.pipeline.control.sensors",
                                              "lapcam.pipeline.cosim.blocks",
                                              "lapcam.pipeline.control.force_control",
                                              "lapcam.pipeline.control.arm"]


def test_a_python_block_of_ones_own_only_with_the_opt_in(tmp_path, capsys, probe):
    ran, imported = probe
    path = _system_file(tmp_path / "mine.yaml", {"type": f"{PROBE_MODULE}:Block",
                                                 "name": "mine"})
    with pytest.raises(DataError, match="--allow-python-blocks"):
        System.from_yaml(path)
    assert not imported.exists()
    system = System.from_yaml(path, allow_python_blocks=True)
    assert imported.exists() and type(system.blocks[0]).__name__ == "Block"
    # the command-line flag reaches the loader: the block is built, then the missing FMU
    out = tmp_path / "out"
    assert main(["cosim", str(path), "--out", str(out), "--allow-python-blocks",
                 "--stop-time", "0.1", "--no-progress"]) == 2
    _assert_one_line(capsys, "FMU of instance 'plant' not found")


def _ssd_with_blocks(folder: Path, fmu: Path, blocks: list) -> Path:
    annotation = json.dumps({"blocks": blocks})
    path = folder / "evil.ssd"
    path.write_text(f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription version="1.0" name="evil"
    xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
    xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon">
  <ssd:System name="evil">
    <ssd:Elements><ssd:Component name="magnet" source="{fmu}"/></ssd:Elements>
    <ssd:Annotations>
      <ssc:Annotation type="org.lapcam.cosim">
        <x:system xmlns:x="urn:lapcam:cosim">{annotation}</x:system>
      </ssc:Annotation>
    </ssd:Annotations>
  </ssd:System>
</ssd:SystemStructureDescription>
""")
    return path


def test_an_ssp_annotation_never_names_python_code(tmp_path, capsys, probe, pipeline_fmus):
    """Not even with --allow-python-blocks: an archive is a model exchanged as data."""
    ran, imported = probe
    blocks = [{"type": target, "name": "evil", **kw}
              for target, kw in _code_blocks(ran).items()]
    for block in blocks:
        path = _ssd_with_blocks(tmp_path, pipeline_fmus["Magnet"], [block])
        assert main(["cosim", str(path), "--out", str(tmp_path / "out"),
                     "--allow-python-blocks", "--no-progress"]) == 2
        _assert_one_line(capsys, str(path), "blocks[0] 'evil'",
                         "annotation org.lapcam.cosim names registered types only",
                         "force_control_loop")
    assert not ran.exists() and not imported.exists() and PROBE_MODULE not in sys.modules


def test_a_cohort_override_never_names_python_code(tmp_path, probe):
    from lapcam.pipeline.sweep.cohort import load_cohort
    ran, imported = probe
    controller = ROOT / "results" / "controller" / "controller.json"
    if not controller.is_file():
        pytest.skip("results/controller/controller.json not built: run `make test-inputs`")
    (tmp_path / "scenario.yaml").write_text(
        f"system: {ROOT / 'experiments' / 'closed_loop' / 'system.yaml'}\n")
    for target, kw in _code_blocks(ran).items():
        override = json.dumps({"blocks": [{"type": target, "name": "evil", **kw}]})
        path = tmp_path / "cohort.yaml"
        path.write_text(f"cohort: {{n_patients: 1, seed: 0}}\nscenarios:\n"
                        f"  - {{path: scenario.yaml, overrides: {override}}}\n"
                        f"controllers: [open]\ndefault_controller: {controller}\n")
        with pytest.raises(DataError) as info:
            load_cohort(path)
        message = str(info.value)
        assert str(path) in message and "scenarios[0]" in message and "'evil'" in message
        assert "not a registered block type" in message and "force_control_loop" in message
    assert not ran.exists() and not imported.exists() and PROBE_MODULE not in sys.modules


def test_export_ssp_writes_type_names_and_refuses_python_blocks(tmp_path, capsys, probe):
    from lapcam.pipeline.cosim.system_file import merged_document
    document = merged_document(ROOT / "experiments" / "systems" / "plant.yaml")
    assert [b["type"] for b in document["blocks"]] == ["proportional_force_controller"]
    path = _system_file(tmp_path / "mine.yaml", {"type": f"{PROBE_MODULE}:Block",
                                                 "name": "mine"})
    assert main(["export-ssp", str(path), "--out", str(tmp_path / "out")]) == 2
    _assert_one_line(capsys, str(path), "blocks[0] 'mine'", "an SSP archive names registered "
                     "types only")
    assert not (tmp_path / "out").exists() and not probe[1].exists()
