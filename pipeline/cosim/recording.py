"""The output grid of a run and the signals recorded on it."""

from __future__ import annotations

import math

import numpy as np
from lapcam.pipeline.cosim.evaluation import Evaluator


class Recorder:
    """``t_out``: the output grid (0, dt_out, ..., and ``stop`` when it is not on it);
    ``data``: one row per output point, one column per recorded slot (NaN until recorded).
    Output points are step ends: the solver stops at each one."""

    def __init__(self, evaluator: Evaluator, slots: list[int], stop: float, dt_out: float):
        self.evaluator, self.slots = evaluator, slots
        n_out = int(math.floor(stop / dt_out + 1e-9)) + 1
        t_out = np.arange(n_out) * dt_out
        if t_out[-1] < stop - 1e-12 * max(stop, 1.0):
            t_out = np.append(t_out, stop)
        self.t_out = t_out
        self.data = np.full((len(t_out), len(slots)), np.nan)

    def record(self, k: int, t: float, x: np.ndarray) -> None:
        """Output point k at (t, x): every signal evaluated, the recorded ones kept."""
        self.evaluator.signals(t, x, extra=True)
        self.data[k] = self.evaluator.sig[self.slots]
