"""Stage ``lapcam fit``: Voigt chains (Eq. 1) fitted to the creep tests of each load.

Physics. A specimen under a constant force step F [N] creeps as (Eq. 1, typo corrected,
docs/models.md 1)::

    d(t) = F * sum_i c_i * (1 - exp(-t / tau_i)),   c_i = 1 / E_i [m/N],  tau_i = eta_i / E_i [s]

with E_i [N/m] the spring and eta_i [N*s/m] the dashpot of Voigt element i.

Estimator. For each load, every test at that load is pooled (as the paper pooled its 5
repeats): the parameters minimise the pooled sum of squares ``sum_j sum_k (y_jk - d(t_jk))^2``
over tests j and samples k. Samples taken at the same time are grouped exactly: with
``ybar`` the mean of the w readings at one time, ``sum (y - d)^2 = w (ybar - d)^2 + sum (y -
ybar)^2``, so on a shared time grid the pooled fit is a weighted fit to the mean curve plus a
constant; this is exact, not an approximation, and makes the pooled fit as cheap as one curve.

The model is written in CasADi (exact Jacobian by algorithmic differentiation). Starts:
every combination of n retardation times from a log-spaced grid, plus the best
(n-1)-element solution with one element added, each screened by a non-negative linear
least-squares solve for the compliances (for fixed tau_i the model is linear in c_i). The
best few starts are refined in two steps, both by a box-bounded Levenberg-Marquardt method
on CasADi Jacobians: variable projection over ln tau_i alone (compliances eliminated by
linear least squares, Kaufman's Jacobian), then the positive parameterisation
``p = (ln c_1..ln c_n, ln tau_1..ln tau_n)`` from there, so every compliance and retardation
time is positive. Levenberg-Marquardt stops where a step no longer changes the likelihood
meaningfully, a point that depends on its path and so on the BLAS kernel's rounding; each
refined start is therefore polished to the minimum by Newton's method on the exact Hessian, with
every sum taken by CasADi in a fixed order (:func:`_polish`). Elements are reported ordered by
retardation time.

Model choice. AIC and BIC per (load, n) come from the Gaussian likelihood of the group means
(the mean curve on a shared grid), ``K ln(RSS_curve / K) + penalty``, K the number of
distinct sample times, 2n + 1 parameters. The i.i.d. likelihood of every reading is not used:
there the test-to-test (specimen) scatter, correlated along each test, swamps every
difference between the models.

Uncertainty. 95 % (configurable) Wald intervals from the Jacobian at the optimum,
``cov(p) = s^2 (J^T J)^-1`` with ``s^2 = RSS / (N - 2n)``, in the log parameters, mapped to E,
eta and tau (so they are positive and asymmetric). Directions in which J^T J is numerically
singular give infinite intervals for the parameters that depend on them; a parameter held at
a bound of the search box is not estimated: its element gets NaN intervals, and J^T J (with its
condition number) is that of the other parameters. The readings of one test (and of one specimen)
are correlated, so these intervals treat far more samples as independent than there are and
are optimistic.

Quality gate (:func:`quality_problems`, applied by the stage before anything is written). A
load whose record is shorter than ``fit.min_duration_s``, whose data show no creep above the
reading noise, or whose largest chain leaves a running-mean deviation from the data above
``fit.max_deviation_running_mean_pct_of_final`` % of the final displacement stops the stage
with the load and the figure; ``--allow-poor-fit`` keeps the fit with a warning, and
metrics.json then lists the problems under ``poor_fit_kept``.

Digits. Every number written carries the digits the data determine, not those of the
arithmetic: the most significant digits for which the largest difference between two BLAS
kernels (OpenBLAS Haswell and SkylakeX on the bundled data) stays below a thousandth of the
last digit. Fitted E, eta, tau: 7 (VALUE_DIGITS); interval ends: 6 (INTERVAL_DIGITS); aic, bic
and the RMS residuals, second order in the parameters: 10 (OBJECTIVE_DIGITS); the other numbers
of metrics.json: 7 (METRIC_DIGITS). The outputs are then the same bytes under either kernel
(tests/creep/test_blas_kernels.py). A minimum that is not unique (two elements with the same
tau: only the sum of their compliances counts) leaves the split where the optimiser's path put
it; its digits are not the data's, and may differ under another kernel.

Outputs (written atomically into ``--out``): ``parameters.csv``, ``metrics.json``,
``creep_fit.png`` (the paper's Fig. 2a) and ``residuals.png``.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd
from lapcam.models.errors import DataError, FitError, ParameterError
from lapcam.models.parameters import VoigtChain
from lapcam.pipeline.creep.store import CreepTest, read_store
from scipy import optimize, stats

log = logging.getLogger(__name__)


#: Largest number of elements the output format has columns for.
MAX_ELEMENTS = 4


#: The fit's time per screened set of retardation times, for the 7 loads of the bundled data
#: (docs/benchmarks.md: 8.2 s at n_tau_starts 10, 85.9 s at 30, 2-core machine under load).
SCREEN_S_PER_SET = 2.5e-3


@dataclass(frozen=True)
class FitConfig:
    """The ``fit:`` section of params.yaml.

    max_elements: chains of 1..max_elements Voigt elements are fitted per load (<= 4).
    tau_start_min_s, tau_start_max_s, n_tau_starts: the log-spaced grid of starting
        retardation times [s]; every combination of n of them is screened.
    n_refined_starts: how many of the best screened starts Levenberg-Marquardt refines.
    max_iterations: Levenberg-Marquardt iterations per start.
    confidence_level: of the Wald intervals (0.95 gives 95 % intervals).
    min_tests_per_load: a load needs at least this many tests (repeats) to be fitted.
    max_deviation_running_mean_pct_of_final: quality gate (:func:`quality_problems`): the
        largest |running mean of (mean curve - fitted curve)| of the max_elements chain, in %
        of the fitted final displacement, that a load may have (:func:`deviation_pct`).
    min_duration_s: quality gate: the shortest record [s] a load may have.
    """

    max_elements: int = 4
    tau_start_min_s: float = 0.005
    tau_start_max_s: float = 50.0
    n_tau_starts: int = 10
    n_refined_starts: int = 3
    max_iterations: int = 200
    confidence_level: float = 0.95
    min_tests_per_load: int = 2
    max_deviation_running_mean_pct_of_final: float = 10.0
    min_duration_s: float = 5.0

    def screened_sets(self) -> int:
        """How many sets of retardation times the fit screens per load: every combination of
        n of the n_tau_starts grid times, for n = 1..max_elements (the fit's cost grows with
        it: :data:`SCREEN_S_PER_SET`)."""
        return sum(math.comb(self.n_tau_starts, n) for n in range(1, self.max_elements + 1))

    def __post_init__(self):
        if not (isinstance(self.max_elements, int) and 1 <= self.max_elements <= MAX_ELEMENTS):
            raise ParameterError(f"fit.max_elements must be an integer in 1..{MAX_ELEMENTS}, "
                                 f"got {self.max_elements!r}")
        if not (0 < self.tau_start_min_s < self.tau_start_max_s):
            raise ParameterError("fit.tau_start_min_s and fit.tau_start_max_s must satisfy "
                                 f"0 < min < max, got {self.tau_start_min_s} and {self.tau_start_max_s}")
        if not (isinstance(self.n_tau_starts, int) and self.n_tau_starts >= self.max_elements):
            raise ParameterError(f"fit.n_tau_starts must be an integer >= max_elements "
                                 f"({self.max_elements}), got {self.n_tau_starts!r}")
        for name in ("n_refined_starts", "max_iterations", "min_tests_per_load"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ParameterError(f"fit.{name} must be an integer >= 1, got {value!r}")
        if not (0 < self.confidence_level < 1):
            raise ParameterError(f"fit.confidence_level must be in (0, 1), got {self.confidence_level}")
        for name in ("max_deviation_running_mean_pct_of_final", "min_duration_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not (math.isfinite(value) and value > 0):
                raise ParameterError(f"fit.{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class PooledData:
    """All tests of one load, with the samples taken at the same time grouped (see module doc).

    time_s [s], mean_m [m] and weight [-] (number of readings at that time) per distinct time;
    within_ss_m2 [m^2] the sum of squares of the readings about their group means.
    """

    load_N: float
    time_s: np.ndarray
    mean_m: np.ndarray
    weight: np.ndarray
    within_ss_m2: float
    n_tests: int
    tests: tuple[CreepTest, ...]

    @property
    def n_samples(self) -> int:
        return int(self.weight.sum())

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1])

    def mean_curve(self, n_bins: int = 300) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(time_s, mean_m, low_m, high_m) of the tests: the exact mean when all tests share
        one time grid, otherwise means over ``n_bins`` equal time bins; low/high is the range
        over tests (shared grid) or over readings in the bin."""
        t_all = np.concatenate([t.time_s for t in self.tests])
        y_all = np.concatenate([t.displacement_m for t in self.tests])
        if np.all(self.weight == self.n_tests):
            order = np.argsort(t_all, kind="stable")
            ys = y_all[order].reshape(len(self.time_s), self.n_tests)
            return self.time_s, self.mean_m, ys.min(axis=1), ys.max(axis=1)
        edges = np.linspace(self.time_s[0], self.time_s[-1], n_bins + 1)
        idx = np.clip(np.searchsorted(edges, t_all, side="right") - 1, 0, n_bins - 1)
        frame = pd.DataFrame({"b": idx, "t": t_all, "y": y_all}).groupby("b")
        return (frame["t"].mean().to_numpy(), frame["y"].mean().to_numpy(),
                frame["y"].min().to_numpy(), frame["y"].max().to_numpy())


