"""Evaluation of a system's signals and derivatives at (t, x): the right-hand side of the
solver.

Signals live in one float array ``sig`` (one slot per signal, :mod:`.graph`). A right-hand
side sets time and states in every FMU, runs the plan (:mod:`.plan`: the connected inputs set
from the slots, the FMU outputs read into slots) and reads ``dx/dt`` from every FMU. With a C
compiler all of that is one call into the compiled kernel (:mod:`lapcam.pipeline.cosim.native`);
without one, the FMI functions are called through ctypes. External inputs and block outputs
given as functions of time (*timed* signals) are evaluated at each evaluation's time; at the
end of an integration interval they are taken as left limits.
"""

from __future__ import annotations

from ctypes import byref, c_bool

import numpy as np
from lapcam.pipeline.cosim.errors import CosimError
from lapcam.pipeline.cosim.fmu import ptr
from lapcam.pipeline.cosim.graph import SignalGraph
from lapcam.pipeline.cosim.native import NativeFmus, library
from lapcam.pipeline.cosim.plan import Plan


class Evaluator:
    """Signals and derivatives of one run.

    ``layout``: (FMU, offset of its states in x, number of states) per FMU; ``sig``: the
    signal slots; ``xbuf``/``dx``: states and derivatives of the last evaluation;
    ``trajectories``: block output slot -> function of time until the block's next step;
    ``native``: the compiled plan or None; ``memo``: (t, extra, te) of the last compiled
    evaluation (:meth:`_native_eval`), None when the FMUs or ``sig`` changed since;
    ``t_left``: the left-limit time of the current integration interval; ``n_rhs``: the
    right-hand sides evaluated."""

    def __init__(self, graph: SignalGraph, plan: Plan, layout: list):
        self.layout = layout
        self.nx = sum(n for _, _, n in layout)
        self.external = graph.external
        self.rhs_ops, self.extra_ops = plan.rhs_ops, plan.extra_ops
        self.rhs_slots = plan.rhs_slots
        self.xbuf, self.dx = np.zeros(self.nx), np.zeros(self.nx)
        self.sig = np.zeros(plan.n_slots)
        self.trajectories: dict = {}
        self.completing = [(f, a, n) for f, a, n in layout if f.needs_completed_step]
        self.n_rhs = 0
        self.t_left, self._interval_constant, self._stage_cache = np.inf, set(), None
        self._setup_native()

    def _setup_native(self) -> None:
        """The compiled plan (:mod:`lapcam.pipeline.cosim.native`): one C call per RHS runs
        every FMI call of the plan; None without a C compiler (the ctypes loop below)."""
        lib = library()
        self.native = self.memo = None
        if lib is None:
            return
        nf = NativeFmus(lib, self.layout)
        rhs_ops = nf.ops(self.rhs_ops)
        extra_ops = nf.ops(self.extra_ops)
        self.native = dict(lib=lib, fmus=nf, rhs=rhs_ops, extra=extra_ops,
                           x=self.xbuf.ctypes.data, sig=self.sig.ctypes.data,
                           dx=self.dx.ctypes.data)

    # -- the timed signals ----------------------------------------------------------------
    def timed(self) -> list:
        """(slot, function of time) of the external inputs and of the block outputs that are
        trajectories until their block's next step (``DiscreteBlock``): both are evaluated at
        every solver stage, the compiled Newton gets their values at its stage times."""
        if not self.trajectories:
            return self.external
        return self.external + list(self.trajectories.items())

    def stage_signals(self) -> tuple[list, tuple]:
        """The timed signals evaluated at each solver stage, and (int32 array of their slots,
        its address): those the RHS plan reads (a recorded block output that drives no FMU
        input is evaluated only at output points and events), less those constant over
        the current integration interval (:meth:`begin_interval`). Cached until the
        trajectories or the interval change."""
        cached = self._stage_cache
        if cached is None:
            timed = [(slot, fn) for slot, fn in self.timed()
                     if slot in self.rhs_slots and slot not in self._interval_constant]
            slots = np.array([slot for slot, _ in timed] or [0], dtype=np.int32)
            cached = self._stage_cache = (timed, (slots, slots.ctypes.data))
        return cached

    def begin_interval(self, t0: float, t_end: float) -> None:
        """Before integrating [t0, t_end] (no instant inside): the external functions are
        taken as left limits at t_end (a step exactly at t_end belongs to the next interval,
        as the blocks' outputs do), and those that are constant between their breakpoints
        (``piecewise_constant``: steps, constants) are set once instead of at every stage."""
        self.t_left = np.nextafter(t_end, -np.inf)
        mid = 0.5 * (t0 + t_end)
        self._interval_constant = set()
        for slot, fn in self.timed():
            if getattr(fn, "piecewise_constant", False):
                value = fn(mid)
                if value != self.sig[slot]:
                    self.memo = None
                self.sig[slot] = value
                self._interval_constant.add(slot)
        self._stage_cache = None

    def end_interval(self) -> None:
        self.t_left = np.inf
        self._interval_constant = set()
        self._stage_cache = None

    def signals_changed(self) -> None:
        """Block outputs were written into ``sig`` or became trajectories (an event): the
        next evaluation is a new one and the timed signals are collected anew."""
        self._stage_cache = None
        self.memo = None

    # -- evaluation -------------------------------------------------------------------------
    def _native_eval(self, t: float, x: np.ndarray, extra: bool) -> None:
        """Signals and derivatives at (t, x) in one C call. A repeated evaluation at the same
        point (same t, state and left-limit time, block outputs unchanged: an instant's
        events after the step that ended there, its record, the solver's restart) is
        skipped, or only the extra reads are made: ``self.memo`` holds (t, extra, te) and
        ``xbuf`` the state of the last evaluation (the timed signals are functions of te,
        and their set changes only at events, which set ``memo`` to None, as does whoever
        changes ``sig`` or the FMUs otherwise). Without ``extra`` only the timed signals the
        derivatives read are evaluated (:meth:`stage_signals`)."""
        nat = self.native
        lib, nf = nat["lib"], nat["fmus"]
        te = min(t, self.t_left)  # left limit at the end of an integration interval
        sig = self.sig
        memo = self.memo
        if memo is not None and memo[0] == t and memo[2] == te \
                and np.array_equal(self.xbuf, x):
            if extra and not memo[1]:
                for slot, fn in self.timed():   # the signals the derivatives do not read
                    sig[slot] = fn(te)
                if self.extra_ops:
                    status = lib.lc_run_ops(nf.ref, nat["extra"][1], nat["sig"])
                    if status:
                        self.memo = None
                        nf.raise_error(status, t)
                self.memo = (t, True, te)
            return
        self.memo = None
        np.copyto(self.xbuf, x)
        for slot, fn in (self.timed() if extra else self.stage_signals()[0]):
            sig[slot] = fn(te)
        # the derivatives always: the FMUs evaluated their model for the outputs already
        status = lib.lc_rhs(nf.ref, nat["rhs"][1], t, nat["x"], nat["sig"], nat["dx"])
        if status == 0 and extra and self.extra_ops:
            status = lib.lc_run_ops(nf.ref, nat["extra"][1], nat["sig"])
        if status:
            nf.raise_error(status, t)
        self.memo = (t, extra, te)

    def set_states(self, t: float, x: np.ndarray) -> None:
        self.memo = None
        np.copyto(self.xbuf, x)
        for f, a, n in self.layout:
            f.check(f._setTime(f.c, t), "fmi3SetTime", t)
            if n:
                f.check(f._setX(f.c, ptr(self.xbuf, a), n), "fmi3SetContinuousStates", t)

    def _run_ops(self, ops, t) -> None:
        sig = self.sig
        for op in ops:
            f = op.fmu
            if op.kind == "set":
                np.dot(op.W, sig, out=op.buf)
                op.buf += op.const
                sig[op.slots] = op.buf[:op.n]
                f.check(f._set(f.c, op.vrs, op.n, op.ptr, op.n), "fmi3SetFloat64", t)
            else:
                f.check(f._get(f.c, op.vrs, op.n, op.ptr, op.n), "fmi3GetFloat64", t)
                sig[op.slots] = op.buf[:op.n]

    def signals(self, t: float, x: np.ndarray, extra: bool = False) -> None:
        if self.native is not None:
            self._native_eval(t, x, extra)
            return
        self.set_states(t, x)
        te = min(t, self.t_left)  # left limit at the end of an integration interval
        for slot, fn in self.timed():
            self.sig[slot] = fn(te)
        self._run_ops(self.rhs_ops, t)
        if extra and self.extra_ops:
            self._run_ops(self.extra_ops, t)

    def rhs(self, t: float, x: np.ndarray) -> np.ndarray:
        self.n_rhs += 1
        if self.native is not None:
            self._native_eval(t, x, False)
            return self.dx.copy()
        self.signals(t, x)
        for f, a, n in self.layout:
            if n:
                f.check(f._getDx(f.c, ptr(self.dx, a), n),
                        "fmi3GetContinuousStateDerivatives", t)
        return self.dx.copy()

    def complete_step(self, t: float, y: np.ndarray) -> None:
        """``fmi3CompletedIntegratorStep`` for the FMUs that need it, after an accepted step
        ending at (t, y); an FMU that asks for an event or termination is an error."""
        for f, a, n in self.completing:
            self.set_states(t, y)
            enter, terminate = c_bool(), c_bool()
            f.check(f._completed(f.c, c_bool(True), byref(enter), byref(terminate)),
                    "fmi3CompletedIntegratorStep", t)
            if enter.value or terminate.value:
                raise CosimError(f"FMU {f.name!r} requested an event or termination "
                                 f"at t = {t:g} s (not supported)")
