"""The co-simulation interface of the FMUs (lapcam.fmus.cosimulation): CVODE inside the FMU,
checked against Eq. (1), against the co-simulation master on the model-exchange interface of
the same FMU, and for its errors."""

from __future__ import annotations

import subprocess
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from lapcam.fmus import cosimulation as cs
from lapcam.fmus import export as ex
from lapcam.models.parameters import table1
from lapcam.models.specimen import build_creep_specimen
from lapcam.pipeline.cosim import System, run
from lapcam.pipeline.cosim.system_file import TimeFunction

ROOT = Path(__file__).resolve().parents[2]
INPUTS = ROOT / "experiments" / "fmu_inputs"
#: every FMU but the model-exchange-only Tissue (fmus/export.py MODEL_EXCHANGE_ONLY)
CS_FMUS = tuple(name for name, _builder in ex.COMPONENTS if name not in ex.MODEL_EXCHANGE_ONLY)


def cs_fmu(pipeline_fmus, name: str) -> Path:
    """The pipeline's FMU, skipping (with the reason) when it was built without co-simulation."""
    fmu = pipeline_fmus[name]
    with zipfile.ZipFile(fmu) as archive:
        root = ET.fromstring(archive.read("modelDescription.xml"))
    if root.find("CoSimulation") is None:
        reason = cs.cosimulation_unavailable() or "the FMU predates the co-simulation interface"
        pytest.skip(f"{fmu.name} has no co-simulation interface: {reason}")
    return fmu


@pytest.mark.parametrize("name", CS_FMUS)
def test_both_interfaces_declared(pipeline_fmus, name):
    """(FMPy's validation of each FMU is part of its export.)"""
    fmu = cs_fmu(pipeline_fmus, name)
    description = fmpy.read_model_description(str(fmu))
    assert description.modelExchange.modelIdentifier == name
    assert description.coSimulation.modelIdentifier == name
    assert description.coSimulation.canHandleVariableCommunicationStepSize


def test_plant_cs_under_fmpy_matches_the_master_on_model_exchange(pipeline_fmus):
    """`fmpy simulate` (simulate_fmu, CoSimulation) of Plant.fmu with Plant_gap_step.csv and
    `lapcam cosim` of the same FMU's model-exchange interface with the same inputs
    (experiments/cosimulation/plant_gap_step.yaml): the contact force within 1e-4 N."""
    fmu = cs_fmu(pipeline_fmus, "Plant")
    result = fmpy.simulate_fmu(str(fmu), fmi_type="CoSimulation", stop_time=2.0,
                               output_interval=0.05, relative_tolerance=1e-6,
                               input=fmpy.read_csv(str(INPUTS / "Plant_gap_step.csv")),
                               output=["plant.F_c"])
    system = System.from_yaml(ROOT / "experiments" / "cosimulation" / "plant_gap_step.yaml")
    system.fmus["plant"] = str(fmu)
    reference = run(system, 2.0, output_interval_s=0.01, rtol=1e-6, record=["plant.F_c"],
                    progress=False)
    force = np.interp(result["time"], reference.time_s, reference["plant.F_c"])
    assert result["time"][-1] == pytest.approx(2.0)
    # the gap step moves the force by far more than the tolerance: the comparison can fail
    assert np.ptp(force) > 0.1
    assert np.max(np.abs(result["plant.F_c"] - force)) < 1e-4


def _held(times_s: np.ndarray, values: np.ndarray, step_s: float) -> TimeFunction:
    """The input an importer without input derivatives feeds: the signal's value at each
    communication point, held over the step (what FMPy CS sets), as a staircase for the master."""
    def fn(t):
        return float(np.interp(step_s * np.floor(t / step_s + 1e-9), times_s, values))
    points = tuple(np.arange(step_s, times_s[-1] + step_s / 2, step_s))
    return TimeFunction(fn, points, "held", piecewise_constant=True)


