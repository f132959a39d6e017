"""SSP 1.0 system files: ``.ssd`` (SystemStructureDescription) and ``.ssp`` (a zip with
``SystemStructure.ssd`` and the FMUs under ``resources/``), read into and written from the
system documents of :mod:`lapcam.pipeline.cosim.system_file`.

Mapping (SSP 1.0, namespaces ``ssd``, ``ssc``, ``ssv``):

* ``ssd:Component`` (``type`` application/x-fmu-sharedlibrary) -> an entry of ``fmus``
  (instance = component name, FMU = ``source``, relative to the .ssd or inside the .ssp);
  its ``ssd:Connectors`` are the FMU's inputs, outputs and parameters (``ssc:Real`` with unit;
  units in ``ssd:Units`` from the FMUs' unit definitions);
* ``ssd:Connection`` component output -> component input, with an optional
  ``ssc:LinearTransformation`` (target = factor x source + offset) -> a connection
  ``[factor*source + offset, target]``;
* a system ``ssd:Connector`` of kind input is an external signal; a connection from it to a
  component input names the input it drives;
* ``ssd:ParameterBinding`` with inline ``ssd:ParameterValues`` or a ``source`` ``.ssv`` file
  (``ssv:Real`` values, ``prefix`` honoured) -> ``start_values`` of that component's variables;
* ``ssd:DefaultExperiment`` ``stopTime`` -> ``run.stop_time_s`` (``startTime`` must be 0).

What SSP 1.0 cannot express - the external signals' functions of time, discrete blocks
(the force controller), connections whose source is a block output or a combination of several
signals, the output interval and tolerance - is kept in one annotation of type
:data:`ANNOTATION_TYPE` on the system (JSON, read back by :func:`read_document`), so that a
system written by ``lapcam export-ssp`` (:mod:`lapcam.pipeline.stages.export_ssp`) runs in
``lapcam cosim`` exactly as its YAML. Other SSP
tools ignore it and see the FMUs, their connections and parameters.
"""

from __future__ import annotations

import atexit
import json
import math
import shutil
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

from lapcam.models.errors import DataError
from lapcam.pipeline.cosim.names import parse_linear

SSD = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
#: The annotation (reverse domain name, SSP 1.0 section 2.2.5) with what SSP cannot express.
ANNOTATION_TYPE = "org.lapcam.cosim"
SUFFIXES = (".ssp", ".ssd")
#: The name of every parameter set written: an importer that applies parameter sets by name
#: (Ecos: ``init(parameter_set=...)``) selects the start values with it.
PARAMETER_SET = "initial"
_FMU_TYPE = "application/x-fmu-sharedlibrary"
_KINDS = {"input": "input", "output": "output", "parameter": "parameter"}

#: The children of ssd:System that lapcam reads, and those that only say how it looks (SSP
#: 1.0 section 5.3: geometry and graphics, without effect on a simulation).
_SYSTEM_READ = {f"{{{SSD}}}{t}" for t in ("Connectors", "Elements", "Connections",
                                           "Annotations")}
_SYSTEM_LOOKS = {f"{{{SSD}}}{t}" for t in ("ElementGeometry", "SystemGeometry",
                                            "GraphicalElements")}

for _prefix, _uri in (("ssd", SSD), ("ssc", SSC), ("ssv", SSV)):
    ET.register_namespace(_prefix, _uri)


def _q(ns: str, tag: str) -> str:
    return f"{{{ns}}}{tag}"


# -- reading --------------------------------------------------------------------------------

_EXTRACTED: dict[tuple[str, int, int], Path] = {}


def _extract(path: Path) -> Path:
    """The folder an .ssp is unpacked to (once per file version and process; removed at exit)."""
    stat = path.stat()
    key = (str(path), stat.st_mtime_ns, stat.st_size)
    if key not in _EXTRACTED:
        folder = Path(tempfile.mkdtemp(prefix="lapcam-ssp-"))
        atexit.register(shutil.rmtree, folder, True)
        try:
            with zipfile.ZipFile(path) as archive:
                for member in archive.namelist():
                    target = (folder / member).resolve()
                    if folder.resolve() not in target.parents and target != folder.resolve():
                        raise DataError(f"archive member {member!r} points outside the archive",
                                        file=str(path))
                archive.extractall(folder)
        except zipfile.BadZipFile as exc:
            raise DataError(f"not an SSP archive (zip): {exc}", file=str(path)) from None
        if not (folder / "SystemStructure.ssd").is_file():
            raise DataError("no SystemStructure.ssd at the top of the archive", file=str(path))
        _EXTRACTED[key] = folder
    return _EXTRACTED[key]


