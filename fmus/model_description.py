"""Repairs of the modelDescription.xml that CasADi 3.8.2's (experimental) FMU exporter writes.

Each function fixes one known defect of the generated file and is tested on its own:

a) :func:`remove_helper_variables`: CasADi lists internal helpers named ``__assign__der(x)__``;
   they are not structured names (FMI 3.0, 2.4.7.5) and nothing references them.
b) :func:`fix_state_initials`: states with a start are written ``initial="calculated"`` with no
   start, so the importer cannot set them and ModelStructure/InitialUnknown is wrong; they become
   ``initial="exact"`` with their start, and the InitialUnknowns are rebuilt (outputs and state
   derivatives, FMI 3.0 section 2.4.8).
c) :func:`add_unit_definitions`: no ``<UnitDefinitions>`` are written although variables carry
   units; every unit used gets a ``<Unit>`` with its SI ``<BaseUnit>`` exponents and factor.
d) :func:`apply_metadata`: start values are rounded to 6 significant digits; every start, min,
   max and nominal is written again with ``repr`` precision (17 significant digits), together
   with the unit and description of every variable, from the :class:`ComponentModel`.
e) the state nominals (written here as ``nominal`` attributes) are returned by the patched
   ``fmi3GetNominalsOfContinuousStates`` (:mod:`lapcam.fmus.wrapper`).

:func:`number_time_variable`: the independent variable ``time`` is listed with value reference
4294967295, which no table of the generated C code holds, so an importer that reads it (FMI 3.0
allows ``fmi3GetFloat64`` on it) got an error; it gets value reference 0, the slot the
generated code keeps for it, which the patched wrapper serves.
"""

from __future__ import annotations

import hashlib
import math
import xml.etree.ElementTree as ET

from lapcam.fmus.units import BASE, derivative_unit, parse_unit
from lapcam.models.base import ComponentModel, Variable
from lapcam.models.errors import FmuExportError

#: Schema order of the children of fmiModelDescription (FMI 3.0 fmi3ModelDescription.xsd).
_CHILD_ORDER = ("ModelExchange", "CoSimulation", "ScheduledExecution", "UnitDefinitions",
                "TypeDefinitions", "LogCategories", "DefaultExperiment", "ModelVariables",
                "ModelStructure", "Annotations")
LOG_CATEGORIES = {
    "logStatusError": "errors (the call returns fmi3Error): an input or parameter set outside its "
                      "declared range, a non-finite value or result, an unknown value reference",
    "logStatusWarning": "warnings (the call returns fmi3Warning): a state or output outside its "
                        "declared range, once each time it leaves the range",
}
#: The value reference of the independent variable (the generated code's slot 0).
TIME_VALUE_REFERENCE = 0


def fmt(value: float) -> str:
    """Full-precision text of a float (shortest repr that round-trips)."""
    return repr(float(value))


def _variables(root: ET.Element) -> ET.Element:
    mv = root.find("ModelVariables")
    if mv is None:
        raise FmuExportError("generated modelDescription.xml has no ModelVariables")
    return mv


def _insert_in_order(root: ET.Element, element: ET.Element) -> None:
    old = root.find(element.tag)
    if old is not None:
        root.remove(old)
    rank = _CHILD_ORDER.index(element.tag)
    position = len(root)
    for i, child in enumerate(root):
        if child.tag in _CHILD_ORDER and _CHILD_ORDER.index(child.tag) > rank:
            position = i
            break
    root.insert(position, element)


def remove_helper_variables(root: ET.Element) -> list[str]:
    """Defect (a): drop CasADi's internal ``__*__`` variables; returns their names."""
    mv = _variables(root)
    helpers = [v for v in mv if v.get("name", "").startswith("__")]
    referenced = {vr for e in root.iter() if e.tag in ("Output", "ContinuousStateDerivative",
                                                      "InitialUnknown", "EventIndicator")
                  for vr in [e.get("valueReference")] + (e.get("dependencies") or "").split()}
    for v in helpers:
        if v.get("valueReference") in referenced:
            raise FmuExportError(f"helper variable {v.get('name')} is referenced in ModelStructure")
        mv.remove(v)
    return [v.get("name") for v in helpers]


