"""Compute time of the insertion-test estimation per patient (under 0.5 s).

Simulates the insertion window of each patient (the truth, not timed), then times the
estimation alone (force calibration, Gauss-Newton fit with exact sensitivities, intervals,
wall): wall-clock and process CPU time, first patient (CasADi functions built) separately.
Run: ``.venv/bin/python benchmarks/bench_estimation.py [N_PATIENTS] [SEED]``.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from lapcam.pipeline.config import load_section
from lapcam.pipeline.estimation.config import EstimationConfig
from lapcam.pipeline.estimation.estimator import estimate_from_window, window_model
from lapcam.pipeline.estimation.insertion import measure_window
from lapcam.pipeline.estimation.patients import sample_cohort


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    n = int(argv[0]) if argv else 10
    seed = int(argv[1]) if len(argv) > 1 else 0
    config = load_section("params.yaml", "estimation", EstimationConfig)
    t0 = time.perf_counter()
    window_model(config)
    build_s = time.perf_counter() - t0
    patients = sample_cohort(n, seed, config.cohort_config())
    windows, sim = [], []
    for p in patients:
        t0 = time.perf_counter()
        windows.append(measure_window(p, config))
        sim.append(time.perf_counter() - t0)
    wall, cpu, iters = [], [], []
    for p, w in zip(patients, windows):
        t0, c0 = time.perf_counter(), time.process_time()
        r = estimate_from_window(w, config, p.name)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        iters.append(r.iterations)
    wall, cpu = np.array(wall), np.array(cpu)
    print(f"estimator CasADi functions built once: {build_s:.3f} s")
    print(f"truth window simulation (not part of the estimate): mean {np.mean(sim):.2f} s, "
          f"max {np.max(sim):.2f} s per patient")
    print(f"estimation over {n} patients (window {config.window_s:g} s, "
          f"{config.n_samples} samples): wall mean {wall.mean():.4f} s, max {wall.max():.4f} s; "
          f"CPU mean {cpu.mean():.4f} s, max {cpu.max():.4f} s; Gauss-Newton iterations "
          f"{min(iters)}-{max(iters)}")
    print(f"spec < 0.5 s per patient: {'met' if wall.max() < 0.5 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
