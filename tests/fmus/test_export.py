"""FMU export: validation, Eq. (1) through `fmpy simulate`, FMU == native CasADi,
each repair of CasADi 3.8.2's exporter on its own, and error handling in the importer.

The component FMUs are the pipeline's (fixture ``pipeline_fmus``: fmus/*.fmu, built by
`make test-inputs` from the fitted chain), compared with the native models built the same way
(``pipeline_models``, ``pipeline_chain``). Only the tests of the export itself export here:
CasADi's raw output and the repairs on the CreepSpecimen, the adjoint option on the Capsule,
the stage and its errors, and small hand-made models.
"""

import contextlib
import ctypes
import math
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import casadi as ca
import fmpy
import numpy as np
import pandas as pd
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu
from lapcam.fmus import export as ex
from lapcam.fmus import model_description as md
from lapcam.fmus.units import parse_unit
from lapcam.models.base import ComponentModel, Variable, simulate
from lapcam.models.errors import FmuExportError
from lapcam.models.parameters import VoigtChain, table1
from lapcam.models.specimen import build_creep_specimen

TABLE1 = table1()
NOMINAL_LOAD_N = 2.0
FMU_NAMES = [name for name, _builder in ex.COMPONENTS]

#: Constant inputs, duration [s] and number of output points of the FMU == native comparison,
#: one operating point per component (inputs not named stay at their start values). The output
#: interval is short enough for fmpy's CVode (500 steps per output interval) at rtol 1e-10.
EXCITATION = {
    "CreepSpecimen": ({"specimen.F": 2.0}, 20.0, 31),
    "Tissue": ({"tissue.delta": 1.0e-3, "tissue.v": 0.02, "tissue.omega": 0.5}, 0.3, 31),
    "PlantTissue": ({"tissue.delta": 1.0e-3, "tissue.v": 0.02, "tissue.omega": 0.5}, 0.3, 31),
    "Capsule": ({"capsule.F_mx": 0.01, "capsule.F_my": 0.5, "capsule.T_m": 1e-4}, 0.5, 31),
    "Magnet": ({"magnet.dx": 0.005, "magnet.h": 0.05, "magnet.dpsi": 0.1}, 1.0, 11),
    "Plant": ({"plant.x_s": 0.005, "plant.D": 0.012, "plant.psi_s": 0.05}, 0.1, 201),
}
# The layer PlantTissue (an input tissue.H): 0.1 mm pressed at once into the unloaded layer
# (1 mm is 2.7 times the layer's 0.37 mm depth at 2 N), FMPy's CVODE at rtol 1e-8: at 1e-10 it
# stops on mxstep within the first millisecond (measured: 0.1 and 0.3 mm alike).
LAYER_EXCITATION = ({"tissue.delta": 1.0e-4, "tissue.v": 0.02, "tissue.omega": 0.5,
                     "tissue.H": 0.026}, 0.3, 31)


@pytest.fixture(scope="session")
def raw_specimen(tmp_path_factory):
    """CasADi's export of the CreepSpecimen as generated, before any repair."""
    model = build_creep_specimen(TABLE1[NOMINAL_LOAD_N])
    build = tmp_path_factory.mktemp("raw")
    with contextlib.chdir(build):
        ex.build_dae(model).export_fmu({"no_warning": True, "with_serialization": False})
    return model, build


def fmu_for(pipeline_fmus, name):
    if name not in pipeline_fmus:
        pytest.skip(f"{name}: builder not available")
    return pipeline_fmus[name]


def step_input(names_values: dict, stop_s: float) -> np.ndarray:
    dtype = [("time", float)] + [(n, float) for n in names_values]
    return np.array([(0.0, *names_values.values()), (stop_s, *names_values.values())], dtype=dtype)


# ---- validation and fmpy info ----------------------------------------------------------------

@pytest.mark.parametrize("name", FMU_NAMES)
def test_fmpy_validate_finds_no_problem(pipeline_fmus, name):
    """The command a user runs (it calls fmpy.validation.validate_fmu: one run of the check,
    which takes about a minute on the large models)."""
    fmu = fmu_for(pipeline_fmus, name)
    cli = subprocess.run([sys.executable, "-m", "fmpy", "validate", str(fmu)],
                         capture_output=True, text=True)
    assert cli.returncode == 0 and "No problems found" in cli.stdout, cli.stdout + cli.stderr