def pool_tests(tests: list[CreepTest], *, source: str | Path = "", min_tests: int = 2) -> PooledData:
    """Group the readings of ``tests`` (one load) by sample time (exact pooled least squares)."""
    if len(tests) < min_tests:
        raise DataError(f"load {tests[0].load_N:g} N has {len(tests)} test(s); the pooled fit "
                        f"needs at least {min_tests} repeated tests per load "
                        "(fit.min_tests_per_load)", file=source or None)
    t_all = np.concatenate([np.asarray(t.time_s, float) for t in tests])
    y_all = np.concatenate([np.asarray(t.displacement_m, float) for t in tests])
    if not (np.all(np.isfinite(t_all)) and np.all(np.isfinite(y_all))):
        raise DataError(f"load {tests[0].load_N:g} N: non-finite time or displacement values",
                        file=source or None)
    load, peak = float(tests[0].load_N), float(np.max(np.abs(y_all)))
    if not PLAUSIBLE_LOAD_N[0] <= load <= PLAUSIBLE_LOAD_N[1]:
        raise DataError(f"load {load:g} N is outside {PLAUSIBLE_LOAD_N[0]:g}-"
                        f"{PLAUSIBLE_LOAD_N[1]:g} N, the range a creep test of tissue can "
                        "have (a unit error?)", file=source or None)
    if not PLAUSIBLE_DISPLACEMENT_M[0] <= peak <= PLAUSIBLE_DISPLACEMENT_M[1]:
        raise DataError(f"load {load:g} N: max |displacement| {peak:.3g} m is outside "
                        f"{PLAUSIBLE_DISPLACEMENT_M[0]:g}-{PLAUSIBLE_DISPLACEMENT_M[1]:g} m, "
                        "the range a creep test of tissue can have (no creep recorded, or a "
                        "unit error?)", file=source or None)
    times, inverse, counts = np.unique(t_all, return_inverse=True, return_counts=True)
    means = np.bincount(inverse, weights=y_all) / counts
    within = float(np.sum((y_all - means[inverse]) ** 2))
    return PooledData(load_N=float(tests[0].load_N), time_s=times, mean_m=means,
                      weight=counts.astype(float), within_ss_m2=within, n_tests=len(tests),
                      tests=tuple(tests))


#: Loads [N] and displacements [m] a creep test of tissue can have, with orders of magnitude to
#: spare (the paper: 0.5-6 N, up to a few mm); beyond them the fit's floating-point range, not
#: the data, would decide the result.
PLAUSIBLE_LOAD_N = (1e-6, 1e4)


PLAUSIBLE_DISPLACEMENT_M = (1e-9, 1.0)     # of the largest |displacement| of a load


_MODEL_CACHE: dict[tuple[int, int], tuple[ca.Function, ca.Function]] = {}


def creep_model_functions(n_elements: int, n_samples: int) -> tuple[ca.Function, ca.Function]:
    """CasADi functions of Eq. (1) on ``n_samples`` times: ``(p, t, F) -> (d, dd/dp)`` and
    ``(p, t, F) -> d``.

    p = (ln c_1..ln c_n, ln tau_1..ln tau_n) with c_i = 1/E_i [m/N], tau_i [s]; t [s] (column);
    F [N]; d [m] (column) and its exact Jacobian (n_samples x 2n) by algorithmic differentiation.
    """
    key = (n_elements, n_samples)
    if key not in _MODEL_CACHE:
        p = ca.MX.sym("p", 2 * n_elements)
        t = ca.MX.sym("t", n_samples)
        force = ca.MX.sym("F")
        compliance = ca.exp(p[:n_elements])
        tau = ca.exp(p[n_elements:])
        d = force * ca.mtimes(1 - ca.exp(-ca.mtimes(t, (1 / tau).T)), compliance)
        names = (["p", "t_s", "F_N"], ["d_m", "jac_d_p"])
        with_jac = ca.Function(f"creep_eq1_jac_n{n_elements}", [p, t, force],
                               [d, ca.densify(ca.jacobian(d, p))], *names)
        value = ca.Function(f"creep_eq1_n{n_elements}", [p, t, force], [d],
                            names[0], names[1][:1])
        _MODEL_CACHE[key] = (with_jac, value)
    return _MODEL_CACHE[key]


