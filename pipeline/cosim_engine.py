"""The engine behind :func:`lapcam.pipeline.cosim.run`: FMU access, signal graph, RHS, Jacobian,
solver loop with time events. See :mod:`lapcam.pipeline.cosim` for the method.

Signals live in one float array ``sig`` (one slot per signal). Per right-hand-side call the
*plan* (a list of batched operations in topological order) sets the FMUs' connected inputs
from the slots and reads the FMU outputs into slots; FMU calls go straight to the FMI C
functions with preallocated buffers (fmpy's FMU3Model loads and instantiates the FMU and does
the initialization; its per-call Python wrappers are bypassed in the loop). With a C compiler
the plan runs compiled (:mod:`lapcam.pipeline.cosim_native`: one C call per right-hand side,
the Radau Newton iteration and the Newton-matrix LU in C); without one, through ctypes.
"""

from __future__ import annotations

import ctypes
import logging
import math
import re
import shutil
import tempfile
import time as _time
from ctypes import POINTER, byref, c_bool, c_double, c_uint32
from pathlib import Path
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.integrate import BDF

from lapcam.pipeline.cosim import CosimError, CosimResult, System, _unknown
from lapcam.models.errors import ParameterError

log = logging.getLogger(__name__)

_DBL = POINTER(c_double)
#: The Radau solver's tolerances are this factor times the run's rtol and atol (see
#: Master._integrate_radau).
RADAU_TOLERANCE_FACTOR = 0.3
#: A step within this relative distance of one whose LU pair is cached reuses that pair (the
#: Newton matrix need not be exact: modified Newton converges with it, to the same tolerance).
#: Measured on components.yaml, 10 s at rtol 1e-6 (D jumps every 10 ms, 4,400 steps): LU
#: pairs 2,674 -> 828, 1.96 -> 1.40 s; F_c at the end equal to 8 digits; neutral to slightly
#: faster on the other benchmark systems (bench_cosim.py) and on an interaction run.
LU_REUSE = 0.05
_STATUS = ("OK", "Warning", "Discard", "Error", "Fatal")


def _ptr(array: np.ndarray, offset: int = 0):
    return ctypes.cast(array.ctypes.data + 8 * offset, _DBL)


def _vr_array(vrs) -> ctypes.Array:
    return (c_uint32 * max(len(vrs), 1))(*vrs)


