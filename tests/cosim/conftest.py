"""Shared FMUs and scenarios of the co-simulation tests: the Plant and PlantTissue FMUs on the
bed (tests/conftest.py ``bed_fmus``: the master's adjoint and per-state paths, which the layer's
dense FMUs do not take; the layer's own paths are tests/fmus/test_dense_jacobian.py's), the
pipeline's Capsule and Magnet (``pipeline_fmus``, built by `make test-inputs`), with the native
models of the same chain (``bed_models``); only the tiny test models are exported here, once per
pytest run."""

import zipfile
from pathlib import Path
from types import SimpleNamespace

import fmpy
import pytest

from lapcam.fmus.export import ADJOINT_FMUS
from lapcam.models.magnet import MagnetParams
from lapcam.pipeline.cosim import System, state_starts

STOP_S = 0.5
D_STEP_S, D0_M, D1_M = 0.1, 0.010, 0.012   # stator gap step: the capsule sinks out


def d_of_t(t):
    return D0_M if t < D_STEP_S else D1_M


def component_system(paths, d_source="stator.D"):
    """Capsule + PlantTissue + Magnet connected as inside the Plant FMU, from the Plant's
    rest state, with the stator gap step d_of_t on D (or D from ``d_source``)."""
    mp = MagnetParams()
    e = mp.e_s_m + mp.e_r_m
    conns = [("capsule.delta", "tissue.delta"), ("capsule.v_x", "tissue.v"),
             ("capsule.omega", "tissue.omega"), ("stator.x_s - capsule.x", "magnet.dx"),
             (f"stator.H + {d_source} + {e!r} - capsule.delta", "magnet.h"),
             ("stator.psi_s - capsule.psi", "magnet.dpsi"), ("magnet.F_x", "capsule.F_mx"),
             ("magnet.F_y", "capsule.F_my"), ("magnet.T", "capsule.T_m"),
             ("tissue.F_n", "capsule.F_n"), ("tissue.F_x", "capsule.F_x"),
             ("tissue.T", "capsule.T_t")]
    inputs = {"stator.H": lambda t: 0.026, "stator.x_s": lambda t: 0.0,
              "stator.psi_s": lambda t: 0.0}
    if d_source == "stator.D":
        inputs["stator.D"] = d_of_t
    return System(fmus={"capsule": paths["Capsule"], "tissue": paths["PlantTissue"],
                        "magnet": paths["Magnet"]},
                  start_values=state_starts(paths["Plant"]), connections=conns, inputs=inputs)


@pytest.fixture(scope="session")
def scenario():
    """The stator-gap-step scenario: its constants, D(t) and the three-FMU system."""
    return SimpleNamespace(STOP_S=STOP_S, D_STEP_S=D_STEP_S, D0_M=D0_M, D1_M=D1_M,
                           d_of_t=d_of_t, component_system=component_system)


@pytest.fixture(scope="session")
def plant_model(bed_models):
    """The composed Plant model (bed, fitted chain) the bed Plant.fmu was exported from."""
    return bed_models["Plant"]


@pytest.fixture(scope="session")
def component_fmus(pipeline_fmus):
    """The pipeline's Capsule and Magnet FMUs (forward directional derivatives only)."""
    return {name: pipeline_fmus[name] for name in ("Capsule", "Magnet")}


@pytest.fixture(scope="session")
def fmus(bed_fmus, component_fmus, plant_model):
    """(paths, plant model): the bed's Plant and PlantTissue, with adjoint derivatives
    (fmus/export.py ADJOINT_FMUS), plus Capsule and Magnet; all from the same fitted chain."""
    assert {"Plant", "PlantTissue"} <= ADJOINT_FMUS
    paths = {"Plant": bed_fmus["Plant"], "PlantTissue": bed_fmus["PlantTissue"],
             **component_fmus}
    return paths, plant_model


def without_adjoints(fmu: Path, out: Path) -> Path:
    """A copy of ``fmu`` whose modelDescription.xml says providesAdjointDerivatives="false":
    an importer (the master, lapcam.pipeline.cosim.fmu) then never calls
    fmi3GetAdjointDerivative and takes its forward-only paths, as on an FMU exported without
    adjoints; the binary and every other attribute are the same."""
    copy = out / fmu.name
    with zipfile.ZipFile(fmu) as source, zipfile.ZipFile(copy, "w", zipfile.ZIP_DEFLATED) as dest:
        for item in source.infolist():
            data = source.read(item)
            if item.filename == "modelDescription.xml":
                # one per interface: model exchange, and co-simulation where the FMU has it
                assert data.count(b'providesAdjointDerivatives="true"') >= 1, fmu
                data = data.replace(b'providesAdjointDerivatives="true"',
                                    b'providesAdjointDerivatives="false"')
            dest.writestr(item, data)
    return copy


@pytest.fixture(scope="session")
def fmus_without_adjoints(tmp_path_factory, bed_fmus, component_fmus):
    """Plant, PlantTissue, Capsule and Magnet FMUs without adjoint derivatives (the master's
    per-state output rows and partial Jacobians): the bed's FMUs, the adjoint ones with the
    capability switched off in their model description (``without_adjoints``)."""
    out = tmp_path_factory.mktemp("fmus_forward")
    paths = {name: without_adjoints(bed_fmus[name], out) for name in ("Plant", "PlantTissue")}
    for path in paths.values():
        assert not fmpy.read_model_description(str(path)).modelExchange \
            .providesAdjointDerivatives
    return {**paths, **component_fmus}


def _tiny_models():
    """Three one-state FMUs: a stiff cubic lag x' = k (r - x^3 / m^2) [k = 1e7 1/s] whose
    output feeds a sink with a declared input range [-1, 1] m (z' = u - z), and x' = x^2
    (a finite-time blow-up at t = 1/x0)."""
    import casadi as ca
    from lapcam.models.base import ComponentModel, Variable
    x, r, k = ca.SX.sym("x"), ca.SX.sym("r"), ca.SX.sym("k")
    lag = ComponentModel(
        "Lag", x, r, k, k * (r - x ** 3), x,
        (Variable("lag.x", "m", "lag state", start=0.0, nominal=1.0),),
        (Variable("lag.r", "m", "reference", min=-10.0, max=10.0, start=0.0),),
        (Variable("lag.k", "1/s", "rate", min=0.0, start=1e7),),
        (Variable("lag.y", "m", "lag output"),))
    z, u = ca.SX.sym("z"), ca.SX.sym("u")
    sink = ComponentModel(
        "Sink", z, u, ca.SX(0, 1), u - z, z,
        (Variable("sink.z", "m", "sink state", start=0.0, nominal=1.0),),
        (Variable("sink.u", "m", "input, declared range [-1, 1] m", min=-1.0, max=1.0,
                  start=0.0),), (), (Variable("sink.y", "m", "sink output"),))
    b = ca.SX.sym("b")
    blow = ComponentModel(
        "Blow", b, ca.SX(0, 1), ca.SX(0, 1), b * b, b,
        (Variable("blow.x", "m", "blows up at t = 1/x0", start=1.0, nominal=1.0),),
        (), (), (Variable("blow.y", "m", "the state"),))
    return lag, sink, blow


@pytest.fixture(scope="session")
def tiny_fmus(tmp_path_factory):
    from lapcam.fmus.export import export_fmu
    out = tmp_path_factory.mktemp("tiny_fmus")
    return {m.name: export_fmu(m, out) for m in _tiny_models()}