def read_document(path: str | Path) -> dict:
    """The system document (the mapping a YAML system file reads as, FMU paths absolute) of an
    ``.ssp`` or ``.ssd`` file. Raises :class:`DataError` naming the file and element."""
    path = Path(path).resolve()
    if not path.is_file():
        raise DataError("no such file", file=str(path))
    ssd = _extract(path) / "SystemStructure.ssd" if path.suffix.lower() == ".ssp" else path
    try:
        root = ET.parse(ssd).getroot()
    except ET.ParseError as exc:
        raise DataError(f"not XML: {exc}", file=str(path)) from None
    if root.tag != _q(SSD, "SystemStructureDescription"):
        raise DataError(f"root element {root.tag!r}, expected ssd:SystemStructureDescription "
                        f"(SSP 1.0 namespace {SSD})", file=str(path))
    return _SsdReader(root, ssd.parent, str(path),
                      in_archive=path.suffix.lower() == ".ssp").document()


class _SsdReader:
    def __init__(self, root: ET.Element, base: Path, file: str, in_archive: bool = False):
        # in_archive: every file the .ssd names must lie inside the archive (an archive is
        # shared as one thing: it does not reach into the folders of the machine it is read on)
        self.root, self.base, self.file, self.in_archive = root, base, file, in_archive
        if root.get("version") != "1.0":
            raise DataError(f"SSD version {root.get('version')!r}; lapcam reads SSP 1.0 "
                            f"(version=\"1.0\" in the SSP 1.0 namespace)", file=file)
        self.system = root.find(_q(SSD, "System"))
        if self.system is None:
            raise DataError("no ssd:System element", file=file)
        for child in self.system:
            tag = child.tag if isinstance(child.tag, str) else ""
            if tag in _SYSTEM_READ or tag in _SYSTEM_LOOKS:
                continue
            local = tag.split("}")[-1]
            raise DataError(f"system element {local!r} ({tag.split('}')[0].lstrip('{')}) is "
                            f"not read: lapcam reads the system's "
                            f"{', '.join(sorted(t.split('}')[-1] for t in _SYSTEM_READ))}; "
                            f"anything else would be ignored in silence (remove it, or run the "
                            f"file in a tool that reads it)", file=file)

    def error(self, message: str) -> DataError:
        return DataError(message, file=self.file)

    def document(self) -> dict:
        extra = self.annotation()
        components = self.components()
        variables = {inst: fmu_variables(path) for inst, path in components.items()}
        self.variables = variables
        doc: dict = {"fmus": {k: str(v) for k, v in components.items()}}
        if self.root.get("name"):
            doc["description"] = self.root.get("name")
        signals = Signals(variables)

        def signal(inst, var):
            try:
                return signals.name(inst, var)
            except DataError as exc:
                raise self.error(str(exc)) from None
        self.signal = signal
        start = self.parameters(components)
        if start:
            doc["start_values"] = start
        connections = self.connections(components) + list(extra.get("connections", []))
        order = {target: i for i, target in enumerate(extra.get("connection_order", []))}
        # the written order (each FMU input is driven once): the master then builds the same
        # graph, and the same Jacobian layout, as from the YAML
        connections.sort(key=lambda c: order.get(c[1], len(order)))
        if connections:
            doc["connections"] = connections
        for key in ("inputs", "blocks", "description"):
            if key in extra:
                doc[key] = extra[key]
        run = dict(extra.get("run", {}))
        experiment = self.root.find(_q(SSD, "DefaultExperiment"))
        if experiment is not None:
            if float(experiment.get("startTime", "0")) != 0.0:
                raise self.error("ssd:DefaultExperiment startTime must be 0 (the master starts "
                                 f"at t = 0), got {experiment.get('startTime')}")
            if experiment.get("stopTime") is not None:
                run["stop_time_s"] = float(experiment.get("stopTime"))
        if run:
            doc["run"] = run
        return doc

    def annotation(self) -> dict:
        for element in self.system.iterfind(f"{_q(SSD, 'Annotations')}/{_q(SSC, 'Annotation')}"):
            if element.get("type") == ANNOTATION_TYPE:
                text = "".join(element.itertext()).strip()
                try:
                    data = json.loads(text)
                except json.JSONDecodeError as exc:
                    raise self.error(f"annotation {ANNOTATION_TYPE}: not JSON ({exc})") from None
                if not isinstance(data, dict):
                    raise self.error(f"annotation {ANNOTATION_TYPE}: expected a JSON object")
                return data
        return {}

    def source_path(self, source: str, what: str) -> Path:
        """The file an element's ``source`` names, relative to the .ssd; in an archive it must
        lie inside the archive (not an absolute path, no ``..`` out of it)."""
        path = (self.base / source).resolve()
        if self.in_archive and not path.is_relative_to(self.base.resolve()):
            raise self.error(f"{what}: source {source!r} lies outside the archive; an SSP "
                             f"archive's files are inside it (resources/...)")
        return path

    def components(self) -> dict[str, Path]:
        out = {}
        elements = self.system.find(_q(SSD, "Elements"))
        for element in (elements if elements is not None else []):
            name = element.get("name")
            if not name:
                raise self.error("a component without a name; every ssd:Component needs a "
                                 "unique name")
            if name in out:
                raise self.error(f"component name {name!r} is given twice; component names "
                                 f"must be unique (the second would replace the first)")
            if element.tag != _q(SSD, "Component"):
                raise self.error(f"element {name!r}: {element.tag.split('}')[-1]} is not "
                                 f"supported (only ssd:Component FMUs, no nested systems)")
            kind = element.get("type", _FMU_TYPE)
            if kind != _FMU_TYPE:
                raise self.error(f"component {name!r}: type {kind!r}, expected {_FMU_TYPE}")
            source = element.get("source", "")
            fmu = self.source_path(source, f"component {name!r}")
            if not source or not fmu.is_file():
                raise self.error(f"component {name!r}: FMU {source!r} not found")
            out[name] = fmu
        if not out:
            raise self.error("the system has no FMU components")
        return out

    def parameters(self, components: dict[str, Path]) -> dict[str, float]:
        start = {}
        for element in self.system.iterfind(f"{_q(SSD, 'Elements')}/{_q(SSD, 'Component')}"):
            inst = element.get("name")
            for binding in element.iterfind(f"{_q(SSD, 'ParameterBindings')}/"
                                            f"{_q(SSD, 'ParameterBinding')}"):
                prefix = binding.get("prefix", "")
                for name, value in self.parameter_values(binding, inst):
                    # the prefix is prepended (SSP 1.0 5.3.2); "<component>." names the component
                    full = prefix + name
                    rest = full[len(inst) + 1:]
                    var = rest if full.startswith(inst + ".") and rest in self.variables[inst] \
                        else full
                    start[self.signal(inst, var)] = value
        return start

    def parameter_values(self, binding: ET.Element, inst: str):
        inline = binding.find(f"{_q(SSD, 'ParameterValues')}/{_q(SSV, 'ParameterSet')}")
        if inline is None and binding.get("source"):
            source = self.source_path(binding.get("source"), f"component {inst!r}: "
                                                             f"parameter file")
            try:
                inline = ET.parse(source).getroot()
            except (OSError, ET.ParseError) as exc:
                raise self.error(f"component {inst!r}: parameter file "
                                 f"{binding.get('source')!r}: {exc}") from None
        if inline is None:
            return
        for parameter in inline.iterfind(f"{_q(SSV, 'Parameters')}/{_q(SSV, 'Parameter')}"):
            real = parameter.find(_q(SSV, "Real"))
            if real is None:
                raise self.error(f"component {inst!r}: parameter {parameter.get('name')!r} is "
                                 f"not ssv:Real (only real parameters are supported)")
            try:
                value = float(real.get("value"))
            except (TypeError, ValueError):
                raise self.error(f"component {inst!r}: parameter {parameter.get('name')!r} "
                                 f"value {real.get('value')!r} is not a number") from None
            yield parameter.get("name"), value

    def connections(self, components: dict[str, Path]) -> list[list[str]]:
        system_inputs = {c.get("name") for c in self.system.iterfind(
            f"{_q(SSD, 'Connectors')}/{_q(SSD, 'Connector')}")}
        out = []
        for c in self.system.iterfind(f"{_q(SSD, 'Connections')}/{_q(SSD, 'Connection')}"):
            start_el, end_el = c.get("startElement"), c.get("endElement")
            if end_el is None:
                raise self.error(f"connection to system connector {c.get('endConnector')!r}: "
                                 f"system outputs are not supported")
            for el in (start_el, end_el):
                if el is not None and el not in components:
                    raise self.error(f"connection: unknown element {el!r}")
            target = self.signal(end_el, c.get("endConnector"))
            if start_el is None:
                source = c.get("startConnector")
                if source not in system_inputs:
                    raise self.error(f"connection: unknown system connector {source!r}")
                if source == target:    # an external signal driving the input of its name
                    continue
            else:
                source = self.signal(start_el, c.get("startConnector"))
            linear = c.find(_q(SSC, "LinearTransformation"))
            if linear is not None:
                factor = float(linear.get("factor", "1"))
                offset = float(linear.get("offset", "0"))
                source = f"{factor!r}*{source}" + (f" + {offset!r}" if offset > 0 else
                                                  f" - {-offset!r}" if offset < 0 else "")
            elif len(c) and c[0].tag not in (_q(SSD, "ConnectionGeometry"),
                                             _q(SSD, "Annotations")):
                raise self.error(f"connection to {target}: transformation "
                                 f"{c[0].tag.split('}')[-1]} is not supported "
                                 f"(only ssc:LinearTransformation)")
            out.append([source, target])
        return out


