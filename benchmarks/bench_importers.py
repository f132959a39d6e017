"""Plant.fmu in the importers users pick: FMPy's model exchange, FMPy's co-simulation at a fixed
communication step (CVODE inside the FMU), and lapcam's master (`lapcam cosim`, Radau on model
exchange), on the same inputs in one run: wall and CPU time and the largest difference of the
contact force F_c from a tight reference (the master at --reference-rtol). With --phases, FMPy
CS's CPU time per communication step at rest, across the gap step and during the ramp
(docs/fmi_tools.md). CPU time is this process's (every engine runs in it, single-threaded):
on a shared machine it is the figure that does not depend on the other jobs.

The inputs (2 s): the stator gap D at 10 mm (rest), stepping to 12 mm at 0.5 s (the gap step),
back to 10 mm on a smooth ramp (smoothstep, C1) from 1.0 s to 1.5 s, held to 2 s; x_s = psi_s
= 0, H = 26 mm. The ramp is a table sampled every 5 ms that all three interpolate linearly; FMPy
sets it at the communication points (FMPy CS holds it over each step, as every importer without
input derivatives does), the master at every solver step.

    .venv/bin/python benchmarks/bench_importers.py --fmu fmus/Plant.fmu [--fmu other/Plant.fmu]
        [--stop-time 2] [--step 1e-3] [--rtol 1e-8] [--reference-rtol 1e-10]
        [--engines fmpy-me fmpy-cs master] [--phases]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import fmpy
import numpy as np
from lapcam.pipeline.cosim import System, run
from lapcam.pipeline.cosim.system_file import TimeFunction

ROOT = Path(__file__).resolve().parents[1]
STEP_TIME_S, RAMP_S = 0.5, (1.0, 1.5)
D_REST_M, D_STEPPED_M, H_M = 0.010, 0.012, 0.026
RAMP_SAMPLE_S = 0.005
#: the phases whose cost per communication step --phases prints: [from, to) in s
PHASES = {"rest": (0.2, 0.5), "step": (0.5, 0.51), "after step": (0.51, 1.0),
          "ramp": RAMP_S}


def _ramp_table() -> tuple[np.ndarray, np.ndarray]:
    """(times [s], D [m]) of the ramp's samples, from the step to the end of the ramp."""
    t0, t1 = RAMP_S
    ts = np.concatenate([[STEP_TIME_S], np.arange(t0, t1 + RAMP_SAMPLE_S / 2, RAMP_SAMPLE_S)])
    s = np.clip((ts - t0) / (t1 - t0), 0.0, 1.0)
    return ts, D_STEPPED_M + (D_REST_M - D_STEPPED_M) * s * s * (3 - 2 * s)


def gap(t: float) -> float:
    """The stator gap D(t) [m] of the scenario."""
    if t < STEP_TIME_S:
        return D_REST_M
    ts, ds = _ramp_table()
    return float(np.interp(t, ts, ds))


def fmpy_input(stop_s: float) -> np.ndarray:
    """The inputs as FMPy takes them: a structured array (a repeated time is a jump)."""
    ts, ds = _ramp_table()
    times = np.concatenate([[0.0, STEP_TIME_S], ts, [stop_s]])
    values = np.concatenate([[D_REST_M, D_REST_M], ds, [ds[-1]]])
    signal = np.zeros(len(times), dtype=[("time", float), ("plant.D", float), ("plant.x_s", float),
                                         ("plant.psi_s", float), ("plant.H", float)])
    signal["time"], signal["plant.D"], signal["plant.H"] = times, values, H_M
    return signal


def master_system(fmu: Path) -> System:
    ts, _ = _ramp_table()
    return System(fmus={"plant": str(fmu)},
                  inputs={"plant.D": TimeFunction(gap, (STEP_TIME_S, *ts[1:]), "bench gap"),
                          "plant.x_s": TimeFunction(lambda t: 0.0, (), "0", True),
                          "plant.psi_s": TimeFunction(lambda t: 0.0, (), "0", True),
                          "plant.H": TimeFunction(lambda t: H_M, (), str(H_M), True)})


def run_master(fmu: Path, stop_s: float, step_s: float, rtol: float):
    started, cpu = time.perf_counter(), time.process_time()
    result = run(master_system(fmu), stop_s, output_interval_s=step_s, rtol=rtol,
                 record=["plant.F_c"], progress=False)
    return (time.perf_counter() - started, time.process_time() - cpu, result.time_s,
            result["plant.F_c"], None)


