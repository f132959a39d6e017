"""Benchmark of the `fit` stage against scipy.optimize.curve_fit (a script, not a test).

Fits a four-element Voigt chain (Eq. 1) at each of the 7 loads of the bundled data set (or of
a creep store given with --data) and prints:

- the wall time of lapcam's fit (CasADi Jacobians, grouped pooled least squares, screened
  starts, Levenberg-Marquardt), for four elements only and for the whole stage (1..4 elements);
- the wall time of scipy.optimize.curve_fit on the same data (every reading of every test,
  pooled) and model, from the same starting points (lapcam's screened starts), positive
  bounds (method "trf"), its default finite-difference Jacobian;
- the accuracy of both: pooled residual sum of squares and, on the bundled data, the paper's
  5 % criterion (max deviation from the Table I curve over 0-20 s / Table I final displacement).

Usage: .venv/bin/python benchmarks/bench_fit.py [--data FILE.h5] [--params params.yaml]
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
from lapcam.models.parameters import VoigtChain, table1
from lapcam.pipeline.config import load_section
from lapcam.pipeline.creep.fit import (
    FitConfig,
    fit_tests,
    group_by_load,
    pool_tests,
    starting_points,
)
from lapcam.pipeline.creep.store import CreepTest, read_store
from lapcam.pipeline.creep.synthetic import (
    CreepDataConfig,
    bundled_creep_frame,
)
from scipy import optimize

T_CHECK = np.linspace(0.0, 20.0, 4001)


def bundled_tests(params: Path) -> list[CreepTest]:
    c = load_section(params, "make_creep_data", CreepDataConfig)
    frame = bundled_creep_frame(c)
    return [CreepTest(float(load), str(s), int(r), g["time_s"].to_numpy(),
                      g["displacement_mm"].to_numpy() * 1e-3)
            for (load, s, r), g in frame.groupby(["load_N", "specimen", "repeat"], sort=True)]


def deviation(reference: VoigtChain, fitted: VoigtChain, load: float) -> float:
    ref = reference.creep_m(load, T_CHECK)
    return float(np.max(np.abs(fitted.creep_m(load, T_CHECK) - ref)) / ref[-1])


def pooled_rss(chain: VoigtChain, tests: list[CreepTest], load: float) -> float:
    return sum(float(np.sum((t.displacement_m - chain.creep_m(load, t.time_s)) ** 2)) for t in tests)


def curve_fit_load(tests: list[CreepTest], load: float, starts, n: int):
    """Best curve_fit over the given starts; parameters (c_i [mm/N], tau_i [s]), data in mm."""
    t_all = np.concatenate([t.time_s for t in tests])
    y_mm = np.concatenate([t.displacement_m for t in tests]) * 1e3

    def model(tt, *p):
        c, tau = np.asarray(p[:n]), np.asarray(p[n:])
        return load * (1 - np.exp(-tt[:, None] / tau[None, :])) @ c

    best, evaluations = None, 0
    for _, log_c, log_tau in starts:
        p0 = np.r_[np.exp(log_c) * 1e3, np.exp(log_tau)]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                popt, _, info, _, _ = optimize.curve_fit(model, t_all, y_mm, p0=p0,
                                                         bounds=(0, np.inf), method="trf",
                                                         full_output=True)
        except (RuntimeError, ValueError) as exc:
            print(f"    curve_fit failed from one start at {load:g} N: {exc}")
            continue
        evaluations += int(info["nfev"])
        rss = float(np.sum((model(t_all, *popt) - y_mm) ** 2))
        if best is None or rss < best[0]:
            best = (rss, popt)
    if best is None:
        return None, evaluations
    popt = best[1]
    c, tau = popt[:n] * 1e-3, popt[n:]
    keep = c > 0
    return VoigtChain.from_tau(tuple(1.0 / c[keep]), tuple(tau[keep])), evaluations


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="creep store (default: the bundled data set)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    config = load_section(args.params, "fit", FitConfig)
    tests = read_store(args.data) if args.data else bundled_tests(args.params)
    truth = None if args.data else table1()
    n = 4

    fit_tests(tests[:2] + tests[-2:], config, elements=(1,))      # warm-up: imports, CasADi
    t0 = time.perf_counter()
    fit_tests(tests, config, elements=(n,))
    t_four_only = time.perf_counter() - t0
    t0 = time.perf_counter()
    ours = fit_tests(tests, config, elements=tuple(range(1, n + 1)))
    t_ours = time.perf_counter() - t0

    t_cf = 0.0
    rows = []
    for load, group in group_by_load(tests).items():
        data = pool_tests(group, min_tests=config.min_tests_per_load)
        # exactly the starts of lapcam's four-element fit (grid + the three-element solution)
        starts = starting_points(data, n, config, ours.loads[load].fits[n - 1])
        starts = starts[:config.n_refined_starts]
        t0 = time.perf_counter()
        chain_cf, nfev = curve_fit_load(group, load, starts, n)
        t_cf += time.perf_counter() - t0
        chain_ours = ours.loads[load].fits[n].chain
        rows.append((load, pooled_rss(chain_ours, group, load),
                     pooled_rss(chain_cf, group, load) if chain_cf else float("nan"),
                     deviation(truth[load], chain_ours, load) if truth else float("nan"),
                     deviation(truth[load], chain_cf, load) if truth and chain_cf else float("nan"),
                     nfev))

    n_samples = sum(t.time_s.size for t in tests)
    print(f"data: {len(tests)} tests, {len(rows)} loads, {n_samples} readings; "
          f"{config.n_refined_starts} starts per load for both methods")
    print(f"lapcam fit, all loads, 1..{n} elements (the stage; the {n}-element fit also starts "
          f"from the {n - 1}-element one): {t_ours:.2f} s")
    print(f"lapcam fit, all loads, {n} elements only (grid starts only): {t_four_only:.2f} s")
    print(f"scipy curve_fit (trf, bounds > 0, 2-point Jacobian), same starts: {t_cf:.2f} s")
    print(f"speed-up: {t_cf / t_ours:.1f} x")
    print(f"{'load_N':>6} {'RSS_lapcam_mm2':>15} {'RSS_curve_fit_mm2':>18} {'dev_lapcam_%':>13} "
          f"{'dev_curve_fit_%':>16} {'curve_fit_nfev':>15}")
    for load, rss_o, rss_c, dev_o, dev_c, nfev in rows:
        print(f"{load:6g} {rss_o * 1e6:15.6f} {rss_c * 1e6:18.6f} {100 * dev_o:13.3f} "
              f"{100 * dev_c:16.3f} {nfev:15d}")
    rel = [(r[1] - r[2]) / r[2] for r in rows]
    print(f"relative RSS difference (lapcam - curve_fit) / curve_fit: min {min(rel):.3g}, "
          f"max {max(rel):.3g} ({sum(x <= 0 for x in rel)} of {len(rel)} loads lapcam <= curve_fit)")
    if truth:
        print(f"5 % criterion: lapcam max {100 * max(r[3] for r in rows):.3f} %, "
              f"curve_fit max {100 * np.nanmax([r[4] for r in rows]):.3f} %")


if __name__ == "__main__":
    main()
