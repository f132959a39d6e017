"""Co-simulation master: model-exchange FMUs integrated together, plus discrete-time blocks.

A :class:`System` is a set of FMI 3.0 model-exchange FMUs (instance name -> ``.fmu``), the
connections between them (source signal -> FMU input), external time functions driving
signals (a motion plan ramp, a wall-thickness step) and discrete-time blocks (sensors,
controllers, motion plans) with their own sample times. :func:`run` integrates it:

* **Continuous part.** The FMUs' continuous states are concatenated into one vector x and
  integrated by one stiff solver between communication points, with the FMUs' own
  derivatives: every right-hand-side call sets time and states in every FMU, then resolves the
  connections in topological order of the signal graph (an FMU output is read only after every
  input it depends on, by the FMU's ``ModelStructure``, has been set: direct feedthrough; an
  FMU's inputs are set as early and its outputs read as late as that order allows, so that it
  evaluates its model once per call), then reads ``dx/dt`` from every FMU. A cycle in that graph is an algebraic loop and an error that
  names its signals.
* **Jacobian.** Exact, from the FMUs' forward directional derivatives
  (``fmi3GetDirectionalDerivative``): per FMU k the blocks ``A_k = d xdot_k / d x_k``,
  ``B_k = d xdot_k / d u_k``, ``C_k = d y_k / d x_k``, ``D_k = d y_k / d u_k``; with the linear
  connection map ``u = L y + (external)`` the coupled Jacobian is
  ``J = A + B (I - L D)^-1 L C`` (sparse; ``I - L D`` is invertible because there is no
  algebraic loop). FMU columns that share no derivative row (ModelStructure) are seeded
  together; output rows that depend on every state (the tissue's normal force) take one call
  per state, the costly part, so a *partial* refresh keeps C from the last full Jacobian.
  The Newton matrices are factorized by a bordered-banded LU
  (:mod:`lapcam.pipeline.cosim_linalg`: banded tissue bed, dense capsule border).
* **Solver.** Radau IIA of order 5 (:mod:`lapcam.pipeline.cosim_solver`), one solver for the
  whole run, tolerances ``0.3 x rtol`` and ``0.3 x rtol x`` each state's nominal (its error
  estimate discounts the stiff contact modes that the forces amplify). It is a one-step
  method, so the restarts at the sample instants and at the breakpoints of the external
  functions (steps, ramp corners, table points; evaluated as left limits at the end of an
  interval) keep the step size, the Jacobian and the LU factors. Modified Newton: J is
  refreshed (partially first) only when Newton fails at a step no longer than one it handled
  or converges slowly. An FMU that refuses a trial state (an input outside its declared range:
  ``fmi3Error``) makes the step shrink; only a persistent failure, a step collapsing to
  rounding level or too many tiny steps is a :class:`CosimError` naming t and the cause.
  Output points are step ends. ``Master(..., method="bdf")`` keeps the first version (scipy's
  BDF restarted cold at every instant) for comparison.
* **Discrete blocks.** At each block's sample instants ``k * sample_time_s`` (time events):
  integrate to the instant, read the signals, step the due blocks in dependency order, apply
  their outputs (zero-order hold until their next instant) and restart the solver.

A connection source is a signal name or a linear combination of signals and constants, e.g.
``"stator.H + stator.D + 0.016 - capsule.delta"`` (the stator-rotor distance h of DESIGN.md
2.4, which the composed Plant computes inside). Signals are FMU variables by their structured
name (``plant.F_c``; ``<instance>.<variable>`` when two instances share a name), block outputs
(``controller.D``) and external signals (keys of ``System.inputs`` that are not FMU inputs).

System files (YAML, under ``experiments/``) are described in :meth:`System.from_yaml`.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from lapcam.pipeline.files import atomic_write
from lapcam.models.errors import LapcamError, ParameterError


class CosimError(LapcamError):
    """The co-simulation failed (an FMU returned an error, the solver failed)."""


# ---- the public interface ------------------------------------------------------------------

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
    output_interval_s, rtol).
    """

    fmus: dict[str, str | Path]
    start_values: dict[str, float] = field(default_factory=dict)
    connections: list[tuple[str, str]] = field(default_factory=list)
    blocks: list = field(default_factory=list)
    inputs: dict[str, Callable[[float], float]] = field(default_factory=dict)
    run_settings: dict = field(default_factory=dict)
    source: str | None = None

    @classmethod
    def from_yaml(cls, path: str | Path) -> "System":
        """Read a system (or experiment) file; see :mod:`lapcam.pipeline.cosim_yaml`."""
        from lapcam.pipeline.cosim_yaml import load_system
        return load_system(path)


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
            raise KeyError(_unknown("signal", name, list(self.signals))) from None

    def to_pandas(self):
        """DataFrame with column ``time_s`` then one column per signal; units in ``df.attrs``."""
        import pandas as pd
        df = pd.DataFrame({"time_s": self.time_s, **self.signals})
        df.attrs["units"] = {"time_s": "s", **self.units}
        return df

    def to_hdf5(self, path: str | Path) -> Path:
        """Write ``time_s`` then every signal as 1-D datasets with a ``unit`` attribute
        (creation order tracked, so time comes first); atomic (temporary file, then rename)."""
        import h5py
        path = Path(path)

        def write(tmp):
            with h5py.File(tmp, "w", track_order=True) as f:
                d = f.create_dataset("time_s", data=self.time_s)
                d.attrs["unit"] = "s"
                d.attrs["description"] = "simulation time"
                for name, values in self.signals.items():
                    d = f.create_dataset(name, data=values)
                    d.attrs["unit"] = self.units.get(name, "")
                for key, value in self.stats.items():
                    if isinstance(value, (int, float, str)):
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
            atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
        finally:
            plt.close(fig)
        return path


def run(system: System, stop_time_s: float, *, output_interval_s: float = 0.01,
        rtol: float = 1e-6, record: list[str] | None = None,
        progress: bool = True) -> CosimResult:
    """Simulate ``system`` from t = 0 to ``stop_time_s`` [s]; see the module docstring.

    ``output_interval_s`` [s] is the recording grid (block sample instants are not added to
    it); ``rtol`` the solver's relative tolerance, the absolute one is ``rtol`` times each
    state's nominal value; ``record`` the signals to keep (default: every connected signal,
    every external input and every block output).
    """
    from lapcam.pipeline.cosim_engine import Master
    if not (isinstance(stop_time_s, (int, float)) and math.isfinite(stop_time_s)
            and stop_time_s > 0):
        raise ParameterError(f"stop_time_s must be a positive number of seconds, got "
                             f"{stop_time_s!r}")
    if not (isinstance(output_interval_s, (int, float)) and output_interval_s > 0):
        raise ParameterError(f"output_interval_s must be > 0 s, got {output_interval_s!r}")
    if not (isinstance(rtol, (int, float)) and 0 < rtol < 1):
        raise ParameterError(f"rtol must be in (0, 1), got {rtol!r}")
    master = Master(system, rtol=rtol)
    try:
        return master.simulate(float(stop_time_s), float(output_interval_s), record, progress)
    finally:
        master.close()


# ---- helpers shared with the engine ----------------------------------------------------------

def _unknown(kind: str, name: str, known: list[str]) -> str:
    close = difflib.get_close_matches(name, known, n=5, cutoff=0.5)
    hint = f"; close matches: {', '.join(close)}" if close else ""
    return f"unknown {kind} {name!r}{hint}"
