"""Every variable of every pipeline FMU through the FMI calls a recording importer makes, the
range messages for states and outputs, and the DefaultExperiment that `fmpy simulate X.fmu`
runs without options.

The FMUs are the pipeline's (fixture ``pipeline_fmus``), driven with FMPy's low-level FMI 3.0
API (``fmpy.fmi3.FMU3Model``): every value reference of the modelDescription.xml read after
instantiation, in initialization mode and after one explicit Euler step; every settable
variable set to its start value and read back.
"""

import ctypes
import math

import fmpy
import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi3 import FMU3Model
from lapcam.fmus import export as ex
from lapcam.fmus import model_description as md

FMU_NAMES = [name for name, _builder in ex.COMPONENTS]
#: Euler step of the walk [s]: small against the fastest time constant of every FMU (the
#: Tissue bed's stiffest cells), so the step stays in range and the walk tests reading, not
#: stability
EULER_STEP_S = 1e-7


class Importer:
    """One model-exchange instance of an FMU through FMPy's low-level API, with every log
    message kept as (status, category, message)."""

    def __init__(self, fmu, unzip_dir):
        self.description = fmpy.read_model_description(str(fmu))
        self.messages = []
        self.instance = FMU3Model(guid=self.description.guid,
                                  unzipDirectory=fmpy.extract(str(fmu), unzipdir=str(unzip_dir)),
                                  modelIdentifier=self.description.modelExchange.modelIdentifier,
                                  instanceName="walk")
        self._logger = lambda _env, status, category, message: self.messages.append(
            (int(status), category.decode(), message.decode()))
        self.instance.instantiate(loggingOn=True, logMessage=self._logger)
        self.vr = {v.name: v.valueReference for v in self.description.modelVariables}

    def read_all(self, when: str) -> dict[str, float]:
        """Every variable, one fmi3GetFloat64 call each (a failure names the variable)."""
        values = {}
        for var in self.description.modelVariables:
            try:
                values[var.name], = self.instance.getFloat64([var.valueReference])
            except FMICallException as exc:
                raise AssertionError(f"{when}: fmi3GetFloat64({var.name}, value reference "
                                     f"{var.valueReference}) failed: {exc}; "
                                     f"log: {self.messages[-3:]}") from None
            assert math.isfinite(values[var.name]), f"{when}: {var.name} = {values[var.name]}"
        return values

    def close(self):
        self.instance.freeInstance()


def settable(var) -> bool:
    """Inputs, parameters and states with initial="exact": what an importer may set in
    initialization mode (FMI 3.0 section 2.4.7.4)."""
    return var.causality in ("input", "parameter") or (
        var.causality == "local" and var.initial == "exact" and var.start is not None)


@pytest.mark.parametrize("name", FMU_NAMES)
def test_every_variable_readable_and_settable_through_a_step(pipeline_fmus, tmp_path, name):
    fmu = pipeline_fmus[name]
    importer = Importer(fmu, tmp_path / "unzipped")
    instance, description = importer.instance, importer.description
    try:
        times = [v for v in description.modelVariables if v.causality == "independent"]
        assert [v.name for v in times] == ["time"]
        importer.read_all("after instantiation")
        instance.enterInitializationMode(startTime=0.0)
        importer.read_all("in initialization mode")
        for var in filter(settable, description.modelVariables):
            start = float(var.start)
            instance.setFloat64([var.valueReference], [start])
            got, = instance.getFloat64([var.valueReference])
            assert got == start, f"{var.name}: set {start!r}, read {got!r}"
        # the independent variable is set with fmi3SetTime only (FMI 3.0): refused, logged
        with pytest.raises(FMICallException):
            instance.setFloat64([times[0].valueReference], [1.0])
        assert importer.messages[-1][:2] == (3, "logStatusError")
        assert "fmi3SetTime" in importer.messages[-1][2]
        del importer.messages[:]
        instance.exitInitializationMode()
        instance.enterContinuousTimeMode()
        n = description.numberOfContinuousStates
        x, dx = (ctypes.c_double * max(n, 1))(), (ctypes.c_double * max(n, 1))()
        if n:
            instance.getContinuousStates(x, n)
            instance.getContinuousStateDerivatives(dx, n)
        instance.setTime(EULER_STEP_S)
        if n:
            stepped = (ctypes.c_double * n)(*[x[i] + EULER_STEP_S * dx[i] for i in range(n)])
            instance.setContinuousStates(stepped, n)
        instance.completedIntegratorStep()
        after = importer.read_all("after one Euler step")
        assert after["time"] == EULER_STEP_S
        if n:
            states = [importer.description.derivatives[i].variable.derivative.name
                      for i in range(n)]
            assert [after[s] for s in states] == list(stepped)
        # at the start values and one short step from them, nothing is out of range
        assert importer.messages == []
    finally:
        importer.close()


