"""CPU cost of the operating envelope per patient (pipeline/control/envelope.py).

Runs ``wall_envelope`` on the first six patients of a sampled cohort's patient folder
(``lapcam estimation --cohort`` writes them: <out>/patients/*.yaml) with their one-slice
plants, or, with ``none``, only builds those plants; the difference of the two under
farm-bench is the envelope's cost:

    farm-bench -n 5 --vs 'python benchmarks/bench_envelope.py bed PATIENTS none' -- \\
        python benchmarks/bench_envelope.py bed PATIENTS envelope
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from lapcam.pipeline.control.design_config import DesignConfig
from lapcam.pipeline.control.envelope import wall_envelope
from lapcam.pipeline.estimation.insertion import plant_case
from lapcam.pipeline.estimation.patients import load_patients


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", choices=("bed", "layer"))
    parser.add_argument("patients", type=Path, help="a folder of patient files")
    parser.add_argument("what", choices=("envelope", "none"))
    args = parser.parse_args()
    config = replace(DesignConfig(), tissue_model=args.model)
    patients = load_patients(args.patients)[:6]
    # the build and the first steady-state solve are paid in both variants
    plant_case(patients[0].chain(), 1, args.model).static_force_N(0.0, 0.026)
    for p in patients:
        case = plant_case(p.chain(), 1, args.model)
        if args.what == "envelope":
            wall_envelope(case, p.wall_thickness_m, config)


if __name__ == "__main__":
    main()