@pytest.mark.parametrize("case", ["gap step", "ramp"])
def test_plant_cs_follows_a_moving_input_as_model_exchange_does(pipeline_fmus, case):
    """FMPy CS at 1 ms communication steps (CVODE inside the FMU, restarted at every input
    change) against the master on the same FMU's model-exchange interface, fed the same held
    inputs: the gap D steps 10 -> 12 mm at 20 ms, or ramps 10 -> 11 mm over 20-70 ms (a new
    value at every communication point). Within 1e-6 N of each other: the CS run asks rtol
    1e-8 (CVODE runs at 1e-9), the master runs at 1e-10; BDF controls the local error, and
    across the stiff contact's transient the global error in F_c (2 N) grows to about 80 x
    CVODE's tolerance (measured 2026-12-25: 1.6e-7 N after the gap step, 3.5e-8 N on the ramp;
    the dense-solver FMU without restarts: 8.3e-8 and 1.0e-7 N). An input taken up one
    communication step late moves F_c by 0.36 N (step) and 3.9e-3 N (ramp): checked below
    to be far above the tolerance."""
    fmu = cs_fmu(pipeline_fmus, "Plant")
    step_s, stop_s = 1e-3, 0.12
    if case == "gap step":
        times = np.array([0.0, 0.02 - 1e-12, 0.02, stop_s])
        gap = np.array([0.01, 0.01, 0.012, 0.012])
    else:
        times = np.linspace(0.0, stop_s, 121)
        gap = 0.01 + 0.001 * np.clip((times - 0.02) / 0.05, 0.0, 1.0)
    signal = np.zeros(len(times), dtype=[("time", float), ("plant.D", float),
                                         ("plant.x_s", float), ("plant.psi_s", float),
                                         ("plant.H", float)])
    signal["time"], signal["plant.D"], signal["plant.H"] = times, gap, 0.026
    result = fmpy.simulate_fmu(str(fmu), fmi_type="CoSimulation", stop_time=stop_s,
                               output_interval=step_s, relative_tolerance=1e-8, input=signal,
                               output=["plant.F_c"])
    held = _held(times, gap, step_s)
    constant = {"plant.x_s": 0.0, "plant.psi_s": 0.0, "plant.H": 0.026}
    system = System(fmus={"plant": str(fmu)},
                    inputs={"plant.D": held, **{name: TimeFunction(lambda t, v=v: v, (), str(v),
                                                                   True)
                                                for name, v in constant.items()}})
    reference = run(system, stop_s, output_interval_s=step_s / 2, rtol=1e-10,
                    record=["plant.F_c"], progress=False)
    t = result["time"]
    force = np.interp(t, reference.time_s, reference["plant.F_c"])
    assert t[-1] == pytest.approx(stop_s)
    assert np.max(np.abs(result["plant.F_c"] - force)) < 1e-6
    # the input's effect within one communication step is far above the tolerance: an input
    # taken up a step late, or a restart from the wrong states, fails the comparison
    assert np.max(np.abs(np.diff(force))) > 1000 * 1e-6


@pytest.mark.parametrize("step_s", [0.5, 0.05])
def test_creep_specimen_cs_reproduces_eq1(pipeline_fmus, step_s):
    """Eq. (1) at the communication points, for long and short steps; the force steps from 1 N
    to 3 N at 4 s (a restart of the integrator inside the FMU)."""
    fmu = cs_fmu(pipeline_fmus, "CreepSpecimen")
    chain = table1()[2.0]
    starts = {}
    for i, (E, eta) in enumerate(zip(chain.stiffness_N_per_m, chain.viscosity_Ns_per_m), start=1):
        starts[f"specimen.E{i}"], starts[f"specimen.eta{i}"] = E, eta
    signal = np.array([(0.0, 1.0), (4.0, 1.0), (4.0, 3.0), (10.0, 3.0)],
                      dtype=[("time", float), ("specimen.F", float)])
    result = fmpy.simulate_fmu(str(fmu), fmi_type="CoSimulation", stop_time=10.0,
                               output_interval=step_s, relative_tolerance=1e-8,
                               start_values=starts, input=signal, output=["specimen.d"])
    t = result["time"]
    # superposition of two creep responses: 1 N from 0 s, 2 N more from 4 s
    expected = chain.creep_m(1.0, t) + np.where(t >= 4.0, chain.creep_m(2.0, np.maximum(t - 4.0, 0)),
                                                0.0)
    assert np.max(np.abs(result["specimen.d"] - expected)) < 1e-5 * np.max(expected)


