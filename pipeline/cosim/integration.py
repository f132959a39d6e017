"""Integration of the continuous part between two instants (no input discontinuity inside):
one Radau IIA solver for the whole run (:class:`RadauIntegration`), or scipy's BDF restarted
cold at every instant (:class:`BdfIntegration`, the first version, kept for comparison). Both
record the output points inside the interval and tell the FMUs that need it about each
completed step."""

from __future__ import annotations

import math

import numpy as np
from lapcam.pipeline.cosim.compiled_step import CompiledStep
from lapcam.pipeline.cosim.errors import CosimError
from lapcam.pipeline.cosim.evaluation import Evaluator
from lapcam.pipeline.cosim.jacobian import JacobianAssembler
from lapcam.pipeline.cosim.linalg import BorderedBanded
from lapcam.pipeline.cosim.radau import Radau5
from lapcam.pipeline.cosim.recording import Recorder
from scipy.integrate import BDF

#: The Radau solver's tolerances are this factor times the run's rtol and atol (see
#: RadauIntegration).
RADAU_TOLERANCE_FACTOR = 0.3
#: A step within this relative distance of one whose LU pair is cached reuses that pair (the
#: Newton matrix need not be exact: modified Newton converges with it, to the same tolerance).
#: Measured on components.yaml, 10 s at rtol 1e-6 (D jumps every 10 ms, 4,400 steps): LU
#: pairs 2,674 -> 828, 1.96 -> 1.40 s; F_c at the end equal to 8 digits; neutral to slightly
#: faster on the other benchmark systems (bench_cosim.py) and on an interaction run.
LU_REUSE = 0.05


class RadauIntegration:
    """Radau IIA from instant to instant: step size, Jacobian and LUs carry over the
    instants (:class:`~lapcam.pipeline.cosim.radau.Radau5`)."""

    def __init__(self, evaluator: Evaluator, jacobians: JacobianAssembler, rtol: float,
                 atol: np.ndarray, orderings: dict):
        self.evaluator = evaluator
        # Radau's error estimate is filtered through (I - h gamma J)^-1: it discounts
        # errors in the stiff modes, and the contact penalty layer turns those into force
        # errors 1000x larger (F_n = k_pen x gap). The step is therefore controlled to
        # RADAU_TOLERANCE_FACTOR x rtol (measured on test_interaction's rig run, rtol 1e-6:
        # tissue.F_n within 7e-6 relative of native CVODES at rtol 1e-8 after the speed
        # step with the factor 0.3, 4e-6 with 0.1, 8e-4 with 1).
        f = RADAU_TOLERANCE_FACTOR

        def linear(J):
            return BorderedBanded(J, orderings=orderings)
        self.solver = Radau5(evaluator.rhs, jacobians.jacobian, linear, f * rtol, f * atol,
                             lu_reuse=LU_REUSE,
                             jac_partial=(jacobians.jacobian_partial
                                          if jacobians.partial_jacobian_useful else None),
                             attempt=(CompiledStep(evaluator)
                                      if evaluator.native is not None else None))

    def integrate(self, t0: float, x0: np.ndarray, t_end: float, recorder: Recorder,
                  k_out: int) -> tuple[np.ndarray, float]:
        """From (t0, x0) to t_end; records the output points k_out, ... inside the interval.
        Returns (x, t_end)."""
        ev, solver = self.evaluator, self.solver
        ev.begin_interval(t0, t_end)
        solver.restart(t0, x0)

        def on_step(dense):
            if ev.completing:
                ev.complete_step(solver.t, solver.y)

        # Output points inside the interval are step ends (no restart there: the inputs are
        # continuous), not interpolated: Radau's collocation polynomial is only third-order
        # accurate between the step ends, the step ends fifth-order.
        t_out = recorder.t_out
        k = k_out
        while k < len(t_out) and t_out[k] < t_end - 1e-12 * max(1.0, t_end):
            tk = t_out[k]
            if tk > t0 + 1e-12 * max(1.0, t0):
                solver.advance(tk, on_step)
                recorder.record(k, tk, solver.y)
            k += 1
        solver.advance(t_end, on_step)
        ev.end_interval()
        return solver.y.copy(), t_end

    def stats(self) -> dict:
        r = self.solver
        return {"steps": r.n_steps, "lu_factorizations": r.n_lu,
                "rejected_steps": r.n_rejected + r.n_newton_failures,
                "refused_trial_states": r.n_trial_failures,
                "jacobian_reasons": dict(r.jac_reasons)}


