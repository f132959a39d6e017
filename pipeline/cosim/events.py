"""Time events: the blocks' sample instants ``k * sample_time_s`` and the breakpoints of the
external functions (steps, ramp corners, table points), where the integration stops and the
solver restarts. At a sample instant the due blocks step in dependency order and their
outputs are applied: held until the block's next instant, or evaluated as a function of time
until then (a trajectory, :class:`~lapcam.pipeline.cosim.system.DiscreteBlock`)."""

from __future__ import annotations

import math

import numpy as np
from lapcam.pipeline.cosim.errors import CosimError
from lapcam.pipeline.cosim.evaluation import Evaluator
from lapcam.pipeline.cosim.graph import SignalGraph


class BlockSchedule:
    """The instants of one run: ``counters`` (the next sample index of each block) and the
    breakpoints of the external functions inside (0, stop)."""

    def __init__(self, graph: SignalGraph, stop: float):
        self.blocks = graph.blocks
        self.in_slots = {b.name: [graph.slot(n) for n in b.inputs] for b in self.blocks}
        self.out_slots = {b.name: [graph.slot_of[o] for o in b.outputs] for b in self.blocks}
        self.counters = {b.name: 0 for b in self.blocks}
        self.breakpoints = sorted({float(tb) for _, fn in graph.external
                                   for tb in getattr(fn, "breakpoints_s", ()) if 0 < tb < stop})

    def reset(self) -> None:
        for b in self.blocks:
            b.reset()

    def next_instant(self, t: float) -> float:
        """The first block instant or breakpoint after t (inf when none)."""
        counters = self.counters
        tb = next((b for b in self.breakpoints if b > t + 1e-12 * max(1.0, t)), math.inf)
        return min(min((counters[b.name] * b.sample_time_s for b in self.blocks),
                       default=math.inf), tb)

    def do_events(self, ev: Evaluator, t: float, x: np.ndarray) -> None:
        """Step the blocks due at t (state x) in dependency order, each reading the signals
        (evaluated by ``ev``) after the outputs of the blocks before it were applied."""
        counters = self.counters
        ev.signals(t, x, extra=True)
        due = [b for b in self.blocks
               if abs(counters[b.name] * b.sample_time_s - t) <= 1e-9 * max(1.0, t)]
        for b in due:
            values = {n: float(ev.sig[s]) for n, s in zip(b.inputs, self.in_slots[b.name])}
            out = b.step(t, values)
            if not isinstance(out, dict) or set(out) != set(b.outputs):
                got = sorted(out) if isinstance(out, dict) else type(out).__name__
                raise CosimError(f"block {b.name!r} step at t = {t:g} s returned {got}, "
                                 f"expected the outputs {list(b.outputs)}")
            for name, s in zip(b.outputs, self.out_slots[b.name]):
                value = out[name]
                if callable(value):    # a trajectory until the block's next step
                    ev.trajectories[s] = value
                    value = value(t)
                else:
                    ev.trajectories.pop(s, None)
                value = float(value)
                if not math.isfinite(value):
                    raise CosimError(f"block {b.name!r} output {name!r} = {value} at "
                                     f"t = {t:g} s")
                ev.sig[s] = value
            ev.signals_changed()
            counters[b.name] += 1
            ev.signals(t, x, extra=True)