def run_fmpy(fmu: Path, stop_s: float, step_s: float, rtol: float, interface: str):
    """FMPy's simulate_fmu; with co-simulation ``step_s`` is the communication step."""
    finished = []

    def step_finished(t, _recorder):
        finished.append((t, time.process_time()))
        return True

    started, cpu = time.perf_counter(), time.process_time()
    result = fmpy.simulate_fmu(str(fmu), fmi_type=interface, stop_time=stop_s,
                               output_interval=step_s, relative_tolerance=rtol,
                               input=fmpy_input(stop_s), output=["plant.F_c"],
                               step_finished=step_finished)
    return (time.perf_counter() - started, time.process_time() - cpu, result["time"],
            result["plant.F_c"], np.array(finished))


def phase_costs(finished: np.ndarray) -> dict[str, float]:
    """Mean CPU time [ms] of a communication step ending in each phase of PHASES."""
    t, clock = finished[1:, 0], np.diff(finished[:, 1])
    return {name: 1e3 * float(np.mean(clock[(t > a + 1e-12) & (t <= b + 1e-12)]))
            for name, (a, b) in PHASES.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fmu", type=Path, action="append", required=True,
                        help="a Plant.fmu (repeat for several: the bed's and the layer's)")
    parser.add_argument("--stop-time", type=float, default=2.0)
    parser.add_argument("--step", type=float, default=1e-3,
                        help="communication step and output interval [s]")
    parser.add_argument("--rtol", type=float, default=1e-8)
    parser.add_argument("--reference-rtol", type=float, default=1e-10)
    parser.add_argument("--engines", nargs="+", default=["fmpy-me", "fmpy-cs", "master"],
                        choices=["fmpy-me", "fmpy-cs", "master"])
    parser.add_argument("--phases", action="store_true",
                        help="FMPy CS's wall time per communication step by phase")
    args = parser.parse_args(argv)
    engines = {"fmpy-me": ("FMPy ME", lambda f: run_fmpy(f, args.stop_time, args.step, args.rtol,
                                                          "ModelExchange")),
               "fmpy-cs": (f"FMPy CS ({args.step * 1e3:g} ms)",
                           lambda f: run_fmpy(f, args.stop_time, args.step, args.rtol,
                                              "CoSimulation")),
               "master": ("lapcam master", lambda f: run_master(f, args.stop_time, args.step,
                                                                args.rtol))}
    rows = []
    for fmu in args.fmu:
        ref_wall, _, ref_t, ref_f, _ = run_master(fmu, args.stop_time, args.step / 2,
                                               args.reference_rtol)
        print(f"{fmu}: reference (master, rtol {args.reference_rtol:g}) {ref_wall:.1f} s, "
              f"F_c {ref_f.min():.4f} to {ref_f.max():.4f} N", flush=True)
        for key in args.engines:
            label, runner = engines[key]
            wall, cpu, t, force, finished = runner(fmu)
            if abs(t[-1] - args.stop_time) > 1e-9:
                raise SystemExit(f"{fmu}: {label} stopped at t = {t[-1]} s")
            difference = np.abs(force - np.interp(t, ref_t, ref_f))
            # before the ramp the input is constant between its jumps, the same for an
            # importer that holds it over a step: the difference there is the solvers'
            error = float(np.max(difference))
            before_ramp = float(np.max(difference[t < RAMP_S[0]]))
            rows.append((str(fmu), label, wall, cpu, error, before_ramp))
            print(f"  {label}: wall {wall:.2f} s, CPU {cpu:.2f} s, max |dF_c| {error:.3g} N "
                  f"({before_ramp:.3g} N before the ramp)", flush=True)
            if args.phases and key == "fmpy-cs":
                costs = phase_costs(finished)
                print("    CPU per communication step [ms]: " +
                      ", ".join(f"{name} {ms:.2f}" for name, ms in costs.items()), flush=True)
    print(f"\n| FMU | engine (rtol {args.rtol:g}) | wall [s] for {args.stop_time:g} s | CPU [s] | "
          f"max abs(dF_c) [N] vs master at rtol {args.reference_rtol:g} | before the ramp |")
    print("|---|---|---|---|---|---|")
    for fmu, label, wall, cpu, error, before_ramp in rows:
        print(f"| {fmu} | {label} | {wall:.2f} | {cpu:.2f} | {error:.2g} | {before_ramp:.2g} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