class BdfIntegration:
    """scipy's BDF, a fresh solver at every instant (the inputs jump there)."""

    def __init__(self, evaluator: Evaluator, jacobians: JacobianAssembler, rtol: float,
                 atol: np.ndarray, orderings: dict):
        self.evaluator, self.jacobians = evaluator, jacobians
        self.rtol, self.atol, self.orderings = rtol, atol, orderings
        self.J, self.J_time = None, -math.inf
        self.h_last = None
        self.n_steps = self.n_lu = 0
        self._tiny = 0
        self._struct_J = None

    def integrate(self, t0: float, x0: np.ndarray, t_end: float, recorder: Recorder,
                  k_out: int) -> tuple[np.ndarray, float]:
        """From (t0, x0) to t_end; records the output points k_out, ... inside the interval.
        Returns (x, t_end)."""
        ev = self.evaluator
        self._fresh = 0  # a fresh solver (restart) at every sample instant: the inputs jump
        ev.begin_interval(t0, t_end)

        def jac(t, x):
            # A solver restart gets the last Jacobian; a repeated request (Newton
            # convergence trouble) a fresh one unless the last is from this interval;
            # the third request always a fresh one. (Measured: keeping a Jacobian for
            # 20 ms or longer costs 3-30x more steps; J changes with the contact set.)
            self._fresh += 1
            if self.J is None or (self._fresh > 1 and self.J_time < t0) \
                    or self._fresh > 2:
                self.J = self.jacobians.jacobian(t, x)
                self.J_time = t
            return self.J

        # scipy's own first step (measured: starting each interval with the last step size
        # instead costs twice the Jacobians, the first order-1 step after an input jump fails)
        solver = BDF(ev.rhs, t0, x0, t_end, rtol=self.rtol, atol=self.atol, jac=jac)
        solver.lu = self._banded_lu
        t_out = recorder.t_out
        while solver.status == "running":
            t_prev = solver.t
            message = solver.step()
            if solver.status == "failed":
                raise CosimError(f"the BDF solver failed at t = {solver.t:.6g} s: {message}")
            self.n_steps += 1
            tiny = solver.step_size is not None and solver.step_size < 1e-12 * max(1.0, solver.t)
            self._tiny = self._tiny + 1 if tiny else 0
            if self._tiny > 200:
                raise CosimError(f"the step size collapsed to {solver.step_size:.3g} s at "
                                 f"t = {solver.t:.9g} s (a discontinuity the solver cannot "
                                 f"pass: put it on a sample instant or a breakpoint)")
            if ev.completing:
                ev.complete_step(solver.t, solver.y)
            if k_out < len(t_out) and t_out[k_out] < solver.t - 1e-12 * max(1.0, solver.t):
                dense = solver.dense_output()
                while k_out < len(t_out) and t_out[k_out] < solver.t - 1e-12 * max(1.0, solver.t):
                    tk = t_out[k_out]
                    if tk > t_prev - 1e-15:
                        recorder.record(k_out, tk, dense(tk))
                    k_out += 1
        ev.end_interval()
        self.h_last = solver.step_size if solver.step_size else self.h_last
        return solver.y.copy(), t_end

    def _banded_lu(self, A):
        """Factorize scipy's BDF Newton matrix ``A = I - c J`` with the bordered-banded LU
        (:mod:`lapcam.pipeline.cosim.linalg`); the structure analysis is redone per Jacobian."""
        if self._struct_J is not self.J:
            self._struct, self._struct_J = BorderedBanded(self.J, orderings=self.orderings), \
                self.J
        self.n_lu += 1
        return self._struct.factor(A)

    def stats(self) -> dict:
        return {"steps": self.n_steps, "lu_factorizations": self.n_lu, "rejected_steps": 0,
                "refused_trial_states": 0, "jacobian_reasons": {}}