@pytest.mark.parametrize("name", FMU_NAMES)
def test_fmpy_info_shows_names_units_descriptions(pipeline_fmus, pipeline_models, name):
    fmu = fmu_for(pipeline_fmus, name)
    info = subprocess.run([sys.executable, "-m", "fmpy", "info", str(fmu)],
                          capture_output=True, text=True, check=True).stdout
    assert "FMI Version        3.0" in info and "Model Exchange" in info
    model = pipeline_models[name]
    for var in model.inputs + model.outputs:  # `fmpy info` lists inputs and outputs
        # fmpy info prints names in 18 columns: a longer one as "..." + its last 15 characters
        shown = var.name if len(var.name) <= 18 else "..." + var.name[-15:]
        line = next((l for l in info.splitlines() if l.split()[:1] == [shown]), None)
        assert line is not None, f"{var.name} missing from fmpy info"
        assert f" {var.unit} " in line
        assert var.description[:20] in line


@pytest.mark.parametrize("name", FMU_NAMES)
def test_every_variable_has_unit_description_and_full_precision(pipeline_fmus, pipeline_models,
                                                                 name):
    fmu = fmu_for(pipeline_fmus, name)
    description = fmpy.read_model_description(str(fmu))
    by_name = {v.name: v for v in description.modelVariables}
    units = {u.name for u in description.unitDefinitions}
    for var in by_name.values():
        assert var.unit in units, var.name
        assert var.description, var.name
    model = pipeline_models[name]
    for var in model.variables:
        fmi = by_name[var.name]
        for attribute in ("min", "max"):
            value = getattr(var, attribute)
            if math.isfinite(value):
                assert float(getattr(fmi, attribute)) == value
    for var in model.states + model.parameters:  # start values exactly, not to 6 digits
        assert float(by_name[var.name].start) == var.start


# ---- Eq. (1) through `fmpy simulate` with default settings --------------------------------

@pytest.mark.parametrize("load_N", sorted(TABLE1))
def test_fmpy_simulate_defaults_reproduce_eq1(pipeline_fmus, tmp_path, load_N):
    """`fmpy simulate CreepSpecimen.fmu --input-file step.csv --start-values ...`, no other option."""
    fmu = fmu_for(pipeline_fmus, "CreepSpecimen")
    chain = TABLE1[load_N]
    inputs = tmp_path / "step.csv"
    pd.DataFrame({"time": [0.0, 20.0], "specimen.F": [load_N, load_N]}).to_csv(inputs, index=False)
    starts = []
    for i, (E, eta) in enumerate(zip(chain.stiffness_N_per_m, chain.viscosity_Ns_per_m), start=1):
        starts += [f"specimen.E{i}", repr(E), f"specimen.eta{i}", repr(eta)]
    out = tmp_path / "out.csv"
    subprocess.run([sys.executable, "-m", "fmpy", "simulate", str(fmu), "--input-file", str(inputs),
                    "--output-file", str(out), "--start-values", *starts],
                   capture_output=True, text=True, check=True)
    result = pd.read_csv(out)
    assert result["time"].iloc[-1] == pytest.approx(20.0)  # the FMU's DefaultExperiment
    error = np.max(np.abs(result["specimen.d"] - chain.creep_m(load_N, result["time"])))
    # within 0.5 % of the final displacement with fmpy's default tolerances
    assert error / chain.creep_m(load_N, 20.0) < 5e-3


# ---- every FMU == the native CasADi integration of the same builder ----------------------

@pytest.mark.parametrize("name", FMU_NAMES)
def test_fmu_matches_native_integration(pipeline_fmus, pipeline_models, pipeline_tissue_model,
                                       name):
    fmu = fmu_for(pipeline_fmus, name)
    model = pipeline_models[name]
    layer = name == "PlantTissue" and pipeline_tissue_model == "layer"
    values, stop, n_points = LAYER_EXCITATION if layer else EXCITATION[name]
    u = np.array([values.get(v.name, md.input_start(v)) for v in model.inputs])
    output_interval = stop / (n_points - 1)
    result = fmpy.simulate_fmu(   # the model-exchange interface (tests/fmus/test_cosimulation.py)
        str(fmu), fmi_type="ModelExchange", stop_time=stop, output_interval=output_interval,
        relative_tolerance=1e-8 if layer else 1e-10,
        input=step_input({v.name: u[i] for i, v in enumerate(model.inputs)}, stop),
        output=[v.name for v in model.outputs])
    t = np.linspace(0.0, stop, n_points)
    assert np.allclose(result["time"], t, rtol=0, atol=1e-9 * stop)
    if model.x.numel():
        reference = simulate(model, t, lambda _t: u, rtol=1e-10, atol=1e-12)
    else:  # a static model (Magnet): the outputs are a function of the inputs
        y = np.array(model.function()([], u, model.p0())[1]).ravel()
        reference = {v.name: np.full(n_points, y[j]) for j, v in enumerate(model.outputs)}
    for var in model.outputs:
        scale = np.max(np.abs(reference[var.name]))
        difference = np.max(np.abs(result[var.name] - reference[var.name]))
        # the same result within 1e-6 relative at tight tolerance (both integrators at
        # rtol 1e-10), relative to the output's largest magnitude over the run; plus 1e-12 SI
        # units (1 pm, 1 pN, 1 prad) for outputs that are physically 0 and carry round-off only.
        # The layer's FMU at rtol 1e-8: 3e-5 (the global error of the penalty contact's stiff
        # start reaches about 1000 x the local rtol; measured 8.6e-6 on tissue.F_p)
        assert difference <= (3e-5 if layer else 1e-6) * scale + 1e-12, \
            f"{var.name}: |FMU - native| = {difference:.3g} against max |native| = {scale:.3g}"


