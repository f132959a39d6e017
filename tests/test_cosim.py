"""Co-simulation master (issue 4): three connected FMUs == the composed Plant FMU == CasADi-native
integration of the composed model; discrete blocks; algebraic loops and bad names; files.

The FMUs are exported once per session into a temporary folder (fixture ``fmus``).
"""

import h5py
import numpy as np
import pytest

from lapcam.fmus.export import export_fmu, tissue_chain, with_chain
from lapcam.models.base import simulate
from lapcam.models.capsule import build_capsule
from lapcam.models.magnet import MagnetParams, build_magnet
from lapcam.models.plant import PlantParams, build_plant, default_plant_tissue
from lapcam.pipeline.cosim import CosimResult, System, run
from lapcam.pipeline.cosim_blocks import SampleHold
from lapcam.models.plant_tissue import build_plant_tissue
from lapcam.pipeline.cosim_yaml import state_starts
from lapcam.models.errors import ParameterError

STOP_S = 0.5
D_STEP_S, D0_M, D1_M = 0.1, 0.010, 0.012   # stator gap step: the capsule sinks out


def d_of_t(t):
    return D0_M if t < D_STEP_S else D1_M


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    out = tmp_path_factory.mktemp("fmus")
    chain = tissue_chain(None, 2.0)
    plant = build_plant(PlantParams(tissue=default_plant_tissue()))
    # with adjoint derivatives, as the pipeline exports them (fmus/export.py ADJOINT_FMUS)
    paths = {"Plant": export_fmu(plant, out, adjoint_derivatives=True),
             "PlantTissue": export_fmu(build_plant_tissue(chain), out, adjoint_derivatives=True),
             "Capsule": export_fmu(build_capsule(), out),
             "Magnet": export_fmu(build_magnet(), out)}
    return paths, plant


def component_system(paths, d_source="stator.D"):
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


def test_components_equal_plant_fmu_and_native(fmus):
    paths, plant = fmus
    rtol = 1e-8
    comp = run(component_system(paths), STOP_S, output_interval_s=0.01, rtol=rtol,
               record=["tissue.F_n", "capsule.delta", "magnet.h", "tissue.F_x"],
               progress=False)
    single = run(System(fmus={"plant": paths["Plant"]}, inputs={"plant.D": d_of_t}), STOP_S,
                 output_interval_s=0.01, rtol=rtol,
                 record=["plant.F_c", "plant.delta", "plant.h", "plant.F_x"], progress=False)
    t = comp.time_s
    native = simulate(plant, t, lambda tt: np.array([d_of_t(tt), 0.0, 0.0, 0.026]))
    # The step makes the capsule sink out: F_c falls from 2.0 N by about 0.37 N.
    assert native["plant.F_c"][0] == pytest.approx(2.005, abs=0.01)
    assert native["plant.F_c"][-1] < 1.7
    for ours, theirs in (("tissue.F_n", "plant.F_c"), ("capsule.delta", "plant.delta"),
                         ("magnet.h", "plant.h")):
        scale = np.max(np.abs(native[theirs]))
        # 1e-4 relative (the requirement): both integrations run at rtol 1e-8 (the
        # native one at 1e-10), far below; relative to the signal's peak because the
        # signals do not cross zero.
        np.testing.assert_allclose(comp[ours], single[theirs], rtol=0, atol=1e-4 * scale)
        np.testing.assert_allclose(comp[ours], native[theirs], rtol=0, atol=1e-4 * scale)
        np.testing.assert_allclose(single[theirs], native[theirs], rtol=0, atol=1e-4 * scale)