_OBJECTIVE_CACHE: dict[tuple[int, int], ca.Function] = {}


def creep_objective_function(n_elements: int, n_samples: int) -> ca.Function:
    """CasADi function of one (load, n)'s weighted sum of squares and its exact derivatives:
    ``(p, t, F, y, w) -> (f, g, H, g_abs)``.

    f = sum_k (w_k (d(t_k) - y_k))^2 with d of Eq. (1) (p as in :func:`creep_model_functions`),
    g = df/dp, H = d2f/dp2 (exact, with the residual's second-order term), g_abs =
    2 sum_k |w_k dd_k/dp| w_k (|d_k| + |y_k|): the terms of g with each residual replaced by the
    size of what it is the difference of, so that eps x g_abs is the scale of g's rounding.
    CasADi sums in its own fixed order, not through BLAS, so the values are the same under
    every BLAS kernel.
    """
    key = (n_elements, n_samples)
    if key not in _OBJECTIVE_CACHE:
        p = ca.MX.sym("p", 2 * n_elements)
        t = ca.MX.sym("t", n_samples)
        force = ca.MX.sym("F")
        y = ca.MX.sym("y", n_samples)
        w = ca.MX.sym("w", n_samples)
        compliance = ca.exp(p[:n_elements])
        tau = ca.exp(p[n_elements:])
        d = force * ca.mtimes(1 - ca.exp(-ca.mtimes(t, (1 / tau).T)), compliance)
        r = w * (d - y)
        f = ca.sumsqr(r)
        hessian, gradient = ca.hessian(f, p)
        g_abs = 2 * ca.mtimes(ca.fabs(ca.jacobian(r, p)).T, w * (ca.fabs(d) + ca.fabs(y)))
        _OBJECTIVE_CACHE[key] = ca.Function(
            f"creep_eq1_objective_n{n_elements}", [p, t, force, y, w],
            [f, gradient, hessian, g_abs], ["p", "t_s", "F_N", "y_m", "w_per_m"],
            ["f", "g", "H", "g_abs"])
    return _OBJECTIVE_CACHE[key]


class _Problem:
    """Weighted least squares of one (load, n): residual r = sqrt(w) (d(t) - ybar) / scale.

    The CasADi functions are evaluated through their numpy buffers (no copies per call).
    """

    def __init__(self, data: PooledData, n: int, lower, upper, scale_m: float):
        self.data, self.n, self.lower, self.upper, self.scale_m = data, n, lower, upper, scale_m
        with_jac, value = creep_model_functions(n, len(data.time_s))
        self._p = np.zeros(2 * n)
        self._t = np.ascontiguousarray(data.time_s, dtype=float)
        self._force = np.array([data.load_N], dtype=float)
        self._d = np.zeros(len(data.time_s))
        self._jac_t = np.zeros((2 * n, len(data.time_s)))   # column-major N x 2n
        self._eval_jac = self._bind(with_jac, [self._d, self._jac_t])
        self._eval_value = self._bind(value, [self._d])
        self._w = np.sqrt(data.weight) / scale_m
        self._objective = creep_objective_function(n, len(data.time_s))

    def _bind(self, function, results):
        buffer, trigger = function.buffer()
        for i, arg in enumerate((self._p, self._t, self._force)):
            buffer.set_arg(i, memoryview(arg))
        for i, res in enumerate(results):
            buffer.set_res(i, memoryview(res))
        return buffer, trigger

    def residual(self, p, jacobian=True):
        self._p[:] = p
        if not jacobian:
            self._eval_value[1]()
            return self._w * (self._d - self.data.mean_m), None
        self._eval_jac[1]()
        return self._w * (self._d - self.data.mean_m), self._jac_t.T * self._w[:, None]

    def objective(self, p) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """(f = r^T r, gradient, exact Hessian, g_abs) at p (:func:`creep_objective_function`:
        the same under every BLAS kernel)."""
        f, g, hessian, g_abs = (np.asarray(v, dtype=float) for v in self._objective(
            p, self._t, self._force[0], self.data.mean_m, self._w))
        return float(f.item()), g.ravel(), hessian, g_abs.ravel()


EPS = float(np.finfo(float).eps)


#: A log parameter within this of a bound of the search box is held at that bound.
BOUND_TOLERANCE = 1e-9


#: Levenberg-Marquardt stops when a step lowers -2 ln(likelihood) of the mean curve (the
#: likelihood of the information criteria) by less than this: statistically nothing (AIC
#: differences below 2 are already "no evidence").
LOGLIK_TOLERANCE = 1e-4


#: ... or when the last STALL_WINDOW steps together lowered it by less than STALL_TOLERANCE:
#: the search crawls along a flat valley (an unidentifiable combination of parameters) where
#: no statistically meaningful improvement is left.
STALL_WINDOW = 20


STALL_TOLERANCE = 1e-2