# ---- defect (a): helper variables with non-structured names ------------------------------

def test_a_helper_variables_removed(raw_specimen, pipeline_fmus):
    model, build = raw_specimen
    raw = ET.parse(build / "modelDescription.xml").getroot()
    assert any(v.get("name").startswith("__assign__") for v in raw.find("ModelVariables"))
    removed = md.remove_helper_variables(raw)
    assert removed and all(n.startswith("__") for n in removed)
    assert not any(v.get("name").startswith("__") for v in raw.find("ModelVariables"))
    fixed = fmpy.read_model_description(str(fu := fmu_for(pipeline_fmus, "CreepSpecimen")))
    assert fixed.variableNamingConvention == "structured"
    assert not [v.name for v in fixed.modelVariables if v.name.startswith("__")]
    assert validate_fmu(str(fu)) == []


# ---- defect (b): states initial="calculated" without start -------------------------------

def test_b_states_exact_with_start_and_initial_unknowns(raw_specimen, pipeline_fmus):
    model, build = raw_specimen
    raw = ET.parse(build / "modelDescription.xml").getroot()
    state = next(v for v in raw.find("ModelVariables") if v.get("name") == "specimen.u1")
    assert state.get("initial") == "calculated" and state.get("start") is None
    md.remove_helper_variables(raw)
    md.apply_metadata(raw, model)
    md.fix_state_initials(raw, model)
    by_name = {v.get("name"): v for v in raw.find("ModelVariables")}
    for var in model.states:
        assert by_name[var.name].get("initial") == "exact"
        assert float(by_name[var.name].get("start")) == var.start
    initial_unknowns = {e.get("valueReference") for e in raw.find("ModelStructure")
                        if e.tag == "InitialUnknown"}
    expected = {by_name[v.name].get("valueReference") for v in model.outputs} | \
        {by_name[f"der({v.name})"].get("valueReference") for v in model.states}
    assert initial_unknowns == expected
    # and the importer can set a state's start: begin the creep from a preloaded element
    fmu = fmu_for(pipeline_fmus, "CreepSpecimen")
    result = fmpy.simulate_fmu(str(fmu), start_values={"specimen.u1": 0.1}, stop_time=1.0)
    assert result["specimen.d"][0] == pytest.approx(1e-4, rel=1e-12)  # 0.1 mm


# ---- defect (c): no UnitDefinitions ---------------------------------------------------------

@pytest.mark.parametrize("unit, factor, exponents", [
    ("N", 1.0, {"kg": 1, "m": 1, "s": -2}),
    ("m", 1.0, {"m": 1}),
    ("mm", 1e-3, {"m": 1}),
    ("s", 1.0, {"s": 1}),
    ("N/m", 1.0, {"kg": 1, "s": -2}),
    ("N.s/m", 1.0, {"kg": 1, "s": -1}),
    ("rad", 1.0, {"rad": 1}),
    ("rad/s", 1.0, {"rad": 1, "s": -1}),
    ("m/s", 1.0, {"m": 1, "s": -1}),
    ("N.m", 1.0, {"kg": 1, "m": 2, "s": -2}),
    ("A.m2", 1.0, {"A": 1, "m": 2}),
    ("Pa", 1.0, {"kg": 1, "m": -1, "s": -2}),
    ("kg", 1.0, {"kg": 1}),
    ("1", 1.0, {}),
    ("mm/s2", 1e-3, {"m": 1, "s": -2}),
    ("Pa.s", 1.0, {"kg": 1, "m": -1, "s": -1}),
])
def test_c_unit_exponents(unit, factor, exponents):
    parsed = parse_unit(unit)
    assert parsed.exponents == exponents
    assert parsed.factor == pytest.approx(factor, rel=1e-15)


def test_c_unknown_unit_is_an_export_error():
    with pytest.raises(FmuExportError, match="furlong"):
        parse_unit("furlong/s")


