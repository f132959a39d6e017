"""The one interface every model builder returns, shared by native integration and FMU export.

A :class:`ComponentModel` is an explicit ODE ``dx/dt = f(x, u, p)`` with outputs
``y = g(x, u, p)``, written in CasADi SX, plus FMI metadata for every scalar: a structured name
(``tissue.F_n``), an SI unit, a description, min and max, and a start value for states and
parameters. The FMU exporter (``lapcam.fmus.export``) and the CasADi-native simulator
(:func:`simulate`) both consume exactly this object.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from lapcam.models.errors import ParameterError

# FMI 3.0 structured naming: dot-separated identifiers, optional [i] / [i,j] subscripts.
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\[[0-9]+(,[0-9]+)*\])?"
                   r"(\.[A-Za-z_][A-Za-z0-9_]*(\[[0-9]+(,[0-9]+)*\])?)*$")


@dataclass(frozen=True)
class Variable:
    """FMI metadata of one scalar. ``unit`` is an SI unit string such as "N", "m", "N.s/m"."""

    name: str
    unit: str
    description: str
    min: float = -math.inf
    max: float = math.inf
    start: float | None = None
    nominal: float | None = None

    def __post_init__(self):
        if not _NAME.match(self.name):
            raise ParameterError(f"variable name {self.name!r} is not an FMI structured name")
        if not self.description:
            raise ParameterError(f"variable {self.name!r} needs a description")
        if not self.min <= self.max:
            raise ParameterError(f"variable {self.name!r}: min {self.min} > max {self.max}")
        if self.start is not None and not self.min <= self.start <= self.max:
            raise ParameterError(f"variable {self.name!r}: start {self.start} outside "
                                 f"[{self.min}, {self.max}]")


def default_experiment(stop_time_s: float, step_size_s: float,
                       tolerance: float = 1e-6) -> dict:
    """``metadata["default_experiment"]`` of a model: what its FMU's ``<DefaultExperiment>``
    declares, so that ``fmpy simulate X.fmu`` without options runs from t = 0 to
    ``stop_time_s`` [s] at the start values, output every ``step_size_s`` [s], at relative
    tolerance ``tolerance`` (fmpy's own default, 1e-5, is looser)."""
    return {"startTime": 0.0, "stopTime": float(stop_time_s), "tolerance": float(tolerance),
            "stepSize": float(step_size_s)}


@dataclass(frozen=True)
class ComponentModel:
    """``dx/dt = ode(x, u, p)``, ``y = outputs(x, u, p)``; every SX is a dense column.

    ``metadata["bottleneck"]`` (optional): the equations written with intermediate symbols
    ``w`` that carry a dense coupling (``ode``, ``y`` in x, u, p and w), ``w = dw_de e`` with
    ``e`` = ``e_of`` (x, u, p) and ``w_of_e`` the same in e; ``ode``/``y`` above are these with w
    put in. Used for the Jacobian's factored form (:mod:`lapcam.fmus.dense_jacobian`)."""

    name: str
    x: ca.SX
    u: ca.SX
    p: ca.SX
    ode: ca.SX
    y: ca.SX
    states: tuple[Variable, ...]
    inputs: tuple[Variable, ...]
    parameters: tuple[Variable, ...]
    outputs: tuple[Variable, ...]
    description: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        for sym, meta, what in ((self.x, self.states, "states"), (self.u, self.inputs, "inputs"),
                                (self.p, self.parameters, "parameters"),
                                (self.y, self.outputs, "outputs")):
            if sym.numel() != len(meta):
                raise ParameterError(f"{self.name}: {sym.numel()} {what} but {len(meta)} Variable "
                                     f"descriptions")
        if self.ode.numel() != self.x.numel():
            raise ParameterError(f"{self.name}: ode has {self.ode.numel()} entries for "
                                 f"{self.x.numel()} states")
        names = [v.name for v in self.variables]
        duplicated = {n for n in names if names.count(n) > 1}
        if duplicated:
            raise ParameterError(f"{self.name}: duplicated variable names {sorted(duplicated)}")
        for v in self.states + self.parameters:
            if v.start is None:
                raise ParameterError(f"{self.name}: {v.name} needs a start value")

    @property
    def variables(self) -> tuple[Variable, ...]:
        return self.states + self.inputs + self.parameters + self.outputs

    def function(self) -> ca.Function:
        """``f(x, u, p) -> (xdot, y)`` as one CasADi function."""
        return ca.Function(self.name, [self.x, self.u, self.p], [self.ode, self.y],
                           ["x", "u", "p"], ["xdot", "y"])

    def x0(self) -> np.ndarray:
        return np.array([v.start for v in self.states], dtype=float)

    def p0(self) -> np.ndarray:
        return np.array([v.start for v in self.parameters], dtype=float)

    def index(self, group: str, name: str) -> int:
        """Position of variable ``name`` in ``states``/``inputs``/``parameters``/``outputs``."""
        for i, v in enumerate(getattr(self, group)):
            if v.name == name:
                return i
        raise KeyError(f"{self.name}: no {group[:-1]} named {name!r}")


class SymbolicCache:
    """CasADi functions built from models' symbolic expressions, kept for reuse.

    Building a rootfinder, integrator or Jacobian of a 400-state model costs 0.1-0.6 s, more
    than using it; a sweep or a design asks for the same ones on many copies of one model that
    differ only in start values (``dataclasses.replace`` shares the expressions). Entries are
    keyed by the identity of the expressions (x, u, p, ode, y of each model) plus ``extra``,
    and hold references to them, so an id is never reused while its entry lives; the oldest
    entry goes beyond ``size``. Parameter values must be arguments of what is built."""

    def __init__(self, size: int = 16):
        self.size, self._entries = size, {}

    def get(self, models, extra, build):
        refs = tuple(e for m in models for e in (m.x, m.u, m.p, m.ode, m.y))
        key = tuple(map(id, refs)) + (extra,)
        hit = self._entries.get(key)
        if hit is None or any(a is not b for a, b in zip(hit[0], refs)):
            if len(self._entries) >= self.size:
                self._entries.pop(next(iter(self._entries)))
            hit = self._entries[key] = (refs, build())
        return hit[1]


_INTEGRATORS = SymbolicCache()


def simulate(model: ComponentModel, t_s, u_of_t=None, p=None, x0=None,
             rtol: float = 1e-10, atol: float = 1e-12,
             integrator_options: dict | None = None) -> dict[str, np.ndarray]:
    """CasADi-native integration (CVODES) on the grid ``t_s``; returns {variable name: samples}.

    ``u_of_t(t) -> array`` gives the inputs, held constant from each grid point to the next
    (zero-order hold, what an FMU importer does with sampled inputs). This is the reference the
    FMUs are compared against. ``integrator_options`` are passed on to CasADi's CVODES
    (e.g. ``{"linear_solver": "csparse"}``). A model with no states is evaluated directly.
    """
    t_s = np.asarray(t_s, dtype=float)
    p = model.p0() if p is None else np.asarray(p, dtype=float)
    x0 = model.x0() if x0 is None else np.asarray(x0, dtype=float)
    nu = model.u.numel()
    U = np.zeros((nu, len(t_s)))
    if u_of_t is not None:
        U = np.column_stack([np.asarray(u_of_t(t), dtype=float).reshape(nu) for t in t_s])
    if model.x.numel() == 0:
        X = np.zeros((0, len(t_s)))
    else:
        dae = {"x": model.x, "u": model.u, "p": model.p, "ode": model.ode}
        options = {"abstol": atol, "reltol": rtol, **(integrator_options or {})}
        integrator = _INTEGRATORS.get(
            (model,), (t_s.tobytes(), repr(sorted(options.items()))),
            lambda: ca.integrator("simulate_" + model.name, "cvodes", dae, t_s[0], t_s[1:],
                                  options))
        X = np.column_stack([x0, np.array(integrator(x0=x0, p=p, u=U[:, :-1])["xf"])])
    Y = np.array(model.function().map(len(t_s))(X, U, np.tile(p[:, None], len(t_s)))[1])
    out = {"time": t_s}
    for rows, metas in ((X, model.states), (U, model.inputs), (Y, model.outputs)):
        for i, v in enumerate(metas):
            out[v.name] = np.asarray(rows[i]).ravel()
    return out
