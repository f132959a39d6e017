"""Benchmark of the `fe` stage (a script, not a test).

Runs ``lapcam fe`` into a temporary folder (all run groups unless --only says otherwise) and
prints the wall time of every run (its timing file, results/timings/fe.json in the pipeline), the slowest Fig. 4 run against the 60 s budget
and the stage's total against the 8 min budget.

Usage: .venv/bin/python benchmarks/bench_fe.py [--only GROUP ...] [--fit-table FILE]
       [--params params.yaml]
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

from lapcam.pipeline.cli import main
from lapcam.pipeline.files import read_timings

FIG4 = ("linear_speed", "linear_speed_tau_s", "normal_force", "normal_force_tau_s")


def bench(only=None, parameters=None, params=Path("params.yaml")) -> int:
    with tempfile.TemporaryDirectory(prefix="bench_fe_") as tmp:
        out, timings = Path(tmp) / "fe", Path(tmp) / "timings"
        argv = ["fe", "--out", str(out), "--timings", str(timings), "--params", str(params)]
        if only:
            argv += ["--only", *only]
        if parameters:
            argv += ["--fit-table", str(parameters)]
        t0 = time.perf_counter()
        status = main(argv)
        total = time.perf_counter() - t0
        if status:
            return status
        with open(out / "runs.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        walls = read_timings(timings, "fe")["runs_s"]
    print(f"{'experiment':24s} {'run':44s} {'steps':>6s} {'wall [s]':>9s}")
    for r in rows:
        print(f"{r['experiment']:24s} {r['run']:44s} {r['steps']:>6s} "
              f"{walls[r['experiment'] + '/' + r['run']]:9.2f}")
    fig4 = [walls[r["experiment"] + "/" + r["run"]] for r in rows if r["experiment"] in FIG4]
    if fig4:
        print(f"slowest Fig. 4 run: {max(fig4):.1f} s (budget 60 s); {len(fig4)} runs, "
              f"{sum(fig4):.1f} s together")
    print(f"stage total: {total:.1f} s (budget 480 s)")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=None)
    ap.add_argument("--fit-table", type=Path, default=None)
    ap.add_argument("--params", type=Path, default=Path("params.yaml"))
    a = ap.parse_args()
    raise SystemExit(bench(a.only, a.fit_table, a.params))
