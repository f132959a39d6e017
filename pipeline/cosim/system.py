"""What a co-simulation is made of and what it returns: :class:`System` (FMUs, connections,
external inputs, discrete blocks), the :class:`DiscreteBlock` interface and
:class:`CosimResult` (the recorded signals). The method is described in
:mod:`lapcam.pipeline.cosim`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np
from lapcam.models.errors import unknown_name
from lapcam.pipeline.cosim.system_file import document_arguments, system_arguments
from lapcam.pipeline.files import atomic_write, save_png


@runtime_checkable
class DiscreteBlock(Protocol):
    """A discrete-time block: sensor, controller, motion plan.

    ``inputs`` are signal names read at the block's sample instants (FMU variables such as
    ``"plant.F_c"``, other blocks' outputs such as ``"sensor.F_c_meas"``, external signals);
    ``outputs`` are its own signals ``"<name>.<signal>"``, held constant between its samples
    (zero-order hold). ``step(t_s, inputs)`` returns {output name: value} for every output.
    A value may instead be a function of time (a *trajectory*, e.g. an actuator's exact motion
    under the command it just took): the master then evaluates it at every solver stage and
    record until the block's next step, so the signal is continuous where the physics is.
    An optional attribute ``units: dict[str, str]`` gives the outputs' units.
    """

    name: str
    sample_time_s: float
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    def reset(self) -> None: ...

    def step(self, t_s: float, inputs: dict[str, float]) -> dict[str, float]: ...


@dataclass
class System:
    """FMUs, connections, external inputs and discrete blocks (module docstring).

    ``fmus``: instance name -> path of the .fmu; ``start_values``: FMU variable -> value
    (parameters and input start values set in initialization mode, states override the initial
    state vector); ``connections``: (source, FMU input), the source a signal or a linear
    combination of signals; ``blocks``: :class:`DiscreteBlock` objects; ``inputs``: signal ->
    function of time [s] (an FMU input, or a new external signal used as a source).
    ``run_settings``: defaults for :func:`run` read from a file (stop_time_s,
    output_interval_s, rtol); ``record``: the signals :func:`run` records when it is not
    given a list (None: its default); ``initial_states_from``: (FMU path, its state names)
    when the state start values come from another FMU, checked to cover every state of the
    system's FMUs.
    """

    fmus: dict[str, str | Path]
    start_values: dict[str, float] = field(default_factory=dict)
    connections: list[tuple[str, str]] = field(default_factory=list)
    blocks: list = field(default_factory=list)
    inputs: dict[str, Callable[[float], float]] = field(default_factory=dict)
    run_settings: dict = field(default_factory=dict)
    source: str | None = None
    record: list[str] | None = None
    initial_states_from: tuple[str, tuple[str, ...]] | None = None

    @classmethod
    def from_yaml(cls, path: str | Path, allow_python_blocks: bool = False) -> "System":
        """Read a system (or experiment) file; see :mod:`lapcam.pipeline.cosim.system_file`.
        Its blocks are registered types (:mod:`lapcam.pipeline.cosim.block_types`); with
        ``allow_python_blocks`` (the caller's explicit opt-in) a block may also name a Python
        class as ``module:Class``, which is then imported."""
        return cls(**system_arguments(path, allow_python_blocks))

    @classmethod
    def from_document(cls, document: dict, source: str) -> "System":
        """A system from a merged system document held in memory (the mapping a system file
        reads as, :func:`~lapcam.pipeline.cosim.system_file.merged_document`); ``source``
        names it in errors. Blocks are built from registered types only (a cohort's
        scenarios and overrides come this way: never a Python class)."""
        return cls(**document_arguments(document, source))


#: Solver statistics that are wall times: not written by :meth:`CosimResult.to_hdf5` (they
#: differ from run to run; the stages print them or write them to their timing file).
TIMING_STATS = ("wall_time_s", "jacobian_time_s")


@dataclass
class CosimResult:
    """Recorded signals on the output grid: ``time_s`` first, then ``signals[name]``."""

    time_s: np.ndarray
    signals: dict[str, np.ndarray]
    units: dict[str, str]
    stats: dict = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        if name in ("time_s", "time"):
            return self.time_s
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(unknown_name("signal", name, list(self.signals))) from None

    def to_pandas(self):
        """DataFrame with column ``time_s`` then one column per signal; units in ``df.attrs``."""
        import pandas as pd
        df = pd.DataFrame({"time_s": self.time_s, **self.signals})
        df.attrs["units"] = {"time_s": "s", **self.units}
        return df

    def to_hdf5(self, path: str | Path) -> Path:
        """Write ``time_s`` then every signal as 1-D datasets with a ``unit`` attribute
        (creation order tracked, so time comes first) and the solver statistics but the wall
        times (:data:`TIMING_STATS`) as file attributes; no object timestamps, so equal
        results give equal bytes; atomic (temporary file, then rename)."""
        import h5py
        path = Path(path)

        def write(tmp):
            with h5py.File(tmp, "w", track_order=True) as f:
                d = f.create_dataset("time_s", data=self.time_s, track_times=False)
                d.attrs["unit"] = "s"
                d.attrs["description"] = "simulation time"
                for name, values in self.signals.items():
                    d = f.create_dataset(name, data=values, track_times=False)
                    d.attrs["unit"] = self.units.get(name, "")
                for key, value in self.stats.items():   # counts, not times (TIMING_STATS)
                    if isinstance(value, (int, float, str)) and key not in TIMING_STATS:
                        f.attrs[key] = value

        atomic_write(path, write)
        return path

    def plot(self, path: str | Path, signals: list[str] | None = None) -> Path:
        """One panel per signal against time, written atomically to ``path`` (PNG)."""
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        names = list(self.signals) if signals is None else list(signals)
        n = max(len(names), 1)
        cols = 1 if n <= 4 else 2 if n <= 12 else 3
        rows = math.ceil(n / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 1.9 * rows + 0.6),
                                 sharex=True, squeeze=False)
        for ax, name in zip(axes.flat, names):
            ax.plot(self.time_s, self.signals[name], lw=1.0)
            unit = self.units.get(name, "")
            ax.set_ylabel(f"[{unit}]" if unit else "", fontsize=8)
            ax.set_title(name, fontsize=8, loc="left")
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        for ax in list(axes.flat)[len(names):]:
            ax.set_visible(False)
        for ax in axes[-1]:
            ax.set_xlabel("time [s]", fontsize=8)
        fig.tight_layout()
        path = Path(path)
        try:
            atomic_write(path, lambda tmp: save_png(fig, tmp, dpi=110))
        finally:
            plt.close(fig)
        return path


def load_system(path: str | Path) -> System:
    """The :class:`System` of a system or experiment file (:meth:`System.from_yaml`)."""
    return System.from_yaml(path)