def apply_metadata(root: ET.Element, model: ComponentModel) -> None:
    """Defect (d) and the metadata: unit, description, min, max, nominal, start at full precision.

    Also sets, on ``der(x)`` variables, the unit of x per second and a description, and on the
    independent variable ``time`` the unit s.
    """
    mv = _variables(root)
    by_name = {v.get("name"): v for v in mv}
    root.set("description", model.description or model.name)
    root.set("generationTool", "CasADi 3.8.2 DaeBuilder.export_fmu, repaired by lapcam.fmus.export")
    groups = (("state", model.states), ("input", model.inputs), ("parameter", model.parameters),
              ("output", model.outputs))
    known = {"time"}
    for kind, variables in groups:
        for var in variables:
            element = by_name.get(var.name)
            if element is None:
                raise FmuExportError(f"{model.name}: variable {var.name} missing from the "
                                     f"generated modelDescription.xml")
            known.add(var.name)
            _set_attributes(element, var, kind)
            if kind == "state":
                der = by_name.get(f"der({var.name})")
                if der is None:
                    raise FmuExportError(f"{model.name}: der({var.name}) missing")
                known.add(der.get("name"))
                der.set("unit", derivative_unit(var.unit))
                der.set("description", f"time derivative of {var.name}")
    if "time" in by_name:
        by_name["time"].set("unit", "s")
        by_name["time"].set("description", "simulation time")
    unexpected = sorted(set(by_name) - known)
    if unexpected:
        raise FmuExportError(f"{model.name}: generated modelDescription.xml has unexpected "
                             f"variables {unexpected}")


def _set_attributes(element: ET.Element, var: Variable, kind: str) -> None:
    element.set("unit", var.unit)
    element.set("description", var.description)
    for attribute in ("min", "max", "nominal", "start"):
        element.attrib.pop(attribute, None)
    if math.isfinite(var.min):
        element.set("min", fmt(var.min))
    if math.isfinite(var.max):
        element.set("max", fmt(var.max))
    if var.nominal is not None:
        element.set("nominal", fmt(var.nominal))
    if kind in ("state", "parameter"):
        element.set("start", fmt(var.start))
    elif kind == "input":
        element.set("start", fmt(input_start(var)))


def input_start(var: Variable) -> float:
    """Start of an input: its declared start, else 0 moved into [min, max]."""
    if var.start is not None:
        return float(var.start)
    return float(min(max(0.0, var.min), var.max))


def number_time_variable(root: ET.Element) -> None:
    """``time`` gets value reference :data:`TIME_VALUE_REFERENCE` (module docstring); an error
    when another variable has it."""
    mv = _variables(root)
    times = [v for v in mv if v.get("causality") == "independent"]
    if len(times) != 1:
        raise FmuExportError(f"generated modelDescription.xml has {len(times)} independent "
                             f"variables, expected one (time)")
    taken = [v.get("name") for v in mv if v.get("causality") != "independent"
             and v.get("valueReference") == str(TIME_VALUE_REFERENCE)]
    if taken:
        raise FmuExportError(f"value reference {TIME_VALUE_REFERENCE} for time is taken by "
                             f"{taken[0]}")
    times[0].set("valueReference", str(TIME_VALUE_REFERENCE))


def fix_state_initials(root: ET.Element, model: ComponentModel) -> None:
    """Defect (b): states are ``initial="exact"`` with a start; InitialUnknowns rebuilt.

    The initial unknowns of a model-exchange FMU whose states are all exact are its outputs and
    its state derivatives (FMI 3.0 section 2.4.8.3); their dependencies are those of the
    corresponding Output / ContinuousStateDerivative element.
    """
    mv = _variables(root)
    by_name = {v.get("name"): v for v in mv}
    for var in model.states:
        element = by_name[var.name]
        element.set("initial", "exact")
        element.set("start", fmt(var.start))
    structure = root.find("ModelStructure")
    if structure is None:
        raise FmuExportError("generated modelDescription.xml has no ModelStructure")
    deps = {e.get("valueReference"): e.get("dependencies")
            for e in structure if e.tag in ("Output", "ContinuousStateDerivative")}
    for e in [e for e in structure if e.tag == "InitialUnknown"]:
        structure.remove(e)
    wanted = [by_name[v.name].get("valueReference") for v in model.outputs] + \
             [by_name[f"der({v.name})"].get("valueReference") for v in model.states]
    for vr in wanted:
        if vr not in deps:
            raise FmuExportError(f"{model.name}: value reference {vr} has no Output or "
                                 f"ContinuousStateDerivative element")
        attributes = {"valueReference": vr}
        if deps[vr] is not None:
            attributes["dependencies"] = deps[vr]
        ET.SubElement(structure, "InitialUnknown", attributes)


def add_unit_definitions(root: ET.Element) -> list[str]:
    """Defect (c): a ``<Unit>`` with SI ``<BaseUnit>`` exponents for every unit in use."""
    units = sorted({v.get("unit") for v in _variables(root) if v.get("unit")})
    definitions = ET.Element("UnitDefinitions")
    for unit in units:
        parsed = parse_unit(unit)
        element = ET.SubElement(definitions, "Unit", {"name": unit})
        attributes = {b: str(parsed.exponents[b]) for b in BASE if b in parsed.exponents}
        if parsed.factor != 1.0:
            attributes["factor"] = fmt(parsed.factor)
        ET.SubElement(element, "BaseUnit", attributes)
    _insert_in_order(root, definitions)
    return units