def test_c_unit_definitions_written(raw_specimen, pipeline_fmus):
    _model, build = raw_specimen
    raw = ET.parse(build / "modelDescription.xml").getroot()
    assert raw.find("UnitDefinitions") is None
    used = md.add_unit_definitions(raw)
    assert set(used) >= {"N", "m", "mm", "N/m", "N.s/m"}
    description = fmpy.read_model_description(str(fmu_for(pipeline_fmus, "CreepSpecimen")))
    units = {u.name: u.baseUnit for u in description.unitDefinitions}
    assert units["N.s/m"].kg == 1 and units["N.s/m"].s == -1 and units["N.s/m"].m == 0
    assert units["mm"].m == 1 and float(units["mm"].factor) == 1e-3
    fmpy.simulate_fmu(str(fmu_for(pipeline_fmus, "CreepSpecimen")), stop_time=0.1)  # no unit error


# ---- defect (d): start values rounded to 6 significant digits ---------------------------

def test_d_start_values_full_precision(tmp_path):
    chain = VoigtChain((13026.6123456789, 3852.2, 3866.4, 9845.9),
                       (347.91234567891, 329.6, 330.8, 99894.1234567))
    model = build_creep_specimen(chain)
    build = tmp_path / "raw"
    build.mkdir()
    with contextlib.chdir(build):
        ex.build_dae(model).export_fmu({"no_warning": True, "with_serialization": False})
    raw = {v.get("name"): v for v in ET.parse(build / "modelDescription.xml").getroot()
           .find("ModelVariables")}
    assert float(raw["specimen.E1"].get("start")) != 13026.6123456789  # the defect
    fmu = ex.export_fmu(model, tmp_path / "out")
    fixed = {v.name: v for v in fmpy.read_model_description(str(fmu)).modelVariables}
    assert float(fixed["specimen.E1"].start) == 13026.6123456789
    assert float(fixed["specimen.eta1"].start) == 347.91234567891
    assert float(fixed["specimen.eta4"].start) == 99894.1234567


# ---- defect (e): nominals of continuous states ------------------------------------------

def specimen_in_metres(chain: VoigtChain, nominal_m: float | None) -> ComponentModel:
    """The chain with unscaled states in m (what the issue's 8 % error came from)."""
    n = chain.n_elements
    x, F, E, eta = ca.SX.sym("x", n), ca.SX.sym("F"), ca.SX.sym("E", n), ca.SX.sym("eta", n)
    return ComponentModel(
        name="SpecimenMetres", x=x, u=F, p=ca.vertcat(E, eta), ode=(F - E * x) / eta,
        y=ca.sum1(x),
        states=tuple(Variable(f"chain.u{i}", "m", f"element {i} deflection", start=0.0,
                              nominal=nominal_m) for i in range(1, n + 1)),
        inputs=(Variable("chain.F", "N", "force", min=0.0, max=10.0, start=0.0),),
        parameters=tuple(Variable(f"chain.E{i}", "N/m", "stiffness", min=1.0,
                                  start=chain.stiffness_N_per_m[i - 1]) for i in range(1, n + 1))
        + tuple(Variable(f"chain.eta{i}", "N.s/m", "viscosity", min=1e-3,
                         start=chain.viscosity_Ns_per_m[i - 1]) for i in range(1, n + 1)),
        outputs=(Variable("chain.d", "m", "deflection"),),
        metadata={"default_experiment": {"startTime": 0.0, "stopTime": 20.0}})


def creep_error_with_defaults(fmu: Path, chain: VoigtChain, load_N: float) -> float:
    # fmpy's own CVode on the model-exchange interface: what the nominals are for
    result = fmpy.simulate_fmu(str(fmu), fmi_type="ModelExchange",
                               input=step_input({"chain.F": load_N}, 20.0))
    return float(np.max(np.abs(result["chain.d"] - chain.creep_m(load_N, result["time"])))
                 / chain.creep_m(load_N, 20.0))


def test_e_nominals_returned_and_default_tolerance_accurate(tmp_path):
    chain, load = TABLE1[0.5], 0.5  # smallest deflections of Table I: 1.1e-4 m
    with_nominal = ex.export_fmu(specimen_in_metres(chain, 1e-4), tmp_path / "nominal")
    without = ex.export_fmu(specimen_in_metres(chain, None), tmp_path / "none")
    # the patched fmi3GetNominalsOfContinuousStates returns the declared nominals
    unzipped = fmpy.extract(str(with_nominal), unzipdir=str(tmp_path / "unzipped"))
    description = fmpy.read_model_description(unzipped)
    instance = fmpy.instantiate_fmu(unzipped, description, "ModelExchange")
    from ctypes import c_double
    buffer = (c_double * 4)()
    instance.getNominalsOfContinuousStates(buffer, 4)
    assert list(buffer) == [1e-4] * 4
    instance.freeInstance()
    # with nominals the importer's default absolute tolerance (1e-5 * 1e-4 m) fits: Eq. 1 to
    # 0.5 %; with the nominals at 1, fmpy's defaults miss Eq. 1 by more than 1 % (the defect)
    assert creep_error_with_defaults(with_nominal, chain, load) < 5e-3
    assert creep_error_with_defaults(without, chain, load) > 1e-2


