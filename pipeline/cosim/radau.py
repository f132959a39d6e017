"""Radau IIA (order 5) with warm restarts: the stiff solver of the co-simulation master.

The master's inputs jump at every sample instant of a discrete block (a controller updates
its output every 10 ms), so the solution is continuous there but its derivative is not. A
multistep method (BDF) must throw its history away at each instant and climb back from order
1 with small steps; Radau IIA is a one-step method (3-stage collocation, order 5, stiffly
accurate, L-stable), so a restart costs nothing but the new right-hand side at the instant:
the step size, the Jacobian and the LU factors of the Newton matrices carry over. With a
100 Hz block and step sizes above 10 ms every interval is then one step, and consecutive
intervals of equal length reuse the same LU factors.

The step is scipy's ``Radau`` (Hairer & Wanner, *Solving ODEs II*, Sec. IV.8: simplified
Newton on the transformed collocation system, one real and one complex LU per step size,
third-order embedded error estimate, Gustafsson's predictive step-size controller), with
three changes for the master:

* **Restarts** keep h, J and the LUs (:meth:`Radau5.restart`); the first step after one
  starts Newton from zero increments (the old collocation polynomial has the old slope).
* **Modified Newton with a costly Jacobian.** J (from the FMUs' directional derivatives,
  milliseconds) is recomputed only when Newton fails to converge with the current one, or
  converges slowly (rate above ``jac_rate``); a fresh J is evaluated at the start of the
  step, after the instant's input update.
* **Refused trial states.** When the right-hand side raises :class:`CosimError` at a trial
  state (an FMU refuses an input outside its declared range), the Newton iteration counts as
  not converged and the step is halved; only a failure that persists down to the smallest
  representable step or for ``max_rejections`` consecutive attempts is an error, naming t, h
  and the last cause. A run cannot hang: more than ``max_tiny_steps`` accepted steps in a row
  below ``h_min_rel`` x max(1, t), or ``max_steps_per_advance`` steps in one call, are errors.

The linear algebra is supplied by the caller: ``linear(J)`` returns an object whose
``factor_shifted(sigma)`` factorizes ``sigma I - J`` (sigma real or complex) and returns an object
with ``solve(b)`` (:class:`lapcam.pipeline.cosim.linalg.BorderedBanded`).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
from lapcam.pipeline.cosim.errors import CosimError

# ---- Radau IIA coefficients (as in scipy.integrate._ivp.radau, Hairer & Wanner IV.8) ----------
S6 = 6 ** 0.5
C = np.array([(4 - S6) / 10, (4 + S6) / 10, 1])
E = np.array([-13 - 7 * S6, -13 + 7 * S6, -1]) / 3
MU_REAL = 3 + 3 ** (2 / 3) - 3 ** (1 / 3)
MU_COMPLEX = (3 + 0.5 * (3 ** (1 / 3) - 3 ** (2 / 3))
              - 0.5j * (3 ** (5 / 6) + 3 ** (7 / 6)))
T = np.array([
    [0.09443876248897524, -0.14125529502095421, 0.03002919410514742],
    [0.25021312296533332, 0.20412935229379994, -0.38294211275726192],
    [1, 1, 0]])
TI = np.array([
    [4.17871859155190428, 0.32768282076106237, 0.52337644549944951],
    [-4.17871859155190428, -0.32768282076106237, 0.47662355450055044],
    [0.50287263494578682, -2.57192694985560522, 0.59603920482822492]])
TI_REAL = TI[0]
TI_COMPLEX = TI[1] + 1j * TI[2]
P = np.array([
    [13 / 3 + 7 * S6 / 3, -23 / 3 - 22 * S6 / 3, 10 / 3 + 5 * S6],
    [13 / 3 - 7 * S6 / 3, -23 / 3 + 22 * S6 / 3, 10 / 3 - 5 * S6],
    [1 / 3, -8 / 3, 10 / 3]])

NEWTON_MAXITER = 7   # simplified Newton iterations per attempt (Hairer's RADAU5 default)
MIN_FACTOR = 0.2     # largest step decrease after a failed error test
MAX_FACTOR = 10.0    # largest step increase


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.dot(x, x) / x.size)) if x.size else 0.0


def _predict_factor(h, h_old, err, err_old) -> float:
    """Gustafsson's predictive controller (scipy ``radau.predict_factor``)."""
    if err_old is None or h_old is None or err == 0:
        multiplier = 1.0
    else:
        multiplier = h / h_old * (err_old / err) ** 0.25
    with np.errstate(divide="ignore"):
        return min(1.0, multiplier) * err ** -0.25 if err > 0 else MAX_FACTOR


