"""Cohort statistics: Wilson intervals of rates, bootstrap intervals of means, percentiles per group.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from lapcam.models.errors import ParameterError
from lapcam.pipeline.sweep.config import VARIANTS, SweepConfig


def _z(confidence: float) -> float:
    from scipy.stats import norm
    return float(norm.ppf(0.5 + confidence / 2.0))


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (Wilson 1927; Newcombe 1998)."""
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= k <= n:
        raise ParameterError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    z = _z(confidence)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_mean_interval(x, confidence: float = 0.95, samples: int = 2000,
                            seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``x`` (seeded, so reproducible)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return (math.nan, math.nan)
    if x.size == 1 or np.all(x == x[0]):
        return (float(x[0]), float(x[0]))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(samples, x.size))].mean(axis=1)
    a = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [a, 1.0 - a])
    return (float(lo), float(hi))


def _median(x) -> float:
    """Median that allows +inf (np.percentile computes inf - inf between neighbours)."""
    x = np.sort(np.asarray(x, dtype=float))
    if x.size == 0:
        return math.nan
    a, b = x[(x.size - 1) // 2], x[x.size // 2]
    return float(a if a == b else 0.5 * (a + b))


def _group_summary(df: pd.DataFrame, config: SweepConfig) -> dict:
    cl = config.confidence_level
    ok = df[df["error"].fillna("") == ""]
    n = len(ok)
    out = {"n_runs": int(len(df)), "n_errors": int(len(df) - n),
           "n_patients": int(df["patient"].nunique())}
    band_violation = ok["time_outside_band_s"].astype(float) > 0.0
    for name, flags in (("fall", ok["fall"].astype(bool)),
                        ("overload", ok["overload"].astype(bool)),
                        ("band_violation", band_violation)):
        k = int(flags.sum())
        lo, hi = wilson_interval(k, n, cl)
        out.update({f"{name}_count": k, f"{name}_rate": k / n if n else math.nan,
                    f"{name}_rate_ci_low": lo, f"{name}_rate_ci_high": hi})
    for col in ("time_outside_band_s", "min_Fc_N", "max_Fc_N", "rms_error_N"):
        x = ok[col].astype(float).to_numpy()
        fin = x[np.isfinite(x)]
        lo, hi = bootstrap_mean_interval(fin, cl, config.bootstrap_samples, config.bootstrap_seed)
        out.update({f"{col}_mean": float(fin.mean()) if fin.size else math.nan,
                    f"{col}_mean_ci_low": lo, f"{col}_mean_ci_high": hi})
        for q in config.percentiles:
            out[f"{col}_p{q:g}"] = float(np.percentile(fin, q)) if fin.size else math.nan
    frac = ok["time_outside_band_s"].astype(float) / ok["duration_s"].astype(float)
    out["fraction_outside_band_mean"] = float(frac.mean()) if n else math.nan
    s = ok["settling_s"].astype(float).to_numpy()
    out["settled_count"] = int(np.isfinite(s).sum())
    out["settling_s_p50"] = _median(s)                                  # inf: never settled
    return out


def summarise_rows(rows: list[dict], config: SweepConfig = SweepConfig()) -> tuple[list, dict]:
    """(summary rows per controller x scenario and per controller over all scenarios,
    paired comparison default vs retuned)."""
    df = pd.DataFrame(rows)
    table = []
    if df.empty:
        return table, {}
    for ctl in [c for c in VARIANTS if c in set(df["controller"])]:
        d = df[df["controller"] == ctl]
        for scen in sorted(set(d["scenario"])) + ["all"]:
            g = d if scen == "all" else d[d["scenario"] == scen]
            table.append({"controller": ctl, "scenario": scen, **_group_summary(g, config)})
    comparison = {}
    if {"default", "retuned"} <= set(df["controller"]):
        ok = df[df["error"].fillna("") == ""]
        bad = ok.assign(bad=ok["fall"].astype(bool) | ok["overload"].astype(bool)
                        | (ok["time_outside_band_s"].astype(float) > 0))
        piv = bad.pivot_table(index=["patient", "scenario"], columns="controller", values="bad",
                              aggfunc="first").dropna(subset=["default", "retuned"])
        piv = piv.astype(bool)
        comparison = {
            "pairs": int(len(piv)),
            "outcome": "fall or overload or any time outside [F_min, F_max]",
            "default_only_bad": int((piv["default"] & ~piv["retuned"]).sum()),
            "retuned_only_bad": int((~piv["default"] & piv["retuned"]).sum()),
            "both_bad": int((piv["default"] & piv["retuned"]).sum()),
            "neither_bad": int((~piv["default"] & ~piv["retuned"]).sum()),
            "default_bad_patients": sorted({p for (p, _), v in piv["default"].items() if v}),
        }
        if "controller_is_default" in df:
            ret = df[df["controller"] == "retuned"]
            same = ret["controller_is_default"].map(lambda v: v is True or v == "true")
            comparison["retuned_equal_to_default_patients"] = int(ret[same]["patient"].nunique())
            comparison["retuned_patients"] = int(ret["patient"].nunique())
    return table, comparison