def test_cs_refuses_a_wrong_token_and_a_step_from_elsewhere(pipeline_fmus, tmp_path):
    fmu = cs_fmu(pipeline_fmus, "Capsule")
    description = fmpy.read_model_description(str(fmu))
    unzipped = fmpy.extract(str(fmu), unzipdir=str(tmp_path / "capsule"))
    messages = []

    def logger(_env, status, category, message):
        messages.append(message.decode())

    slave = fmpy.fmi3.FMU3Slave(guid="{not-this-fmu}", unzipDirectory=unzipped,
                                modelIdentifier="Capsule", instanceName="wrong")
    with pytest.raises(Exception):
        slave.instantiate(logMessage=logger)
    assert any("wrong instantiationToken" in m for m in messages)
    slave = fmpy.fmi3.FMU3Slave(guid=description.guid, unzipDirectory=unzipped,
                                modelIdentifier="Capsule", instanceName="capsule")
    slave.instantiate(logMessage=logger)
    slave.enterInitializationMode(startTime=0.0)
    slave.exitInitializationMode()
    with pytest.raises(Exception):
        slave.doStep(currentCommunicationPoint=1.0, communicationStepSize=0.1)
    assert any("communication point 1" in m and "the FMU is at t = 0" in m for m in messages)
    slave.terminate()
    slave.freeInstance()


def test_sundials_is_inside_the_binary_and_hidden(pipeline_fmus, tmp_path):
    """Linked statically (nothing to install on the importing machine) and not exported (no
    clash with another SUNDIALS in the importer's process)."""
    fmu = cs_fmu(pipeline_fmus, "Capsule")
    with zipfile.ZipFile(fmu) as archive:
        names = [n for n in archive.namelist() if n.startswith("binaries/")]
        library = tmp_path / "Capsule.so"
        library.write_bytes(archive.read(names[0]))
    needed = subprocess.run(["ldd", str(library)], capture_output=True, text=True).stdout
    assert "sundials" not in needed
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(library)], capture_output=True,
                             text=True, check=True).stdout.split()
    assert "fmi3DoStep" in symbols
    assert not [s for s in symbols if s.startswith(("CVode", "SUN", "N_V"))]


def test_without_sundials_the_fmu_is_model_exchange_only(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("LAPCAM_FMU_COSIMULATION", "0")
    fmu = ex.export_fmu(build_creep_specimen(table1()[2.0]), tmp_path)
    description = fmpy.read_model_description(str(fmu))
    assert description.coSimulation is None and description.modelExchange is not None
    assert "model exchange only" in caplog.text and "LAPCAM_FMU_COSIMULATION=0" in caplog.text
    with zipfile.ZipFile(fmu) as archive:   # CasADi's stubs, no CVODE code
        wrapper = archive.read("sources/CreepSpecimen_wrap.c")
    assert b"cvode" not in wrapper and b"lapcam_cs_" not in wrapper


def test_tissue_is_model_exchange_only(pipeline_fmus):
    description = fmpy.read_model_description(str(pipeline_fmus["Tissue"]))
    assert description.coSimulation is None and description.modelExchange is not None


def test_colouring_gives_structurally_orthogonal_columns():
    """A banded pattern with a dense border row and column (the Plant's shape): no two columns
    of a colour share a row, and far fewer colours than columns."""
    n = 60
    pattern = [{j for j in (i - 1, i, i + 1) if 0 <= j < n} | {0} for i in range(n)]
    pattern[0] = set(range(n))
    colour = cs.colour_columns(pattern, n)
    for c in set(colour):
        columns = [j for j in range(n) if colour[j] == c]
        rows = [i for i, p in enumerate(pattern) for j in columns if j in p]
        assert len(rows) == len(set(rows)), c
    # row 0 touches every column: they all need their own colour
    assert len(set(colour)) == n
    banded = [{j for j in (i - 1, i, i + 1) if 0 <= j < n} for i in range(n)]
    assert len(set(cs.colour_columns(banded, n))) == 3