# ---- defect (f): Euler with no event indicators -----------------------------------------

def test_f_euler_runs_without_event_indicators(pipeline_fmus, pipeline_chain):
    fmu = fmu_for(pipeline_fmus, "CreepSpecimen")
    assert fmpy.read_model_description(str(fmu)).numberOfEventIndicators == 0
    chain = pipeline_chain  # the FMU's start values
    h = 1e-3  # fmpy's Euler takes one step per output interval
    result = fmpy.simulate_fmu(str(fmu), fmi_type="ModelExchange", solver="Euler", step_size=h,
                               output_interval=h,
                               input=step_input({"specimen.F": NOMINAL_LOAD_N}, 20.0))
    error = np.max(np.abs(result["specimen.d"] - chain.creep_m(NOMINAL_LOAD_N, result["time"])))
    # explicit Euler's global error is about h / (2 tau) of an element's deflection: about 2 %
    # of the fastest element (tau 0.023 s fitted at 2 N, 0.027 s in Table I), which carries
    # under a quarter of d: 1 % bounds it
    assert error / chain.creep_m(NOMINAL_LOAD_N, 20.0) < 1e-2


# ---- errors reach the importer as a status and a log message, never a crash ---------------

_ERROR_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    import fmpy
    fmu, case = sys.argv[1], sys.argv[2]
    messages = []
    def logger(environment, status, category, message):
        messages.append([int(status), category.decode(), message.decode()])
    kwargs = {"logger": logger, "stop_time": 1.0}
    if case == "negative_stiffness":
        kwargs["start_values"] = {"specimen.E2": -3852.2}
    elif case == "force_out_of_range":
        kwargs["input"] = np.array([(0.0, 2.0), (0.5, 2.0), (0.5, 50.0), (1.0, 50.0)],
                                   dtype=[("time", float), ("specimen.F", float)])
    elif case == "nan_parameter":
        kwargs["start_values"] = {"specimen.eta1": float("nan")}
    try:
        fmpy.simulate_fmu(fmu, **kwargs)
        outcome = {"raised": None}
    except Exception as exc:
        outcome = {"raised": type(exc).__name__, "status": getattr(exc, "status", None),
                   "text": str(exc)}
    outcome["messages"] = messages
    print(json.dumps(outcome))