@pytest.mark.parametrize("system", ["components", "plant"])
@pytest.mark.parametrize("output_rows", ["adjoint", "forward"])
def test_master_jacobian_equals_casadi_jacobian_of_the_composed_plant(fmus, system, output_rows):
    """The master's Jacobian from the FMUs' derivatives (connections eliminated: J = A +
    B (I - L D)^-1 L C; the dense output rows, and the Plant FMU's capsule rows, by one adjoint
    call per row, or by one forward call per state when the FMU offers no adjoint) equals
    CasADi's symbolic Jacobian of the composed Plant model at the same state, in contact after
    the gap step. Tolerance 1e-10 of the largest entry: exact derivatives on both sides,
    rounding through the elimination's solve, entries below 1e-12 of the largest dropped."""
    import casadi as ca
    from lapcam.pipeline.cosim_engine import Master
    paths, plant = fmus
    sys_ = component_system(paths) if system == "components" else \
        System(fmus={"plant": paths["Plant"]}, inputs={"plant.D": d_of_t})
    master = Master(sys_, rtol=1e-6)
    try:
        master.simulate(0.15, 0.01, None, False)
        t, x = master._radau.t, master._radau.y.copy()
        if output_rows == "forward":
            for part in master.jac_parts:
                part["fmu"]._adj = None
        assert any(p["fmu"]._adj is not None for p in master.jac_parts) == (output_rows == "adjoint")
        J = master.jacobian(t, x).toarray()
        names = [v.name for f, _, _ in master.layout for v in f.states]
    finally:
        master.close()
    if system == "components":
        # the composed model of the same pieces: PlantTissue's chain from tissue_chain, whose
        # elements 2 and 3 come in the other order than in default_plant_tissue (the same
        # chain in series, so the trajectories agree, but the u2/u3 states swap)
        plant = build_plant(with_chain(PlantParams(tissue=default_plant_tissue()),
                                       tissue_chain(None, 2.0)))
    order = [names.index(v.name) for v in plant.states]   # master state index per plant state
    J_ref = np.array(ca.Function("J", [plant.x, plant.u, plant.p],
                                 [ca.jacobian(plant.ode, plant.x)])(
        x[order], np.array([d_of_t(t), 0.0, 0.0, 0.026]), plant.p0()))
    big = np.max(np.abs(J_ref))
    np.testing.assert_allclose(J[np.ix_(order, order)], J_ref, rtol=0, atol=1e-10 * big)


def test_a_step_input_set_once_per_interval_equals_one_evaluated_at_every_stage(fmus):
    """Inputs constant between their breakpoints (YAML steps and constants) are set once per
    integration interval instead of at every solver stage: the same numbers, bit for bit,
    as the same step given as an opaque function of time (evaluated at every stage)."""
    from lapcam.pipeline.cosim_yaml import TimeFunction, time_function
    paths, _ = fmus
    step = time_function({"step": {"time_s": D_STEP_S, "before": D0_M, "after": D1_M}},
                         "stator.D")
    opaque = TimeFunction(lambda t: step(t), step.breakpoints_s)
    assert step.piecewise_constant and not opaque.piecewise_constant
    results = []
    for fn in (step, opaque):
        system = component_system(paths)
        system.inputs["stator.D"] = fn
        results.append(run(system, 0.3, output_interval_s=0.01, rtol=1e-6,
                           record=["tissue.F_n", "capsule.delta"], progress=False))
    once, every = results
    assert once.stats["steps"] == every.stats["steps"] > 0
    for name in ("tissue.F_n", "capsule.delta"):
        np.testing.assert_array_equal(once[name], every[name])


class ArmStep:
    """Commands D1 from D_STEP_S on to a robot arm and hands the master the arm's position as
    its trajectory until the next sample (a block output that is a function of time)."""

    def __init__(self):
        from lapcam.pipeline.controller import Arm
        self.name, self.sample_time_s, self.inputs, self.outputs = "cmd", 0.01, (), ("cmd.D",)
        self.arm = Arm(name="cmd_arm", command_input="cmd.D_cmd", D0_m=D0_M)

    def reset(self):
        self.arm.reset()

    def step(self, t_s, inputs):
        self.arm.step(t_s, {"cmd.D_cmd": d_of_t(t_s)})
        return {"cmd.D": self.arm.trajectory()[0]}


def arm_step_D(t):
    """The arm's step response from D0 to D1 at D_STEP_S (textbook closed form, 4 Hz, zeta
    0.8; its peak speed, 19 mm/s, stays below the 30 mm/s limit)."""
    wn, zeta = 2 * np.pi * 4.0, 0.8
    wd, s = wn * np.sqrt(1 - zeta ** 2), np.maximum(np.asarray(t) - D_STEP_S, 0.0)
    return D0_M + (D1_M - D0_M) * (1 - np.exp(-zeta * wn * s) * (np.cos(wd * s) + zeta * wn / wd
                                                                  * np.sin(wd * s)))