def fmu_variables(fmu: Path) -> dict[str, dict]:
    """{variable name: {causality, unit}} of an FMU's modelDescription.xml."""
    from fmpy import read_model_description
    md = read_model_description(str(fmu), validate=False)
    return {v.name: {"causality": v.causality, "unit": v.unit or (
        v.declaredType.unit if v.declaredType is not None else None), "start": v.start,
        "type": v.type} for v in md.modelVariables}


class Signals:
    """The master's signal name of a component's variable: the variable name where only one
    FMU has it, else ``<instance>.<variable>`` (see the master's name resolution)."""

    def __init__(self, variables: dict[str, dict[str, dict]]):
        self.variables = variables

    def owners(self, var: str) -> list[str]:
        return [i for i, vs in self.variables.items() if var in vs]

    def name(self, inst: str, var: str) -> str:
        if var not in self.variables.get(inst, {}):
            raise DataError(f"component {inst!r} has no variable {var!r}")
        return var if self.owners(var) == [inst] else f"{inst}.{var}"

    def resolve(self, signal: str) -> tuple[str, str] | None:
        """(instance, variable) of an FMU signal name, None for another signal."""
        owners = self.owners(signal)
        if len(owners) == 1:
            return owners[0], signal
        head, _, rest = signal.partition(".")
        if head in self.variables and rest in self.variables[head]:
            return head, rest
        return None