""")


@pytest.mark.parametrize("case, variable", [("negative_stiffness", "specimen.E2"),
                                            ("force_out_of_range", "specimen.F"),
                                            ("nan_parameter", "specimen.eta1")])
def test_bad_values_give_error_status_and_log_message(pipeline_fmus, case, variable):
    import json
    fmu = fmu_for(pipeline_fmus, "CreepSpecimen")
    run = subprocess.run([sys.executable, "-c", _ERROR_SCRIPT, str(fmu), case],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr  # the importing process survived
    outcome = json.loads(run.stdout.strip().splitlines()[-1])
    assert outcome["raised"] == FMICallException.__name__
    assert outcome["status"] == 3  # fmi3Error
    assert any(status == 3 and category == "logStatusError" and variable in message
               for status, category, message in outcome["messages"]), outcome["messages"]


def test_bad_value_in_process_raises_and_logs(pipeline_fmus):
    fmu = fmu_for(pipeline_fmus, "CreepSpecimen")
    messages = []
    with pytest.raises(FMICallException) as info:
        fmpy.simulate_fmu(str(fmu), start_values={"specimen.E1": -1.0}, stop_time=1.0,
                          logger=lambda env, status, category, message: messages.append(message))
    assert info.value.status == 3
    assert any(b"specimen.E1" in m and b"outside its declared range" in m for m in messages)
    # the same FMU still simulates afterwards in this process
    assert fmpy.simulate_fmu(str(fmu), stop_time=0.1)["specimen.d"][-1] == 0.0


# ---- the archive and the stage ---------------------------------------------------------------

def test_archive_layout(pipeline_fmus):
    fmu = fmu_for(pipeline_fmus, "CreepSpecimen")
    platform_tuple, suffix = ex.fmi_platform()
    with zipfile.ZipFile(fmu) as archive:
        names = set(archive.namelist())
    assert {"modelDescription.xml", "sources/CreepSpecimen.c", "sources/CreepSpecimen_wrap.c",
            "sources/CreepSpecimen.h", "sources/buildDescription.xml",
            f"binaries/{platform_tuple}/CreepSpecimen{suffix}"} <= names


def test_archive_is_a_function_of_its_content(tmp_path, monkeypatch):
    """Two exports of one model give the same bytes: entries sorted, dated 1980-01-01 (or
    SOURCE_DATE_EPOCH), no generationDateAndTime, an instantiationToken that is the hash of
    the description without it (and the one the wrapper checks)."""
    import hashlib
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    model = build_creep_specimen(TABLE1[NOMINAL_LOAD_N])
    one = ex.export_fmu(model, tmp_path / "one").read_bytes()
    two = ex.export_fmu(model, tmp_path / "two").read_bytes()
    assert hashlib.sha256(one).hexdigest() == hashlib.sha256(two).hexdigest()
    with zipfile.ZipFile(tmp_path / "one" / f"{model.name}.fmu") as archive:
        infos = archive.infolist()
        text = archive.read("modelDescription.xml").decode()
        wrapper = archive.read(f"sources/{model.name}_wrap.c").decode()
    assert [i.filename for i in infos] == sorted(i.filename for i in infos)
    assert {i.date_time for i in infos} == {(1980, 1, 1, 0, 0, 0)}
    root = ET.fromstring(text)
    assert "generationDateAndTime" not in root.attrib
    token = root.get("instantiationToken")
    assert f'"{token}"' in wrapper
    root.set("instantiationToken", "")
    digest = hashlib.sha256(md.to_text(root).encode()).hexdigest()
    assert token.strip("{}").replace("-", "") == digest[:32]
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")       # 2023-11-14 22:13:20 UTC
    assert ex.archive_date() == (2023, 11, 14, 22, 13, 20)


def fitted_parameters_csv(tmp_path, rows):
    """A fit's parameters.csv with a 4-element row per (load [N], stiffness scale):
    E_i = 1000 i scale N/m, eta_i = 10 i^3 N.s/m."""
    frame = pd.DataFrame([{"load_N": load, "n_elements": 4}
                          | {f"E{i}_N_per_m": 1000.0 * i * scale for i in range(1, 5)}
                          | {f"eta{i}_Ns_per_m": 10.0 * i ** 3 for i in range(1, 5)}
                          for load, scale in rows])
    csv = tmp_path / "parameters.csv"
    frame.to_csv(csv, index=False)
    return csv


def test_stage_uses_fitted_parameters(tmp_path, monkeypatch, capsys):
    """`lapcam fmus --fit-table parameters.csv`: the chain at nominal_load_N of the file."""
    csv = fitted_parameters_csv(tmp_path, ((1.0, 1.0), (3.0, 2.0)))
    params = tmp_path / "params.yaml"
    params.write_text("export_fmus:\n  nominal_load_N: 2.0\n")
    monkeypatch.setattr(ex, "COMPONENTS", ex.COMPONENTS[:1])  # CreepSpecimen only: fast
    from lapcam.pipeline.cli import main
    assert main(["fmus", "--out", str(tmp_path / "out"), "--fit-table", str(csv),
                 "--params", str(params)]) == 0
    assert "exported in" in capsys.readouterr().out
    fixed = {v.name: v for v in fmpy.read_model_description(
        str(tmp_path / "out" / "CreepSpecimen.fmu")).modelVariables}
    # at 2 N, halfway between the rows: compliance interpolated linearly (docs/models.md 1)
    for i in range(1, 5):
        expected = 1.0 / (0.5 / (1000.0 * i) + 0.5 / (2000.0 * i))
        assert float(fixed[f"specimen.E{i}"].start) == pytest.approx(expected, rel=1e-12)


def test_stage_outside_the_fitted_loads_takes_the_nearest_row(tmp_path, monkeypatch, caplog):
    """A fit at 0.5 and 1 N only, nominal load 2 N: the FMUs carry the 1 N row's chain (the
    pipeline's one rule, models.parameters.EXTRAPOLATION_RULE) and the stage warns once."""
    from lapcam.models.parameters import EXTRAPOLATION_RULE
    csv = fitted_parameters_csv(tmp_path, ((0.5, 1.0), (1.0, 2.0)))
    params = tmp_path / "params.yaml"
    params.write_text("tissue:\n  model: bed\nexport_fmus:\n  nominal_load_N: 2.0\n")
    monkeypatch.setattr(ex, "COMPONENTS", ex.COMPONENTS[:1])  # CreepSpecimen only: fast
    from lapcam.pipeline.cli import main
    with caplog.at_level("WARNING"):
        assert main(["fmus", "--out", str(tmp_path / "out"), "--fit-table", str(csv),
                     "--params", str(params)]) == 0
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and "2 N" in warned[0] and EXTRAPOLATION_RULE in warned[0]
    fixed = {v.name: v for v in fmpy.read_model_description(
        str(tmp_path / "out" / "CreepSpecimen.fmu")).modelVariables}
    for i in range(1, 5):
        assert float(fixed[f"specimen.E{i}"].start) == pytest.approx(2000.0 * i, rel=1e-12)


