"""FMU access for the co-simulation master: one instantiated FMI 3.0 model-exchange FMU
(:class:`FmuInstance`) with its FMI C functions at hand.

fmpy's FMU3Model loads and instantiates the FMU and does the initialization; in the master's
loops its per-call Python wrappers are bypassed: the FMI functions are called directly (or
from the compiled kernel, :mod:`lapcam.pipeline.cosim.native`) with preallocated buffers.
"""

from __future__ import annotations

import ctypes
from ctypes import POINTER, byref, c_double, c_size_t, c_uint32
from pathlib import Path

import numpy as np
from lapcam.models.errors import ParameterError, unknown_name
from lapcam.pipeline.cosim.errors import CosimError

DBL = POINTER(c_double)
STATUS = ("OK", "Warning", "Discard", "Error", "Fatal")


def ptr(array: np.ndarray, offset: int = 0):
    """A ``double*`` to ``array[offset]`` (a contiguous float64 array)."""
    return ctypes.cast(array.ctypes.data + 8 * offset, DBL)


def vr_array(vrs) -> ctypes.Array:
    """The value references ``vrs`` as a C ``uint32`` array (at least one element)."""
    return (c_uint32 * max(len(vrs), 1))(*vrs)


def fmi_version(path: Path) -> str | None:
    """The ``fmiVersion`` attribute of an FMU's modelDescription.xml, read before the file is
    validated (a schema of another FMI version would report every element); None when the
    archive or the attribute cannot be read (the validation then says why)."""
    import re
    import zipfile
    try:
        with zipfile.ZipFile(path) as archive:
            head = archive.open("modelDescription.xml").read(4096).decode("utf-8", "replace")
    except (OSError, KeyError, zipfile.BadZipFile):
        return None
    match = re.search(r"""fmiVersion\s*=\s*["']([^"']*)["']""", head)
    return match.group(1) if match else None


def first_lines(exc: Exception, n: int = 2) -> str:
    """An exception's message on one line: its first ``n`` lines and how many more there are
    (a schema validation lists every element it rejects)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    more = f"; and {len(lines) - n} more" if len(lines) > n else ""
    return " ".join(lines[:n]) + more


class FmuInstance:
    """One instantiated model-exchange FMU with fast access to its Float64 variables."""

    def __init__(self, name: str, path: Path, workdir: Path):
        from fmpy import extract, read_model_description
        from fmpy.fmi3 import FMU3Model
        path = Path(path)
        if not path.is_file():
            raise ParameterError(f"FMU of instance {name!r} not found: {path}")
        self.name, self.path = name, path
        version = fmi_version(path)
        if version is not None and not version.startswith("3."):
            raise ParameterError(f"{path}: instance {name!r} is an FMI {version} FMU; lapcam "
                                 f"co-simulates FMI 3.0 model-exchange FMUs (export the model "
                                 f"as FMI 3.0)")
        try:
            md = read_model_description(str(path))
        except Exception as exc:
            raise ParameterError(f"{path}: not a readable FMU ({first_lines(exc)})") from exc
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
            self.messages.append(f"[{STATUS[status] if 0 <= status < 5 else status}] {text}")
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
                             f"{STATUS[status] if status < 5 else status}{at}"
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

    def _bound(self, name: str, which: str) -> float | None:
        v = self.variables[name]
        bound = getattr(v, which, None)
        if bound is None and v.declaredType is not None:
            bound = getattr(v.declaredType, which, None)
        return None if bound in (None, "") else float(bound)

    def check_start_value(self, name: str, value) -> None:
        """A start value the FMU can take: a known, settable Float64 variable (a parameter,
        an input, a state or one with initial exact/approx), a finite number inside its
        declared [min, max]."""
        if name not in self.variables:
            raise ParameterError(f"start value of FMU instance {self.name!r}: " + unknown_name(
                "variable", name, [n for n in self.variables if n != "time"]))
        v = self.variables[name]
        if v.type != "Float64":
            raise ParameterError(f"start value for {self.name}:{name}: only Float64 "
                                 f"variables are supported, it is {v.type}")
        if name not in self.state_index and v.causality not in ("parameter", "input") \
                and v.initial not in ("exact", "approx"):
            raise ParameterError(f"start value for {name!r}: a {v.causality} variable "
                                 f"(initial={v.initial}) cannot be set")
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) \
                or not np.isfinite(value):
            raise ParameterError(f"start value for {name!r}: expected a finite number, got "
                                 f"{value!r}")
        low, high = self._bound(name, "min"), self._bound(name, "max")
        if (low is not None and value < low) or (high is not None and value > high):
            unit = f" {self.unit(name)}" if self.unit(name) else ""
            span = f"[{'-inf' if low is None else f'{low:g}'}, " \
                   f"{'inf' if high is None else f'{high:g}'}]"
            raise ParameterError(f"start value {name} = {value:g}{unit} is outside its "
                                 f"declared range {span}{unit}")

    def initialize(self, start_values: dict[str, float], t0: float, tol: float) -> np.ndarray:
        """Instantiate -> initialization mode (start values) -> continuous-time mode; x0."""
        m = self.model
        x_overrides = {}
        for name, value in start_values.items():
            self.check_start_value(name, value)
        m.enterInitializationMode(tolerance=tol, startTime=t0)
        for name, value in start_values.items():
            v = self.variables[name]
            if name in self.state_index:
                x_overrides[self.state_index[name]] = float(value)
                continue
            vr = vr_array([v.valueReference])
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
        self._check_state_count()
        x0 = np.zeros(self.nx)
        if self.nx:
            self.check(self.model._functions["fmi3GetContinuousStates"](
                self.c, ptr(x0), self.nx), "fmi3GetContinuousStates")
        for i, value in x_overrides.items():
            x0[i] = value
        return x0

    def _check_state_count(self) -> None:
        """The binary's number of continuous states is the model description's: every state
        call passes arrays of the description's length, and a binary with more states writes
        past them (a heap corruption that aborts the process, not an error it can report)."""
        size = c_size_t()
        self.check(self.model._functions["fmi3GetNumberOfContinuousStates"](
            self.c, byref(size)), "fmi3GetNumberOfContinuousStates")
        if size.value != self.nx:
            raise CosimError(f"FMU instance {self.name!r} ({self.path}): its binary has "
                             f"{size.value} continuous states, its modelDescription.xml "
                             f"declares {self.nx} (ContinuousStateDerivative elements): the "
                             f"two do not belong together; rebuild or re-export the FMU")

    def free(self) -> None:
        if getattr(self, "instantiated", False):
            try:
                self.model.terminate()
            except Exception:  # an FMU in error state may refuse; free it anyway
                pass
            self.model.freeInstance()
            self.instantiated = False