def _levenberg_marquardt(residual, p0: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                         max_iterations: int, n_groups: int):
    """Box-bounded Levenberg-Marquardt (Marquardt diagonal scaling, Nielsen damping update).

    ``residual(p, jacobian)`` returns (r, dr/dp or None). Returns (p, rss, iterations,
    converged). Bound-active parameters whose gradient points outward are frozen for the step
    (projected method). Converged: a step changes
    -2 ln L = K ln(RSS_curve / K) + const (K groups of readings) by less than LOGLIK_TOLERANCE
    (or RSS relatively by < 1e-12), or STALL_WINDOW steps by less than STALL_TOLERANCE, or no
    descent step exists.
    """
    p = np.clip(np.asarray(p0, float), lower, upper)
    r, J = residual(p)
    rss = float(r @ r)
    history = [rss]
    mu, nu = None, 2.0
    converged = False
    iteration = 0
    for iteration in range(1, max_iterations + 1):
        g = J.T @ r
        A = J.T @ J
        at_low = (p <= lower) & (g > 0)
        at_high = (p >= upper) & (g < 0)
        free = ~(at_low | at_high)
        if not free.any():
            converged = True
            break
        gf = g[free]
        if np.max(np.abs(gf)) <= 1e-12 * max(rss, 1e-300) ** 0.5 * np.sqrt(np.max(np.diag(A))):
            converged = True
            break
        Af = A[np.ix_(free, free)]
        diag = np.maximum(np.diag(Af), 1e-12 * np.max(np.diag(Af)))
        if mu is None:
            mu = 1e-3
        step_taken = False
        while mu < 1e16:
            try:
                dp_f = np.linalg.solve(Af + mu * np.diag(diag), -gf)
            except np.linalg.LinAlgError:
                mu *= nu
                nu *= 2
                continue
            dp = np.zeros_like(p)
            dp[free] = dp_f
            p_new = np.clip(p + dp, lower, upper)
            dp = p_new - p
            r_new, _ = residual(p_new, jacobian=False)
            rss_new = float(r_new @ r_new)
            predicted = -(2 * g @ dp + dp @ A @ dp)
            rho = (rss - rss_new) / predicted if predicted > 0 else -1.0
            if rho > 0 and rss_new < rss:
                small = ((rss - rss_new) <= max(1e-12 * rss, LOGLIK_TOLERANCE / n_groups * rss_new)
                         or np.max(np.abs(dp)) <= 1e-10)
                p, rss = p_new, rss_new
                history.append(rss)
                if (len(history) > STALL_WINDOW and n_groups
                        * math.log(history[-1 - STALL_WINDOW] / rss) < STALL_TOLERANCE):
                    small = True
                r, J = residual(p)
                mu *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                nu = 2.0
                step_taken = True
                if small:
                    converged = True
                break
            mu *= nu
            nu *= 2
        if not step_taken or converged:
            converged = converged or not step_taken  # no descent possible: a (local) minimum
            break
    return p, rss, iteration, converged


#: Iterations of the polish (:func:`_polish`); from the Levenberg-Marquardt result it takes
#: 1 to 10 on the bundled data.
POLISH_MAX_ITERATIONS = 100


