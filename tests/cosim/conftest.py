"""Shared FMUs and scenarios of the co-simulation tests: every FMU is exported once per pytest
run (fixtures of the widest scope) into a temporary folder."""

from types import SimpleNamespace

import pytest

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
def plant_model():
    from lapcam.models.plant import PlantParams, build_plant, default_plant_tissue
    return build_plant(PlantParams(tissue=default_plant_tissue()))


@pytest.fixture(scope="session")
def component_fmus(tmp_path_factory):
    """Capsule and Magnet FMUs (forward directional derivatives only)."""
    from lapcam.fmus.export import export_fmu
    from lapcam.models.capsule import build_capsule
    from lapcam.models.magnet import build_magnet
    out = tmp_path_factory.mktemp("fmus_components")
    return {"Capsule": export_fmu(build_capsule(), out), "Magnet": export_fmu(build_magnet(), out)}


@pytest.fixture(scope="session")
def fmus(tmp_path_factory, component_fmus, plant_model):
    """(paths, plant model): Plant and PlantTissue with adjoint derivatives, as the pipeline
    exports them (fmus/export.py ADJOINT_FMUS), plus Capsule and Magnet."""
    from lapcam.fmus.export import export_fmu, tissue_chain
    from lapcam.models.plant_tissue import build_plant_tissue
    out = tmp_path_factory.mktemp("fmus_adjoint")
    paths = {"Plant": export_fmu(plant_model, out, adjoint_derivatives=True),
             "PlantTissue": export_fmu(build_plant_tissue(tissue_chain(None, 2.0)), out,
                                       adjoint_derivatives=True),
             **component_fmus}
    return paths, plant_model


@pytest.fixture(scope="session")
def fmus_without_adjoints(tmp_path_factory, component_fmus, plant_model):
    """Plant, PlantTissue, Capsule and Magnet FMUs without adjoint derivatives (the master's
    per-state output rows and partial Jacobians)."""
    from lapcam.fmus.export import export_fmu, tissue_chain
    from lapcam.models.plant_tissue import build_plant_tissue
    out = tmp_path_factory.mktemp("fmus_forward")
    return {"Plant": export_fmu(plant_model, out),
            "PlantTissue": export_fmu(build_plant_tissue(tissue_chain(None, 2.0)), out),
            **component_fmus}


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
