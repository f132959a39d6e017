"""The layer model (models/tissue_layer.py) against the FE study, run by run (a script, not a test).

For every capsule run of the FE's linear_speed, normal_force and thickness groups (both eta
readings; the thickness runs under the project's) the layer model is run as the FE was (press
by the normal force for 1 s, then the travel at the run's speed; a dead-weight rig) on the
Plant's and the Tissue FMU's grids, and its steady reference (models/tissue_layer_steady.py) is
solved; the settled depth and horizontal force are divided by the FE's (summary.csv of
`lapcam fe --out DIR`). The press at rest (0.5, 1, 2, 4, 6 N for 20 s) is run with the FE
(models/tissue_layer_fe.py) and the model: depth against time, ratio at every FE sample after
0.1 s. Writes runs.csv and indentation.csv into --out and prints the tables (the run behind
docs/models.md 2.10: benchmarks/results/tissue_layer_vs_fe_{runs,indentation}.csv).

Usage: .venv/bin/python benchmarks/tissue_layer_vs_fe.py --fe /tmp/fe_ref/summary.csv
       --out /tmp/layer_cmp [--grids plant fmu] [--readings kNs_per_m tau_s] [--no-rest]
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
from lapcam.models.errors import LapcamError
from lapcam.models.fe.config import FEConfig
from lapcam.models.fe.experiments import capsule_runs, load_chains
from lapcam.models.fe.study import KernelCache
from lapcam.models.parameters import chain_for_load, table1
from lapcam.models.tissue_layer import LAYER_FMU_GRID, LAYER_PLANT_GRID
from lapcam.models.tissue_layer_fe import (
    fe_indentation_rest,
    fe_row,
    indentation_rest,
    layer_params_for,
    read_fe_summary,
    settled,
    simulate_run,
)
from lapcam.models.tissue_layer_steady import delta_for_force

GRIDS = {"plant": LAYER_PLANT_GRID, "fmu": LAYER_FMU_GRID}
# the FE stage's indentation group (params.yaml fe.indentation_*; `lapcam fe --only
# indentation` writes the same comparison on fe.layer_grid into indentation.csv)
REST_FORCES = FEConfig().indentation_forces_N
REST_S = FEConfig().indentation_duration_s


def compare_runs(fe_summary: Path, grids, readings, config: FEConfig):
    fe_rows = read_fe_summary(fe_summary)
    runs = capsule_runs(config, load_chains(None, config),
                        ("linear_speed", "normal_force", "thickness"))
    rows = []
    for run in runs:
        if run.eta_reading not in readings:
            continue
        fe = fe_row(fe_rows, run.experiment, run.normal_force_N, run.speed_m_per_s,
                    run.thickness_m * 1e3)
        fe_d, fe_F = float(fe["depth_mm"]), float(fe["horizontal_force_N"])
        row = {"experiment": run.experiment, "eta_reading": run.eta_reading,
               "normal_force_N": run.normal_force_N, "speed_m_per_s": run.speed_m_per_s,
               "wall_thickness_mm": round(run.thickness_m * 1e3, 6), "fe_depth_mm": fe_d,
               "fe_horizontal_force_N": fe_F}
        try:
            ref = delta_for_force(layer_params_for(run), run.normal_force_N,
                                  run.speed_m_per_s, run.thickness_m)
            row["steady_depth_mm"] = ref.delta_m * 1e3
            row["steady_horizontal_force_N"] = ref.F_p_N + run.mu_dynamic * run.normal_force_N
        except LapcamError as exc:
            print(f"  steady reference of {run.experiment}/{run.label} failed: {exc}")
            row["steady_depth_mm"] = row["steady_horizontal_force_N"] = float("nan")
        row["steady_over_fe_depth"] = row["steady_depth_mm"] / fe_d
        row["steady_over_fe_horizontal"] = row["steady_horizontal_force_N"] / fe_F
        for name in grids:
            t0 = time.perf_counter()
            try:
                st = settled(run, simulate_run(run, layer_params_for(run, **GRIDS[name])))
                d, F = st["depth_mm"], st["horizontal_force_N"]
            except RuntimeError as exc:            # CVODES failure: reported, not hidden
                print(f"  {run.experiment}/{run.label} on the {name} grid failed: "
                      f"{str(exc).splitlines()[-1][:120]}")
                d = F = float("nan")
            row[f"{name}_depth_mm"], row[f"{name}_horizontal_force_N"] = d, F
            row[f"{name}_over_fe_depth"], row[f"{name}_over_fe_horizontal"] = d / fe_d, F / fe_F
            row[f"{name}_wall_s"] = time.perf_counter() - t0
        rows.append(row)
        print(f"{run.experiment:20s} F={run.normal_force_N:g} v={run.speed_m_per_s * 1e3:g} "
              f"H={run.thickness_m * 1e3:g}: FE {fe_d:.4f} mm {fe_F:.4f} N | " + " | ".join(
                  f"{g} {row[g + '_over_fe_depth']:.3f} {row[g + '_over_fe_horizontal']:.3f}"
                  for g in grids) + f" | steady {row['steady_over_fe_depth']:.3f} "
              f"{row['steady_over_fe_horizontal']:.3f}", flush=True)
    return rows


def compare_rest(grids, config: FEConfig):
    chains = table1("kNs_per_m")
    kernels = KernelCache()
    rows, summary = [], []
    from lapcam.models.fe.study import CapsuleRun
    for F in REST_FORCES:
        chain = chain_for_load(F, chains)
        t_fe, d_fe = fe_indentation_rest(F, chain, config, REST_S, kernels)
        run = CapsuleRun("indentation", F, 1.0, chain, "kNs_per_m",
                         thickness_m=config.thickness_m, radius_m=config.radius_m,
                         length_m=config.length_m, mu_static=config.mu_static,
                         mu_dynamic=config.mu_dynamic)
        models = {}
        for name in grids:
            t_m, d_m = indentation_rest(run, layer_params_for(run, **GRIDS[name]), REST_S)
            models[name] = np.interp(t_fe, t_m, d_m)
        after = t_fe >= 0.1
        for k in np.flatnonzero(after):
            rows.append({"normal_force_N": F, "time_s": t_fe[k], "fe_depth_mm": 1e3 * d_fe[k],
                         **{f"{g}_depth_mm": 1e3 * models[g][k] for g in grids},
                         **{f"{g}_over_fe_depth": models[g][k] / d_fe[k] for g in grids}})
        for g in grids:
            ratio = models[g][after] / d_fe[after]
            at = {ts: float(np.interp(ts, t_fe, models[g]) / np.interp(ts, t_fe, d_fe))
                  for ts in (0.1, 1.0, 5.0, 20.0)}
            summary.append((F, g, float(ratio.min()), float(ratio.max()), at,
                            {ts: float(np.interp(ts, t_fe, d_fe)) * 1e3 for ts in at}))
            print(f"rest F={F:g} N {g}: model/FE after 0.1 s {ratio.min():.3f}-{ratio.max():.3f}; "
                  + ", ".join(f"t={ts:g}s FE {summary[-1][5][ts]:.4f} mm x{at[ts]:.3f}"
                              for ts in at), flush=True)
    return rows, summary


def write_csv(path: Path, rows):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fe", type=Path, required=True, help="the FE's summary.csv")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--grids", nargs="+", default=["plant", "fmu"], choices=sorted(GRIDS))
    ap.add_argument("--readings", nargs="+", default=["kNs_per_m", "tau_s"])
    ap.add_argument("--no-rest", action="store_true")
    ap.add_argument("--no-runs", action="store_true")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    config = FEConfig()
    if not a.no_runs:
        write_csv(a.out / "runs.csv", compare_runs(a.fe, a.grids, a.readings, config))
    if not a.no_rest:
        rows, _ = compare_rest(a.grids, config)
        write_csv(a.out / "indentation.csv", rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
