"""The fastest oscillatory modes of the co-simulation's Jacobian part-way through a run: what
limits the master's step size on a tissue model (the capsule's bounce on the contact).

    .venv/bin/python benchmarks/contact_modes.py SYSTEM_OR_SCENARIO_FILE [...] [--at 0.6]

Each file is run with the master to ``--at`` seconds; the Jacobian there is taken whole and its
eigenvalues printed: the largest magnitude, the fastest oscillatory modes (imaginary part in
rad/s, damping ratio) and the states that carry the fastest mode. For the layer, give a scenario
whose system names a layer Plant.fmu (`lapcam fmus --params P`, P with
`tissue.model: layer`).
"""

from __future__ import annotations

import argparse

import numpy as np
from lapcam.pipeline.cosim import System
from lapcam.pipeline.cosim.master import Master


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--at", type=float, default=0.6, help="time of the Jacobian [s]")
    args = parser.parse_args()
    for file in args.files:
        master = Master(System.from_yaml(file), rtol=1e-6)
        try:
            master.simulate(args.at, 0.01, None, False)
            solver = master.integration.solver
            J = master.jacobians.jacobian(solver.t, solver.y).toarray()
            names = [v.name for f, _, _ in master.evaluator.layout for v in f.states]
        finally:
            master.close()
        w, V = np.linalg.eig(J)
        oscillating = sorted(((abs(x.imag), -x.real / abs(x), k) for k, x in enumerate(w)
                              if abs(x.imag) > 1.0), reverse=True)
        print(f"{file} at t = {solver.t:.3g} s: |lambda| max {np.abs(w).max():.3g} 1/s")
        print("  fastest oscillatory modes (rad/s, damping ratio): " + ", ".join(
            f"{a:.3g} ({z:.2f})" for a, z, _ in oscillating[:6:2]))
        if oscillating:
            k = oscillating[0][2]
            top = np.argsort(-np.abs(V[:, k]))[:3]
            print("  the fastest carried by: " + ", ".join(names[i] for i in top))


if __name__ == "__main__":
    main()
