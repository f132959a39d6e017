"""Wall time of a cohort sweep with 1 and with 2 local dask workers, and the speed-up.

``--patients N`` takes the first N patients of the cohort file; a sampled cohort
(``cohort: {n_patients, seed, config}``) with fewer patients is sampled again with N patients,
the same seed and CohortConfig. ``--stop-time``/``--controllers`` shorten each run. The issue's
benchmark, 200 patients through cohort_small's 0.5 s wall step (experiments/cohort.yaml's
1800 runs of 2-3.5 s are a cluster's job)::

    .venv/bin/python benchmarks/bench_sweep.py --cohort experiments/cohort_small.yaml \
        --patients 200 --controllers default

Each timing is a fresh output folder (no resumed runs) and includes starting the local
cluster, shipping the FMUs and writing the outputs. Prints the wall times, runs per minute,
the per-run times, the machine's load average before each timing, the workers' CPU time
against their task wall time, and the speed-up (target >= 1.7x with 2 workers). Usage:

    .venv/bin/python benchmarks/bench_sweep.py [--patients 200] [--stop-time S]
        [--controllers default ...] [--cohort experiments/cohort.yaml] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from lapcam.pipeline.config import load_section
from lapcam.pipeline.scenarios.closed_loop import ClosedLoopConfig
from lapcam.pipeline.sweep.cohort import load_cohort
from lapcam.pipeline.sweep.config import VARIANTS, SweepConfig
from lapcam.pipeline.sweep.execute import run_sweep

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cohort", type=Path, default=ROOT / "experiments" / "cohort.yaml")
    ap.add_argument("--patients", type=int, default=200, help="patients (first N of the seed)")
    ap.add_argument("--stop-time", type=float, default=None,
                    help="simulated seconds per run (default: the scenarios' own)")
    ap.add_argument("--controllers", nargs="+", default=None, choices=VARIANTS,
                    help="controller variants (default: the cohort file's)")
    ap.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--params", type=Path, default=ROOT / "params.yaml")
    args = ap.parse_args()

    config = load_section(args.params, "sweep", SweepConfig)
    closed_loop = load_section(args.params, "closed_loop", ClosedLoopConfig)
    cohort = load_cohort(args.cohort)
    patients = cohort.patients[:args.patients]
    if len(patients) < args.patients:
        spec = yaml.safe_load(args.cohort.read_text()).get("cohort")
        if not isinstance(spec, dict):
            raise SystemExit(f"{args.cohort}: {len(cohort.patients)} patient files, fewer than "
                             f"--patients {args.patients}")
        from lapcam.pipeline.estimation.patients import CohortConfig, sample_cohort
        patients = tuple(sample_cohort(args.patients, spec.get("seed", 0),
                                       CohortConfig(**(spec.get("config") or {}))))
        print(f"{args.cohort.name} samples {len(cohort.patients)} patients: sampled "
              f"{args.patients} with its seed {spec.get('seed', 0)} and CohortConfig")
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
        from lapcam.pipeline.control.design_config import DesignConfig
        from lapcam.pipeline.estimation.config import EstimationConfig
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
        load = os.getloadavg()
        with tempfile.TemporaryDirectory(prefix=f"bench_sweep_{n}w_") as out:
            t0 = time.perf_counter()
            res = run_sweep(cohort, out, config=config, closed_loop=closed_loop,
                                  workers=n, progress=False, **retune)
            times[n] = time.perf_counter() - t0
            if res.n_failed:
                raise SystemExit(f"{res.n_failed} runs failed: {res.failures[:2]}")
            docs = [json.loads(p.read_text()) for p in Path(out, "runs").glob("*.json")]
            cpu = sum(d.get("cpu_time_s") or 0.0 for d in docs)
            task_wall = sum(d["wall_time_s"] for d in docs)
            per_run = np.array([d["wall_time_s"] for d in docs])
            est = [json.loads(p.read_text())["wall_time_s"]
                   for p in Path(out, "controllers").glob("*.json")]
            n_err = sum(1 for d in docs if d["row"].get("error"))
        # the workers' CPU time against their wall time: below 1 the workers waited for a core
        # (other processes on the machine), which no scheduler can turn into speed-up
        print(f"{n} worker(s): {times[n]:7.1f} s wall, {60 * n_runs / times[n]:6.1f} runs/min "
              f"(load average before: {load[0]:.2f}); runs: {task_wall:.1f} s wall in tasks, "
              f"{cpu:.1f} s CPU (CPU/task wall {cpu / task_wall:.2f}); per run "
              f"{np.percentile(per_run, 50):.2f} s median, {np.percentile(per_run, 95):.2f} s "
              f"95th pct, {per_run.max():.2f} s max; {n_err} error rows"
              + (f"; estimation+retune {np.mean(est):.2f} s mean over {len(est)}" if est
                 else ""), flush=True)
    if 1 in times:
        for n, t in times.items():
            if n != 1:
                print(f"speed-up {n} workers vs 1: {times[1] / t:.2f}x (target >= 1.7x for 2)")


if __name__ == "__main__":
    main()
