"""Pan torque of the layer model against the bed's pan slices (a script, not a test).

There is no continuum reference for the pan motion yet (the 3-D FE study is to come), so the
layer's torque is compared with the bed's, the model every pan figure so far rests on. Both on
the Plant's grid (2 pan slices at l = +-L/4, contact smoothed over 100 Pa), each pressed to the
same normal force at rest from its static state on a 26 mm wall, then yawed at a constant rate
(no sliding) for 1 s, CasADi-native CVODES at rtol 1e-7. Reported: the settled torque (mean over
the last 10 % of the run) and the normal force, per chain row and yaw rate. The Coulomb part of
the torque is mu F_n mean|l|, the same on both; what differs is the pressure drag of each slice's
moving contact, where the layer's shallower, stiffer contact ploughs less.

Usage: .venv/bin/python benchmarks/layer_pan_torque.py
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from lapcam.models.base import simulate
from lapcam.models.parameters import table1
from lapcam.models.plant import default_plant_tissue
from lapcam.models.tissue import build_tissue
from lapcam.models.tissue import static_state as bed_static
from lapcam.models.tissue_layer import build_tissue_layer
from lapcam.models.tissue_layer import static_state as layer_static
from scipy.optimize import brentq

H_M = 0.026
FORCE_N = 2.0


def static_force(model, x, delta, extra):
    y = model.function()(x, [delta, 0.0, 0.0] + extra, model.p0())[1]
    return float(y[model.index("outputs", "tissue.F_n")])


def pan(model, x0, delta, extra, omega):
    t = np.linspace(0.0, 1.0, 201)
    out = simulate(model, t, lambda tt: [delta, 0.0, omega if tt > 0 else 0.0] + extra, x0=x0,
                   rtol=1e-7, atol=1e-9)
    tail = t >= 0.9
    return float(np.mean(out["tissue.T"][tail])), float(np.mean(out["tissue.F_n"][tail]))


def main() -> int:
    print(f"{'row':>5} {'omega':>6}  {'bed T [mN m]':>13} {'layer T [mN m]':>15} {'layer/bed':>9}"
          f"  {'bed F_n':>8} {'layer F_n':>9}")
    for load in (1.0, 2.0, 4.0):
        chain = table1()[load]
        bed_p = replace(default_plant_tissue("bed"), chain=chain)
        lay_p = replace(default_plant_tissue("layer"), chain=chain)
        bed, lay = build_tissue(bed_p), build_tissue_layer(lay_p)
        d_bed = brentq(lambda d: static_force(bed, bed_static(bed_p, d), d, []) - FORCE_N,
                       1e-5, 3e-3)
        d_lay = brentq(lambda d: static_force(lay, layer_static(lay_p, d, H_M), d, [H_M])
                       - FORCE_N, 1e-5, 2e-3)
        for omega in (0.5, 1.0, 3.0):
            Tb, Fb = pan(bed, bed_static(bed_p, d_bed), d_bed, [], omega)
            Tl, Fl = pan(lay, layer_static(lay_p, d_lay, H_M), d_lay, [H_M], omega)
            print(f"{load:5g} {omega:6g}  {Tb * 1e3:13.4f} {Tl * 1e3:15.4f} {Tl / Tb:9.3f}"
                  f"  {Fb:8.3f} {Fl:9.3f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
