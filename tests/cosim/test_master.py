"""The co-simulation master end to end: three connected FMUs == the composed Plant FMU ==
CasADi-native integration of the composed model; block outputs held and as trajectories;
algebraic loops and bad names; refused trial states and stuck solves.

The FMUs are the pipeline's, the tiny ones exported once per test run (fixtures in conftest.py).
"""

import re

import numpy as np
import pytest

from lapcam.models.base import simulate
from lapcam.models.errors import ParameterError
from lapcam.pipeline.cosim import CosimError, SampleHold, System, run


def test_components_equal_plant_fmu_and_native(fmus, scenario):
    sc = scenario
    paths, plant = fmus
    rtol = 1e-8
    comp = run(sc.component_system(paths), sc.STOP_S, output_interval_s=0.01, rtol=rtol,
               record=["tissue.F_n", "capsule.delta", "magnet.h", "tissue.F_x"],
               progress=False)
    single = run(System(fmus={"plant": paths["Plant"]}, inputs={"plant.D": sc.d_of_t}),
                 sc.STOP_S, output_interval_s=0.01, rtol=rtol,
                 record=["plant.F_c", "plant.delta", "plant.h", "plant.F_x"], progress=False)
    t = comp.time_s
    native = simulate(plant, t, lambda tt: np.array([sc.d_of_t(tt), 0.0, 0.0, 0.026]))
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


class ArmStep:
    """Commands D1 from D_STEP_S on to a robot arm and hands the master the arm's position as
    its trajectory until the next sample (a block output that is a function of time)."""

    def __init__(self, sc):
        from lapcam.pipeline.control.arm import Arm
        self.name, self.sample_time_s, self.inputs, self.outputs = "cmd", 0.01, (), ("cmd.D",)
        self.d_of_t = sc.d_of_t
        self.arm = Arm(name="cmd_arm", command_input="cmd.D_cmd", D0_m=sc.D0_M)

    def reset(self):
        self.arm.reset()

    def step(self, t_s, inputs):
        self.arm.step(t_s, {"cmd.D_cmd": self.d_of_t(t_s)})
        return {"cmd.D": self.arm.trajectory()[0]}


def arm_step_D(sc, t):
    """The arm's step response from D0 to D1 at D_STEP_S (textbook closed form, 4 Hz, zeta
    0.8; its peak speed, 19 mm/s, stays below the 30 mm/s limit)."""
    wn, zeta = 2 * np.pi * 4.0, 0.8
    wd, s = wn * np.sqrt(1 - zeta ** 2), np.maximum(np.asarray(t) - sc.D_STEP_S, 0.0)
    return sc.D0_M + (sc.D1_M - sc.D0_M) * (1 - np.exp(-zeta * wn * s)
                                            * (np.cos(wd * s) + zeta * wn / wd * np.sin(wd * s)))


def test_a_block_trajectory_drives_the_fmus_continuously(fmus, scenario):
    """A block output given as a function of time (the arm's motion between samples) reaches
    the FMUs at every solver stage: three FMUs == Plant FMU == native integration with the
    arm's closed-form D(t), to 1e-4."""
    sc = scenario
    paths, plant = fmus
    rtol = 1e-8
    comp = run(System(**{**sc.component_system(paths, "cmd.D").__dict__,
                         "blocks": [ArmStep(sc)]}),
               sc.STOP_S, output_interval_s=0.01, rtol=rtol, record=["tissue.F_n", "cmd.D"],
               progress=False)
    single = run(System(fmus={"plant": paths["Plant"]}, connections=[("cmd.D", "plant.D")],
                        blocks=[ArmStep(sc)]), sc.STOP_S, output_interval_s=0.01, rtol=rtol,
                 record=["plant.F_c"], progress=False)
    np.testing.assert_allclose(comp["cmd.D"], arm_step_D(sc, comp.time_s), rtol=0, atol=1e-12)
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
    x, p0, out = np.r_[plant.x0(), 1e3 * sc.D0_M, 0.0], plant.p0(), plant.function()
    iF, nx = plant.index("outputs", "plant.F_c"), plant.x.numel()
    F_native = []
    for tk in t:
        F_native.append(float(out(x[:nx], [1e-3 * x[nx], 0.0, 0.0, 0.026], p0)[1][iF]))
        x = np.array(integ(x0=x, p=p0, u=[sc.d_of_t(tk), 0.0, 0.0, 0.026])["xf"]).ravel()
    F_native = np.array(F_native)
    assert F_native[-1] < 1.75              # the capsule sank out with the arm
    scale = np.max(np.abs(F_native))
    np.testing.assert_allclose(comp["tissue.F_n"], F_native, rtol=0, atol=1e-4 * scale)
    np.testing.assert_allclose(single["plant.F_c"], F_native, rtol=0, atol=1e-4 * scale)


def test_sample_and_hold_changes_only_at_its_instants(fmus, scenario):
    sc = scenario
    paths, _ = fmus
    ts = 0.05
    system = System(fmus={"plant": paths["Plant"]}, inputs={"plant.D": sc.d_of_t},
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
    hold = (t > sc.D_STEP_S - 1e-9) & (t < sc.D_STEP_S + ts - 1e-9)  # one hold interval
    assert np.ptp(force[hold]) > 0.05 and np.ptp(held[hold]) == 0.0  # F_c moves, held not


def test_algebraic_loop_is_an_error_naming_its_signals(fmus):
    paths, _ = fmus
    # plant.h (the gap, m) depends on plant.D (m) directly (direct feedthrough): feeding it
    # back is a loop (a loop through different units is a unit error first)
    system = System(fmus={"plant": paths["Plant"]}, connections=[("plant.h", "plant.D")])
    with pytest.raises(ParameterError, match=r"algebraic loop.*plant\.(h|D).*plant\.(D|h)"):
        run(system, 0.1, progress=False)


def test_bad_connection_name_lists_close_matches(fmus, scenario):
    sc = scenario
    paths, _ = fmus
    system = sc.component_system(paths)
    system.connections[9] = ("tissue.F_nn", "capsule.F_n")
    with pytest.raises(ParameterError, match=r"'tissue\.F_nn'.*close matches: tissue\.F_n"):
        run(system, 0.1, progress=False)
    system = sc.component_system(paths)
    system.connections[0] = ("capsule.delta", "tissue.dleta")
    with pytest.raises(ParameterError, match=r"'tissue\.dleta'.*tissue\.delta"):
        run(system, 0.1, progress=False)


# ---- robustness: refused trial states, stuck solves ----------------------------------------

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
    system = System(fmus={"blow": tiny_fmus["Blow"]})
    with pytest.raises(CosimError) as info:
        run(system, 2.0, output_interval_s=0.1, rtol=1e-6, progress=False)
    message = str(info.value)
    t_named = float(re.search(r"t = ([0-9.eE+-]+) s", message).group(1))
    # where it blows up: within 1e-3 s of t = 1 s (x = 1/(1 - t) is 1e3 there, the solver's
    # relative error control cannot follow much further)
    assert abs(t_named - 1.0) < 1e-3, message
    assert re.search(r"cannot advance|collapsed", message), message       # what happened
    assert re.search(r"error test|refused|not finite|Newton", message), message  # why