def test_stage_rejects_unknown_params_key(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("export_fmus:\n  nominal_load: 2.0\n")
    from lapcam.pipeline.cli import main
    assert main(["fmus", "--out", str(tmp_path / "out"), "--params", str(params)]) == 2
    assert not (tmp_path / "out").exists()


def test_export_failure_writes_nothing(tmp_path, monkeypatch):
    model = build_creep_specimen(TABLE1[NOMINAL_LOAD_N])
    monkeypatch.setenv("CC", "no-such-compiler-lapcam")
    with pytest.raises(FmuExportError, match="no-such-compiler"):
        ex.export_fmu(model, tmp_path)
    assert list(tmp_path.iterdir()) == []


# ---- the README's `fmpy simulate` command lines ------------------------------------------------

INPUT_DIR = Path(__file__).resolve().parents[2] / "experiments" / "fmu_inputs"
#: FMU name -> (input file, stop time [s]) of the README's command lines
README_RUNS = {
    "CreepSpecimen": ("CreepSpecimen_step_2N.csv", None),  # the FMU's DefaultExperiment: 20 s
    "Tissue": ("Tissue_slide_1mm_20mm_per_s.csv", 1.0),
    "PlantTissue": ("PlantTissue_slide_0p3mm_20mm_per_s.csv", 1.0),  # with the wall H
    "Capsule": ("Capsule_forces.csv", 1.0),
    "Magnet": ("Magnet_offset_sweep.csv", 1.0),
    "Plant": ("Plant_gap_step.csv", 2.0),
}


@pytest.mark.parametrize("name", FMU_NAMES)
def test_readme_command_lines_run(pipeline_fmus, pipeline_models, tmp_path, name):
    fmu = fmu_for(pipeline_fmus, name)
    input_file, stop = README_RUNS[name]
    frame = pd.read_csv(INPUT_DIR / input_file)
    assert list(frame.columns) == ["time"] + [v.name for v in pipeline_models[name].inputs]
    for v in pipeline_models[name].inputs:  # every input inside its declared range
        assert frame[v.name].between(v.min, v.max).all(), v.name
    out = tmp_path / "out.csv"
    command = [sys.executable, "-m", "fmpy", "simulate", str(fmu), "--input-file",
               str(INPUT_DIR / input_file), "--output-file", str(out)]
    if stop is not None:
        command += ["--stop-time", str(stop)]
    subprocess.run(command, capture_output=True, text=True, check=True)
    result = pd.read_csv(out)
    assert list(result.columns) == ["time"] + [v.name for v in pipeline_models[name].outputs]
    assert np.isfinite(result.to_numpy()).all()


def test_directional_derivatives_kept_adjoint_refused_with_message(pipeline_fmus, pipeline_chain,
                                                                   tmp_path):
    """Forward directional derivatives survive the patches; the stripped adjoint is an error."""
    fmu = fmu_for(pipeline_fmus, "CreepSpecimen")
    with zipfile.ZipFile(fmu) as archive:
        me = ET.fromstring(archive.read("modelDescription.xml")).find("ModelExchange")
    assert me.get("providesDirectionalDerivatives") == "true"
    assert me.get("providesAdjointDerivatives") == "false"
    description = fmpy.read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in description.modelVariables}
    messages = []
    unzipped = fmpy.extract(str(fmu), unzipdir=str(tmp_path / "unzipped"))
    instance = fmpy.instantiate_fmu(unzipped, description, "ModelExchange",
                                    logger=lambda env, status, category, message:
                                    messages.append(message))
    try:
        instance.enterInitializationMode()
        instance.exitInitializationMode()
        instance.setFloat64([vr["specimen.F"]], [2.0])
        instance.setFloat64([vr["specimen.u1"]], [0.05])  # mm
        eta1, E1 = pipeline_chain.viscosity_Ns_per_m[0], pipeline_chain.stiffness_N_per_m[0]
        # du1/dt = (1000 F - E1 u1) / eta1 [mm/s]: d/dF = 1000 / eta1, d/du1 = -E1 / eta1
        d_dF, = instance.getDirectionalDerivative([vr["der(specimen.u1)"]], [vr["specimen.F"]], [1.0])
        d_du, = instance.getDirectionalDerivative([vr["der(specimen.u1)"]], [vr["specimen.u1"]], [1.0])
        assert d_dF == pytest.approx(1000.0 / eta1, rel=1e-14)  # exact AD, round-off only
        assert d_du == pytest.approx(-E1 / eta1, rel=1e-14)
        with pytest.raises(FMICallException):
            instance.getAdjointDerivative([vr["der(specimen.u1)"]], [vr["specimen.F"]], [1.0])
        assert any(b"no adjoint derivatives" in m for m in messages)
    finally:
        instance.freeInstance()