def add_log_categories(root: ET.Element) -> None:
    categories = ET.Element("LogCategories")
    for name, description in LOG_CATEGORIES.items():
        ET.SubElement(categories, "Category", {"name": name, "description": description})
    _insert_in_order(root, categories)


def add_default_experiment(root: ET.Element, model: ComponentModel) -> None:
    """``<DefaultExperiment>`` from ``model.metadata["default_experiment"]`` (some of startTime,
    stopTime, tolerance, stepSize), what ``fmpy simulate X.fmu`` runs without options."""
    experiment = model.metadata.get("default_experiment")
    if not experiment:
        return
    allowed = {"startTime", "stopTime", "stepSize", "tolerance"}
    unknown = sorted(set(experiment) - allowed)
    if unknown:
        raise FmuExportError(f"{model.name}: default_experiment keys {unknown}; expected some of "
                             f"{sorted(allowed)}")
    _insert_in_order(root, ET.Element("DefaultExperiment",
                                      {k: fmt(v) for k, v in experiment.items()}))


#: The Annotation type that names the tissue model an FMU carries (absent: the Winkler bed).
TISSUE_ANNOTATION = "org.lapcam.tissue"


def add_tissue_annotation(root: ET.Element, model: ComponentModel) -> None:
    """``<Annotations><Annotation type="org.lapcam.tissue"><Tissue model="layer"/>`` on an FMU
    whose tissue is not the bed (``model.metadata["tissue_model"]``), so that an importer that
    computes start states itself (the closed-loop scenarios' rest state) builds the same
    tissue. The bed's FMUs carry none (their bytes stay those of the bed alone)."""
    name = model.metadata.get("tissue_model", "bed")
    if name == "bed":
        return
    annotations = root.find("Annotations")
    if annotations is None:
        annotations = ET.Element("Annotations")
        _insert_in_order(root, annotations)
    annotation = ET.SubElement(annotations, "Annotation", {"type": TISSUE_ANNOTATION})
    ET.SubElement(annotation, "Tissue", {"model": name})


def tissue_model_of_description(xml_text: str) -> str:
    """The tissue model a modelDescription.xml's annotation names; "bed" without one."""
    root = ET.fromstring(xml_text)
    for annotation in root.iter("Annotation"):
        if annotation.get("type") == TISSUE_ANNOTATION:
            tissue = annotation.find("Tissue")
            if tissue is not None and tissue.get("model"):
                return tissue.get("model")
    return "bed"


def fmu_tissue_model(fmu_path) -> str:
    """The tissue model of an FMU file (:func:`tissue_model_of_description`)."""
    import zipfile
    with zipfile.ZipFile(fmu_path) as archive:
        return tissue_model_of_description(archive.read("modelDescription.xml").decode("utf-8"))


def repair(xml_text: str, model: ComponentModel) -> ET.Element:
    """All repairs (a)-(d) and the time's value reference on the text of a generated
    modelDescription.xml; returns the root."""
    root = ET.fromstring(xml_text)
    remove_helper_variables(root)
    number_time_variable(root)
    apply_metadata(root, model)
    fix_state_initials(root, model)
    add_unit_definitions(root)
    add_log_categories(root)
    add_default_experiment(root, model)
    add_tissue_annotation(root, model)
    return root


def set_content_token(root: ET.Element) -> str:
    """Replace CasADi's random instantiationToken by one derived from the content: the SHA-256
    of the description without token and without generationDateAndTime (optional in FMI 3.0,
    dropped: a date would make equal models give different files), written as a braced UUID.
    Call it after the last change to ``root``; returns the token."""
    root.attrib.pop("generationDateAndTime", None)
    root.set("instantiationToken", "")
    digest = hashlib.sha256(to_text(root).encode("utf-8")).hexdigest()
    token = "{%s-%s-%s-%s-%s}" % (digest[:8], digest[8:12], digest[12:16], digest[16:20],
                                  digest[20:32])
    root.set("instantiationToken", token)
    return token


def to_text(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def variable_table(root: ET.Element) -> dict[int, dict]:
    """{value reference: {name, causality, min, max, nominal, unit}} of the repaired file."""
    table = {}
    for v in _variables(root):
        table[int(v.get("valueReference"))] = {
            "name": v.get("name"), "causality": v.get("causality", "local"),
            "min": float(v.get("min", "-inf")), "max": float(v.get("max", "inf")),
            "nominal": float(v.get("nominal", "1.0")), "unit": v.get("unit", "")}
    return table