# -- writing --------------------------------------------------------------------------------

def archive_layout(document: dict) -> tuple[dict[str, str], dict[str, Path]]:
    """Where the FMUs of ``document`` go in an SSP archive: (instance -> path in the archive,
    path in the archive -> FMU file), one ``resources/<file name>`` per FMU file."""
    sources, files = {}, {}
    for inst, fmu in ((i, Path(p)) for i, p in document["fmus"].items()):
        entry = f"resources/{fmu.name}"
        if files.setdefault(entry, fmu) != fmu:
            raise DataError(f"two different FMUs named {fmu.name} ({files[entry]}, {fmu}): an "
                            f"SSP archive keeps one file per name under resources/")
        sources[inst] = entry
    return sources, files


def ssd_text_of(document: dict, name: str, sources: dict[str, str]) -> str:
    """SystemStructure.ssd of ``document``; ``sources``: instance -> FMU path as written in
    the SSD (relative to it)."""
    fmus = {inst: Path(p) for inst, p in document["fmus"].items()}
    variables = {inst: fmu_variables(p) for inst, p in fmus.items()}
    signals = Signals(variables)
    root = ET.Element(_q(SSD, "SystemStructureDescription"),
                      {"version": "1.0", "name": name,
                       "generationTool": "lapcam export-ssp"})
    system = ET.SubElement(root, _q(SSD, "System"), {"name": name})
    extra: dict = {}
    inputs = document.get("inputs") or {}
    if inputs:
        connectors = ET.SubElement(system, _q(SSD, "Connectors"))
        for signal in inputs:
            connector = ET.SubElement(connectors, _q(SSD, "Connector"),
                                      {"name": signal, "kind": "input"})
            ET.SubElement(connector, _q(SSC, "Real"))
        extra["inputs"] = inputs
    bindings: dict[str, dict[str, float]] = {inst: {} for inst in fmus}
    for signal, value in (document.get("start_values") or {}).items():
        where = signals.resolve(signal)
        if where is None:
            raise DataError(f"start value {signal!r} is not a variable of any FMU")
        bindings[where[0]][where[1]] = float(value)
    elements = ET.SubElement(system, _q(SSD, "Elements"))
    units: set[str] = set()
    for inst in fmus:
        _component(elements, inst, sources[inst], variables[inst], bindings[inst], units)
    ssd_connections, kept = [], []
    for i, pair in enumerate(document.get("connections") or []):
        connection = ssd_connection(pair, signals, variables)
        (ssd_connections if connection is not None else kept).append(connection or list(pair))
    if ssd_connections:
        connections = ET.SubElement(system, _q(SSD, "Connections"))
        for attributes, linear in ssd_connections:
            element = ET.SubElement(connections, _q(SSD, "Connection"), attributes)
            if linear is not None:
                ET.SubElement(element, _q(SSC, "LinearTransformation"),
                              {"factor": repr(linear[0]), "offset": repr(linear[1])})
    if kept:
        extra["connections"] = kept
    if document.get("connections"):
        extra["connection_order"] = [target for _source, target in document["connections"]]
    for key in ("blocks", "description"):
        if document.get(key):
            extra[key] = document[key]
    run = dict(document.get("run") or {})
    stop = run.pop("stop_time_s", None)
    if run:
        extra["run"] = run
    if extra:
        annotations = ET.SubElement(system, _q(SSD, "Annotations"))
        annotation = ET.SubElement(annotations, _q(SSC, "Annotation"), {"type": ANNOTATION_TYPE})
        content = ET.SubElement(annotation, "{urn:lapcam:cosim}system")
        content.text = json.dumps(extra, indent=1, sort_keys=True)
    _units(root, fmus, units)
    if stop is not None:
        ET.SubElement(root, _q(SSD, "DefaultExperiment"),
                      {"startTime": "0.0", "stopTime": repr(float(stop))})
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _component(elements, inst, source, variables, values, units) -> None:
    component = ET.SubElement(elements, _q(SSD, "Component"),
                              {"name": inst, "type": _FMU_TYPE, "source": source})
    connectors = ET.SubElement(component, _q(SSD, "Connectors"))
    for var, info in variables.items():
        kind = _KINDS.get(info["causality"])
        if kind is None or info["type"] != "Float64":
            continue
        connector = ET.SubElement(connectors, _q(SSD, "Connector"), {"name": var, "kind": kind})
        ET.SubElement(connector, _q(SSC, "Real"), {"unit": info["unit"]} if info["unit"] else {})
        if info["unit"]:
            units.add(info["unit"])
    if values:
        binding = ET.SubElement(ET.SubElement(component, _q(SSD, "ParameterBindings")),
                                _q(SSD, "ParameterBinding"))
        pset = ET.SubElement(ET.SubElement(binding, _q(SSD, "ParameterValues")),
                             _q(SSV, "ParameterSet"), {"version": "1.0", "name": PARAMETER_SET})
        parameters = ET.SubElement(pset, _q(SSV, "Parameters"))
        for var, value in values.items():
            parameter = ET.SubElement(parameters, _q(SSV, "Parameter"), {"name": var})
            ET.SubElement(parameter, _q(SSV, "Real"), {"value": repr(value)})


