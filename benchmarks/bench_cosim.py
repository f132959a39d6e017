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
deviation of F_c at the 10 ms instants over the run.  Usage:
    .venv/bin/python benchmarks/bench_cosim.py [--stop-time 10] [--rtol 1e-6 [1e-4 ...]]
        [--native-rtol 1e-6] [--methods radau bdf] [--no-native]
"""

import argparse
import math
import time

import casadi as ca
import numpy as np

from lapcam.models.plant import build_plant
from lapcam.pipeline.cosim import System
from lapcam.pipeline.cosim_blocks import ProportionalForceController


def native(stop, rtol, linear_solver=None):
    plant = build_plant()
    ctrl = ProportionalForceController(force_input="plant.F_c")
    dt = ctrl.sample_time_s
    integ = ca.integrator("bench", "cvodes", {"x": plant.x, "u": plant.u, "p": plant.p,
                                              "ode": plant.ode}, 0.0, dt,
                          {"abstol": rtol, "reltol": rtol,  # states scaled to nominal 1
                           **({"linear_solver": linear_solver} if linear_solver else {})})
    out = plant.function()
    x, p = plant.x0(), plant.p0()
    iF = plant.index("outputs", "plant.F_c")
    F_c = []
    started = time.perf_counter()
    for k in range(int(round(stop / dt))):
        t = k * dt
        H = 0.026 if t < 1.0 else 0.030
        x_s = 0.01 * (min(max(t, 0.5), 2.5) - 0.5)
        u0 = np.array([0.010, x_s, 0.0, H])
        F = float(out(x, u0, p)[1][iF])
        D = ctrl.step(t, {"plant.F_c": F})["controller.D"]
        x = np.array(integ(x0=x, p=p, u=np.array([D, x_s, 0.0, H]))["xf"]).ravel()
        F_c.append(F)
    return time.perf_counter() - started, np.array(F_c)


def run_master(path, stop, rtol, method):
    """``cosim.run`` with the master's solver chosen (radau or bdf)."""
    from lapcam.pipeline.cosim_engine import Master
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
    args = ap.parse_args()
    stop = args.stop_time
    times, series = {}, {}
    for rtol in args.rtol:
        for method in args.methods:
            for label, path, sig in (("master, 3 FMUs", "experiments/systems/components.yaml",
                                      "tissue.F_n"),
                                     ("master, Plant FMU", "experiments/systems/plant.yaml",
                                      "plant.F_c")):
                label = f"{label} ({method}, rtol {rtol:g})"
                r = run_master(path, stop, rtol, method)
                times[label] = r.stats["wall_time_s"]
                series[label] = np.asarray(r[sig])
                st = r.stats
                print(f"{label:40s} {times[label]:8.2f} s wall for {stop:g} s  (steps "
                      f"{st['steps']}, rejected {st['rejected_steps']}, rhs {st['rhs_calls']}, "
                      f"Jacobians {st['jacobians']} taking {st['jacobian_time_s']:.2f} s, LU "
                      f"{st['lu_factorizations']}, restarts {st['restarts']}); final F_c "
                      f"{series[label][-1]:.6f} N", flush=True)
    native_rtol = args.native_rtol if args.native_rtol is not None else args.rtol[0]
    F_ref = None
    for label, ls in (() if args.no_native else
                      (("native (lapacklu)", "lapacklu"), ("native (default)", None))):
        t_n, F = native(stop, native_rtol, ls)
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
