"""The co-simulation master: :func:`run` and the :class:`Master` behind it, which loads the
FMUs, builds the signal graph (:mod:`.graph`) and, per run, the plan (:mod:`.plan`), the
evaluator (:mod:`.evaluation`), the Jacobians (:mod:`.jacobian`), the integration between
instants (:mod:`.integration`), the events (:mod:`.events`) and the record
(:mod:`.recording`). The method is described in :mod:`lapcam.pipeline.cosim`."""

from __future__ import annotations

import math
import re
import shutil
import tempfile
import time as _time
from pathlib import Path

import numpy as np
from lapcam.models.errors import ParameterError, unknown_name
from lapcam.pipeline.cost import (
    RECORD_LIMIT_BYTES,
    check_record_size,
    check_sample_instants,
)
from lapcam.pipeline.cosim.evaluation import Evaluator
from lapcam.pipeline.cosim.events import BlockSchedule
from lapcam.pipeline.cosim.fmu import FmuInstance
from lapcam.pipeline.cosim.graph import SignalGraph
from lapcam.pipeline.cosim.integration import BdfIntegration, RadauIntegration
from lapcam.pipeline.cosim.jacobian import JacobianAssembler
from lapcam.pipeline.cosim.plan import Plan
from lapcam.pipeline.cosim.recording import Recorder, checked_record, fmu_output_names
from lapcam.pipeline.cosim.system import CosimResult, System