def ssd_connection(pair, signals: Signals, variables):
    """(Connection attributes, (factor, offset) or None) of a connection SSP 1.0 can express:
    one FMU output, scaled and offset, into an FMU input; else None."""
    source, target = pair
    end = signals.resolve(target)
    if end is None or variables[end[0]][end[1]]["causality"] != "input":
        return None
    terms = parse_linear(source)
    named = [(c, s) for c, s in terms if s is not None]
    offset = sum(c for c, s in terms if s is None)
    if len(named) != 1:
        return None
    factor, signal = named[0]
    start = signals.resolve(signal)
    if start is None or variables[start[0]][start[1]]["causality"] != "output":
        return None
    attributes = {"startElement": start[0], "startConnector": start[1],
                  "endElement": end[0], "endConnector": end[1]}
    linear = None if (factor == 1.0 and offset == 0.0) else (factor, offset)
    if linear is not None and not all(math.isfinite(v) for v in linear):
        return None
    return attributes, linear


def _units(root: ET.Element, fmus: dict[str, Path], used: set[str]) -> None:
    """ssd:Units with the SI base-unit exponents of the units the connectors use, copied from
    the FMUs' UnitDefinitions (same attribute names in FMI 3.0 and SSP 1.0)."""
    if not used:
        return
    definitions: dict[str, dict] = {}
    for fmu in fmus.values():
        with zipfile.ZipFile(fmu) as archive:
            md = ET.fromstring(archive.read("modelDescription.xml"))
        for unit in md.iterfind("UnitDefinitions/Unit"):
            base = unit.find("BaseUnit")
            definitions.setdefault(unit.get("name"), dict(base.attrib) if base is not None else {})
    element = ET.Element(_q(SSD, "Units"))
    for name in sorted(used):
        unit = ET.SubElement(element, _q(SSC, "Unit"), {"name": name})
        ET.SubElement(unit, _q(SSC, "BaseUnit"), definitions.get(name, {}))
    root.append(element)

