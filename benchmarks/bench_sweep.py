"""Wall time of a cohort sweep with 1 and with 2 local dask workers, and the speed-up.

The cohort of experiments/cohort.yaml is 200 patients; on this 2-core machine (the master runs
about real time) that is hours, so ``--patients N`` samples a smaller cohort with the same
seed and CohortConfig, and ``--stop-time``/``--controllers`` shorten each run. Each timing is a
fresh output folder (no resumed runs) and includes starting the local cluster. Prints the
wall times, runs per minute and the speed-up (target >= 1.7x with 2 workers). Usage:

    .venv/bin/python benchmarks/bench_sweep.py [--patients 200] [--stop-time S]
        [--controllers default ...] [--cohort experiments/cohort.yaml] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

from lapcam.pipeline import sweep
from lapcam.pipeline.closed_loop import ClosedLoopConfig
from lapcam.pipeline.config import load_section

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cohort", type=Path, default=ROOT / "experiments" / "cohort.yaml")
    ap.add_argument("--patients", type=int, default=200, help="patients (first N of the seed)")
    ap.add_argument("--stop-time", type=float, default=None,
                    help="simulated seconds per run (default: the scenarios' own)")
    ap.add_argument("--controllers", nargs="+", default=None, choices=sweep.VARIANTS,
                    help="controller variants (default: the cohort file's)")
    ap.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--params", type=Path, default=ROOT / "params.yaml")
    args = ap.parse_args()

    config = load_section(args.params, "sweep", sweep.SweepConfig)
    closed_loop = load_section(args.params, "closed_loop", ClosedLoopConfig)
    cohort = sweep.load_cohort(args.cohort)
    patients = cohort.patients[:args.patients]
    if len(patients) < args.patients:
        raise SystemExit(f"the cohort file has {len(cohort.patients)} patients, fewer than "
                         f"--patients {args.patients}; sample_cohort is seeded: raise n there")
    scenarios = cohort.scenarios
    if args.stop_time is not None:
        scenarios = tuple(dataclasses.replace(
            s, system={**s.system, "run": {**s.system.get("run", {}),
                                           "stop_time_s": args.stop_time}})
            for s in scenarios)
    cohort = dataclasses.replace(cohort, patients=patients, scenarios=scenarios,
                                 controllers=tuple(args.controllers or cohort.controllers))
    retune = {}
    if "retuned" in cohort.controllers:
        from lapcam.pipeline.controller_design import DesignConfig
        from lapcam.pipeline.estimation import EstimationConfig
        retune = {"estimation_config": load_section(args.params, "estimation",
                                                    EstimationConfig),
                  "design_config": load_section(args.params, "design", DesignConfig)}
    n_runs = len(patients) * len(scenarios) * len(cohort.controllers)
    print(f"cohort {args.cohort.name}: {len(patients)} patients x {len(scenarios)} scenarios "
          f"({', '.join(s.name for s in scenarios)}) x {len(cohort.controllers)} controllers "
          f"({', '.join(cohort.controllers)}) = {n_runs} runs; stop time "
          f"{args.stop_time if args.stop_time is not None else 'as in the scenarios'}")
    times = {}
    for n in args.workers:
        with tempfile.TemporaryDirectory(prefix=f"bench_sweep_{n}w_") as out:
            t0 = time.perf_counter()
            res = sweep.run_sweep(cohort, out, config=config, closed_loop=closed_loop,
                                  workers=n, progress=False, **retune)
            times[n] = time.perf_counter() - t0
            if res.n_failed:
                raise SystemExit(f"{res.n_failed} runs failed: {res.failures[:2]}")
            docs = [json.loads(p.read_text()) for p in Path(out, "runs").glob("*.json")]
            cpu = sum(d.get("cpu_time_s") or 0.0 for d in docs)
            task_wall = sum(d["wall_time_s"] for d in docs)
        # the workers' CPU time against their wall time: below 1 the workers waited for a core
        # (other processes on the machine), which no scheduler can turn into speed-up
        print(f"{n} worker(s): {times[n]:7.1f} s wall, {60 * n_runs / times[n]:6.1f} runs/min; "
              f"runs: {task_wall:.1f} s wall in tasks, {cpu:.1f} s CPU "
              f"(CPU/task wall {cpu / task_wall:.2f})")
    if 1 in times:
        for n, t in times.items():
            if n != 1:
                print(f"speed-up {n} workers vs 1: {times[1] / t:.2f}x (target >= 1.7x for 2)")


if __name__ == "__main__":
    main()