def _csr_summed(rows: list, cols: list, vals: list, n: int) -> sp.csr_matrix:
    """The n x n CSR matrix of coordinate lists, entries at one position summed (a state
    block's entry and the coupling B G on it), sorted, round-off fill dropped: entries at or
    below 1e-12 of the largest (exact zeros computed as 1e-20 through the feedthrough solve
    only cost LU fill; Newton's convergence needs J to ~1e-3, not to 1e-12). Built directly
    (sort by position, sum runs) instead of through SciPy's COO conversion, which took
    0.7 ms per Jacobian of the 390-state plant."""
    if not vals:
        return sp.csr_matrix((n, n))
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    position = r.astype(np.int64) * n + c
    order = np.argsort(position, kind="stable")
    position, v = position[order], v[order]
    first = np.flatnonzero(np.concatenate(([True], position[1:] != position[:-1])))
    data, position = np.add.reduceat(v, first), position[first]
    big = np.max(np.abs(data)) if data.size else 0.0
    keep = np.abs(data) > 1e-12 * big
    data, position = data[keep], position[keep]
    indptr = np.searchsorted(position // n, np.arange(n + 1)).astype(np.int32)
    return sp.csr_matrix((data, (position % n).astype(np.int32), indptr), shape=(n, n))


def _radau_coefficients() -> np.ndarray:
    """Radau IIA's C, T, TI and the eigenvalues MU: the ``coef`` argument of the compiled
    step attempt (cosim_native.lc_attempt)."""
    from lapcam.pipeline import cosim_solver as cs
    return np.concatenate([cs.C, cs.T.ravel(), cs.TI.ravel(),
                           [cs.MU_REAL, cs.MU_COMPLEX.real, cs.MU_COMPLEX.imag]])


class FmuInstance:
    """One instantiated model-exchange FMU with fast access to its Float64 variables."""

    def __init__(self, name: str, path: Path, workdir: Path):
        from fmpy import extract, read_model_description
        from fmpy.fmi3 import FMU3Model
        path = Path(path)
        if not path.is_file():
            raise ParameterError(f"FMU of instance {name!r} not found: {path}")
        self.name, self.path = name, path
        try:
            md = read_model_description(str(path))
        except Exception as exc:
            raise ParameterError(f"{path}: not a readable FMU ({exc})") from exc
        if md.fmiVersion != "3.0" or md.modelExchange is None:
            raise ParameterError(f"{path}: instance {name!r} must be an FMI 3.0 model-exchange "
                                 f"FMU (fmiVersion {md.fmiVersion}, model exchange "
                                 f"{'yes' if md.modelExchange else 'no'})")
        if md.numberOfEventIndicators:
            raise ParameterError(f"{path}: {md.numberOfEventIndicators} event indicators; the "
                                 f"master handles time events only (no state events)")
        self.md = md
        self.needs_completed_step = bool(md.modelExchange.needsCompletedIntegratorStep)
        unzip = extract(str(path), unzipdir=str(workdir / name))
        self.messages: list[str] = []
        self.model = FMU3Model(guid=md.guid, unzipDirectory=unzip,
                               modelIdentifier=md.modelExchange.modelIdentifier,
                               instanceName=name)

        def logger(_env, status, category, message):
            text = message.decode("utf-8", "replace") if message else ""
            self.messages.append(f"[{_STATUS[status] if 0 <= status < 5 else status}] {text}")
            del self.messages[:-20]

        self.model.instantiate(logMessage=logger)
        self.instantiated = True
        self.c = self.model.component
        fn = self.model._functions
        self._setTime = fn["fmi3SetTime"]
        self._setX = fn["fmi3SetContinuousStates"]
        self._getDx = fn["fmi3GetContinuousStateDerivatives"]
        self._get = fn["fmi3GetFloat64"]
        self._set = fn["fmi3SetFloat64"]
        self._dd = fn.get("fmi3GetDirectionalDerivative")
        # adjoint derivatives: a Jacobian row in one call (the master's dense output rows)
        self._adj = (fn.get("fmi3GetAdjointDerivative")
                     if md.modelExchange.providesAdjointDerivatives else None)
        self._completed = fn["fmi3CompletedIntegratorStep"]
        self.variables = {v.name: v for v in md.modelVariables}
        self.states = [d.variable.derivative for d in md.derivatives]
        self.derivatives = [d.variable for d in md.derivatives]
        self.nx = len(self.states)
        self.state_index = {v.name: i for i, v in enumerate(self.states)}
        self.output_deps = {u.variable.name: u.dependencies for u in md.outputs}
        self.derivative_deps = {d.variable.name: d.dependencies for d in md.derivatives}
        self.inputs = [v.name for v in md.modelVariables if v.causality == "input"]

    # -- checked calls --------------------------------------------------------------------
    def check(self, status: int, what: str, t: float | None = None) -> None:
        if status > 1:
            at = f" at t = {t:.6g} s" if t is not None else ""
            messages = "; ".join(self.messages[-3:])
            raise CosimError(f"FMU instance {self.name!r} ({self.path.name}): {what} returned "
                             f"{_STATUS[status] if status < 5 else status}{at}"
                             + (f": {messages}" if messages else ""))

    def unit(self, name: str) -> str:
        v = self.variables[name]
        if v.unit:
            return v.unit
        if v.declaredType is not None and getattr(v.declaredType, "unit", None):
            return v.declaredType.unit
        return ""

    def nominals(self) -> np.ndarray:
        out = []
        for v in self.states:
            nominal = v.nominal
            if nominal is None and v.declaredType is not None:
                nominal = getattr(v.declaredType, "nominal", None)
            out.append(abs(float(nominal)) if nominal not in (None, 0) else 1.0)
        return np.array(out, dtype=float)

    def initialize(self, start_values: dict[str, float], t0: float, tol: float) -> np.ndarray:
        """Instantiate -> initialization mode (start values) -> continuous-time mode; x0."""
        m = self.model
        x_overrides = {}
        m.enterInitializationMode(tolerance=tol, startTime=t0)
        for name, value in start_values.items():
            v = self.variables[name]
            if name in self.state_index:
                x_overrides[self.state_index[name]] = float(value)
                continue
            if v.type != "Float64":
                raise ParameterError(f"start value for {self.name}:{name}: only Float64 "
                                     f"variables are supported, it is {v.type}")
            if v.causality not in ("parameter", "input") and v.initial not in ("exact", "approx"):
                raise ParameterError(f"start value for {name!r}: a {v.causality} variable "
                                     f"(initial={v.initial}) cannot be set")
            vr = _vr_array([v.valueReference])
            value_buf = (c_double * 1)(float(value))
            self.check(self._set(self.c, vr, 1, value_buf, 1), f"setting {name} = {value}")
        try:
            m.exitInitializationMode()
            while True:
                discrete_needed, terminate, *_ = m.updateDiscreteStates()
                if not discrete_needed or terminate:
                    break
            m.enterContinuousTimeMode()
        except Exception as exc:
            raise CosimError(f"FMU instance {self.name!r}: initialization failed ({exc}); "
                             f"{'; '.join(self.messages[-3:])}") from exc
        x0 = np.zeros(self.nx)
        if self.nx:
            self.check(self.model._functions["fmi3GetContinuousStates"](
                self.c, _ptr(x0), self.nx), "fmi3GetContinuousStates")
        for i, value in x_overrides.items():
            x0[i] = value
        return x0

    def free(self) -> None:
        if getattr(self, "instantiated", False):
            try:
                self.model.terminate()
            except Exception:  # an FMU in error state may refuse; free it anyway
                pass
            self.model.freeInstance()
            self.instantiated = False


class _Op:
    """A batched FMU access: set inputs from slots (``set``) or get variables into slots."""

    __slots__ = ("kind", "fmu", "vrs", "n", "buf", "ptr", "slots", "W", "const")

    def __init__(self, kind, fmu, vrs, slots, W=None, const=None):
        self.kind, self.fmu = kind, fmu
        self.vrs, self.n = _vr_array(vrs), len(vrs)
        self.buf = np.zeros(max(len(vrs), 1))
        self.ptr = _ptr(self.buf)
        self.slots = np.asarray(slots, dtype=int)
        self.W, self.const = W, const


_TERM = re.compile(r"\s*([+-])?\s*([^+\-\s][^+\-]*?)\s*(?=[+-]|$)")


def parse_linear(expression: str) -> list[tuple[float, str | None]]:
    """``"a + 2*b - 0.016"`` -> [(1, "a"), (2, "b"), (-0.016, None)]. Signal names may not
    contain + or -; a term is ``name``, ``number``, ``number*name`` or ``name*number``."""
    text = expression.strip()
    if not text:
        raise ParameterError("empty connection source")
    # split on + and - that are not part of a number's exponent (1e-3)
    tokens = re.split(r"(?<![eE])(?<![eE]\d)\s*([+-])\s*", text)
    terms, sign = [], 1.0
    if tokens and tokens[0] == "":
        tokens = tokens[1:]
    else:
        tokens = ["+"] + tokens
    for i in range(0, len(tokens), 2):
        if i + 1 >= len(tokens) or not tokens[i + 1].strip():
            raise ParameterError(f"connection source {expression!r}: dangling {tokens[i]!r}")
        sign = -1.0 if tokens[i] == "-" else 1.0
        term = tokens[i + 1].strip()
        parts = [p.strip() for p in term.split("*")]
        coef, name = sign, None
        for part in parts:
            try:
                coef *= float(part)
            except ValueError:
                if name is not None:
                    raise ParameterError(f"connection source {expression!r}: term {term!r} "
                                         f"multiplies two signals (only linear combinations)")
                name = part
        terms.append((coef, name))
    return terms


class Master:
    """Builds the plan of a :class:`System` and integrates it (used by ``cosim.run``)."""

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
        self._native = None   # the compiled plan, set up per run (_setup_native)
        self._memo = None     # the point of the last compiled evaluation (_native_eval)
        self.trajectories: dict = {}   # block output slot -> function of time (see _timed)
        try:
            for name, path in system.fmus.items():
                if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", name):
                    raise ParameterError(f"FMU instance name {name!r} must be an identifier")
                self.fmus[name] = FmuInstance(name, Path(path), self.workdir)
            self._build()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        for f in self.fmus.values():
            f.free()
        self.fmus = {}
        shutil.rmtree(self.workdir, ignore_errors=True)

    # -- names --------------------------------------------------------------------------
    def _fmu_variable(self, name: str):
        """(instance, variable name) of an FMU signal, or None."""
        owners = [i for i, f in self.fmus.items() if name in f.variables]
        if len(owners) == 1:
            return owners[0], name
        if len(owners) > 1:
            raise ParameterError(f"signal {name!r} is a variable of FMU instances "
                                 f"{owners}; write it as '<instance>.{name}'")
        head, _, rest = name.partition(".")
        if head in self.fmus and rest in self.fmus[head].variables:
            return head, rest
        return None

    def _known_names(self) -> list[str]:
        names = [n for f in self.fmus.values() for n in f.variables if n != "time"]
        names += [o for b in self.system.blocks for o in b.outputs]
        names += list(self.system.inputs)
        return names

    def _slot(self, name: str, *, create_external: bool = False) -> int:
        if name in self.slot_of:
            return self.slot_of[name]
        if create_external or self._fmu_variable(name) is not None:
            return self._new_slot(name)
        raise ParameterError(_unknown("signal", name, self._known_names()))

    def _new_slot(self, name: str) -> int:
        self.slot_of[name] = len(self.slot_names)
        self.slot_names.append(name)
        return self.slot_of[name]

    # -- the signal graph and the plan -----------------------------------------------------
    def _build(self) -> None:
        system = self.system
        self.slot_of: dict[str, int] = {}
        self.slot_names: list[str] = []
        # blocks
        names = set()
        for b in system.blocks:
            for attr in ("name", "sample_time_s", "inputs", "outputs", "reset", "step"):
                if not hasattr(b, attr):
                    raise ParameterError(f"block {b!r} has no attribute {attr!r} (see "
                                         f"DiscreteBlock)")
            if b.name in names:
                raise ParameterError(f"two blocks are named {b.name!r}")
            names.add(b.name)
            if b.name in self.fmus:
                raise ParameterError(f"block {b.name!r} has the name of an FMU instance")
            if not (isinstance(b.sample_time_s, (int, float)) and b.sample_time_s > 0
                    and math.isfinite(b.sample_time_s)):
                raise ParameterError(f"block {b.name!r}: sample_time_s must be > 0 s, got "
                                     f"{b.sample_time_s!r}")
            for o in b.outputs:
                if not o.startswith(b.name + "."):
                    raise ParameterError(f"block {b.name!r}: output {o!r} must be named "
                                         f"'{b.name}.<signal>'")
                if self._fmu_variable(o) is not None or o in self.slot_of:
                    raise ParameterError(f"block output {o!r} clashes with another signal")
                self._new_slot(o)
        self.block_output_slots = {o for b in system.blocks for o in b.outputs}

        # targets: FMU inputs driven by connections or external functions
        self.drive: dict[tuple[str, str], list[tuple[float, int | None]]] = {}
        self.external: list[tuple[int, Callable]] = []
        targets_seen = {}
        for name, fn in system.inputs.items():
            if not callable(fn):
                raise ParameterError(f"external input {name!r} must be a function of time")
            target = self._fmu_variable(name)
            if target is None:
                if name in self.slot_of:
                    raise ParameterError(f"external input {name!r} clashes with a block output")
                self.external.append((self._slot(name, create_external=True), fn))
            else:
                self._check_input(target, name, "external input")
                slot = self._new_slot(f"__external__:{name}")
                self.external.append((slot, fn))
                self.drive[target] = [(1.0, slot)]
                targets_seen[target] = f"external input {name!r}"
        for pair in system.connections:
            if not (isinstance(pair, (tuple, list)) and len(pair) == 2
                    and all(isinstance(s, str) for s in pair)):
                raise ParameterError(f"a connection must be (source, target) strings, got "
                                     f"{pair!r}")
            source, target_name = pair
            target = self._fmu_variable(target_name)
            if target is None:
                raise ParameterError("connection target: " + _unknown(
                    "FMU input", target_name,
                    [n for f in self.fmus.values() for n in f.inputs]))
            self._check_input(target, target_name, "connection target")
            if target in targets_seen:
                raise ParameterError(f"FMU input {target_name!r} is driven twice (by "
                                     f"{targets_seen[target]} and by {source!r})")
            targets_seen[target] = f"connection from {source!r}"
            terms = []
            for coef, name in parse_linear(source):
                if name is None:
                    terms.append((coef, None))
                    continue
                try:
                    terms.append((coef, self._slot(name)))
                except ParameterError as exc:
                    raise ParameterError(f"connection {source!r} -> {target_name!r}: "
                                         f"{exc}") from None
            self.drive[target] = terms

        # every FMU variable that has a slot and is not a driven input is read from its FMU
        target_slots = {}
        for (inst, var) in self.drive:
            target_slots[(inst, var)] = self._slot_for_var(inst, var)
        self.target_slots = target_slots
        # block inputs must resolve
        for b in system.blocks:
            for name in b.inputs:
                try:
                    self._slot(name)
                except ParameterError as exc:
                    raise ParameterError(f"block {b.name!r} input: {exc}") from None
        self._order_blocks()

    def _slot_for_var(self, inst: str, var: str) -> int:
        for name in (var, f"{inst}.{var}"):
            if name in self.slot_of and self._fmu_variable(name) == (inst, var):
                return self.slot_of[name]
        owners = [i for i, f in self.fmus.items() if var in f.variables]
        return self._new_slot(var if len(owners) == 1 else f"{inst}.{var}")

    def _check_input(self, target, name, what) -> None:
        inst, var = target
        v = self.fmus[inst].variables[var]
        if v.causality != "input":
            raise ParameterError(f"{what} {name!r} is not an FMU input (causality "
                                 f"{v.causality}); inputs of {inst!r}: "
                                 f"{', '.join(self.fmus[inst].inputs)}")

    def _var_of_slot(self, slot: int):
        name = self.slot_names[slot]
        if name.startswith("__external__:") or name in self.block_output_slots:
            return None
        return self._fmu_variable(name)

    def _deps_of(self, slot: int) -> list[int]:
        """Slots that must be computed before ``slot`` within one evaluation."""
        var = self._var_of_slot(slot)
        if var is None:
            return []
        inst, name = var
        if var in self.drive:
            return [s for _, s in self.drive[var] if s is not None]
        f = self.fmus[inst]
        if name in f.state_index:
            return []
        v = f.variables[name]
        if name in f.output_deps and f.output_deps[name] is not None:
            dep_names = [d.name for d in f.output_deps[name]]
        elif v.causality in ("parameter", "independent") or v.variability in ("constant",
                                                                               "fixed", "tunable"):
            dep_names = []
        else:  # unknown dependencies: all inputs of this FMU
            dep_names = f.inputs
        return [self.target_slots[(inst, d)] for d in dep_names if (inst, d) in self.drive]

    def _levels(self, slots: set[int]) -> dict[int, int]:
        level: dict[int, int] = {}
        state: dict[int, int] = {}  # 1 visiting, 2 done

        def visit(s, path):
            if state.get(s) == 2:
                return level[s]
            if state.get(s) == 1:
                cycle = path[path.index(s):] + [s]
                raise ParameterError("algebraic loop (direct feedthrough cycle) through the "
                                     "signals " + " -> ".join(self.slot_names[c] for c in cycle))
            state[s] = 1
            deps = self._deps_of(s)
            level[s] = 1 + max((visit(d, path + [s]) for d in deps), default=-1)
            state[s] = 2
            return level[s]

        for s in sorted(slots):
            visit(s, [])
        return level

    def _ops_for(self, slots: set[int], level: dict[int, int], skip: set[int]) -> list[_Op]:
        ops = []
        for lv in sorted({level[s] for s in slots}):
            here = [s for s in slots if level[s] == lv and s not in skip]
            for inst in self.fmus:
                f = self.fmus[inst]
                sets = [s for s in here if (v := self._var_of_slot(s)) is not None
                        and v[0] == inst and v in self.drive]
                gets = [s for s in here if (v := self._var_of_slot(s)) is not None
                        and v[0] == inst and v not in self.drive]
                if sets:
                    vrs = [f.variables[self._var_of_slot(s)[1]].valueReference for s in sets]
                    W = np.zeros((len(sets), self.n_slots))
                    const = np.zeros(len(sets))
                    for r, s in enumerate(sets):
                        for coef, src in self.drive[self._var_of_slot(s)]:
                            if src is None:
                                const[r] += coef
                            else:
                                W[r, src] += coef
                    ops.append(_Op("set", f, vrs, sets, W, const))
                if gets:
                    vrs = [f.variables[self._var_of_slot(s)[1]].valueReference for s in gets]
                    ops.append(_Op("get", f, vrs, gets))
        return ops

    def _ordered_ops(self, slots: set[int]) -> list[_Op]:
        """Batched operations for ``slots`` in a topological order that sets an FMU's inputs
        as early and reads its outputs as late as the dependencies allow: a model-exchange FMU
        re-evaluates its model when an input changes after an output was read, so reading
        ``tissue.F_n`` before setting ``tissue.v`` would cost a second evaluation per RHS."""
        var = {s: self._var_of_slot(s) for s in slots}
        nodes = {s for s in slots if var[s] is not None}
        deps = {s: {d for d in self._deps_of(s) if d in nodes} for s in nodes}
        users: dict[int, set[int]] = {s: set() for s in nodes}
        for s, ds in deps.items():
            for d in ds:
                users[d].add(s)
        is_set = {s: var[s] in self.drive for s in nodes}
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
                           key=lambda i: (pending_sets.get(i, 0), list(self.fmus).index(i)))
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
                                 + ", ".join(self.slot_names[s] for s in nodes - set(sequence)))
        ops, run_ = [], []

        def flush():
            if not run_:
                return
            kind = "set" if is_set[run_[0]] else "get"
            inst = var[run_[0]][0]
            f = self.fmus[inst]
            vrs = [f.variables[var[s][1]].valueReference for s in run_]
            if kind == "set":
                W = np.zeros((len(run_), self.n_slots))
                const = np.zeros(len(run_))
                for r, s in enumerate(run_):
                    for coef, src in self.drive[var[s]]:
                        if src is None:
                            const[r] += coef
                        else:
                            W[r, src] += coef
                ops.append(_Op("set", f, vrs, list(run_), W, const))
            else:
                ops.append(_Op("get", f, vrs, list(run_)))
            run_.clear()

        # group consecutive operations of one kind on one FMU (a set batch may mix FMUs)
        for s in sequence:
            if run_ and (is_set[s] != is_set[run_[0]] or var[s][0] != var[run_[0]][0]):
                flush()
            run_.append(s)
        flush()
        return ops

    def _plan(self) -> None:
        # slots needed by the derivatives: every driven input and (transitively) its sources
        needed: set[int] = set()
        stack = list(self.target_slots.values())
        while stack:
            s = stack.pop()
            if s in needed:
                continue
            needed.add(s)
            stack.extend(self._deps_of(s))
        self.n_slots = len(self.slot_names)
        level = self._levels(needed)
        self.rhs_slots = needed
        self.rhs_ops = self._ordered_ops(needed)
        self.rhs_level = level
        self.extra_ops: list[_Op] = []
        self.extra_slots: set[int] = set()

    def _require(self, slots: list[int]) -> None:
        """FMU variables recorded or read by blocks that the RHS plan does not compute get
        extra read operations, evaluated only at events and output points."""
        new = {s for s in slots if s not in self.rhs_slots and self._var_of_slot(s) is not None
               and self._var_of_slot(s) not in self.drive}
        if new:
            level = self._levels(new | self.rhs_slots)
            self.extra_slots = new
            self.extra_ops = self._ops_for(new, level, skip=self.rhs_slots)

    def _order_blocks(self) -> None:
        """Dependency order of the blocks (a block reading another's output, directly or
        through FMU feedthrough, steps after it); a cycle is an error."""
        blocks = self.system.blocks
        out_owner = {self.slot_of[o]: b.name for b in blocks for o in b.outputs}

        def ancestors(slot, seen):
            if slot in seen:
                return seen
            seen.add(slot)
            for d in self._deps_of(slot):
                ancestors(d, seen)
            return seen

        deps = {}
        for b in blocks:
            anc = set()
            for name in b.inputs:
                ancestors(self.slot_of[name], anc)
            deps[b.name] = {out_owner[s] for s in anc if s in out_owner} - {b.name}
        order, state = [], {}

        def visit(n, path):
            if state.get(n) == 2:
                return
            if state.get(n) == 1:
                cyc = path[path.index(n):] + [n]
                raise ParameterError("blocks read each other's outputs at the same instant "
                                     "(a loop): " + " -> ".join(cyc))
            state[n] = 1
            for d in sorted(deps[n]):
                visit(d, path + [n])
            state[n] = 2
            order.append(n)

        for b in blocks:
            visit(b.name, [])
        by_name = {b.name: b for b in blocks}
        self.blocks = [by_name[n] for n in order]

    # -- evaluation ------------------------------------------------------------------------
    def _setup_native(self) -> None:
        """The compiled plan (:mod:`lapcam.pipeline.cosim_native`): one C call per RHS runs
        every FMI call of the plan; None without a C compiler (the ctypes loop below)."""
        from lapcam.pipeline.cosim_native import NativeFmus, library
        lib = library()
        self._native = self._memo = None
        if lib is None:
            return
        nf = NativeFmus(lib, self.layout)
        rhs_ops = nf.ops(self.rhs_ops)
        extra_ops = nf.ops(self.extra_ops)
        self._native = dict(lib=lib, fmus=nf, rhs=rhs_ops, extra=extra_ops,
                            x=self.xbuf.ctypes.data, sig=self.sig.ctypes.data,
                            dx=self.dx.ctypes.data)

    def attempt(self, t, y, f, h, t_new, dense, jump, LU_real, LU_complex, faccon, maxiter,
                giveup_rate, newton_tol, atol, rtol):
        """One step attempt of :meth:`Radau5.step` in one C call (``lc_attempt``: the
        predictor from the last step's polynomial ``dense``, Newton, the error estimate and,
        when its norm is <= 1, the derivative at t_new), or None when the factors are not the
        compiled ones. Returns (status, n_iter, Z, rate, faccon, cause, err, y_new, f_new or
        None, error vector, Z^T E / h, Q of the new polynomial); status 0 converged, 1 too
        slow, 2/3 non-finite increments/derivatives, 4 an FMI call failed, 5 no convergence
        in maxiter (:meth:`_newton_cause`)."""
        nat = self._native
        if nat is None or not (hasattr(LU_real, "ref") and hasattr(LU_complex, "ref")):
            return None
        from lapcam.pipeline import cosim_solver as cs
        n = y.shape[0]
        buf = nat.get("attempt")
        if buf is None or buf["atol"] is not atol:
            buf = dict(coef=_radau_coefficients(),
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
        timed, ext_slots = self._stage_signals()
        t_left = self._t_left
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
        self._memo = None   # the FMUs are left at a trial state
        status = nat["lib"].lc_attempt(
            nat["fmus"].ref, nat["rhs"][1], LU_real.b.ref, LU_real.ref, LU_complex.ref, n,
            t, ptr["y"], ptr["f"], h, t_new, dense_ptr, jump_ptr, ptr["atol_c"], rtol,
            ptr["coef"], ptr["EP"], ext_slots[1], len(timed), ext_ptr, nat["sig"],
            ptr["work"], newton_tol, faccon, maxiter, giveup_rate, ptr["Z"], ptr["y_new"],
            nat["dx"], ptr["error"], ptr["ZE"], ptr[q], ptr["out"])
        y_new = buf["y_new"].copy()
        n_iter, rate, faccon, evals = int(out[0]), float(out[1]), float(out[2]), int(out[3])
        self.n_rhs += evals
        rate = None if math.isnan(rate) else rate
        err, f_status = float(out[4]), int(out[5])
        f_new = None
        if status == 0 and f_status == 0:
            # the FMUs are at (t_new, y_new): the memo of that evaluation (_native_eval)
            np.copyto(self.xbuf, y_new)
            self._memo = (t_new, False, min(t_new, t_left))
            f_new = self.dx.copy()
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
                self._native["fmus"].raise_error(status, t)
                return "a trial state was refused: an FMI call failed"
            except CosimError as exc:
                return f"a trial state was refused: {exc}"
        return "Newton did not converge in time"

    def _native_eval(self, t: float, x: np.ndarray, extra: bool) -> None:
        """Signals and derivatives at (t, x) in one C call. A repeated evaluation at the same
        point (same t, state and left-limit time, block outputs unchanged: an instant's
        events after the step that ended there, its record, the solver's restart) is
        skipped, or only the extra reads are made: ``self._memo`` holds (t, extra, te) and
        ``xbuf`` the state of the last evaluation (the timed signals are functions of te,
        and their set changes only at events, which set ``_memo`` to None, as does whoever
        changes ``sig`` or the FMUs otherwise). Without ``extra`` only the timed signals the
        derivatives read are evaluated (:meth:`_stage_signals`)."""
        nat = self._native
        lib, nf = nat["lib"], nat["fmus"]
        te = min(t, self._t_left)  # left limit at the end of an integration interval
        sig = self.sig
        memo = self._memo
        if memo is not None and memo[0] == t and memo[2] == te \
                and np.array_equal(self.xbuf, x):
            if extra and not memo[1]:
                for slot, fn in self._timed():   # the signals the derivatives do not read
                    sig[slot] = fn(te)
                if self.extra_ops:
                    status = lib.lc_run_ops(nf.ref, nat["extra"][1], nat["sig"])
                    if status:
                        self._memo = None
                        nf.raise_error(status, t)
                self._memo = (t, True, te)
            return
        self._memo = None
        np.copyto(self.xbuf, x)
        for slot, fn in (self._timed() if extra else self._stage_signals()[0]):
            sig[slot] = fn(te)
        # the derivatives always: the FMUs evaluated their model for the outputs already
        status = lib.lc_rhs(nf.ref, nat["rhs"][1], t, nat["x"], nat["sig"], nat["dx"])
        if status == 0 and extra and self.extra_ops:
            status = lib.lc_run_ops(nf.ref, nat["extra"][1], nat["sig"])
        if status:
            nf.raise_error(status, t)
        self._memo = (t, extra, te)

    def _timed(self) -> list:
        """(slot, function of time) of the external inputs and of the block outputs that are
        trajectories until their block's next step (``DiscreteBlock``): both are evaluated at
        every solver stage, the compiled Newton gets their values at its stage times."""
        if not self.trajectories:
            return self.external
        return self.external + list(self.trajectories.items())

    def _stage_signals(self) -> tuple[list, tuple]:
        """The timed signals evaluated at each solver stage, and (int32 array of their slots,
        its address): those the RHS plan reads (a recorded block output that drives no FMU
        input is evaluated only at output points and events), less those constant over
        the current integration interval (:meth:`_begin_interval`). Cached until the
        trajectories or the interval change."""
        cached = self._stage_cache
        if cached is None:
            timed = [(slot, fn) for slot, fn in self._timed()
                     if slot in self.rhs_slots and slot not in self._interval_constant]
            slots = np.array([slot for slot, _ in timed] or [0], dtype=np.int32)
            cached = self._stage_cache = (timed, (slots, slots.ctypes.data))
        return cached

    def _begin_interval(self, t0: float, t_end: float) -> None:
        """Before integrating [t0, t_end] (no instant inside): the external functions are
        taken as left limits at t_end (a step exactly at t_end belongs to the next interval,
        as the blocks' outputs do), and those that are constant between their breakpoints
        (``piecewise_constant``: steps, constants) are set once instead of at every stage."""
        self._t_left = np.nextafter(t_end, -np.inf)
        mid = 0.5 * (t0 + t_end)
        self._interval_constant = set()
        for slot, fn in self._timed():
            if getattr(fn, "piecewise_constant", False):
                value = fn(mid)
                if value != self.sig[slot]:
                    self._memo = None
                self.sig[slot] = value
                self._interval_constant.add(slot)
        self._stage_cache = None

    def _end_interval(self) -> None:
        self._t_left = np.inf
        self._interval_constant = set()
        self._stage_cache = None

    def _set_states(self, t: float, x: np.ndarray) -> None:
        self._memo = None
        np.copyto(self.xbuf, x)
        for f, a, n in self.layout:
            f.check(f._setTime(f.c, t), "fmi3SetTime", t)
            if n:
                f.check(f._setX(f.c, _ptr(self.xbuf, a), n), "fmi3SetContinuousStates", t)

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

    def _signals(self, t: float, x: np.ndarray, extra: bool = False) -> None:
        if self._native is not None:
            self._native_eval(t, x, extra)
            return
        self._set_states(t, x)
        te = min(t, self._t_left)  # left limit at the end of an integration interval
        for slot, fn in self._timed():
            self.sig[slot] = fn(te)
        self._run_ops(self.rhs_ops, t)
        if extra and self.extra_ops:
            self._run_ops(self.extra_ops, t)

    def rhs(self, t: float, x: np.ndarray) -> np.ndarray:
        self.n_rhs += 1
        if self._native is not None:
            self._native_eval(t, x, False)
            return self.dx.copy()
        self._signals(t, x)
        for f, a, n in self.layout:
            if n:
                f.check(f._getDx(f.c, _ptr(self.dx, a), n),
                        "fmi3GetContinuousStateDerivatives", t)
        return self.dx.copy()

    # -- Jacobian ----------------------------------------------------------------------------
    def _prepare_jacobian(self) -> None:
        """Index maps for J = A + B (I - L D)^-1 L C (module docstring of cosim)."""
        self.u_list = list(self.drive)                     # driven inputs (inst, var)
        u_index = {u: i for i, u in enumerate(self.u_list)}
        # outputs used as sources of driven inputs
        y_list = []
        for u in self.u_list:
            for _, s in self.drive[u]:
                if s is not None and self._var_of_slot(s) is not None \
                        and self._var_of_slot(s) not in self.drive:
                    v = self._var_of_slot(s)
                    if v not in y_list:
                        y_list.append(v)
        self.y_list = y_list
        y_index = {y: i for i, y in enumerate(y_list)}
        nu, ny = len(self.u_list), len(y_list)
        L = np.zeros((nu, ny))
        Lu = np.zeros((nu, nu))  # inputs copied from other driven inputs (rare)
        for i, u in enumerate(self.u_list):
            for coef, s in self.drive[u]:
                if s is None:
                    continue
                v = self._var_of_slot(s)
                if v is None:
                    continue
                if v in self.drive:
                    Lu[i, u_index[v]] += coef
                else:
                    L[i, y_index[v]] += coef
        self.L, self.Lu = L, Lu
        self.jac_parts = []
        for f, a, n in self.layout:
            us = [u for u in self.u_list if u[0] == f.name]
            ys = [y for y in y_list if y[0] == f.name]
            knowns = [v.valueReference for v in f.states] + \
                     [f.variables[u[1]].valueReference for u in us]
            unknowns = [v.valueReference for v in f.derivatives] + \
                       [f.variables[y[1]].valueReference for y in ys]
            part = dict(fmu=f, a=a, n=n, u_idx=[u_index[u] for u in us],
                        y_idx=[y_index[y] for y in ys], knowns=knowns,
                        unknowns=_vr_array(unknowns), n_unknowns=len(unknowns))
            part.update(self._coloring(f, knowns, ys))
            part["known_array"] = _vr_array(knowns)
            self.jac_parts.append(part)
        # A partial refresh keeps the output rows' state columns, saving one forward call per
        # state of an FMU without adjoints; it converges worse than a full J (stale coupling:
        # measured 47 vs 40 Jacobians, 54 vs 36 rejected steps on components_arm.yaml), so it
        # is used only where that saving is large (a tissue bed, not a 6-state capsule).
        self.partial_jacobian_useful = any(p.get("n_out") and p["fmu"]._adj is None
                                           and p["n"] > 32 for p in self.jac_parts)
        if any(p["fmu"]._dd is None and (p["n"] or p["u_idx"]) for p in self.jac_parts):
            missing = [p["fmu"].name for p in self.jac_parts if p["fmu"]._dd is None]
            raise ParameterError(f"FMU instances {missing} provide no directional derivatives")

    def _colored_part(self, p, t, A_rows, A_cols, A_vals, B, C, D, known, seed,
                      keep_outputs: bool = False) -> None:
        f, a, n = p["fmu"], p["a"], p["n"]
        dd, c = f._dd, f.c
        sens = np.zeros(n)
        sptr = _ptr(sens)
        # the entries of each group straight into coordinate lists (no dense n x n block:
        # scanning it for nonzeros cost more than the FMU calls)
        values = []
        for g in p["groups"]:
            f.check(dd(c, p["deriv_unknowns"], n, g["knowns"], g["nk"], g["seed"], g["nk"],
                       sptr, n), "fmi3GetDirectionalDerivative", t)
            values.append(sens[g["rows"]])
        rows, cols = p["group_rows"], p["group_cols"]
        v = np.concatenate(values) if values else np.zeros(0)
        state = (cols < n) & (v != 0.0)
        A_rows.append(a + rows[state])
        A_cols.append(a + cols[state])
        A_vals.append(v[state])
        if p["u_idx"]:
            inp = cols >= n
            B[a + rows[inp], np.asarray(p["u_idx"])[cols[inp] - n]] = v[inp]
        ny = p["n_out"]
        if ny and f._adj is not None:
            # the output rows (dense in the states) with one adjoint call each
            nk = len(p["knowns"])
            rows_out = np.zeros((ny, nk))
            base = rows_out.ctypes.data
            for r in range(ny):
                known[0] = p["out_unknowns"][r]
                status = f._adj(c, known, 1, p["known_array"], nk, seed, 1,
                                ctypes.cast(base + 8 * r * nk, _DBL), nk)
                if status > 1:
                    f.check(status, "fmi3GetAdjointDerivative", t)
            out = rows_out.T
        elif ny:
            # the output rows (dense in the states: one call per known) are the costly part;
            # a partial refresh (keep_outputs) recomputes only their input columns (D)
            cached = p.get("out_cache") if keep_outputs else None
            out = np.zeros((len(p["knowns"]), ny)) if cached is None else cached.copy()
            base = out.ctypes.data
            for j, vr in enumerate(p["knowns"]):
                if cached is not None and j < n:
                    continue
                known[0] = vr
                status = dd(c, p["out_unknowns"], ny, known, 1, seed, 1,
                            ctypes.cast(base + 8 * j * ny, _DBL), ny)
                if status > 1:
                    f.check(status, "fmi3GetDirectionalDerivative", t)
            p["out_cache"] = out
        if ny:
            n_y, dense = p["n_y"], p["dense_rows"]
            if n_y:
                C[np.ix_(p["y_idx"], np.arange(a, a + n))] = out[:n, :n_y].T
                if p["u_idx"]:
                    D[np.ix_(p["y_idx"], p["u_idx"])] = out[n:, :n_y].T
            if dense.size:   # the dense derivative rows: their A entries and B columns
                Ad = out[:n, n_y:].T                       # dense rows x states
                r, cc = np.nonzero(Ad)
                A_rows.append(a + dense[r])
                A_cols.append(a + cc)
                A_vals.append(Ad[r, cc])
                if p["u_idx"]:
                    B[np.ix_(a + dense, p["u_idx"])] = out[n:, n_y:].T

    @staticmethod
    def _coloring(f: FmuInstance, knowns: list[int], ys) -> dict:
        """Column groups for the derivative rows from the FMU's ModelStructure: columns
        (knowns) that share no derivative row are seeded together (Curtis-Powell-Reid), so
        d xdot / d known takes one directional derivative per group; the output rows (dense
        in the states, e.g. the normal force sums every cell) take one call per known with
        only the outputs as unknowns. Empty when the structure is not declared."""
        n, nk = f.nx, len(knowns)
        if not n or any(f.derivative_deps.get(d.name) is None for d in f.derivatives):
            return {}
        col_of = {vr: j for j, vr in enumerate(knowns)}
        deps_of_row = [[col_of[dep.valueReference] for dep in f.derivative_deps[d.name]
                        if dep.valueReference in col_of] for d in f.derivatives]
        # Derivative rows dense in the knowns (the composed Plant's capsule: its forces sum
        # every cell) would put every column in its own group; they are taken like the
        # output rows instead (one call per known, only these rows as unknowns), the rest
        # of the rows are grouped.
        dense_rows = [i for i, cols in enumerate(deps_of_row) if len(cols) > max(16, nk // 8)]
        dense_set = set(dense_rows)
        rows_of = [[] for _ in range(nk)]
        for i, cols in enumerate(deps_of_row):
            if i not in dense_set:
                for j in cols:
                    rows_of[j].append(i)
        occupied, colors = [], []
        for j in range(nk):
            rows = np.array(rows_of[j], dtype=int)
            for c, occ in enumerate(occupied):
                if not occ[rows].any():
                    occ[rows] = True
                    colors[c].append(j)
                    break
            else:
                occ = np.zeros(n, dtype=bool)
                occ[rows] = True
                occupied.append(occ)
                colors.append([j])
        if len(colors) >= 0.5 * nk:  # no gain
            return {}
        groups = []
        for cols in colors:
            r = np.concatenate([np.array(rows_of[j], dtype=int) for j in cols]) \
                if cols else np.zeros(0, int)
            c = np.concatenate([np.full(len(rows_of[j]), j, dtype=int) for j in cols])
            groups.append(dict(knowns=_vr_array([knowns[j] for j in cols]), nk=len(cols),
                               seed=(c_double * len(cols))(*([1.0] * len(cols))),
                               rows=r, cols=c))
        yvrs = [f.variables[y[1]].valueReference for y in ys]
        dvrs = [f.derivatives[i].valueReference for i in dense_rows]
        return dict(groups=groups,
                    group_rows=np.concatenate([g["rows"] for g in groups]),
                    group_cols=np.concatenate([g["cols"] for g in groups]),
                    deriv_unknowns=_vr_array([v.valueReference for v in f.derivatives]),
                    out_unknowns=_vr_array(yvrs + dvrs), n_out=len(yvrs) + len(dvrs),
                    n_y=len(yvrs), dense_rows=np.array(dense_rows, dtype=int))

    def jacobian_partial(self, t: float, x: np.ndarray) -> sp.csr_matrix:
        """J with fresh state blocks A and input columns (B, D) but the output rows' state
        columns C of the last full J, for FMUs whose derivative rows are seeded in groups
        (the tissue bed: 23 calls instead of 1000); a modified-Newton refresh."""
        return self.jacobian(t, x, keep_outputs=True)

    def jacobian(self, t: float, x: np.ndarray, keep_outputs: bool = False) -> sp.csr_matrix:
        self.n_jac += 1
        started = _time.perf_counter()
        self.rhs(t, x)  # sets states and inputs at (t, x)
        N, nu, ny = self.nx, len(self.u_list), len(self.y_list)
        A_rows, A_cols, A_vals = [], [], []
        B = np.zeros((N, nu))
        C = np.zeros((ny, N))
        D = np.zeros((ny, nu))
        seed = (c_double * 1)(1.0)
        known = (c_uint32 * 1)()
        for p in self.jac_parts:
            f, a, n, nun = p["fmu"], p["a"], p["n"], p["n_unknowns"]
            nk = len(p["knowns"])
            if not nk or not nun:
                continue
            if "groups" in p:
                self._colored_part(p, t, A_rows, A_cols, A_vals, B, C, D, known, seed,
                                   keep_outputs)
                continue
            # one directional derivative per known (state or connected input): a column of
            # [d xdot / d known; d y / d known]
            sens = np.zeros((nk, nun))
            base = sens.ctypes.data
            dd, c, unknowns = f._dd, f.c, p["unknowns"]
            for j, vr in enumerate(p["knowns"]):
                known[0] = vr
                status = dd(c, unknowns, nun, known, 1, seed, 1,
                            ctypes.cast(base + 8 * j * nun, _DBL), nun)
                if status > 1:
                    f.check(status, "fmi3GetDirectionalDerivative", t)
            cols = sens.T                                  # (n + ny_k) x (n + nu_k)
            Ak = cols[:n, :n]
            r, cc = np.nonzero(Ak)
            A_rows.append(a + r)
            A_cols.append(a + cc)
            A_vals.append(Ak[r, cc])
            if p["y_idx"]:
                C[np.ix_(p["y_idx"], np.arange(a, a + n))] = cols[n:, :n]
            if p["u_idx"]:
                B[np.ix_(np.arange(a, a + n), p["u_idx"])] = cols[:n, n:]
                if p["y_idx"]:
                    D[np.ix_(p["y_idx"], p["u_idx"])] = cols[n:, n:]
        if nu:
            M = np.eye(nu) - self.Lu - self.L @ D
            G = np.linalg.solve(M, self.L @ C)            # du/dx, nu x N
            # B G as a sum of outer products over the inputs, on their nonzeros only: an
            # input of the tissue acts on every cell but depends on the capsule's few states,
            # the capsule's inputs on every cell; the dense N x N product is mostly zeros
            # Per FMU (its inputs act on its own state rows only): the block of B G on the
            # nonzero rows and columns, dense, so that the blocks of different FMUs do not
            # overlap and the conversion has few duplicates to sum
            # (the round-off of the solve for G, ~1e-20, is dropped here with the threshold
            # applied to J below, not carried as ~1e5 entries into the sparse conversion)
            big = max((np.max(np.abs(v)) for v in A_vals if v.size), default=0.0)
            blocks = []
            for p in self.jac_parts:
                if not p["u_idx"] or not p["n"]:
                    continue
                a, n, K = p["a"], p["n"], p["u_idx"]
                Bk = B[a:a + n, K]
                rk = np.flatnonzero(np.any(Bk != 0.0, axis=1))
                if rk.size:
                    Bk = Bk[rk]
                    Gk = G[K]
                    # columns where B G can exceed the drop threshold at all (bound
                    # sum_k |B_rk| |G_kj|): the tissue's inputs act on 384 rows but depend
                    # on 6 capsule states, the rest of their G rows is round-off
                    bound = np.max(np.abs(Bk), axis=0) @ np.abs(Gk)
                    blocks.append((a + rk, Bk, Gk, bound))
            # big: the largest entry of A, at most that of J, so that nothing the drop below
            # would keep is left out here
            for rows, Bk, Gk, bound in blocks:
                ck = np.flatnonzero(bound > 1e-12 * big)
                if not ck.size:
                    continue
                block = Bk @ Gk[:, ck]
                r, c = np.nonzero(np.abs(block) > 1e-12 * big)
                A_rows.append(rows[r])
                A_cols.append(ck[c])
                A_vals.append(block[r, c])
        J = _csr_summed(A_rows, A_cols, A_vals, N)
        self.t_jac += _time.perf_counter() - started
        return J

    # -- the run loop ------------------------------------------------------------------------
    def simulate(self, stop: float, dt_out: float, record, progress: bool) -> CosimResult:
        system = self.system
        self.n_rhs = self.n_jac = self.n_steps = self.n_restarts = self.n_lu = 0
        self.trajectories = {}     # block output slot -> function of time until its next step
        self._orderings = {}       # band orderings of this run's Jacobians (BorderedBanded)
        self.t_jac = 0.0
        started = _time.perf_counter()
        # initialization
        per_fmu: dict[str, dict] = {i: {} for i in self.fmus}
        for name, value in system.start_values.items():
            var = self._fmu_variable(name)
            if var is None:
                raise ParameterError("start value: " + _unknown("FMU variable", name,
                                                                self._known_names()))
            per_fmu[var[0]][var[1]] = value
        x0, self.layout, a = [], [], 0
        nominals = []
        for inst, f in self.fmus.items():
            x0.append(f.initialize(per_fmu[inst], 0.0, self.rtol))
            self.layout.append((f, a, f.nx))
            nominals.append(f.nominals())
            a += f.nx
        self.nx = a
        x = np.concatenate(x0) if x0 else np.zeros(0)
        self.xbuf, self.dx = np.zeros(self.nx), np.zeros(self.nx)
        atol = self.rtol * (np.concatenate(nominals) if nominals else np.zeros(0))
        # recorded signals
        if record is None:
            record = self._default_record()
        rec_slots = [self._slot(name) for name in record]
        block_in_slots = {b.name: [self._slot(n) for n in b.inputs] for b in self.blocks}
        self._plan()
        self._require(rec_slots + [s for v in block_in_slots.values() for s in v])
        self.sig = np.zeros(self.n_slots)
        self._setup_native()
        block_out_slots = {b.name: [self.slot_of[o] for o in b.outputs] for b in self.blocks}
        self._prepare_jacobian()
        self.J, self.J_time = None, -math.inf
        self._solver = self._radau = None
        self._t_left, self._tiny = np.inf, 0
        self._interval_constant, self._stage_cache = set(), None
        units = {name: self._unit(name) for name in record}

        n_out = int(math.floor(stop / dt_out + 1e-9)) + 1
        t_out = np.arange(n_out) * dt_out
        if t_out[-1] < stop - 1e-12 * max(stop, 1.0):
            t_out = np.append(t_out, stop)
        data = np.full((len(t_out), len(rec_slots)), np.nan)
        k_out = 0
        counters = {b.name: 0 for b in self.blocks}
        for b in self.blocks:
            b.reset()

        breakpoints = sorted({float(tb) for _, fn in self.external
                              for tb in getattr(fn, "breakpoints_s", ()) if 0 < tb < stop})

        def next_instant():
            tb = next((b for b in breakpoints if b > t + 1e-12 * max(1.0, t)), math.inf)
            return min(min((counters[b.name] * b.sample_time_s for b in self.blocks),
                           default=math.inf), tb)

        def do_events(t, x):
            self._signals(t, x, extra=True)
            due = [b for b in self.blocks
                   if abs(counters[b.name] * b.sample_time_s - t) <= 1e-9 * max(1.0, t)]
            for b in due:
                values = {n: float(self.sig[s]) for n, s in zip(b.inputs, block_in_slots[b.name])}
                out = b.step(t, values)
                if not isinstance(out, dict) or set(out) != set(b.outputs):
                    got = sorted(out) if isinstance(out, dict) else type(out).__name__
                    raise CosimError(f"block {b.name!r} step at t = {t:g} s returned {got}, "
                                     f"expected the outputs {list(b.outputs)}")
                for name, s in zip(b.outputs, block_out_slots[b.name]):
                    value = out[name]
                    if callable(value):    # a trajectory until the block's next step
                        self.trajectories[s] = value
                        value = value(t)
                    else:
                        self.trajectories.pop(s, None)
                    self._stage_cache = None
                    value = float(value)
                    if not math.isfinite(value):
                        raise CosimError(f"block {b.name!r} output {name!r} = {value} at "
                                         f"t = {t:g} s")
                    self.sig[s] = value
                self._memo = None
                counters[b.name] += 1
                self._signals(t, x, extra=True)

        def record_at(k, t, x):
            self._signals(t, x, extra=True)
            data[k] = self.sig[rec_slots]

        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=stop, unit="s_sim", desc="cosim", leave=False,
                       bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}<{remaining}]")
        t, h_last = 0.0, None
        try:
            while True:
                if self.blocks and next_instant() <= t + 1e-12 * max(1.0, t):
                    do_events(t, x)
                while k_out < len(t_out) and t_out[k_out] <= t + 1e-12 * max(1.0, t):
                    record_at(k_out, t, x)
                    k_out += 1
                if t >= stop * (1 - 1e-14):
                    break
                t_end = min(next_instant(), stop)
                if not self.nx:
                    t = t_end
                    continue
                if self.method == "radau":
                    x, t = self._integrate_radau(t, x, t_end, atol, t_out, k_out, data,
                                                 rec_slots)
                else:
                    x, t, h_last = self._integrate(t, x, t_end, atol, h_last, t_out, k_out,
                                                   data, rec_slots)
                k_out = int(np.searchsorted(t_out, t - 1e-12 * max(1.0, t), side="left"))
                # t_out[< k_out] recorded; points equal to t recorded at the top of the loop
                self.n_restarts += 1
                if bar is not None:
                    bar.update(t - bar.n)
        finally:
            if bar is not None:
                bar.close()
        wall = _time.perf_counter() - started
        if self._radau is not None:
            r = self._radau
            self.n_steps, self.n_lu = r.n_steps, r.n_lu
            self.n_rejected = r.n_rejected + r.n_newton_failures
            self.n_trial_failures = r.n_trial_failures
            self.jac_reasons = dict(r.jac_reasons)
        signals = {name: data[:, i].copy() for i, name in enumerate(record)}
        stats = {"wall_time_s": wall, "rhs_calls": self.n_rhs, "jacobians": self.n_jac,
                 "jacobian_time_s": self.t_jac, "steps": self.n_steps,
                 "restarts": self.n_restarts, "lu_factorizations": self.n_lu,
                 "rejected_steps": getattr(self, "n_rejected", 0),
                 "refused_trial_states": getattr(self, "n_trial_failures", 0),
                 "jacobian_reasons": getattr(self, "jac_reasons", {}),
                 "states": self.nx, "rtol": self.rtol, "method": self.method}
        return CosimResult(time_s=t_out, signals=signals, units=units, stats=stats)

    def _integrate(self, t0, x0, t_end, atol, h_last, t_out, k_out, data, rec_slots):
        """BDF from t0 to t_end (no input discontinuity inside); records output points."""
        self._fresh = 0  # a fresh solver (restart) at every sample instant: the inputs jump
        self._begin_interval(t0, t_end)

        def jac(t, x):
            # A solver restart gets the last Jacobian; a repeated request (Newton
            # convergence trouble) a fresh one unless the last is from this interval;
            # the third request always a fresh one. (Measured: keeping a Jacobian for
            # 20 ms or longer costs 3-30x more steps; J changes with the contact set.)
            self._fresh += 1
            if self.J is None or (self._fresh > 1 and self.J_time < t0) \
                    or self._fresh > 2:
                self.J = self.jacobian(t, x)
                self.J_time = t
            return self.J

        # scipy's own first step (measured: starting each interval with the last step size
        # instead costs twice the Jacobians, the first order-1 step after an input jump fails)
        solver = BDF(self.rhs, t0, x0, t_end, rtol=self.rtol, atol=atol, jac=jac)
        solver.lu = self._banded_lu
        self._solver = solver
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
            for f, a, n in self.layout:
                if f.needs_completed_step:
                    self._set_states(solver.t, solver.y)
                    enter, terminate = c_bool(), c_bool()
                    f.check(f._completed(f.c, c_bool(True), byref(enter), byref(terminate)),
                            "fmi3CompletedIntegratorStep", solver.t)
                    if enter.value or terminate.value:
                        raise CosimError(f"FMU {f.name!r} requested an event or termination "
                                         f"at t = {solver.t:g} s (not supported)")
            if k_out < len(t_out) and t_out[k_out] < solver.t - 1e-12 * max(1.0, solver.t):
                dense = solver.dense_output()
                while k_out < len(t_out) and t_out[k_out] < solver.t - 1e-12 * max(1.0, solver.t):
                    tk = t_out[k_out]
                    if tk > t_prev - 1e-15:
                        self._signals(tk, dense(tk), extra=True)
                        data[k_out] = self.sig[rec_slots]
                    k_out += 1
        self._end_interval()
        h = solver.step_size if solver.step_size else h_last
        return solver.y.copy(), t_end, h

    def _integrate_radau(self, t0, x0, t_end, atol, t_out, k_out, data, rec_slots):
        """Radau IIA from t0 to t_end (no input discontinuity inside); records output points.
        One solver for the whole run: step size, Jacobian and LUs carry over the instants."""
        from lapcam.pipeline.cosim_linalg import BorderedBanded
        from lapcam.pipeline.cosim_solver import Radau5
        self._begin_interval(t0, t_end)
        if self._radau is None:
            # Radau's error estimate is filtered through (I - h gamma J)^-1: it discounts
            # errors in the stiff modes, and the contact penalty layer turns those into force
            # errors 1000x larger (F_n = k_pen x gap). The step is therefore controlled to
            # RADAU_TOLERANCE_FACTOR x rtol (measured on test_interaction's rig run, rtol 1e-6:
            # tissue.F_n within 7e-6 relative of native CVODES at rtol 1e-8 after the speed
            # step with the factor 0.3, 4e-6 with 0.1, 8e-4 with 1).
            f = RADAU_TOLERANCE_FACTOR
            orderings = self._orderings

            def linear(J):
                return BorderedBanded(J, orderings=orderings)
            self._radau = Radau5(self.rhs, self.jacobian, linear, f * self.rtol,
                                 f * atol, lu_reuse=LU_REUSE, jac_partial=(self.jacobian_partial
                                                        if self.partial_jacobian_useful
                                                        else None),
                                 attempt=self.attempt if self._native is not None else None)
        solver = self._radau
        solver.restart(t0, x0)
        completing = [(f, a, n) for f, a, n in self.layout if f.needs_completed_step]

        def on_step(dense):
            t_new = solver.t
            for f, a, n in completing:
                self._set_states(t_new, solver.y)
                enter, terminate = c_bool(), c_bool()
                f.check(f._completed(f.c, c_bool(True), byref(enter), byref(terminate)),
                        "fmi3CompletedIntegratorStep", t_new)
                if enter.value or terminate.value:
                    raise CosimError(f"FMU {f.name!r} requested an event or termination "
                                     f"at t = {t_new:g} s (not supported)")

        # Output points inside the interval are step ends (no restart there: the inputs are
        # continuous), not interpolated: Radau's collocation polynomial is only third-order
        # accurate between the step ends, the step ends fifth-order.
        k = k_out
        while k < len(t_out) and t_out[k] < t_end - 1e-12 * max(1.0, t_end):
            tk = t_out[k]
            if tk > t0 + 1e-12 * max(1.0, t0):
                solver.advance(tk, on_step)
                self._signals(tk, solver.y, extra=True)
                data[k] = self.sig[rec_slots]
            k += 1
        solver.advance(t_end, on_step)
        self._end_interval()
        return solver.y.copy(), t_end

    def _banded_lu(self, A):
        """Factorize scipy's BDF Newton matrix ``A = I - c J`` with the bordered-banded LU
        (:mod:`lapcam.pipeline.cosim_linalg`); the structure analysis is redone per Jacobian."""
        from lapcam.pipeline.cosim_linalg import BorderedBanded
        if getattr(self, "_struct_J", None) is not self.J:
            self._struct, self._struct_J = BorderedBanded(self.J, orderings=self._orderings), \
                self.J
        self.n_lu += 1
        return self._struct.factor(A)

    # -- record defaults and units -------------------------------------------------------------
    def _default_record(self) -> list[str]:
        names = []

        def add(n):
            if n not in names and not n.startswith("__external__:"):
                names.append(n)
        for name in self.system.inputs:
            add(name)
        for source, target in self.system.connections:
            for _, n in parse_linear(source):
                if n is not None:
                    add(n)
            add(target)
        for b in self.blocks:
            for n in b.inputs:
                add(n)
            for n in b.outputs:
                add(n)
        return names

    def _unit(self, name: str) -> str:
        var = self._fmu_variable(name)
        if var is not None:
            return self.fmus[var[0]].unit(var[1])
        for b in self.system.blocks:
            if name in b.outputs:
                return dict(getattr(b, "units", {}) or {}).get(name, "")
        # an external signal: the unit of an FMU input it feeds directly
        for source, target in self.system.connections:
            terms = parse_linear(source)
            if len(terms) == 1 and terms[0][1] == name:
                tv = self._fmu_variable(target)
                if tv is not None:
                    return self.fmus[tv[0]].unit(tv[1])
        return ""