def test_a_block_trajectory_drives_the_fmus_continuously(fmus):
    """A block output given as a function of time (the arm's motion between samples) reaches
    the FMUs at every solver stage: three FMUs == Plant FMU == native integration with the
    arm's closed-form D(t), to the issue's 1e-4."""
    paths, plant = fmus
    rtol = 1e-8
    comp = run(System(**{**component_system(paths, "cmd.D").__dict__, "blocks": [ArmStep()]}),
               STOP_S, output_interval_s=0.01, rtol=rtol, record=["tissue.F_n", "cmd.D"],
               progress=False)
    single = run(System(fmus={"plant": paths["Plant"]}, connections=[("cmd.D", "plant.D")],
                        blocks=[ArmStep()]), STOP_S, output_interval_s=0.01, rtol=rtol,
                 record=["plant.F_c"], progress=False)
    np.testing.assert_allclose(comp["cmd.D"], arm_step_D(comp.time_s), rtol=0, atol=1e-12)
    # native: the composed model with the arm's ODE appended (D'' = w^2 (D_cmd - D) - 2 zeta
    # w D', in mm), the command held over each 10 ms interval: the same system, integrated by
    # CVODES at 1e-10 -- the arm's motion is not taken from the block under test
    import casadi as ca
    wn, zeta = 2 * np.pi * 4.0, 0.8
    iD = plant.index("inputs", "plant.D")
    D_mm, v_mm = ca.SX.sym("D_mm"), ca.SX.sym("v_mm")
    ode = ca.vertcat(ca.substitute(plant.ode, plant.u[iD], 1e-3 * D_mm), v_mm,
                     wn ** 2 * (1e3 * plant.u[iD] - D_mm) - 2 * zeta * wn * v_mm)
    t = comp.time_s
    integ = ca.integrator("arm_native", "cvodes", {"x": ca.vertcat(plant.x, D_mm, v_mm),
                                                   "u": plant.u, "p": plant.p, "ode": ode},
                          0.0, 0.01, {"abstol": 1e-10, "reltol": 1e-10})
    x, p0, out = np.r_[plant.x0(), 1e3 * D0_M, 0.0], plant.p0(), plant.function()
    iF, nx = plant.index("outputs", "plant.F_c"), plant.x.numel()
    F_native = []
    for tk in t:
        F_native.append(float(out(x[:nx], [1e-3 * x[nx], 0.0, 0.0, 0.026], p0)[1][iF]))
        x = np.array(integ(x0=x, p=p0, u=[d_of_t(tk), 0.0, 0.0, 0.026])["xf"]).ravel()
    F_native = np.array(F_native)
    assert F_native[-1] < 1.75              # the capsule sank out with the arm
    scale = np.max(np.abs(F_native))
    np.testing.assert_allclose(comp["tissue.F_n"], F_native, rtol=0, atol=1e-4 * scale)
    np.testing.assert_allclose(single["plant.F_c"], F_native, rtol=0, atol=1e-4 * scale)


def test_sample_and_hold_changes_only_at_its_instants(fmus):
    paths, _ = fmus
    ts = 0.05
    system = System(fmus={"plant": paths["Plant"]}, inputs={"plant.D": d_of_t},
                    blocks=[SampleHold("sensor", ts, ["plant.F_c"])])
    r = run(system, 0.3, output_interval_s=0.01, rtol=1e-7, progress=False)
    held, force, t = r["sensor.F_c"], r["plant.F_c"], r.time_s
    k = np.round(t / ts, 9)
    at_instant = np.isclose(k, np.round(k))
    # at its instants the block holds the signal of that instant (exactly the same value)
    np.testing.assert_array_equal(held[at_instant], force[at_instant])
    # between instants it keeps the value of the last instant, although F_c moves
    last = np.floor(k + 1e-9).astype(int)
    for i in np.nonzero(~at_instant)[0]:
        j = np.nonzero(at_instant & (np.floor(k + 1e-9).astype(int) == last[i]))[0][0]
        assert held[i] == held[j]
    hold = (t > D_STEP_S - 1e-9) & (t < D_STEP_S + ts - 1e-9)  # one hold interval
    assert np.ptp(force[hold]) > 0.05 and np.ptp(held[hold]) == 0.0  # F_c moves, held not


def test_algebraic_loop_is_an_error_naming_its_signals(fmus):
    paths, _ = fmus
    # magnet.F_y depends on magnet.h (direct feedthrough): feeding it back is a loop
    system = System(fmus={"magnet": paths["Magnet"]}, connections=[("magnet.F_y", "magnet.h")])
    with pytest.raises(ParameterError, match=r"algebraic loop.*magnet\.(h|F_y).*magnet\.(F_y|h)"):
        run(system, 0.1, progress=False)


def test_bad_connection_name_lists_close_matches(fmus):
    paths, _ = fmus
    system = component_system(paths)
    system.connections[9] = ("tissue.F_nn", "capsule.F_n")
    with pytest.raises(ParameterError, match=r"'tissue\.F_nn'.*close matches: tissue\.F_n"):
        run(system, 0.1, progress=False)
    system = component_system(paths)
    system.connections[0] = ("capsule.delta", "tissue.dleta")
    with pytest.raises(ParameterError, match=r"'tissue\.dleta'.*tissue\.delta"):
        run(system, 0.1, progress=False)