def test_time_value_reference_is_the_wrappers_slot(pipeline_fmus):
    """The independent variable's value reference is the one the wrapper serves
    (model_description.TIME_VALUE_REFERENCE), not CasADi's 4294967295."""
    for name, fmu in pipeline_fmus.items():
        time = next(v for v in fmpy.read_model_description(str(fmu)).modelVariables
                    if v.name == "time")
        assert time.valueReference == md.TIME_VALUE_REFERENCE, name


# ---- states and outputs outside their declared ranges ---------------------------------------

def test_out_of_range_state_and_output_are_logged_once_with_declared_category(pipeline_fmus,
                                                                             tmp_path):
    """CreepSpecimen: element 1 pushed to 2 m (declared max 1000 mm): a warning for the state
    and for the deflection d it makes exceed 1 m, category logStatusWarning as declared in
    LogCategories, status fmi3Warning; the same state evaluated again adds no message; back in
    range and out again logs again; an in-range state logs nothing."""
    importer = Importer(pipeline_fmus["CreepSpecimen"], tmp_path / "unzipped")
    instance, vr, messages = importer.instance, importer.vr, importer.messages
    declared = {c.name for c in importer.description.logCategories}
    try:
        instance.enterInitializationMode(startTime=0.0)
        instance.exitInitializationMode()
        instance.enterContinuousTimeMode()
        instance.setFloat64([vr["specimen.u1"]], [0.5])          # 0.5 mm: in range
        instance.getFloat64([vr["specimen.d"]])
        assert messages == []
        instance.setFloat64([vr["specimen.u1"]], [2000.0])       # 2 m: out of range
        instance.getFloat64([vr["specimen.d"]])                  # status fmi3Warning: no raise
        assert {m[0] for m in messages} == {1}                   # fmi3Warning
        assert {m[1] for m in messages} == {"logStatusWarning"} and "logStatusWarning" in declared
        assert [m[2].split(" = ")[0] for m in messages] == ["specimen.u1", "specimen.d"]
        assert "outside its declared range [-1000, 1000]" in messages[0][2]
        instance.setFloat64([vr["specimen.u2"]], [0.0])          # re-evaluated, still outside
        instance.getFloat64([vr["specimen.d"]])
        assert len(messages) == 2
        instance.setFloat64([vr["specimen.u1"]], [1.0])          # back in range: no message
        instance.getFloat64([vr["specimen.d"]])
        assert len(messages) == 2
        instance.setFloat64([vr["specimen.u1"]], [-2000.0])      # below min: logged again
        instance.getFloat64([vr["specimen.d"]])
        assert [m[2].split(" = ")[0] for m in messages[2:]] == ["specimen.u1", "specimen.d"]
    finally:
        importer.close()


