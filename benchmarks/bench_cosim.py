"""Wall time of a closed-loop-sized run: plant + 100 Hz proportional force controller on D.

Three ways, same scenario (experiments/systems/plant.yaml and components.yaml: the wall
thickens by 4 mm at 1 s, the stator moves 20 mm at 10 mm/s from 0.5 s):
1. the master with Capsule + PlantTissue + Magnet FMUs (fmus/ must hold them: `make fmus`
   and the PlantTissue export),
2. the master with the single Plant FMU,
3. CasADi-native CVODES on the composed model (lapcam.models.plant.build_plant), restarted at
   every 10 ms sample instant with the same zero-order-hold controller, in a Python loop.
Prints wall times, the ratios and the real-time factors, and the accuracy of each master run
against the native one at --native-rtol: F_c at the last sample instant and the largest
deviation of F_c at the 10 ms instants over the run.

``--arm``: the same systems with the robot arm between the controller and D
(experiments/systems/components_arm.yaml, plant_arm.yaml: the 100 Hz command drives the
2nd-order arm of docs/models.md 2.5, whose position reaches the plant as a continuous trajectory,
as a real arm's does, instead of a jump of D at every sample). Its native reference integrates
the plant with the arm's two states appended (D'' = w^2 (D_cmd - D) - 2 zeta w D', the command
held over each interval) and the stator ramp x_s(t) exact inside each interval, so it is the
same system as the master's; the arm's rate limit (30 mm/s) is never reached in this scenario
(the script checks).  Usage:
    .venv/bin/python benchmarks/bench_cosim.py [--stop-time 10] [--rtol 1e-6 [1e-4 ...]]
        [--native-rtol 1e-6] [--methods radau bdf] [--no-native] [--arm] [--repeat 5]
"""

import argparse
import math
import time

import casadi as ca
import numpy as np
from lapcam.models.plant import build_plant
from lapcam.pipeline.cosim import Master, ProportionalForceController, System


def _x_s(t):
    return 0.01 * (min(max(t, 0.5), 2.5) - 0.5)     # the systems' stator ramp [m]


def native(stop, rtol, linear_solver=None, arm=False):
    plant = build_plant()
    ctrl = ProportionalForceController(force_input="plant.F_c")
    dt = ctrl.sample_time_s
    opts = {"abstol": rtol, "reltol": rtol,  # states scaled to nominal 1
            **({"linear_solver": linear_solver} if linear_solver else {})}
    out = plant.function()
    x, p = plant.x0(), plant.p0()
    iF = plant.index("outputs", "plant.F_c")
    iD, ixs = plant.index("inputs", "plant.D"), plant.index("inputs", "plant.x_s")
    if arm:
        # the arm's states appended, in mm and mm/s (nominal 1 like the plant's); inside an
        # interval the input slot plant.D carries the held command and the x_s slot the
        # ramp's slope, x_s = x_s(t_k) + slope * tau with tau the time since t_k
        from lapcam.pipeline.control.arm import Arm
        a = Arm()
        D_mm, v_mm, tau = ca.SX.sym("arm_D_mm"), ca.SX.sym("arm_v_mm"), ca.SX.sym("tau")
        x_s0 = ca.SX.sym("x_s0")
        u_cmd = plant.u[iD]
        ode = ca.substitute(plant.ode, ca.vertcat(plant.u[iD], plant.u[ixs]),
                            ca.vertcat(1e-3 * D_mm, x_s0 + plant.u[ixs] * tau))
        ode = ca.vertcat(ode, v_mm, a.wn ** 2 * (1e3 * u_cmd - D_mm) - 2 * a.zeta * a.wn * v_mm,
                         1.0)
        integ = ca.integrator("bench_arm", "cvodes",
                              {"x": ca.vertcat(plant.x, D_mm, v_mm, tau), "u": plant.u,
                               "p": ca.vertcat(plant.p, x_s0), "ode": ode}, 0.0, dt, opts)
        x = np.concatenate([x, [1e3 * ctrl.D0, 0.0, 0.0]])
        max_rate = 0.0
    else:
        integ = ca.integrator("bench", "cvodes", {"x": plant.x, "u": plant.u, "p": plant.p,
                                                  "ode": plant.ode}, 0.0, dt, opts)
    nx = plant.x.numel()
    F_c = []
    started = time.perf_counter()
    for k in range(int(round(stop / dt))):
        t = k * dt
        H = 0.026 if t < 1.0 else 0.030
        D_now = 1e-3 * x[nx] if arm else 0.010
        u0 = np.array([D_now, _x_s(t), 0.0, H])
        F = float(out(x[:nx], u0, p)[1][iF])
        D = ctrl.step(t, {"plant.F_c": F})["controller.D"]
        if arm:
            slope = (_x_s(t + dt) - _x_s(t)) / dt    # the ramp's kinks are at instants
            x[nx + 2] = 0.0
            x = np.array(integ(x0=x, p=np.r_[p, _x_s(t)],
                               u=np.array([D, slope, 0.0, H]))["xf"]).ravel()
            max_rate = max(max_rate, 1e-3 * abs(x[nx + 1]))
        else:
            x = np.array(integ(x0=x, p=p, u=np.array([D, _x_s(t), 0.0, H]))["xf"]).ravel()
        F_c.append(F)
    wall = time.perf_counter() - started
    if arm and max_rate >= Arm().rate:
        raise SystemExit(f"the arm reached its rate limit ({max_rate:.4f} m/s at a sample): the "
                         f"native reference does not model the limit, so it differs")
    return wall, np.array(F_c)