def test_adjoint_rows_equal_casadi_jacobian_also_between_forward_calls(pipeline_models, tmp_path):
    """An FMU exported with adjoint derivatives (the Plant and PlantTissue FMUs are, for the
    master's dense Jacobian rows): every row from fmi3GetAdjointDerivative and every column
    from fmi3GetDirectionalDerivative equals CasADi's symbolic Jacobian of (ode, y) by (x, u),
    also when the two kinds of call alternate with partial unknown/known lists (defect (g):
    the generated code left the other sensitivities in its seed buffer, and the next call of
    the other kind read them as seeds). Tolerance 1e-12 relative: both are exact
    derivatives, evaluated by different code (generated C vs CasADi's virtual machine)."""
    model = pipeline_models["Capsule"]   # 6 states, 6 inputs, 6 outputs: small, with feedthrough
    fmu = ex.export_fmu(model, tmp_path / "adj", adjoint_derivatives=True)
    with zipfile.ZipFile(fmu) as archive:
        me = ET.fromstring(archive.read("modelDescription.xml")).find("ModelExchange")
    assert me.get("providesAdjointDerivatives") == "true"
    rng = np.random.default_rng(3)
    x = model.x0() + 0.1 * rng.standard_normal(model.x.numel()) * np.maximum(
        np.abs(model.x0()), 1e-3)
    u = np.array([0.2, 0.5, 1e-4, 1.0, 0.05, 1e-5])[:model.u.numel()]
    ref = np.array(ca.Function("J", [model.x, model.u, model.p],
                               [ca.jacobian(ca.vertcat(model.ode, model.y),
                                            ca.vertcat(model.x, model.u))])(x, u, model.p0()))
    description = fmpy.read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in description.modelVariables}
    knowns = [vr[v.name] for v in model.states + model.inputs]
    unknowns = [vr[f"der({v.name})"] for v in model.states] + [vr[v.name] for v in model.outputs]
    unzipped = fmpy.extract(str(fmu), unzipdir=str(tmp_path / "unzipped"))
    instance = fmpy.instantiate_fmu(unzipped, description, "ModelExchange")
    try:
        instance.enterInitializationMode()
        instance.exitInitializationMode()
        instance.setContinuousStates((ctypes.c_double * len(x))(*x), len(x))
        instance.setFloat64([vr[v.name] for v in model.inputs], list(u))
        scale = np.max(np.abs(ref))

        def close(got, want):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * scale)

        def adjoint_row(unknown, over):
            # nSensitivity given: FMPy 0.3.32's default is len(unknowns), but an adjoint call
            # returns one value per known (FMI 3.0 spec), so the default buffer overflows
            return instance.getAdjointDerivative([unknown], over, [1.0], nSensitivity=len(over))

        forward = np.column_stack([instance.getDirectionalDerivative(unknowns, [k], [1.0])
                                   for k in knowns])
        adjoint = np.vstack([adjoint_row(w, knowns) for w in unknowns])
        close(forward, ref)
        close(adjoint, ref)
        n_x = len(model.states)
        for i in range(len(unknowns)):
            # a forward call for the outputs only, then an adjoint call for one row
            instance.getDirectionalDerivative(unknowns[n_x:], [knowns[i % len(knowns)]], [1.0])
            close(adjoint_row(unknowns[i], knowns), ref[i])
            # an adjoint call over the states only, then a forward call for one column
            adjoint_row(unknowns[i], knowns[:n_x])
            j = len(knowns) - 1 - i % len(knowns)
            close(instance.getDirectionalDerivative(unknowns, [knowns[j]], [1.0]), ref[:, j])
    finally:
        instance.freeInstance()


def test_any_component_model_without_inputs_or_parameters(tmp_path):
    """A model with no inputs and no parameters and a constant output exports and runs:
    dx/dt = -x, x(0) = 1, y = 2 x, c = 3 N."""
    x = ca.SX.sym("x")
    model = ComponentModel(
        name="Decay", x=x, u=ca.SX(0, 1), p=ca.SX(0, 1), ode=-x, y=ca.vertcat(2 * x, ca.SX(3.0)),
        states=(Variable("decay.x", "1", "decaying state", start=1.0, nominal=1.0),),
        inputs=(), parameters=(),
        outputs=(Variable("decay.y", "1", "twice the state"), Variable("decay.c", "N", "constant")))
    fmu = ex.export_fmu(model, tmp_path)
    assert validate_fmu(str(fmu)) == []
    result = fmpy.simulate_fmu(str(fmu), fmi_type="ModelExchange", stop_time=1.0,
                               relative_tolerance=1e-10)
    # CVode at rtol 1e-10: 1e-8 bounds the accumulated error on 2 exp(-t)
    assert np.allclose(result["decay.y"], 2 * np.exp(-result["time"]), rtol=1e-8, atol=0)
    assert np.all(result["decay.c"] == 3.0)
