"""A whole Radau IIA step attempt in one call into the compiled kernel (``lc_attempt`` of
:mod:`lapcam.pipeline.cosim.native`): the predictor, the simplified Newton iteration, the
error estimate and the derivative at the step's end; the step-size control and the Jacobian
decisions stay in :class:`lapcam.pipeline.cosim.radau.Radau5`, which calls it through its
``attempt`` hook."""

from __future__ import annotations

import math

import numpy as np
from lapcam.pipeline.cosim import radau as cs
from lapcam.pipeline.cosim.errors import CosimError
from lapcam.pipeline.cosim.evaluation import Evaluator


def radau_coefficients() -> np.ndarray:
    """Radau IIA's C, T, TI and the eigenvalues MU: the ``coef`` argument of the compiled
    step attempt (native.lc_attempt)."""
    return np.concatenate([cs.C, cs.T.ravel(), cs.TI.ravel(),
                           [cs.MU_REAL, cs.MU_COMPLEX.real, cs.MU_COMPLEX.imag]])


class CompiledStep:
    """The ``attempt`` of :class:`~lapcam.pipeline.cosim.radau.Radau5` for an evaluator with
    the compiled plan: the right-hand sides of the attempt run in C on the evaluator's FMUs
    and signal slots (its timed signals evaluated in Python at the stage times first)."""

    def __init__(self, evaluator: Evaluator):
        self.evaluator = evaluator

    def __call__(self, t, y, f, h, t_new, dense, jump, LU_real, LU_complex, faccon, maxiter,
                 giveup_rate, newton_tol, atol, rtol):
        """One step attempt of :meth:`Radau5.step` in one C call (``lc_attempt``: the
        predictor from the last step's polynomial ``dense``, Newton, the error estimate and,
        when its norm is <= 1, the derivative at t_new), or None when the factors are not the
        compiled ones. Returns (status, n_iter, Z, rate, faccon, cause, err, y_new, f_new or
        None, error vector, Z^T E / h, Q of the new polynomial); status 0 converged, 1 too
        slow, 2/3 non-finite increments/derivatives, 4 an FMI call failed, 5 no convergence
        in maxiter (:meth:`_newton_cause`)."""
        ev = self.evaluator
        nat = ev.native
        if nat is None or not (hasattr(LU_real, "ref") and hasattr(LU_complex, "ref")):
            return None
        n = y.shape[0]
        buf = nat.get("attempt")
        if buf is None or buf["atol"] is not atol:
            buf = dict(coef=radau_coefficients(),
                       EP=np.concatenate([cs.E, cs.P.ravel()]), work=np.zeros(19 * n),
                       out=np.zeros(6), y=np.zeros(n), f=np.zeros(n),
                       dense=np.zeros(2 + 4 * n), jump=np.zeros(n),
                       atol_c=np.ascontiguousarray(atol, dtype=float), C=cs.C,
                       Z=np.zeros((3, n)), y_new=np.zeros(n), error=np.zeros(n),
                       ZE=np.zeros(n), Q0=np.zeros((n, 3)), Q1=np.zeros((n, 3)))
            buf["atol"] = atol
            buf["ptr"] = {k: v.ctypes.data for k, v in buf.items()
                          if isinstance(v, np.ndarray) and k != "atol"}
            nat["attempt"] = buf
        ptr = buf["ptr"]
        timed, ext_slots = ev.stage_signals()
        t_left = ev.t_left
        if timed:
            times = [min(t + c * h, t_left) for c in buf["C"]] + [min(t_new, t_left)]
            ext = np.array([[fn(tt) for _, fn in timed] for tt in times])
            ext_ptr = ext.ctypes.data
        else:
            ext_ptr = ptr["out"]
        np.copyto(buf["y"], y)
        np.copyto(buf["f"], f)
        dense_ptr = jump_ptr = None
        if dense is not None:
            d = buf["dense"]
            d[0], d[1] = dense.t_old, dense.h
            d[2:2 + n] = dense.y_old
            d[2 + n:] = dense.Q.ravel()
            dense_ptr = ptr["dense"]
            if jump is not None:
                np.copyto(buf["jump"], jump)
                jump_ptr = ptr["jump"]
        # Z, the error vector and Z^T E / h are used only within the step (kept buffers);
        # the new polynomial Q goes into the one of two buffers the last step's does not use
        Z, error, ZE = buf["Z"], buf["error"], buf["ZE"]
        q = "Q1" if dense is not None and dense.Q is buf["Q0"] else "Q0"
        Q = buf[q]
        out = buf["out"]
        ev.memo = None   # the FMUs are left at a trial state
        status = nat["lib"].lc_attempt(
            nat["fmus"].ref, nat["rhs"][1], LU_real.b.ref, LU_real.ref, LU_complex.ref, n,
            t, ptr["y"], ptr["f"], h, t_new, dense_ptr, jump_ptr, ptr["atol_c"], rtol,
            ptr["coef"], ptr["EP"], ext_slots[1], len(timed), ext_ptr, nat["sig"],
            ptr["work"], newton_tol, faccon, maxiter, giveup_rate, ptr["Z"], ptr["y_new"],
            nat["dx"], ptr["error"], ptr["ZE"], ptr[q], ptr["out"])
        y_new = buf["y_new"].copy()
        n_iter, rate, faccon, evals = int(out[0]), float(out[1]), float(out[2]), int(out[3])
        ev.n_rhs += evals
        rate = None if math.isnan(rate) else rate
        err, f_status = float(out[4]), int(out[5])
        f_new = None
        if status == 0 and f_status == 0:
            # the FMUs are at (t_new, y_new): the memo of that evaluation (Evaluator._native_eval)
            np.copyto(ev.xbuf, y_new)
            ev.memo = (t_new, False, min(t_new, t_left))
            f_new = ev.dx.copy()
        cause = "" if status == 0 else self._newton_cause(status, rate, t)
        return status, n_iter, Z, rate, faccon, cause, err, y_new, f_new, error, ZE, Q

    def _newton_cause(self, status: int, rate, t: float) -> str:
        """The message of a failure status of the compiled Newton iteration (lc_attempt)."""
        if status == 1:
            return f"Newton did not converge (rate {rate:.3g})"
        if status == 2:
            return "the Newton iteration diverged (non-finite)"
        if status == 3:
            return "non-finite derivatives at a trial state"
        if status == 4:
            try:
                self.evaluator.native["fmus"].raise_error(status, t)
                return "a trial state was refused: an FMI call failed"
            except CosimError as exc:
                return f"a trial state was refused: {exc}"
        return "Newton did not converge in time"
