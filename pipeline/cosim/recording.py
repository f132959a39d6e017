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


def fmu_output_names(graph) -> list[str]:
    """Every output of every FMU of ``graph`` (a :class:`~.graph.SignalGraph`) as a signal
    name: the variable's own name (``plant.F_c``), or ``<instance>.<variable>`` when another
    instance has a variable of that name too."""
    names = []
    for instance, fmu in graph.fmus.items():
        for var in fmu.md.outputs:
            name = var.variable.name
            shared = any(name in other.variables for i, other in graph.fmus.items()
                         if i != instance)
            names.append(f"{instance}.{name}" if shared else name)
    return names


def checked_record(graph, names, where: str) -> list[str]:
    """``names`` (a list of signal names) without repeats, each one a signal of ``graph``; an
    unknown one is a :class:`ParameterError` naming ``where`` and the close matches."""
    from lapcam.models.errors import ParameterError, unknown_name
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ParameterError(f"{where}: the signals to record must be a list of names, "
                             f"got {names!r}")
    record = []
    for name in names:
        if name not in graph.slot_of and graph.fmu_variable(name) is None:
            raise ParameterError(f"{where}: {unknown_name('signal', name, graph.known_names())}")
        if name not in record:
            record.append(name)
    return record
