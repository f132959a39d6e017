"""The plan of one evaluation: the FMU accesses of a right-hand side as batched operations
(:class:`Op`: set some inputs of one FMU from the signal slots, or read some of its
variables into slots) in a topological order of the signal graph.

An FMU's inputs are set as early and its outputs read as late as that order allows, so that it
evaluates its model once per call. The FMU variables that only records and blocks read get
extra read operations (:meth:`Plan.require`), made at events and output points only.
"""

from __future__ import annotations

import numpy as np
from lapcam.models.errors import ParameterError
from lapcam.pipeline.cosim.fmu import ptr, vr_array
from lapcam.pipeline.cosim.graph import SignalGraph


class Op:
    """A batched FMU access: set inputs from slots (``set``) or get variables into slots."""

    __slots__ = ("kind", "fmu", "vrs", "n", "buf", "ptr", "slots", "W", "const")

    def __init__(self, kind, fmu, vrs, slots, W=None, const=None):
        self.kind, self.fmu = kind, fmu
        self.vrs, self.n = vr_array(vrs), len(vrs)
        self.buf = np.zeros(max(len(vrs), 1))
        self.ptr = ptr(self.buf)
        self.slots = np.asarray(slots, dtype=int)
        self.W, self.const = W, const


class Plan:
    """``rhs_ops``: the operations of a right-hand side (every driven input and, transitively,
    its sources: ``rhs_slots``); ``extra_ops``: reads of the recorded and block-read FMU
    variables the right-hand side does not compute (``extra_slots``); ``n_slots``: the
    length of the signal array."""

    def __init__(self, graph: SignalGraph):
        self.graph = graph
        # slots needed by the derivatives: every driven input and (transitively) its sources
        needed: set[int] = set()
        stack = list(graph.target_slots.values())
        while stack:
            s = stack.pop()
            if s in needed:
                continue
            needed.add(s)
            stack.extend(graph.deps_of(s))
        self.n_slots = len(graph.slot_names)
        level = graph.levels(needed)
        self.rhs_slots = needed
        self.rhs_ops = self._ordered_ops(needed)
        self.rhs_level = level
        self.extra_ops: list[Op] = []
        self.extra_slots: set[int] = set()

    def require(self, slots: list[int]) -> None:
        """FMU variables recorded or read by blocks that the RHS plan does not compute get
        extra read operations, evaluated only at events and output points."""
        var_of_slot, drive = self.graph.var_of_slot, self.graph.drive
        new = {s for s in slots if s not in self.rhs_slots and var_of_slot(s) is not None
               and var_of_slot(s) not in drive}
        if new:
            level = self.graph.levels(new | self.rhs_slots)
            self.extra_slots = new
            self.extra_ops = self._ops_for(new, level, skip=self.rhs_slots)

    def _ops_for(self, slots: set[int], level: dict[int, int], skip: set[int]) -> list[Op]:
        ops = []
        for lv in sorted({level[s] for s in slots}):
            here = [s for s in slots if level[s] == lv and s not in skip]
            for inst in self.graph.fmus:
                f = self.graph.fmus[inst]
                sets = [s for s in here if (v := self.graph.var_of_slot(s)) is not None
                        and v[0] == inst and v in self.graph.drive]
                gets = [s for s in here if (v := self.graph.var_of_slot(s)) is not None
                        and v[0] == inst and v not in self.graph.drive]
                if sets:
                    vrs = [f.variables[self.graph.var_of_slot(s)[1]].valueReference for s in sets]
                    W = np.zeros((len(sets), self.n_slots))
                    const = np.zeros(len(sets))
                    for r, s in enumerate(sets):
                        for coef, src in self.graph.drive[self.graph.var_of_slot(s)]:
                            if src is None:
                                const[r] += coef
                            else:
                                W[r, src] += coef
                    ops.append(Op("set", f, vrs, sets, W, const))
                if gets:
                    vrs = [f.variables[self.graph.var_of_slot(s)[1]].valueReference for s in gets]
                    ops.append(Op("get", f, vrs, gets))
        return ops

    def _ordered_ops(self, slots: set[int]) -> list[Op]:
        """Batched operations for ``slots`` in a topological order that sets an FMU's inputs
        as early and reads its outputs as late as the dependencies allow: a model-exchange FMU
        re-evaluates its model when an input changes after an output was read, so reading
        ``tissue.F_n`` before setting ``tissue.v`` would cost a second evaluation per RHS."""
        var = {s: self.graph.var_of_slot(s) for s in slots}
        nodes = {s for s in slots if var[s] is not None}
        deps = {s: {d for d in self.graph.deps_of(s) if d in nodes} for s in nodes}
        users: dict[int, set[int]] = {s: set() for s in nodes}
        for s, ds in deps.items():
            for d in ds:
                users[d].add(s)
        is_set = {s: var[s] in self.graph.drive for s in nodes}
        pending_sets = {}
        for s in nodes:
            if is_set[s]:
                pending_sets[var[s][0]] = pending_sets.get(var[s][0], 0) + 1
        ready = {s for s in nodes if not deps[s]}
        sequence = []
        while ready:
            sets = sorted(s for s in ready if is_set[s])
            if sets:
                batch = sets
            else:
                # read the FMU with the fewest inputs still to be set (ideally none)
                inst = min({var[s][0] for s in ready},
                           key=lambda i: (pending_sets.get(i, 0), list(self.graph.fmus).index(i)))
                batch = sorted(s for s in ready if var[s][0] == inst)
            for s in batch:
                ready.discard(s)
                sequence.append(s)
                if is_set[s]:
                    pending_sets[var[s][0]] -= 1
                for u in users[s]:
                    deps[u].discard(s)
                    if not deps[u]:
                        ready.add(u)
        if len(sequence) != len(nodes):  # _levels reports cycles first; defensive
            raise ParameterError("algebraic loop among the signals "
                                 + ", ".join(self.graph.slot_names[s] for s in nodes - set(sequence)))
        ops, run_ = [], []

        def flush():
            if not run_:
                return
            kind = "set" if is_set[run_[0]] else "get"
            inst = var[run_[0]][0]
            f = self.graph.fmus[inst]
            vrs = [f.variables[var[s][1]].valueReference for s in run_]
            if kind == "set":
                W = np.zeros((len(run_), self.n_slots))
                const = np.zeros(len(run_))
                for r, s in enumerate(run_):
                    for coef, src in self.graph.drive[var[s]]:
                        if src is None:
                            const[r] += coef
                        else:
                            W[r, src] += coef
                ops.append(Op("set", f, vrs, list(run_), W, const))
            else:
                ops.append(Op("get", f, vrs, list(run_)))
            run_.clear()

        # group consecutive operations of one kind on one FMU (a set batch may mix FMUs)
        for s in sequence:
            if run_ and (is_set[s] != is_set[run_[0]] or var[s][0] != var[run_[0]][0]):
                flush()
            run_.append(s)
        flush()
        return ops
