"""How one FE capsule run's time grows as the surface mesh is refined: the law behind the FE
stage's cost estimate (``lapcam.models.fe.study.run_cost``, refused above 1000 times the
defaults' work).

    .venv/bin/python benchmarks/bench_fe_mesh.py [H_SURFACE_M ...]   # default 5e-4 2.5e-4 1.25e-4

A 4 mm slide at 2 N and 50 mm/s after a 0.2 s press (Table I, 2 N; 30 mm wall): for each element
size the kernel's build and the run are timed apart, and the run's work units (strip nodes^2
x steps) printed beside them.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

from lapcam.models.fe.config import FEConfig
from lapcam.models.fe.material import ContinuumChain
from lapcam.models.fe.study import MAX_EXTENT, CapsuleRun, KernelCache, run_cost, \
    simulate_capsule
from lapcam.models.parameters import table1


def main(sizes: list[float]) -> None:
    config = FEConfig()
    chain = table1()[2.0]
    material = ContinuumChain.from_specimen(chain, config.specimen_height_m, config.nu)
    for h in sizes:
        disc = replace(config.discretisation(), h_surface_m=h)
        run = CapsuleRun("linear_speed", 2.0, 0.05, chain, "kNs_per_m", thickness_m=0.030,
                         indentation_s=0.2, travel_m=0.004)
        reach = 2 * MAX_EXTENT * run.radius_m + 0.002
        kernels = KernelCache()
        t0 = time.perf_counter()
        kernels.get(run.thickness_m, disc, config.nu, run.travel_m + reach, reach)
        t1 = time.perf_counter()
        simulate_capsule(run, material, disc, kernels)
        t2 = time.perf_counter()
        work, matrix_bytes = run_cost(run, disc)
        print(f"h_surface_m {h:.4g} m: kernel {t1 - t0:.2f} s, run {t2 - t1:.2f} s, "
              f"work {work:.3g} (strip nodes^2 x steps), strip matrix {matrix_bytes / 2**20:.3g} "
              f"MiB", flush=True)


if __name__ == "__main__":
    main([float(a) for a in sys.argv[1:]] or [5e-4, 2.5e-4, 1.25e-4])
