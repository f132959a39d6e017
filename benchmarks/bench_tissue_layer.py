"""The layer model against the bed on the Plant's grid: states, cost per evaluation, Jacobian
structure and a CVODES run, side by side in one run (a script, not a test).

Also the Jacobian's evaluation and the co-simulation master's factorization of I - 1e-3 J
(pipeline/cosim/linalg.py: bordered-banded LU, SuperLU when there is no narrow band).
Both tissues as the Plant composes them (2 pan slices, contact smoothed over 100 Pa), the
Table I 2 N row: pressed at rest from their static states at about the same force (the bed
at 1 mm, the layer, stiffer, at 0.35 mm), then sliding at 20 mm/s
while panning at 0.5 rad/s, 3 s, CasADi-native CVODES at rtol 1e-6.

Usage: .venv/bin/python benchmarks/bench_tissue_layer.py
"""

from __future__ import annotations

import time
from dataclasses import replace

import casadi as ca
import numpy as np
import scipy.sparse as sp
from lapcam.models.base import simulate
from lapcam.models.parameters import table1
from lapcam.models.plant import PLANT_CONTACT_SMOOTHING_PA, default_plant_tissue
from lapcam.models.tissue import build_tissue
from lapcam.models.tissue import static_state as bed_static
from lapcam.models.tissue_layer import LAYER_PLANT_GRID, LayerTissueParams, build_tissue_layer
from lapcam.models.tissue_layer import static_state as layer_static
from lapcam.pipeline.cosim.linalg import BorderedBanded


def measure(name, model, x0, delta_m, extra_inputs):
    f = model.function()
    u = [delta_m, 0.02, 0.5] + extra_inputs
    p = model.p0()
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        f(x0, u, p)
    rhs_us = (time.perf_counter() - t0) / n * 1e6
    J = ca.jacobian(model.ode, model.x)
    Jf = ca.Function("J", [model.x, model.u, model.p], [J])
    t0 = time.perf_counter()
    for _ in range(20):
        Jv = Jf(x0, u, p)
    jac_ms = (time.perf_counter() - t0) / 20 * 1e3
    Js = sp.csr_matrix(Jv.sparse())
    Js.sum_duplicates()
    Js.sort_indices()
    lu = BorderedBanded(Js)                       # the co-simulation master's linear algebra
    A = sp.coo_matrix(sp.eye(Js.shape[0], format="csr") - 1e-3 * Js)
    t0 = time.perf_counter()
    for _ in range(20):
        lu.factor(A)
    lu_ms = (time.perf_counter() - t0) / 20 * 1e3
    t0 = time.perf_counter()
    out = simulate(model, np.linspace(0.0, 3.0, 301), lambda t: u, x0=x0, rtol=1e-6,
                   atol=1e-8)
    sim_s = time.perf_counter() - t0
    print(f"{name:18s} states {model.x.numel():4d}  rhs {rhs_us:7.1f} us  jacobian nnz "
          f"{J.nnz():6d} (eval {jac_ms:.2f} ms; master's LU {'banded' if lu.ok else 'SuperLU'} "
          f"{lu_ms:.2f} ms)  instructions {f.n_instructions():6d}  CVODES 3 s: {sim_s:5.2f} s  "
          f"F_n {out['tissue.F_n'][-1]:.3f} N  F_x {out['tissue.F_x'][-1]:.4f} N  "
          f"T {out['tissue.T'][-1] * 1e3:.3f} mN.m")


def main() -> int:
    chain = table1()[2.0]
    bed_p = replace(default_plant_tissue(), chain=chain)
    lay_p = LayerTissueParams(chain=chain, n_slices=2,
                              contact_smoothing_Pa=PLANT_CONTACT_SMOOTHING_PA, **LAYER_PLANT_GRID)
    t0 = time.perf_counter()
    layer = build_tissue_layer(lay_p)
    print(f"layer build (kernels at {len(lay_p.thickness_grid_m)} thicknesses): "
          f"{time.perf_counter() - t0:.1f} s")
    measure("bed", build_tissue(bed_p), bed_static(bed_p, 1e-3), 1e-3, [])
    measure("layer", layer, layer_static(lay_p, 0.35e-3, 0.026), 0.35e-3, [0.026])
    low = replace(lay_p, penalty_factor=1000.0)
    measure("layer, penalty 1e3", build_tissue_layer(low), layer_static(low, 0.35e-3, 0.026),
            0.35e-3, [0.026])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
