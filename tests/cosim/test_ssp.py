"""SSP 1.0 system files (lapcam.pipeline.cosim.ssp, `lapcam export-ssp`): the written
SystemStructure.ssd against the standard's schema, the YAML -> .ssp -> `lapcam cosim` round
trip, a hand-written .ssd, and bad archives."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from lapcam.models.errors import DataError
from lapcam.pipeline.cli import main
from lapcam.pipeline.cosim import System, run, state_starts
from lapcam.pipeline.cosim.ssp import ANNOTATION_TYPE, read_document
from lapcam.pipeline.stages.export_ssp import system_document, write_ssp

ROOT = Path(__file__).resolve().parents[2]
SYSTEMS = ROOT / "experiments" / "systems"
SCHEMA = Path(__file__).resolve().parents[1] / "data" / "ssp1" / "SystemStructureDescription.xsd"


@pytest.fixture(scope="module")
def archives(pipeline_fmus, tmp_path_factory):
    """plant.yaml and components.yaml as .ssp archives (`lapcam export-ssp`)."""
    out = tmp_path_factory.mktemp("ssp")
    assert main(["export-ssp", str(SYSTEMS / "plant.yaml"), str(SYSTEMS / "components.yaml"),
                 "--out", str(out)]) == 0
    return {"plant": out / "plant.ssp", "components": out / "components.ssp"}


@pytest.mark.parametrize("name", ["plant", "components"])
def test_written_ssd_is_valid_ssp_1_0(archives, name):
    from lxml import etree
    schema = etree.XMLSchema(etree.parse(str(SCHEMA)))
    with zipfile.ZipFile(archives[name]) as archive:
        ssd = etree.fromstring(archive.read("SystemStructure.ssd"))
        names = set(archive.namelist())
    schema.assertValid(ssd)
    sources = {c.get("source") for c in ssd.iter("{*}Component")}
    assert sources and sources <= names


def test_components_ssp_says_in_ssp_what_ssp_can_say(archives, pipeline_fmus):
    """FMU-to-FMU connections are ssd:Connections, the Plant's rest state parameter
    bindings; only the stator's functions of time, the controller and the stator geometry
    (a sum of several signals) stay in the lapcam annotation."""
    from lxml import etree
    with zipfile.ZipFile(archives["components"]) as archive:
        ssd = etree.fromstring(archive.read("SystemStructure.ssd"))
    pairs = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"),
              c.get("endConnector")) for c in ssd.iter("{*}Connection")}
    assert ("tissue", "tissue.F_n", "capsule", "capsule.F_n") in pairs
    assert ("magnet", "magnet.T", "capsule", "capsule.T_m") in pairs
    bound = {p.get("name") for p in ssd.iter("{*}Parameter")}
    capsule_states = {k for k in state_starts(pipeline_fmus["Plant"]) if k.startswith("capsule.")}
    assert capsule_states and capsule_states <= bound
    annotation = [a for a in ssd.iter("{*}Annotation") if a.get("type") == ANNOTATION_TYPE]
    assert len(annotation) == 1
    # blocks by their registered type, never a Python import path
    from lapcam.pipeline.cosim.block_types import BLOCK_TYPES
    blocks = json.loads("".join(annotation[0].itertext()))["blocks"]
    assert blocks and all(b["type"] in BLOCK_TYPES for b in blocks)
    document = read_document(archives["components"])
    kept = [c for c in document["connections"] if c[1] == "magnet.h"]
    assert kept == [["stator.H + controller.D + 0.010 + 0.006 - capsule.delta", "magnet.h"]]


def test_round_trip_yaml_ssp_cosim_same_result(archives):
    """components.yaml and its .ssp through the master: the same signals (the H step at 1 s
    included)."""
    kwargs = dict(output_interval_s=0.01, rtol=1e-6, progress=False,
                  record=["tissue.F_n", "capsule.delta", "controller.D"])
    stop = 1.2
    a = run(System.from_yaml(SYSTEMS / "components.yaml"), stop, **kwargs)
    b = run(System.from_yaml(archives["components"]), stop, **kwargs)
    assert np.array_equal(a.time_s, b.time_s)
    for name in kwargs["record"]:
        np.testing.assert_allclose(b[name], a[name], rtol=1e-9, atol=0)
    assert np.ptp(a["tissue.F_n"]) > 0.01   # the force moves: the comparison can fail


def test_export_ssp_is_byte_reproducible(archives, tmp_path):
    again = write_ssp(system_document(SYSTEMS / "components.yaml"), tmp_path / "c.ssp",
                      "components")
    assert again.read_bytes() == archives["components"].read_bytes()


def write_ssd(folder: Path, body: str) -> Path:
    path = folder / "system.ssd"
    path.write_text(f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription version="1.0" name="hand"
    xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
    xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"
    xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues">
{body}
</ssd:SystemStructureDescription>
""")
    return path