def test_unstable_explicit_step_reports_forces_out_of_range(pipeline_fmus, tmp_path):
    """The importer's finding: explicit Euler far beyond the PlantTissue bed's stability limit
    drives tissue.F_n beyond its declared maximum; the FMU says so (warning, category
    logStatusWarning), with the number of further messages bounded."""
    importer = Importer(pipeline_fmus["PlantTissue"], tmp_path / "unzipped")
    instance, vr, messages = importer.instance, importer.vr, importer.messages
    F_max = float(next(v.max for v in importer.description.modelVariables
                       if v.name == "tissue.F_n"))
    try:
        instance.enterInitializationMode(startTime=0.0)
        instance.exitInitializationMode()
        instance.enterContinuousTimeMode()
        instance.setFloat64([vr["tissue.delta"]], [2e-3])   # 2 mm indentation
        n = importer.description.numberOfContinuousStates
        x, dx = (ctypes.c_double * n)(), (ctypes.c_double * n)()
        instance.getContinuousStates(x, n)
        h, t = 0.05, 0.0   # 50 ms explicit steps: far beyond the stiffest cell's limit
        for _ in range(40):
            instance.getContinuousStateDerivatives(dx, n)
            t += h
            instance.setTime(t)
            x = (ctypes.c_double * n)(*[x[i] + h * dx[i] for i in range(n)])
            if not all(math.isfinite(v) for v in x):
                break
            instance.setContinuousStates(x, n)
            instance.completedIntegratorStep()
            F_n, = instance.getFloat64([vr["tissue.F_n"]])
            if F_n > F_max:
                break
        assert F_n > F_max, "the explicit step did not diverge: choose a larger step"
        assert any(m[:2] == (1, "logStatusWarning") and m[2].startswith("tissue.F_n = ")
                   for m in messages), messages[:12]
        # at most MAX_RANGE_MESSAGES messages and one count per evaluation
        from lapcam.fmus.wrapper import MAX_RANGE_MESSAGES
        per_instant = {}
        for m in messages:
            per_instant.setdefault(m[2].rsplit("at t = ", 1)[-1], []).append(m)
        assert max(len(v) for v in per_instant.values()) <= MAX_RANGE_MESSAGES + 1
    finally:
        importer.close()


# ---- DefaultExperiment: `fmpy simulate X.fmu` without options -------------------------------

@pytest.mark.parametrize("name", FMU_NAMES)
def test_default_experiment_runs_something_physical(pipeline_fmus, pipeline_models, name):
    fmu = pipeline_fmus[name]
    experiment = fmpy.read_model_description(str(fmu)).defaultExperiment
    assert experiment is not None
    for attribute in ("startTime", "stopTime", "tolerance", "stepSize"):
        assert getattr(experiment, attribute) is not None, attribute
    messages = []
    result = fmpy.simulate_fmu(str(fmu), logger=lambda _e, status, _c, message:
                               messages.append((int(status), message.decode())))
    assert messages == []            # no warning: every output stays in its declared range
    t = result["time"]
    assert t[0] == float(experiment.startTime) and t[-1] == pytest.approx(
        float(experiment.stopTime), rel=1e-12)
    # a time series: fmpy's grid of a model-exchange run, or the DefaultExperiment's stepSize
    # through the co-simulation interface (the Magnet: 1 s in 0.1 s steps)
    assert len(t) > 10
    model = pipeline_models[name]
    for var in model.outputs:
        assert np.isfinite(result[var.name]).all() and \
            (var.min <= result[var.name]).all() and (result[var.name] <= var.max).all(), var.name
    p = dict(zip((v.name for v in model.parameters), model.p0()))
    if name == "Capsule":
        # no force at the start values: free fall from rest, delta = -g t^2 / 2
        g = p["capsule.g"]
        np.testing.assert_allclose(result["capsule.v_y"], -g * t, rtol=1e-4, atol=1e-9)
        np.testing.assert_allclose(result["capsule.delta"], -0.5 * g * t ** 2, rtol=1e-4,
                                   atol=1e-9)
        assert np.all(result["capsule.x"] == 0.0) and np.all(result["capsule.psi"] == 0.0)
    elif name == "Plant":
        # at rest: the pull carries the weight and the contact force, F_m = m g + F_c, and
        # nothing moves; both to 10 times the experiment's relative tolerance (the solver's
        # drift off the rest state, measured 2.7e-6 over 2 s)
        weight = p["capsule.m"] * p["capsule.g"]
        rtol = 10 * float(experiment.tolerance)
        np.testing.assert_allclose(result["plant.F_m"], weight + result["plant.F_c"], rtol=rtol)
        assert np.ptp(result["plant.F_c"]) < rtol * result["plant.F_c"][0]
        assert result["plant.F_c"][0] > 0.1        # held against the wall, not falling away
    elif name == "Magnet":
        # coaxial (dx = 0, dpsi = 0): a pure attraction, no lateral force or torque
        assert np.all(result["magnet.F_y"] > 0)
        assert np.all(result["magnet.F_x"] == 0.0) and np.all(result["magnet.T"] == 0.0)
    elif name in ("Tissue", "PlantTissue"):
        # no indentation: no contact force beyond the smoothing's remainder (< 1 mN)
        assert np.all(np.abs(result["tissue.F_n"]) < 1e-3)
    elif name == "CreepSpecimen":
        # no load: no deflection
        assert np.all(result["specimen.d"] == 0.0)