class Dense:
    """The collocation polynomial of the last step: y(t) for t in [t_old, t_new]."""

    __slots__ = ("t_old", "h", "y_old", "Q")

    def __init__(self, t_old, h, y_old, Z, Q=None):
        self.t_old, self.h, self.y_old = t_old, h, y_old
        self.Q = Z.T @ P if Q is None else Q

    def __call__(self, t: float) -> np.ndarray:
        x = (t - self.t_old) / self.h
        return self.y_old + self.Q @ np.array([x, x * x, x * x * x])

    def at(self, ts: np.ndarray) -> np.ndarray:
        """y at several times, one row each (one product instead of one per time)."""
        x = (ts - self.t_old) / self.h
        return self.y_old + (self.Q @ np.array([x, x * x, x * x * x])).T


class Radau5:
    """Radau IIA order 5 with warm restarts (module docstring).

    ``fun(t, y)`` -> dy/dt (a new array; may raise :class:`CosimError` at trial states),
    ``jac(t, y)`` -> sparse J, ``linear(J)`` -> structure with ``factor_shifted(sigma)``.
    ``rtol`` scalar, ``atol`` per component. Method constants (numerical, not physical):
    ``jac_rate``: Newton contraction above which J is refreshed after the step;
    ``jac_partial``/``max_partial``: a cheaper refresh and how many may follow each other
    before a full one; ``newton_maxiter``; ``giveup_rate``: below this contraction Newton is
    not stopped early on a pessimistic forecast; ``predictor``: "jump" (the first guess
    after a restart continues the last polynomial plus the derivative's jump) or "zero";
    ``lu_cache``: LU pairs kept per J (steps of equal length reuse them); ``h_grid`` and
    ``lu_reuse``: step quantisation and approximate LU reuse (0 = off; the master reuses
    within 5 %: :data:`lapcam.pipeline.cosim.integration.LU_REUSE`); the guards
    ``h_min_rel``/``max_tiny_steps``,
    ``max_rejections``, ``max_steps_per_advance`` (module docstring); ``attempt``: an
    optional compiled replacement of a whole step attempt (predictor, Newton, error
    estimate, the derivative at the step's end; :meth:`_attempt`), or None.
    """

    def __init__(self, fun: Callable, jac: Callable, linear: Callable, rtol: float,
                 atol: np.ndarray, *, jac_rate: float = 0.3, h_min_rel: float = 1e-12,
                 max_tiny_steps: int = 200,
                 max_rejections: int = 60, max_steps_per_advance: int = 200_000,
                 lu_cache: int = 6, h_grid: float = 0.0, lu_reuse: float = 0.0,
                 jac_partial: Callable | None = None, max_partial: int = 4,
                 predictor: str = "jump", newton_maxiter: int = NEWTON_MAXITER,
                 giveup_rate: float = 0.3, attempt: Callable | None = None):
        self.fun, self.jac, self.linear = fun, jac, linear
        self.attempt = attempt
        self.jac_partial, self.max_partial = jac_partial, max_partial
        self.predictor, self.newton_maxiter = predictor, newton_maxiter
        self.giveup_rate = giveup_rate
        self.jump = None
        self.n_partial = 0  # partial refreshes since the last full J
        self.rtol, self.atol = float(rtol), np.asarray(atol, dtype=float)
        self.newton_tol = max(10 * np.finfo(float).eps / rtol, min(0.03, rtol ** 0.5))
        self.jac_rate, self.h_min_rel, self.max_tiny_steps = jac_rate, h_min_rel, max_tiny_steps
        self.max_rejections, self.max_steps = max_rejections, max_steps_per_advance
        self.lu_cache_size, self.h_grid, self.lu_reuse = lu_cache, h_grid, lu_reuse
        self.h: float | None = None       # proposed size of the next step
        self.h_restart: float | None = None  # proposed size of the first step after a restart
        self.J = self.lin = None
        self.J_current = False   # J evaluated at the start of the current step
        self.h_conv = 0.0        # the longest step that converged with the current J
        self.J_partial = False   # the current J is a partial refresh
        self.J_wanted = True     # evaluate a new J at the start of the next step
        self.lus: dict[float, tuple] = {}  # h -> (LU_real, LU_complex) for the current J
        self.h_old = self.err_old = None
        self.n_steps = self.n_rejected = self.n_newton_failures = 0
        self.n_trial_failures = self.n_lu = self.n_jac = 0
        self.jac_reasons: dict[str, int] = {}
        self.t = self.y = self.f = None
        self.dense, self.first = None, True
        self.faccon = 1.0  # rate / (1 - rate) of the last converged Newton iteration

    # -- state ------------------------------------------------------------------------------
    def restart(self, t: float, y: np.ndarray) -> None:
        """Continue from (t, y) with a new right-hand side (inputs jumped at t): keeps the
        step size, the Jacobian and the LU factors; forgets the step-size history."""
        self.t, self.y = float(t), np.array(y, dtype=float)
        f_left = self.f if self.dense is not None and self.f is not None and abs(
            self.t - (self.dense.t_old + self.dense.h)) <= 1e-12 * max(1.0, abs(self.t)) \
            else None
        self.f = self.fun(self.t, self.y)
        # Newton's first guess after the jump: the last step's polynomial continued, plus
        # the jump of the derivative times the time since the instant
        self.jump = None if f_left is None else self.f - f_left
        self.h_old = self.err_old = None
        self.first = True
        if self.h is None:
            self.h = self._initial_step()

    def _initial_step(self) -> float:
        scale = self.atol + np.abs(self.y) * self.rtol
        d0, d1 = _rms(self.y / scale), _rms(self.f / scale)
        h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
        return float(min(max(h0, 1e-9), 1e-2))

    def _new_jacobian(self, why: str, partial: bool = False) -> None:
        """A new J at the current point: full, or partial (``jac_partial``: the costly
        parts kept from the last full J; at most ``max_partial`` in a row)."""
        partial = partial and self.jac_partial is not None and self.J is not None \
            and self.n_partial < self.max_partial
        why = why + (" (partial)" if partial else "")
        self.jac_reasons[why] = self.jac_reasons.get(why, 0) + 1
        if partial:
            self.J = self.jac_partial(self.t, self.y)
            self.n_partial += 1
        else:
            self.J = self.jac(self.t, self.y)
            self.n_partial = 0
        self.J_partial = partial
        self.lin = self.linear(self.J)
        self.n_jac += 1
        self.J_current, self.J_wanted = True, False
        self.h_conv = 0.0   # the longest step that converged with this J
        self.lus = {}

    def _lu(self, h: float) -> tuple:
        """The LU pair of ``MU/h I - J`` from the cache (a step within 1e-6 relative of a
        cached one reuses it: the iteration matrix need not be exact) or new."""
        near = [(abs(h / k - 1.0), k) for k in self.lus]
        lu = None
        if near:
            dist, k = min(near)
            if dist <= max(1e-6, self.lu_reuse):
                lu = self.lus[k]
        if lu is None:
            lu = (self.lin.factor_shifted(MU_REAL / h), self.lin.factor_shifted(MU_COMPLEX / h))
            self.n_lu += 1
            if len(self.lus) >= self.lu_cache_size:
                self.lus.pop(next(iter(self.lus)))
            self.lus[h] = lu
        return lu

    def _quantize(self, h: float) -> float:
        """Round a proposed step down to the grid 2**(k * h_grid) (h_grid > 0), so that steps
        repeat and their LU factors can be reused; 0 switches it off."""
        if self.h_grid <= 0 or h <= 0:
            return h
        k = math.floor(math.log2(h) / self.h_grid + 1e-9)
        return 2.0 ** (k * self.h_grid)

    # -- stepping ---------------------------------------------------------------------------
    def advance(self, t_end: float, on_step: Callable | None = None) -> None:
        """Step from the current t to exactly ``t_end``; ``on_step(dense)`` after each step."""
        steps = tiny = 0
        while self.t < t_end:
            self.step(t_end)
            steps += 1
            if on_step is not None:
                on_step(self.dense)
            tiny = tiny + 1 if self.h_old < self.h_min_rel * max(1.0, abs(self.t)) else 0
            if tiny > self.max_tiny_steps:
                raise CosimError(f"the step size collapsed to {self.h_old:.3g} s at t = "
                                 f"{self.t:.9g} s ({tiny} steps in a row): a discontinuity the "
                                 f"solver cannot pass (put it on a sample instant or a "
                                 f"breakpoint) or a stuck system")
            if steps > self.max_steps:
                raise CosimError(f"the solver took {steps} steps without reaching t = "
                                 f"{t_end:.9g} s (now t = {self.t:.9g} s, step {self.h:.3g} "
                                 f"s): the system is stuck; check its inputs and parameters")

    def _attempt(self, t, y, h, t_new, predict, first, LU_real, LU_complex):
        """A whole step attempt by the compiled ``attempt`` (the same predictor, Newton
        iteration and error estimate as the Python path; the derivative at t_new when the
        estimate passes) -> (converged, n_iter, Z, rate, cause, (y_new, err, error, Z^T E / h,
        f_new or None, Q)), or None when there is none or it does not take these factors."""
        if self.attempt is None:
            return None
        faccon = max(self.faccon, np.finfo(float).eps) ** 0.8
        res = self.attempt(t, y, self.f, h, t_new, self.dense if predict else None,
                           self.jump if predict and first else None, LU_real, LU_complex,
                           faccon, self.newton_maxiter, self.giveup_rate, self.newton_tol,
                           self.atol, self.rtol)
        if res is None:
            return None
        status, n_iter, Z, rate, faccon, cause, err, y_new, f_new, error, ZE, Q = res
        if status == 0:
            self.faccon = faccon
            return True, n_iter, Z, rate, "", (y_new, err, error, ZE, f_new, Q)
        if status == 4:
            self.n_trial_failures += 1
        return False, n_iter, Z, rate, cause, None

    def _collocation(self, t, y, h, Z0, scale, LU_real, LU_complex):
        """Simplified Newton on the collocation system -> (converged, n_iter, Z, rate, cause).

        Convergence test as in Hairer's RADAU5: after each update the remaining error is
        estimated as ``faccon * |dW|`` with ``faccon = rate / (1 - rate)``; before a rate is
        known (first iteration) the last step's faccon is used (raised to the power 0.8), so
        a step whose first update is already at rounding level is accepted instead of being
        judged on the ratio of two rounding errors."""
        faccon = max(self.faccon, np.finfo(float).eps) ** 0.8
        n = y.shape[0]
        M_real, M_complex = MU_REAL / h, MU_COMPLEX / h
        W = TI @ Z0
        Z = Z0
        F = np.empty((3, n))
        ch = h * C
        dW = np.empty_like(W)
        dW_norm_old, rate = None, None
        maxiter = self.newton_maxiter
        for k in range(maxiter):
            try:
                for i in range(3):
                    F[i] = self.fun(t + ch[i], y + Z[i])
            except CosimError as exc:
                self.n_trial_failures += 1
                return False, k + 1, Z, rate, f"a trial state was refused: {exc}"
            if not np.all(np.isfinite(F)):
                return False, k + 1, Z, rate, "non-finite derivatives at a trial state"
            f_real = F.T @ TI_REAL - M_real * W[0]
            f_complex = F.T @ TI_COMPLEX - M_complex * (W[1] + 1j * W[2])
            dW_real = LU_real.solve(f_real)
            dW_complex = LU_complex.solve(f_complex)
            dW[0] = dW_real
            dW[1] = dW_complex.real
            dW[2] = dW_complex.imag
            dW_norm = _rms((dW / scale).ravel())  # RMS over the 3 n components (as scipy)
            if not math.isfinite(dW_norm):
                return False, k + 1, Z, rate, "the Newton iteration diverged (non-finite)"
            if dW_norm_old is not None:
                rate = dW_norm / dW_norm_old
                if rate >= 0.99 or (rate > self.giveup_rate and rate ** (maxiter - k)
                                    / (1 - rate) * dW_norm > self.newton_tol):
                    return False, k + 1, Z, rate, f"Newton did not converge (rate {rate:.3g})"
                faccon = rate / (1 - rate)
            W += dW
            Z = T @ W
            if faccon * dW_norm <= self.newton_tol:
                self.faccon = faccon
                return True, k + 1, Z, rate, ""
            dW_norm_old = dW_norm
        return False, maxiter, Z, rate, "Newton did not converge in time"

    def _plan(self, t: float, h: float, t_end: float, stretch: float = 1.25) -> float:
        """Step size towards t_end: the whole rest if it is within ``stretch`` x h, half of
        it if it is under 2 h (no sliver of a last step). After a rejection stretch is 1,
        so that the step does shrink."""
        rest = t_end - t
        if rest <= stretch * h:
            return rest
        if rest < 2.0 * h:
            return 0.5 * rest
        return h

    def _newton(self, t, y, h_try, t_new, predict, first):
        """The collocation system of a step from (t, y) to t_new solved by simplified Newton,
        compiled (``attempt``) or in Python, with J refreshed when it is the stale one ->
        (converged, n_iter, Z, rate, cause, the compiled attempt's estimate or None, the real
        LU factors)."""
        Z0 = scale = None   # the Python path's predictor and scale, made when needed
        while True:
            try:
                LU_real, LU_complex = self._lu(h_try)
                done = self._attempt(t, y, h_try, t_new, predict, first, LU_real,
                                     LU_complex)
                if done is not None:
                    converged, n_iter, Z, rate, why, estimate = done
                else:
                    if Z0 is None:
                        if predict:
                            Z0 = self.dense.at(t + h_try * C) - y
                            if first:
                                Z0 += np.outer(h_try * C, self.jump)
                        else:
                            Z0 = np.zeros((3, y.shape[0]))
                        scale = self.atol + np.abs(y) * self.rtol
                    converged, n_iter, Z, rate, why = self._collocation(
                        t, y, h_try, Z0, scale, LU_real, LU_complex)
                    estimate = None
            except np.linalg.LinAlgError as exc:
                self.lus.pop(h_try, None)
                converged, why = False, f"the Newton matrix could not be factorized ({exc})"
            if converged:
                self.h_conv = max(self.h_conv, h_try)
                return True, n_iter, Z, rate, why, estimate, LU_real
            # A fresh J helps only if the old one is the problem: Newton failed at a step
            # no longer than one that converged with it. A longer step fails because of
            # the nonlinearity (contact edges moving): halving is far cheaper than J.
            if (self.J_current and not self.J_partial) or h_try > self.h_conv * (1 + 1e-9):
                return False, None, None, None, why, None, None
            # stale J: try again with a fresh one (partial first, then full)
            self._new_jacobian("Newton failure", partial=not self.J_current)

    def step(self, t_end: float) -> None:
        t, y, f = self.t, self.y, self.f
        first = self.first
        h = self.h
        if first and self.h_restart is not None:
            h = min(h, self.h_restart)
        h = self._quantize(h)
        h_min = 10 * abs(np.nextafter(t, np.inf) - t)  # below this t + h == t (scipy's)
        h = max(h, h_min)  # a proposal below it is raised; only a rejection below it fails
        rejections, cause = 0, ""
        if self.J is None or self.J_wanted:
            self._new_jacobian("first" if self.J is None else "slow Newton convergence",
                               partial=True)
        else:
            self.J_current = False
        while True:
            if h < h_min or rejections > self.max_rejections:
                raise CosimError(f"the solver cannot advance from t = {t:.9g} s (step "
                                 f"{h:.3g} s after {rejections} rejected attempts): {cause}")
            h_try = self._plan(t, h, t_end, 1.0 if rejections else 1.25)
            t_new = t_end if h_try == t_end - t else t + h_try
            h_try = t_new - t
            predict = self.dense is not None and (not first or (self.predictor == "jump"
                                                                and self.jump is not None))
            converged, n_iter, Z, rate, why, estimate, LU_real = self._newton(
                t, y, h_try, t_new, predict, first)
            if not converged:
                self.n_newton_failures += 1
                rejections += 1
                cause = why
                h = self._quantize(0.5 * h_try)
                continue
            if estimate is not None:   # computed with the attempt (the same formulas)
                y_new, err, error, ZE, f_new, Q = estimate
            else:
                y_new = y + Z[-1]
                ZE = Z.T @ E / h_try
                error = LU_real.solve(f + ZE)
                scale = self.atol + np.maximum(np.abs(y), np.abs(y_new)) * self.rtol
                err = _rms(error / scale)
                f_new = Q = None
            safety = 0.9 * (2 * self.newton_maxiter + 1) / (2 * self.newton_maxiter + n_iter)
            if (rejections or first) and err > 1:
                scale = self.atol + np.maximum(np.abs(y), np.abs(y_new)) * self.rtol
                try:  # Hairer's improved estimate for the first and rejected steps
                    error = LU_real.solve(self.fun(t, y + error) + ZE)
                    err = _rms(error / scale)
                    f_new = None   # evaluated with the first estimate's verdict only
                except CosimError:
                    pass
            if err > 1:
                factor = _predict_factor(h_try, self.h_old, err, self.err_old)
                h = self._quantize(h_try * max(MIN_FACTOR, safety * factor))
                rejections += 1
                self.n_rejected += 1
                cause = f"the error test failed (error norm {err:.3g})"
                continue
            try:
                if f_new is None:
                    f_new = self.fun(t_new, y_new)
            except CosimError as exc:  # the new point itself is refused: a smaller step
                self.n_trial_failures += 1
                rejections += 1
                cause = f"the step's end state was refused: {exc}"
                h = self._quantize(0.5 * h_try)
                continue
            break
        self.n_steps += 1
        if n_iter > 2 and rate is not None and rate > self.jac_rate:
            self.J_wanted = True
        factor = min(MAX_FACTOR, safety * _predict_factor(h_try, self.h_old, err, self.err_old))
        if 1.0 <= factor < 1.2:
            factor = 1.0
        h_next = h_try * factor
        if first:
            self.h_restart = h_next
        if rejections:
            h_next = min(h_next, h_try)  # no increase right after a rejection (Hairer)
        elif h_try < h:
            h_next = max(h_next, h)   # the end of the interval cut the step, not the error
        self.h_old, self.err_old = h_try, err
        self.h = h_next
        self.dense = Dense(t, h_try, y, Z, Q)
        self.t, self.y, self.f = t_new, y_new, f_new
        self.first = False