def test_hand_written_ssd_maps_to_a_system(pipeline_fmus, tmp_path):
    """Another tool's .ssd: FMUs beside it, a scaled connection, an .ssv parameter file with a
    prefix (the component's name, as for a set written for the system), a DefaultExperiment."""
    for name in ("Capsule", "Magnet"):
        shutil.copy(pipeline_fmus[name], tmp_path / f"{name}.fmu")
    (tmp_path / "magnet.ssv").write_text("""<?xml version="1.0" encoding="UTF-8"?>
<ssv:ParameterSet version="1.0" name="m"
    xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues">
  <ssv:Parameters>
    <ssv:Parameter name="magnet.dx"><ssv:Real value="0.002"/></ssv:Parameter>
  </ssv:Parameters>
</ssv:ParameterSet>""")
    path = write_ssd(tmp_path, """
  <ssd:System name="hand">
    <ssd:Elements>
      <ssd:Component name="capsule" source="Capsule.fmu"/>
      <ssd:Component name="magnet" source="Magnet.fmu">
        <ssd:ParameterBindings>
          <ssd:ParameterBinding source="magnet.ssv" prefix="magnet."/>
        </ssd:ParameterBindings>
      </ssd:Component>
    </ssd:Elements>
    <ssd:Connections>
      <ssd:Connection startElement="magnet" startConnector="magnet.F_y"
                      endElement="capsule" endConnector="capsule.F_my">
        <ssc:LinearTransformation factor="0.5" offset="-0.25"/>
      </ssd:Connection>
    </ssd:Connections>
  </ssd:System>
  <ssd:DefaultExperiment startTime="0" stopTime="0.4"/>""")
    document = read_document(path)
    assert document["fmus"] == {"capsule": str(tmp_path / "Capsule.fmu"),
                                "magnet": str(tmp_path / "Magnet.fmu")}
    assert document["connections"] == [["0.5*magnet.F_y - 0.25", "capsule.F_my"]]
    assert document["start_values"] == {"magnet.dx": 0.002}
    assert document["run"] == {"stop_time_s": 0.4}
    System.from_yaml(path)   # a valid system for the master


@pytest.mark.parametrize("body, message", [
    ("<ssd:System name='s'><ssd:Elements><ssd:System name='inner'/></ssd:Elements></ssd:System>",
     "no nested systems"),
    ("<ssd:System name='s'><ssd:Elements><ssd:Component name='c' source='missing.fmu'/>"
     "</ssd:Elements></ssd:System>", "FMU 'missing.fmu' not found"),
    ("<ssd:System name='s'/>", "the system has no FMU components"),
    # elements the reader does not use would be ignored in silence
    ("<ssd:System name='s'><ssd:SignalDictionaries/></ssd:System>",
     "system element 'SignalDictionaries' .* is not read: lapcam reads the system's Annotations, "
     "Connections, Connectors, Elements"),
    ("<ssd:System name='s'><ssd:ParameterBindings/></ssd:System>",
     "system element 'ParameterBindings'"),
    ("<ssd:System name='s'><x:Extra xmlns:x='urn:other'/></ssd:System>",
     "system element 'Extra' \\(urn:other\\) is not read"),
])
def test_bad_ssd_is_one_line_naming_the_file(tmp_path, body, message):
    path = write_ssd(tmp_path, body)
    with pytest.raises(DataError, match=message) as info:
        read_document(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_cosim_on_a_broken_ssp_exits_2_and_writes_nothing(tmp_path, capsys):
    broken = tmp_path / "broken.ssp"
    with zipfile.ZipFile(broken, "w") as archive:
        archive.writestr("resources/readme.txt", "no SystemStructure.ssd")
    out = tmp_path / "out"
    assert main(["cosim", str(broken), "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert error.strip().count("\n") == 0
    assert "broken.ssp" in error and "SystemStructure.ssd" in error
    assert not out.exists()


def test_two_components_of_one_name_are_an_error(pipeline_fmus, tmp_path):
    """Read into a mapping, the second `magnet` would replace the first in silence."""
    shutil.copy(pipeline_fmus["Magnet"], tmp_path / "Magnet.fmu")
    path = write_ssd(tmp_path, """
  <ssd:System name="s"><ssd:Elements>
    <ssd:Component name="magnet" source="Magnet.fmu"/>
    <ssd:Component name="magnet" source="Magnet.fmu"/>
  </ssd:Elements></ssd:System>""")
    with pytest.raises(DataError, match="component name 'magnet' is given twice") as info:
        read_document(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("source", ["ABSOLUTE", "../outside/Magnet.fmu"], ids=["absolute", "dotdot"])
def test_an_archive_reads_no_file_outside_it(pipeline_fmus, tmp_path, source):
    """An .ssp is shared as one file: a component whose source is a path of the machine it is
    read on (absolute, or out of the archive by ..) is refused, though the file exists there."""
    host = tmp_path / "outside" / "Magnet.fmu"
    host.parent.mkdir()
    shutil.copy(pipeline_fmus["Magnet"], host)
    source = str(host) if source == "ABSOLUTE" else source
    ssd = write_ssd(tmp_path / "outside", f"""
  <ssd:System name="s"><ssd:Elements>
    <ssd:Component name="magnet" source="{source}"/>
  </ssd:Elements></ssd:System>""")
    archive = tmp_path / "a.ssp"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.write(ssd, "SystemStructure.ssd")
    with pytest.raises(DataError, match="lies outside the archive") as info:
        read_document(archive)
    assert str(archive) in str(info.value) and "'magnet'" in str(info.value)
    assert read_document(ssd)["fmus"] == {"magnet": str(host)}   # a bare .ssd may point there


def test_an_ssd_of_another_version_is_refused_and_geometry_is_no_error(pipeline_fmus, tmp_path):
    shutil.copy(pipeline_fmus["Magnet"], tmp_path / "Magnet.fmu")
    body = """
  <ssd:System name="s">
    <ssd:Elements><ssd:Component name="magnet" source="Magnet.fmu"/></ssd:Elements>
    <ssd:SystemGeometry x1="0" y1="0" x2="1" y2="1"/>
  </ssd:System>"""
    path = write_ssd(tmp_path, body)
    assert read_document(path)["fmus"] == {"magnet": str(tmp_path / "Magnet.fmu")}
    path.write_text(path.read_text().replace('version="1.0" name="hand"', 'version="2.0" name="hand"'))
    with pytest.raises(DataError, match="SSD version '2.0'; lapcam reads SSP 1.0"):
        read_document(path)