def test_yaml_system_and_hdf5(fmus, tmp_path):
    paths, _ = fmus
    text = f"""
fmus: {{plant: {paths['Plant']}}}
inputs:
  plant.H: 0.026
connections:
  - [controller.D, plant.D]
blocks:
  - class: lapcam.pipeline.cosim_blocks:ProportionalForceController
    name: controller
    sample_time_s: 0.01
    force_input: plant.F_c
    set_point_N: 1.5
    gain_m_per_N: 0.002
run: {{stop_time_s: 0.2}}
"""
    (tmp_path / "s.yaml").write_text(text)
    system = System.from_yaml(tmp_path / "s.yaml")
    r = run(system, system.run_settings["stop_time_s"], progress=False)
    assert isinstance(r, CosimResult)
    # the controller lowers F_c from 2.0 N towards its set point 1.5 N by raising D
    assert r["controller.D"][-1] > 0.010 and r["plant.F_c"][-1] < 1.95
    # D applied to the plant is the controller's held output
    np.testing.assert_array_equal(r["plant.D"], r["controller.D"])
    path = r.to_hdf5(tmp_path / "out" / "cosim.h5")
    with h5py.File(path) as f:
        assert list(f)[0] == "time_s"
        assert f["plant.F_c"].attrs["unit"] == "N" and f["controller.D"].attrs["unit"] == "m"
        np.testing.assert_array_equal(f["plant.F_c"][:], r["plant.F_c"])
    assert r.plot(tmp_path / "out" / "signals.png").stat().st_size > 1000


# ---- robustness: refused trial states, stuck solves (issue 4) ---------------------------------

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


@pytest.fixture(scope="module")
def tiny_fmus(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_fmus")
    return {m.name: export_fmu(m, out) for m in _tiny_models()}


def test_a_refused_trial_state_shrinks_the_step_instead_of_aborting(tiny_fmus):
    """The lag's reference steps 0 -> 0.9 m at t = 0.1 s (a breakpoint). The solution rises
    monotonically to 0.9^(1/3) = 0.965 m, inside the sink's input range [-1, 1] m. At x = 0
    the lag's Jacobian is 0 (d(x^3)/dx), so Newton's first iterate after the jump is an
    explicit step, x ~ h k 0.9 >> 1 m for any step above 1e-7 s: the Sink FMU refuses that
    trial input (fmi3Error), which must only shrink the step, not abort the run."""
    from scipy.integrate import solve_ivp

    def r_of_t(t):
        return 0.0 if t < 0.1 else 0.9
    r_of_t.breakpoints_s = (0.1,)
    system = System(fmus={"lag": tiny_fmus["Lag"], "sink": tiny_fmus["Sink"]},
                    connections=[("lag.y", "sink.u")], inputs={"lag.r": r_of_t})
    res = run(system, 0.2, output_interval_s=0.005, rtol=1e-8, progress=False)
    # the path under test was taken (else the test proves nothing)
    assert res.stats["refused_trial_states"] > 0
    # independent reference: scipy's Radau on the same ODE after the step (x = 0 before it)
    t = res.time_s
    after = t >= 0.1
    ref = solve_ivp(lambda tt, xx: 1e7 * (0.9 - xx ** 3), (0.1, 0.2), [0.0], method="Radau",
                    t_eval=t[after], rtol=1e-11, atol=1e-13,
                    jac=lambda tt, xx: [[-3e7 * xx[0] ** 2]])
    np.testing.assert_array_equal(res["lag.y"][~after], 0.0)
    # rtol 1e-8 with atol 1e-8 x nominal (1 m): 1e-6 m leaves a margin of 100 for the
    # local errors accumulated over the transient
    np.testing.assert_allclose(res["lag.y"][after], ref.y[0], rtol=0, atol=1e-6)
    assert res["lag.y"][-1] == pytest.approx(0.9 ** (1 / 3), rel=1e-6)  # steady: x^3 = r
    assert np.all(np.abs(res["sink.u"]) <= 1.0)


def test_a_stuck_solve_is_an_error_naming_t_and_the_cause(tiny_fmus):
    """x' = x^2 from x0 = 1 blows up at t = 1 s: the steps shrink to nothing there. The run
    must stop with a CosimError naming the time and why (no hang, no silent garbage)."""
    from lapcam.pipeline.cosim import CosimError
    system = System(fmus={"blow": tiny_fmus["Blow"]})
    with pytest.raises(CosimError) as info:
        run(system, 2.0, output_interval_s=0.1, rtol=1e-6, progress=False)
    message = str(info.value)
    import re
    t_named = float(re.search(r"t = ([0-9.eE+-]+) s", message).group(1))
    # where it blows up: within 1e-3 s of t = 1 s (x = 1/(1 - t) is 1e3 there, the solver's
    # relative error control cannot follow much further)
    assert abs(t_named - 1.0) < 1e-3, message
    assert re.search(r"cannot advance|collapsed", message), message       # what happened
    assert re.search(r"error test|refused|not finite|Newton", message), message  # why