def run_master(path, stop, rtol, method):
    """``cosim.run`` with the master's solver chosen (radau or bdf)."""
    master = Master(System.from_yaml(path), rtol=rtol, method=method)
    try:
        return master.simulate(stop, 0.01, None, False)
    finally:
        master.close()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--stop-time", type=float, default=10.0)
    ap.add_argument("--rtol", type=float, nargs="+", default=[1e-6],
                    help="master's relative tolerance(s); each is run and compared")
    ap.add_argument("--native-rtol", type=float, default=None,
                    help="tolerance of the native reference runs (default: the first --rtol)")
    ap.add_argument("--methods", nargs="+", default=["radau"], choices=["radau", "bdf"],
                    help="master's solver(s): radau (default, warm restarts) and/or bdf "
                         "(scipy's BDF restarted cold at every instant, the first version)")
    ap.add_argument("--no-native", action="store_true", help="skip the CasADi-native runs")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs per master configuration (after one warm-up run): the fastest "
                         "is reported with the median, since a shared or virtual machine's "
                         "speed varies from run to run")
    ap.add_argument("--arm", action="store_true",
                    help="the systems with the robot arm on D (components_arm.yaml, "
                         "plant_arm.yaml) and the native reference with the arm's states")
    args = ap.parse_args()
    suffix = "_arm" if args.arm else ""
    stop = args.stop_time
    times, series = {}, {}
    for rtol in args.rtol:
        for method in args.methods:
            for label, path, sig in (("master, 3 FMUs",
                                      f"experiments/systems/components{suffix}.yaml",
                                      "tissue.F_n"),
                                     ("master, Plant FMU",
                                      f"experiments/systems/plant{suffix}.yaml", "plant.F_c")):
                label = f"{label} ({method}, rtol {rtol:g})"
                if args.repeat > 1:
                    run_master(path, min(stop, 1.0), rtol, method)   # warm-up (compiled kernel)
                walls = []
                for _ in range(max(args.repeat, 1)):
                    r = run_master(path, stop, rtol, method)
                    walls.append(r.stats["wall_time_s"])
                times[label] = min(walls)
                series[label] = np.asarray(r[sig])
                st = r.stats
                spread = (f" (fastest of {len(walls)}, median {np.median(walls):.2f} s)"
                          if len(walls) > 1 else "")
                print(f"{label:40s} {times[label]:8.2f} s wall for {stop:g} s{spread}  (steps "
                      f"{st['steps']}, rejected {st['rejected_steps']}, rhs {st['rhs_calls']}, "
                      f"Jacobians {st['jacobians']} taking {st['jacobian_time_s']:.2f} s, LU "
                      f"{st['lu_factorizations']}, restarts {st['restarts']}); final F_c "
                      f"{series[label][-1]:.6f} N", flush=True)
    native_rtol = args.native_rtol if args.native_rtol is not None else args.rtol[0]
    F_ref = None
    for label, ls in (() if args.no_native else
                      (("native (lapacklu)", "lapacklu"), ("native (default)", None))):
        t_n, F = native(stop, native_rtol, ls, arm=args.arm)
        label = f"{label} rtol {native_rtol:g}"
        times[label] = t_n
        F_ref = F if F_ref is None else F_ref
        print(f"{label:40s} {t_n:8.2f} s wall; F_c at the last instant {F[-1]:.6f} N",
              flush=True)
    natives = [v for k, v in times.items() if k.startswith("native")]
    t_native = min(natives) if natives else math.nan
    for label, value in times.items():
        line = (f"{label:40s} ratio to fastest native {value / t_native:6.2f}   real-time "
                f"factor {stop / value:6.2f}x")
        if F_ref is not None and label in series:
            # the native F_c list holds the instants 0, dt, ..., stop - dt (before each step)
            ours = series[label][:len(F_ref)]
            line += (f"   F_c at {stop - 0.01:g} s {ours[-1] - F_ref[-1]:+.2e} N vs native, "
                     f"max |dF_c| {np.max(np.abs(ours - F_ref)):.2e} N")
        print(line)

if __name__ == "__main__":
    main()