class Master:
    """The FMUs and signal graph of a :class:`System`, integrated by :meth:`simulate` (used
    by :func:`run`). ``method``: "radau" (one Radau IIA solver with warm restarts) or "bdf"
    (scipy's BDF restarted cold at every instant, for comparison).

    After a run: ``graph``, ``plan``, ``evaluator`` (signals, derivatives, ``layout``),
    ``jacobians`` and ``integration`` (``integration.solver`` is the Radau solver)."""

    def __init__(self, system: System, rtol: float = 1e-6, method: str = "radau"):
        if method not in ("radau", "bdf"):
            raise ParameterError(f"solver method must be 'radau' or 'bdf', got {method!r}")
        self.method = method
        if not isinstance(system, System):
            raise ParameterError(f"run() needs a System, got {type(system).__name__}")
        if not system.fmus:
            raise ParameterError("the system has no FMUs")
        self.system, self.rtol = system, rtol
        self.workdir = Path(tempfile.mkdtemp(prefix="lapcam-cosim-"))
        self.fmus: dict[str, FmuInstance] = {}
        self.plan = self.evaluator = self.jacobians = self.integration = None
        try:
            for name, path in system.fmus.items():
                if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", name):
                    raise ParameterError(f"FMU instance name {name!r} must be an identifier")
                self.fmus[name] = FmuInstance(name, Path(path), self.workdir)
            self.graph = SignalGraph(system, self.fmus)
        except ParameterError as exc:
            self.close()
            if system.source:   # the file the system came from names where to look
                raise ParameterError(f"{system.source}: {exc}") from None
            raise
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        for f in self.fmus.values():
            f.free()
        self.fmus = {}
        shutil.rmtree(self.workdir, ignore_errors=True)

    @property
    def radau(self):
        """The run's Radau solver (None before a run, or with method "bdf")."""
        return getattr(self.integration, "solver", None)

    def _initialize(self) -> tuple[list, np.ndarray, np.ndarray]:
        """Every FMU through initialization (start values) into continuous-time mode ->
        (layout, x0, atol): (FMU, state offset, number of states) per FMU, the initial
        state vector and the absolute tolerances (rtol times each state's nominal)."""
        graph = self.graph
        per_fmu: dict[str, dict] = {i: {} for i in self.fmus}
        for name, value in self.system.start_values.items():
            var = graph.fmu_variable(name)
            if var is None:
                raise ParameterError("start value: " + unknown_name("FMU variable", name,
                                                                    graph.known_names()))
            per_fmu[var[0]][var[1]] = value
        x0, layout, a = [], [], 0
        nominals = []
        for inst, f in self.fmus.items():
            x0.append(f.initialize(per_fmu[inst], 0.0, self.rtol))
            layout.append((f, a, f.nx))
            nominals.append(f.nominals())
            a += f.nx
        x = np.concatenate(x0) if x0 else np.zeros(0)
        atol = self.rtol * (np.concatenate(nominals) if nominals else np.zeros(0))
        return layout, x, atol

    def _prepare(self, record: list[str], stop: float, dt_out: float):
        """The run's parts, after the FMUs' initialization -> (x0, recorder, schedule)."""
        graph = self.graph
        layout, x, atol = self._initialize()
        rec_slots = [graph.slot(name) for name in record]
        schedule = BlockSchedule(graph, stop)
        self.plan = Plan(graph)
        self.plan.require(rec_slots + [s for v in schedule.in_slots.values() for s in v])
        self.evaluator = Evaluator(graph, self.plan, layout)
        self.jacobians = JacobianAssembler(graph, self.evaluator)
        orderings = {}   # band orderings of this run's Jacobians (BorderedBanded)
        integration = RadauIntegration if self.method == "radau" else BdfIntegration
        self.integration = integration(self.evaluator, self.jacobians, self.rtol, atol,
                                       orderings)
        recorder = Recorder(self.evaluator, rec_slots, stop, dt_out)
        schedule.reset()
        return x, recorder, schedule

    def simulate(self, stop: float, dt_out: float, record, progress: bool,
                 record_fmu_outputs: bool = False,
                 max_record_bytes: float = RECORD_LIMIT_BYTES,
                 allow_long_run: bool = False) -> CosimResult:
        """Integrate from t = 0 to ``stop`` [s], recording every ``dt_out`` [s] the signals
        ``record`` (None: the system's ``record``, else :meth:`SignalGraph.default_record`
        and, with ``record_fmu_outputs``, every FMU output); see :func:`run`."""
        started = _time.perf_counter()
        where = "record"
        if record is None and self.system.record is not None:
            record, where = self.system.record, f"{self.system.source or 'system'}: record"
        if record is None:
            record = self.graph.default_record()
            if record_fmu_outputs:
                record = record + fmu_output_names(self.graph)
        record = checked_record(self.graph, record, where)
        check_record_size(len(record), stop, dt_out, max_record_bytes)
        check_sample_instants(self.system.blocks, stop, allow_long_run, self.system.source)
        x, recorder, schedule = self._prepare(record, stop, dt_out)
        units = {name: self.graph.unit(name) for name in record}
        restarts = self._loop(x, stop, recorder, schedule, progress)
        wall = _time.perf_counter() - started
        ev, jac = self.evaluator, self.jacobians
        signals = {name: recorder.data[:, i].copy() for i, name in enumerate(record)}
        solver = self.integration.stats()
        stats = {"wall_time_s": wall, "rhs_calls": ev.n_rhs, "jacobians": jac.n_jac,
                 "jacobian_time_s": jac.t_jac, "steps": solver["steps"],
                 "restarts": restarts, "lu_factorizations": solver["lu_factorizations"],
                 "rejected_steps": solver["rejected_steps"],
                 "refused_trial_states": solver["refused_trial_states"],
                 "jacobian_reasons": solver["jacobian_reasons"],
                 "states": ev.nx, "rtol": self.rtol, "method": self.method}
        return CosimResult(time_s=recorder.t_out, signals=signals, units=units, stats=stats)

    def _loop(self, x: np.ndarray, stop: float, recorder: Recorder, schedule: BlockSchedule,
              progress: bool) -> int:
        """From instant to instant: the events and output points at t, then the integration
        to the next instant. Returns the number of restarts."""
        ev, integration = self.evaluator, self.integration
        t_out, k_out, restarts = recorder.t_out, 0, 0
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=stop, unit="s_sim", desc="cosim", leave=False,
                       bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}<{remaining}]")
        t = 0.0
        try:
            while True:
                if schedule.blocks and schedule.next_instant(t) <= t + 1e-12 * max(1.0, t):
                    schedule.do_events(ev, t, x)
                while k_out < len(t_out) and t_out[k_out] <= t + 1e-12 * max(1.0, t):
                    recorder.record(k_out, t, x)
                    k_out += 1
                if t >= stop * (1 - 1e-14):
                    break
                t_end = min(schedule.next_instant(t), stop)
                if not ev.nx:
                    t = t_end
                    continue
                x, t = integration.integrate(t, x, t_end, recorder, k_out)
                k_out = int(np.searchsorted(t_out, t - 1e-12 * max(1.0, t), side="left"))
                # t_out[< k_out] recorded; points equal to t recorded at the top of the loop
                restarts += 1
                if bar is not None:
                    bar.update(t - bar.n)
        finally:
            if bar is not None:
                bar.close()
        return restarts


def run(system: System, stop_time_s: float, *, output_interval_s: float = 0.01,
        rtol: float = 1e-6, record: list[str] | None = None,
        progress: bool = True, record_fmu_outputs: bool = False,
        max_record_bytes: float = RECORD_LIMIT_BYTES,
        allow_long_run: bool = False) -> CosimResult:
    """Simulate ``system`` from t = 0 to ``stop_time_s`` [s] (:mod:`lapcam.pipeline.cosim`).

    ``output_interval_s`` [s] is the recording grid (block sample instants are not added to
    it); ``rtol`` the solver's relative tolerance, the absolute one is ``rtol`` times each
    state's nominal value; ``record`` the signals to keep (default: the system's ``record``
    list, else every connected signal, every external input and every block output, and with
    ``record_fmu_outputs`` every FMU output too, as ``lapcam cosim`` records);
    ``max_record_bytes`` the memory the recording may take (refused before the run above it);
    ``allow_long_run`` starts a run whose blocks sample more than a thousand times as often as
    a 10 ms controller (:func:`lapcam.pipeline.cost.check_sample_instants`; refused otherwise).
    """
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
        return master.simulate(float(stop_time_s), float(output_interval_s), record, progress,
                               record_fmu_outputs, max_record_bytes, allow_long_run)
    finally:
        master.close()