def _held(p: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The log parameters held at a bound of the search box (within BOUND_TOLERANCE)."""
    return (p <= lower + BOUND_TOLERANCE) | (p >= upper - BOUND_TOLERANCE)


def _newton_step(hessian: np.ndarray, gradient: np.ndarray, mu: float) -> np.ndarray | None:
    """Step of (H + mu diag|H|) dp = -g, or None when that matrix is not positive definite."""
    damped = hessian + mu * np.diag(np.maximum(np.abs(np.diag(hessian)), 1e-300))
    try:
        np.linalg.cholesky(damped)
        return np.linalg.solve(damped, -gradient)
    except np.linalg.LinAlgError:
        return None


def _polish(problem: _Problem, p: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """From the optimiser's result to the minimum the data determine, to machine precision.

    Levenberg-Marquardt stops where a step no longer changes the likelihood meaningfully; that
    point depends on its path, and so on the rounding of the BLAS kernel (J^T J of an
    ill-conditioned chain), and lies up to 1e-2 (relative) from the minimum in an
    unidentifiable element. The polish takes Newton steps on the exact Hessian
    (:func:`creep_objective_function`, summed by CasADi in a fixed order), damped
    (Levenberg-Marquardt on the Hessian) where the full step raises f, over the parameters not
    held at a bound of the search box. Once every component of the gradient is within its
    rounding (K eps g_abs, K distinct sample times), full Newton steps go on while each is
    at most half the one before (quadratic convergence); a step that no longer halves is made
    of the gradient's rounding, and the polish stops before it. On the bundled data the point
    reached is the same under two BLAS kernels to 2.7e-11 (relative), against 1e-7 for
    Levenberg-Marquardt's stop.

    Returns (p, f = r^T r at p, converged: that stopping point was reached).
    """
    lower, upper = problem.lower, problem.upper
    free = ~_held(p, lower, upper)
    f, g, hessian, g_abs = problem.objective(p)
    rounding = len(problem.data.time_s) * EPS
    mu, last_step, near = 0.0, math.inf, False
    for _ in range(POLISH_MAX_ITERATIONS):
        if not free.any():
            return p, f, True
        if not near and np.all(np.abs(g[free]) <= rounding * g_abs[free]):
            near, last_step = True, math.inf
        step = _newton_step(hessian[np.ix_(free, free)], g[free], 0.0 if near else mu)
        if near and (step is None or not np.max(np.abs(step)) <= last_step / 2):
            return p, f, True
        if step is not None:
            trial = np.clip(p + _scatter(step, free), lower, upper)  # a bound stops the step
            f_trial, g_trial, h_trial, g_abs_trial = problem.objective(trial)
            # Where f is flat to its rounding, a step counts when it shrinks the gradient.
            flat = f_trial <= f * (1 + rounding)
            if f_trial < f or (flat and (near or _relative_gradient(g_trial, g_abs_trial, free)
                                         < _relative_gradient(g, g_abs, free))):
                p, f, g, hessian, g_abs = trial, f_trial, g_trial, h_trial, g_abs_trial
                free &= ~_held(p, lower, upper)
                last_step = float(np.max(np.abs(step)))
                mu = 0.0 if mu < 1e-9 else mu / 10
                continue
            if near:
                return p, f, True
        mu = max(10 * mu, 1e-9)
        if mu > 1e16:
            break
    return p, f, False


def _scatter(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = np.zeros(mask.shape)
    out[mask] = values
    return out


def _relative_gradient(g: np.ndarray, g_abs: np.ndarray, free: np.ndarray) -> float:
    return float(np.max(np.abs(g[free]) / g_abs[free]))


def _varpro_residual(problem: _Problem):
    """Variable projection (Golub-Pereyra, Kaufman's Jacobian) over theta = ln tau.

    For fixed tau the model is linear in the compliances: with Phi_j = F (1 - exp(-t/tau_j))
    (the columns dd/d(ln c_j) / c_j of the CasADi Jacobian at c = 1) and the weights, c(theta)
    is the linear least-squares solution and r = Phi c - y. Kaufman's Jacobian is
    ``(I - Q Q^T) dPhi/dtheta c`` with Q an orthonormal basis of the columns of Phi. The
    compliances of the last evaluation are kept in ``residual.compliance``.
    """
    n = problem.n
    target = problem._w * problem.data.mean_m

    def residual(theta, jacobian=True):
        problem._p[:n] = 0.0                      # c = 1: Jacobian columns are Phi_j
        problem._p[n:] = theta
        problem._eval_jac[1]()
        phi = problem._jac_t[:n].T * problem._w[:, None]
        q, rr = np.linalg.qr(phi)
        c = np.linalg.lstsq(rr, q.T @ target, rcond=None)[0]
        residual.compliance = c
        r = phi @ c - target
        if not jacobian:
            return r, None
        b = problem._jac_t[n:].T * problem._w[:, None] * c[None, :]
        return r, b - q @ (q.T @ b)

    residual.compliance = None
    return residual


@dataclass(frozen=True)
class ChainFit:
    """The fit of one n-element chain at one load.

    chain: the fitted chain, elements ordered by retardation time. intervals: column name
    (E1_N_per_m, eta1_Ns_per_m, tau1_s, ...) -> (low, high), SI units. rss_m2: pooled residual
    sum of squares over every reading [m^2]; n_samples: readings. aic, bic: from the likelihood
    of the group means (module doc). rms_m: RMS of the mean curve minus the fit [m];
    rms_pooled_m: RMS over every reading (includes the test-to-test scatter) [m].
    condition_number: of J^T J at the optimum. notes: why intervals are wide, infinite or NaN.
    """

    load_N: float
    n_elements: int
    chain: VoigtChain
    intervals: dict[str, tuple[float, float]]
    rss_m2: float
    n_samples: int
    aic: float
    bic: float
    rms_m: float
    rms_pooled_m: float
    condition_number: float
    iterations: int
    converged: bool
    notes: tuple[str, ...]
    n_starts_refined: int

    def predict_m(self, time_s) -> np.ndarray:
        return self.chain.creep_m(self.load_N, time_s)


def _screen_starts(data: PooledData, n: int, tau_grid: np.ndarray, extra: list[np.ndarray]):
    """Non-negative linear least squares for the compliances at each candidate tau set.

    Returns a list of (rss, log_c, log_tau) sorted by rss (variable projection: for fixed
    tau_i the model is linear in c_i). Each candidate is solved on its n x n Gram system
    (Cholesky factor L of Phi^T Phi: ||Phi c - b||^2 = ||L^T c - L^-1 Phi^T b||^2 + const),
    so the grid's columns are computed once per load.
    """
    sw = np.sqrt(data.weight)
    b = sw * data.mean_m
    grid = [(np.array(taus), None) for taus in itertools.combinations(range(len(tau_grid)), n)]
    columns = [sw[:, None] * data.load_N * (1 - np.exp(-data.time_s[:, None] / tau_grid[None, :]))]
    for taus in extra:
        columns.append(sw[:, None] * data.load_N * (1 - np.exp(-data.time_s[:, None] / taus[None, :])))
    phi_all = np.hstack(columns)
    gram, proj, bb = phi_all.T @ phi_all, phi_all.T @ b, float(b @ b)
    all_taus = np.r_[tau_grid, np.concatenate(extra) if extra else np.zeros(0)]
    index_sets = [idx for idx, _ in grid]
    offset = len(tau_grid)
    for _ in extra:
        index_sets.append(np.arange(offset, offset + n))
        offset += n
    results = []
    for idx in index_sets:
        g = gram[np.ix_(idx, idx)]
        try:
            chol = np.linalg.cholesky(g + 1e-13 * np.trace(g) * np.eye(n))
        except np.linalg.LinAlgError:
            continue
        rhs = np.linalg.solve(chol, proj[idx])
        c, rnorm = optimize.nnls(chol.T, rhs)
        if not np.any(c > 0):
            continue
        rss = rnorm ** 2 + bb - float(rhs @ rhs)
        floor = 1e-3 * c.max()
        results.append((rss, np.log(np.maximum(c, floor)), np.log(all_taus[idx])))
    results.sort(key=lambda item: item[0])
    return results


#: A log-space half width beyond ln(1e6) (an interval spanning twelve decades) is reported as
#: the unbounded interval (0, inf): the data say nothing about that parameter.
UNBOUNDED_LOG_HALF_WIDTH = math.log(1e6)


def _intervals(p: np.ndarray, jac_si: np.ndarray, s2: float, n: int, level: float, dof: int,
               at_bound: np.ndarray):
    """Wald intervals of E, eta, tau from cov(p) = s^2 (J^T J)^+ in the log parameters.

    A linear combination a^T p has variance s^2 a^T V S^-2 V^T a over the numerically nonzero
    singular values; any component of a along a numerically null direction of J makes it
    infinite. Returns (intervals, condition_number_of_JtJ, notes).
    """
    # SVD of the triangular factor of J (same singular values and V, much cheaper than J's),
    # over the parameters not held at a bound: a held parameter is not estimated, and its
    # column (a compliance at 1e-8 of the scale) would add a null direction made of rounding.
    estimated = ~at_bound
    _, sv, vt = np.linalg.svd(np.linalg.qr(jac_si[:, estimated], mode="r"))
    cond = float((sv[0] / sv[-1]) ** 2) if sv[-1] > 0 else math.inf
    tol = sv[0] * max(jac_si.shape) * np.finfo(float).eps
    nonzero = sv > tol
    q = float(stats.t.ppf(0.5 + level / 2, max(dof, 1)))
    notes = []
    if not nonzero.all():
        notes.append(f"J^T J is singular ({int((~nonzero).sum())} null direction(s), condition "
                     f"number {cond:.3g}): parameters along them are not identifiable, "
                     "their intervals are infinite")
    elif cond > 1e12:
        notes.append(f"J^T J is ill-conditioned (condition number {cond:.3g}): nearly equal "
                     "retardation times or a negligible element; intervals are very wide")

    def std(a):
        coords = vt @ a[estimated]
        if np.any(np.abs(coords[~nonzero]) > 1e-6 * np.linalg.norm(a)):
            return math.inf
        return math.sqrt(s2 * float(np.sum((coords[nonzero] / sv[nonzero]) ** 2)))

    intervals = {}
    with np.errstate(over="ignore"):
        for i in range(n):
            a_c = np.zeros(2 * n)
            a_c[i] = 1.0
            a_t = np.zeros(2 * n)
            a_t[n + i] = 1.0
            if at_bound[i] or at_bound[n + i]:
                nan = (math.nan, math.nan)
                intervals.update({f"E{i + 1}_N_per_m": nan, f"eta{i + 1}_Ns_per_m": nan,
                                  f"tau{i + 1}_s": nan})
                notes.append(f"element {i + 1} is at a bound of the search box (tau in "
                             "[0.2 sample interval, 10 x record length]): no interval")
                continue
            # E = 1/c: ln E = -ln c; eta = tau / c: ln eta = ln tau - ln c.
            for name, centre, a in ((f"E{i + 1}_N_per_m", -p[i], -a_c),
                                    (f"eta{i + 1}_Ns_per_m", p[n + i] - p[i], a_t - a_c),
                                    (f"tau{i + 1}_s", p[n + i], a_t)):
                half = q * std(a)
                if half > UNBOUNDED_LOG_HALF_WIDTH:
                    intervals[name] = (0.0, math.inf)
                else:
                    intervals[name] = (float(np.exp(centre - half)), float(np.exp(centre + half)))
    return intervals, cond, notes


def _search_box(data: PooledData, n: int):
    """(final displacement [m], lower, upper bounds of p): tau in [0.2 sample interval,
    10 x record length], compliance within 1e-8..1e3 x final displacement / load."""
    if len(data.time_s) < 2 * n + 1:
        raise FitError(f"load {data.load_N:g} N: {len(data.time_s)} distinct sample times are "
                       f"too few to fit {2 * n} parameters of a {n}-element chain")
    if np.count_nonzero(data.time_s > 0) < 2:
        raise FitError(f"load {data.load_N:g} N: fewer than 2 samples after t = 0")
    final = float(np.mean(data.mean_m[-max(1, len(data.mean_m) // 50):]))
    if not final > 0:
        raise FitError(f"load {data.load_N:g} N: the mean final displacement is {final:.3g} m; "
                       "creep under a compressive load must be positive (check the sign of the data)")
    dt_min = float(np.min(np.diff(data.time_s)))
    tau_lo, tau_hi = 0.2 * max(dt_min, 1e-9), 10.0 * data.duration_s
    c_scale = final / data.load_N
    lower = np.r_[np.full(n, np.log(c_scale * 1e-8)), np.full(n, np.log(tau_lo))]
    upper = np.r_[np.full(n, np.log(c_scale * 1e3)), np.full(n, np.log(tau_hi))]
    return final, lower, upper


def starting_points(data: PooledData, n: int, config: FitConfig,
                    previous: ChainFit | None = None) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Screened starts, best first: (pooled-curve RSS [m^2 w/o within part], ln c, ln tau).

    Every combination of n retardation times of the log-spaced grid, plus (if given) the
    (n-1)-element solution with one grid time added; compliances from non-negative least squares.
    """
    _, lower, upper = _search_box(data, n)
    tau_lo, tau_hi = math.exp(lower[n]), math.exp(upper[n])
    tau_grid = np.clip(np.geomspace(config.tau_start_min_s, config.tau_start_max_s,
                                    config.n_tau_starts), tau_lo * 1.01, tau_hi / 1.01)
    extra = []
    if previous is not None and previous.n_elements == n - 1:
        old = np.array(previous.chain.retardation_time_s)
        for tau in tau_grid:
            if np.all(np.abs(np.log(old / tau)) > 0.3):
                extra.append(np.sort(np.r_[old, tau]))
    return _screen_starts(data, n, tau_grid, extra)


def fit_chain(data: PooledData, n: int, config: FitConfig,
              previous: ChainFit | None = None) -> ChainFit:
    """Fit an n-element chain (Eq. 1) to the pooled tests of one load (see module doc)."""
    final, lower, upper = _search_box(data, n)
    problem = _Problem(data, n, lower, upper, scale_m=final)
    starts = starting_points(data, n, config, previous)
    if not starts:
        raise FitError(f"load {data.load_N:g} N: no start gives a positive creep curve")
    groups = len(data.time_s)
    varpro = _varpro_residual(problem)
    best = None
    for _, log_c, log_tau in starts[:config.n_refined_starts]:
        # Variable projection first (only the n retardation times are iterated), then the
        # positive parameterisation polishes (or, if the projected optimum has a negative
        # compliance, starts again from the screened start).
        theta, _, it_vp, _ = _levenberg_marquardt(varpro, log_tau, lower[n:], upper[n:],
                                                  config.max_iterations, groups)
        varpro(theta, jacobian=False)
        c = varpro.compliance
        p0 = np.r_[np.log(c), theta] if np.all(c > 0) else np.r_[log_c, log_tau]
        p, rss, iterations, converged = _levenberg_marquardt(
            problem.residual, p0, lower, upper, config.max_iterations, groups)
        iterations += it_vp
        # Each start is polished before the best is chosen, so that the choice compares minima:
        # a polished one first, then the lowest f, a difference within f's rounding
        # (K eps, K distinct sample times) being no difference (the earlier start is kept).
        p, rss, converged = _polish(problem, p)
        if best is None or (converged, -rss) > (best[3], -best[1] * (1 - groups * EPS)):
            best = (p, rss, iterations, converged)
    p, rss_scaled, iterations, converged = best

    order = np.argsort(p[n:], kind="stable")
    p = np.r_[p[:n][order], p[n:][order]]
    at_bound = _held(p, lower, upper)              # same box for every element
    compliance, tau = np.exp(p[:n]), np.exp(p[n:])
    chain = VoigtChain.from_tau(tuple(1.0 / compliance), tuple(tau))

    _, jac = problem.residual(p)
    rss_curve = rss_scaled * final ** 2            # back to m^2 (summed by CasADi, see _polish)
    rss = rss_curve + data.within_ss_m2             # pooled residual sum of squares [m^2]
    n_samples = data.n_samples
    k = 2 * n
    dof = n_samples - k
    s2 = rss / dof if dof > 0 else math.nan
    intervals, cond, notes = _intervals(p, jac * final, s2, n, config.confidence_level, dof,
                                        at_bound)
    for i in range(n):
        low, high = intervals[f"E{i + 1}_N_per_m"]
        tlow, thigh = intervals[f"tau{i + 1}_s"]
        if math.isnan(low):
            continue
        if not (0 < low and high <= 10 * low and 0 < tlow and thigh <= 10 * tlow):
            notes.append(f"element {i + 1} (tau {tau[i]:.3g} s): the {config.confidence_level:.0%} "
                         f"intervals of E [{low:.3g}, {high:.3g}] N/m and tau [{tlow:.3g}, "
                         f"{thigh:.3g}] s span more than a factor of 10: not identifiable on its own")
    if not converged:
        notes = notes + [f"the fit stopped after {iterations} Levenberg-Marquardt iterations "
                         "and the polish without reaching a minimum to machine precision"]
    # Information criteria from the likelihood of the group means (the mean curve when all tests
    # share one time grid): ybar_k ~ N(d(t_k), sigma^2 / w_k), K groups, k + 1 parameters with
    # sigma. Not the i.i.d. likelihood of all readings: there the test-to-test (specimen)
    # scatter, which is correlated along each test, swamps every difference between models.
    groups = len(data.time_s)
    loglik_term = groups * math.log(max(rss_curve, 1e-300) / groups)
    aic = loglik_term + 2 * (k + 1)
    bic = loglik_term + (k + 1) * math.log(groups)
    # RMS of (group mean - fit): on a shared grid, sum_k w (ybar - d)^2 / sum w is the mean
    # square of the mean curve's residual.
    return ChainFit(load_N=data.load_N, n_elements=n, chain=chain, intervals=intervals,
                    rss_m2=rss, n_samples=n_samples, aic=aic, bic=bic,
                    rms_m=math.sqrt(rss_curve / n_samples), rms_pooled_m=math.sqrt(rss / n_samples),
                    condition_number=cond,
                    iterations=iterations, converged=converged, notes=tuple(notes),
                    n_starts_refined=min(config.n_refined_starts, len(starts)))


@dataclass(frozen=True)
class LoadFit:
    """All chain fits at one load, and the pooled data they were fitted to."""

    data: PooledData
    fits: dict[int, ChainFit]

    @property
    def load_N(self) -> float:
        return self.data.load_N


@dataclass(frozen=True)
class FitResult:
    loads: dict[float, LoadFit]
    fit_time_s: float
    source: str

    def chains(self, n_elements: int = 4) -> dict[float, VoigtChain]:
        return {load: lf.fits[n_elements].chain for load, lf in self.loads.items()}


def group_by_load(tests: list[CreepTest]) -> dict[float, list[CreepTest]]:
    groups: dict[float, list[CreepTest]] = {}
    for test in tests:
        groups.setdefault(float(test.load_N), []).append(test)
    return dict(sorted(groups.items()))


def fit_tests(tests: list[CreepTest], config: FitConfig = FitConfig(), *,
              elements: tuple[int, ...] | None = None, source: str | Path = "") -> FitResult:
    """Fit 1..config.max_elements element chains (or just ``elements``) at every load."""
    if not tests:
        raise DataError("the creep store holds no tests", file=source or None)
    elements = tuple(elements or range(1, config.max_elements + 1))
    if not all(isinstance(n, int) and 1 <= n <= MAX_ELEMENTS for n in elements):
        raise ParameterError(f"elements must be whole numbers in 1..{MAX_ELEMENTS}, got {elements}")
    start = time.perf_counter()
    loads = {}
    for load, group in group_by_load(tests).items():
        t0 = time.perf_counter()
        data = pool_tests(group, source=source, min_tests=config.min_tests_per_load)
        fits: dict[int, ChainFit] = {}
        previous = None
        for n in sorted(elements):      # nested: each fit also starts from the one before
            previous = fits[n] = fit_chain(data, n, config, previous)
        loads[load] = LoadFit(data, fits)
        top = fits[max(elements)]
        log.info("load %g N: %d tests, %d samples; %d-element rms %.4g mm, taus %s s (%.2f s)",
                 load, data.n_tests, data.n_samples, top.n_elements, top.rms_m * 1e3,
                 ", ".join(f"{t:.3g}" for t in top.chain.retardation_time_s),
                 time.perf_counter() - t0)
    return FitResult(loads=loads, fit_time_s=time.perf_counter() - start, source=str(source))


def fit_store(path: str | Path, config: FitConfig = FitConfig()) -> FitResult:
    """Read a creep store (``lapcam ingest``'s HDF5) and fit every load."""
    tests = read_store(path)
    return fit_tests(tests, config, source=path)


def _value_columns(n_max: int = MAX_ELEMENTS) -> list[str]:
    return ([f"E{i}_N_per_m" for i in range(1, n_max + 1)]
            + [f"eta{i}_Ns_per_m" for i in range(1, n_max + 1)]
            + [f"tau{i}_s" for i in range(1, n_max + 1)])


#: Significant digits of the written numbers (module doc, "Digits"): the most digits for which
#: the largest difference between two BLAS kernels (OpenBLAS Haswell and SkylakeX, bundled data)
#: stays below a thousandth of the last digit. Fitted E, eta, tau (the polished minimum, 2.7e-11
#: relative apart): 7.
VALUE_DIGITS = 7


#: Ends of the intervals (the SVD of the Jacobian at the minimum, 5.4e-10 apart): 6.
INTERVAL_DIGITS = 6


#: Numbers of the minimum's value (aic, bic and the RMS residuals: second order in the
#: parameters, 3e-15 apart): 10.
OBJECTIVE_DIGITS = 10


#: Every other number of metrics.json (deviations, autocorrelations, final displacement,
#: condition number: 3.8e-11 apart): 7.
METRIC_DIGITS = 7


OBJECTIVE_KEYS = ("aic", "bic", "rms_mm", "rms_pooled_mm")


def significant(value: float, digits: int) -> float:
    """value rounded to ``digits`` significant digits (0, inf and NaN as they are)."""
    if not math.isfinite(value) or value == 0:
        return value
    return float(f"{value:.{digits}g}")


def _written(item, digits: int):
    """item (a number, or nested dicts and lists of them) with every float rounded to its
    digits: OBJECTIVE_DIGITS under an OBJECTIVE_KEYS key, ``digits`` elsewhere."""
    if isinstance(item, dict):
        return {key: _written(value, OBJECTIVE_DIGITS if key in OBJECTIVE_KEYS else digits)
                for key, value in item.items()}
    if isinstance(item, list):
        return [_written(value, digits) for value in item]
    return significant(item, digits) if isinstance(item, float) else item


def parameters_frame(result: FitResult) -> pd.DataFrame:
    """One row per (load, n_elements) in the parameters.csv layout (SI units, NaN = absent),
    every number rounded to its digits (VALUE_DIGITS, INTERVAL_DIGITS, OBJECTIVE_DIGITS)."""
    values = _value_columns()
    columns = (["load_N", "n_elements"] + values
               + [f"{c}_ci_{side}" for c in values for side in ("low", "high")]
               + ["aic", "bic", "rms_mm"])
    rows = []
    for load, lf in result.loads.items():
        for n, fit in sorted(lf.fits.items()):
            row = dict.fromkeys(columns, math.nan)
            row.update(_written({"aic": fit.aic, "bic": fit.bic, "rms_mm": fit.rms_m * 1e3},
                                OBJECTIVE_DIGITS), load_N=load, n_elements=n)
            for i, (E, eta, tau) in enumerate(zip(fit.chain.stiffness_N_per_m,
                                                  fit.chain.viscosity_Ns_per_m,
                                                  fit.chain.retardation_time_s), start=1):
                row.update(_written({f"E{i}_N_per_m": E, f"eta{i}_Ns_per_m": eta,
                                     f"tau{i}_s": tau}, VALUE_DIGITS))
            for name, (low, high) in fit.intervals.items():
                row.update(_written({f"{name}_ci_low": low, f"{name}_ci_high": high},
                                    INTERVAL_DIGITS))
            rows.append(row)
    frame = pd.DataFrame(rows, columns=columns)
    frame["n_elements"] = frame["n_elements"].astype(int)
    return frame


def _lag1(x: np.ndarray) -> float:
    """Lag-1 autocorrelation of a residual sequence (NaN if too short or constant)."""
    if len(x) < 3 or np.std(x[:-1]) == 0 or np.std(x[1:]) == 0:
        return math.nan
    return float(np.corrcoef(x[:-1], x[1:])[0, 1])


def _residual(lf: LoadFit, n_elements: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(time_s, mean curve of the tests minus the n_elements fit [m], fitted final displacement
    [m]) of one load."""
    fit = lf.fits[n_elements]
    t, mean, _, _ = lf.data.mean_curve()
    return t, mean - fit.predict_m(t), float(fit.predict_m(lf.data.duration_s))


def deviation_pct(lf: LoadFit, n_elements: int) -> tuple[float, float, float]:
    """(max |mean curve - fit|, max |running mean of it|, time [s] of the latter's maximum),
    the deviations in % of the fitted final displacement.

    The running mean spans 1 % of the samples: it keeps a systematic misfit and averages the
    reading noise, which dominates the plain maximum at small loads (at 0.5 N the bundled
    data's plain maximum is about 10 %, its running mean about 1 %)."""
    t, resid, final = _residual(lf, n_elements)
    window = max(1, len(resid) // 100)
    smooth = np.convolve(resid, np.ones(window) / window, mode="valid")
    worst = int(np.argmax(np.abs(smooth)))
    return (100.0 * float(np.max(np.abs(resid))) / final,
            100.0 * abs(float(smooth[worst])) / final, float(t[worst + window // 2]))


#: A load shows creep when its mean displacement grows from the first sample to the end of
#: the record (the mean of its last 2 %) by more than this many standard deviations of the
#: mean curve's reading noise: below that, the "creep" a fit explains is noise.
MIN_CREEP_TO_NOISE = 3.0


def creep_rise(data: PooledData) -> tuple[float, float]:
    """(rise [m] of the mean displacement from the first sample to the end of the record, noise
    [m]: standard deviation of the mean curve's reading noise).

    The noise comes from successive differences (robust: median absolute deviation), which a
    smooth creep curve hardly changes: for white noise of sd s, a difference has sd s sqrt(2).
    """
    y = data.mean_m
    end = float(np.mean(y[-max(1, len(y) // 50):]))
    steps = np.diff(y)
    mad = float(np.median(np.abs(steps - np.median(steps)))) if steps.size else 0.0
    return end - float(y[0]), 1.4826 * mad / math.sqrt(2.0)


def quality_problems(result: FitResult, config: FitConfig) -> list[str]:
    """Why the fit of a load cannot be trusted (one sentence per problem, naming the load and
    the figure; empty when every load passes).

    A load fails when its record is shorter than ``config.min_duration_s``, when its data show
    no creep (:data:`MIN_CREEP_TO_NOISE`), or when the largest |mean curve - fitted curve| of
    its largest chain (running mean, :func:`deviation_pct`) exceeds
    ``config.max_deviation_running_mean_pct_of_final`` % of the fitted final displacement.
    """
    problems = []
    for load, lf in result.loads.items():
        n = max(lf.fits)
        data = lf.data
        if data.duration_s < config.min_duration_s:
            problems.append(f"load {load:g} N: the record is {data.duration_s:.3g} s long; "
                            f"expected at least fit.min_duration_s = {config.min_duration_s:g} s")
        rise, noise = creep_rise(data)
        if not rise > MIN_CREEP_TO_NOISE * noise:
            problems.append(f"load {load:g} N: no creep: the mean displacement changes by "
                            f"{rise * 1e3:.3g} mm from t = {data.time_s[0]:.3g} s to the end "
                            f"against a reading noise of {noise * 1e3:.3g} mm; expected it to "
                            f"grow by more than {MIN_CREEP_TO_NOISE:g} x the noise")
            continue
        _, deviation, at = deviation_pct(lf, n)
        limit = config.max_deviation_running_mean_pct_of_final
        if not deviation <= limit:
            problems.append(f"load {load:g} N: the {n}-element fit deviates from the running "
                            f"mean of the tests by {deviation:.3g} % of its final displacement "
                            f"(at t = {at:.3g} s); expected at most "
                            f"fit.max_deviation_running_mean_pct_of_final = {limit:g} %")
    return problems


def metrics_dict(result: FitResult, n_elements: int) -> dict:
    """Per-load fit quality of the n_elements chain and the AIC/BIC choice (the fit time is not
    here: it differs from run to run; the stage writes it to its timing file), every number
    rounded to its digits (METRIC_DIGITS, OBJECTIVE_DIGITS under OBJECTIVE_KEYS)."""
    out = {"n_elements_reported": n_elements,
           "confidence_intervals": (
               "Wald intervals from s^2 (J^T J)^-1 of the pooled fit, in log parameters. They "
               "take every reading as independent, but the residual of a test is mostly its "
               "specimen's deviation, correlated along the test (test_residual_lag1_"
               "autocorrelation, per load), so the intervals are optimistic"),
           "information_criteria": (
               "aic, bic from the Gaussian likelihood of the mean curve (group means of the "
               "readings at each sample time); residual_lag1_autocorrelation is that of the "
               "mean curve's residual"),
           "loads": {}}
    for load, lf in result.loads.items():
        fit = lf.fits[n_elements]
        _, resid, final = _residual(lf, n_elements)
        lag1 = _lag1(resid)
        test_lag1 = float(np.mean([_lag1(t.displacement_m - fit.predict_m(t.time_s))
                                   for t in lf.data.tests]))
        aic = {n: f.aic for n, f in lf.fits.items()}
        bic = {n: f.bic for n, f in lf.fits.items()}
        deviation, deviation_running, _ = deviation_pct(lf, n_elements)
        out["loads"][f"{load:g}"] = {
            "load_N": load,
            "n_tests": lf.data.n_tests,
            "n_samples": fit.n_samples,
            "max_deviation_pct_of_final": deviation,
            "max_deviation_running_mean_pct_of_final": deviation_running,
            "rms_mm": fit.rms_m * 1e3,
            "rms_pooled_mm": fit.rms_pooled_m * 1e3,
            "final_displacement_mm": final * 1e3,
            "residual_lag1_autocorrelation": lag1,
            "test_residual_lag1_autocorrelation": test_lag1,
            "condition_number_JtJ": fit.condition_number,
            "converged": fit.converged,
            "n_elements_best_aic": min(aic, key=aic.get),
            "n_elements_best_bic": min(bic, key=bic.get),
            "aic": {str(n): v for n, v in aic.items()},
            "bic": {str(n): v for n, v in bic.items()},
            "notes": {str(n): list(f.notes) for n, f in lf.fits.items() if f.notes},
        }
    return _written(out, METRIC_DIGITS)

