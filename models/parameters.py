"""Tissue parameters: the paper's Table I, fitted parameter files, and the chain for a load.

Units (docs/models.md 1): Table I prints E_i in kN/m and eta_i with the unit "(s)"; the
project reads eta_i in kN*s/m, so the retardation time is ``tau_i = eta_i / E_i``. Inside the
project everything is SI: E in N/m, eta in N*s/m, tau in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
from lapcam.models.errors import ROW_NOTE, DataError, ParameterError, csv_line

#: Cross-section of the paper's creep specimens, 20 mm x 20 mm [m^2] (docs/models.md 1).
SPECIMEN_AREA_M2 = 4.0e-4

#: How eta in Table I is read: "kNs_per_m" (the project's reading) or "tau_s" (eta printed in
#: seconds is itself the retardation time; kept only for sensitivity analysis).
ETA_READINGS = ("kNs_per_m", "tau_s")


@dataclass(frozen=True)
class VoigtChain:
    """Kelvin-Voigt elements in series (Fig. 1c); element i has spring E_i and dashpot eta_i.

    Creep under a force step F (Eq. 1, typo corrected):
    ``d(t) = sum_i F / E_i * (1 - exp(-E_i t / eta_i))``.
    """

    stiffness_N_per_m: tuple[float, ...]
    viscosity_Ns_per_m: tuple[float, ...]

    def __post_init__(self):
        E, eta = tuple(map(float, self.stiffness_N_per_m)), tuple(map(float, self.viscosity_Ns_per_m))
        object.__setattr__(self, "stiffness_N_per_m", E)
        object.__setattr__(self, "viscosity_Ns_per_m", eta)
        if len(E) != len(eta) or not E:
            raise ParameterError(f"VoigtChain needs as many stiffnesses as viscosities (>= 1), "
                                 f"got {len(E)} and {len(eta)}")
        for name, values in (("stiffness_N_per_m", E), ("viscosity_Ns_per_m", eta)):
            for i, value in enumerate(values, start=1):
                if not (math.isfinite(value) and value > 0):
                    raise ParameterError(f"VoigtChain.{name}[{i}] must be finite and > 0, got {value}")

    @property
    def n_elements(self) -> int:
        return len(self.stiffness_N_per_m)

    @property
    def retardation_time_s(self) -> tuple[float, ...]:
        return tuple(eta / E for E, eta in zip(self.stiffness_N_per_m, self.viscosity_Ns_per_m))

    @property
    def static_compliance_m_per_N(self) -> float:
        return sum(1.0 / E for E in self.stiffness_N_per_m)

    def creep_m(self, force_N: float, time_s) -> np.ndarray:
        """Closed-form creep displacement [m] under a constant force step at t = 0 (Eq. 1)."""
        t = np.asarray(time_s, dtype=float)
        return sum(force_N / E * (1.0 - np.exp(-t / tau))
                   for E, tau in zip(self.stiffness_N_per_m, self.retardation_time_s))

    def sorted_by_retardation(self) -> "VoigtChain":
        order = np.argsort(self.retardation_time_s, kind="stable")
        return VoigtChain(tuple(self.stiffness_N_per_m[i] for i in order),
                          tuple(self.viscosity_Ns_per_m[i] for i in order))

    @classmethod
    def from_tau(cls, stiffness_N_per_m, retardation_time_s) -> "VoigtChain":
        return cls(tuple(stiffness_N_per_m),
                   tuple(E * tau for E, tau in zip(stiffness_N_per_m, retardation_time_s)))


def table1(eta_reading: str = "kNs_per_m") -> dict[float, VoigtChain]:
    """Table I of the paper as {load_N: VoigtChain} in SI units."""
    if eta_reading not in ETA_READINGS:
        raise ParameterError(f"eta_reading must be one of {ETA_READINGS}, got {eta_reading!r}")
    with resources.files("lapcam.models").joinpath("table1_creep_parameters.csv").open() as fh:
        frame = pd.read_csv(fh, comment="#")
    chains = {}
    for _, row in frame.iterrows():
        E = [row[f"E{i}_kN_per_m"] * 1e3 for i in range(1, 5)]
        if eta_reading == "kNs_per_m":
            eta = [row[f"eta{i}"] * 1e3 for i in range(1, 5)]
        else:  # eta printed in s is the retardation time itself
            eta = [E_i * row[f"eta{i}"] for i, E_i in enumerate(E, start=1)]
        chains[float(row["load_N"])] = VoigtChain(tuple(E), tuple(eta))
    return chains


def _positive_cell(frame: pd.DataFrame, index, column: str, path: Path, expected: str) -> float:
    """The cell as a finite number > 0, else a :class:`DataError` naming file, line, column.
    The number is pandas' own parse of the cell (the values every stage has always used)."""
    value = frame.at[index, column]
    try:
        number = math.nan if isinstance(value, bool) else float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not (math.isfinite(number) and number > 0):
        shown = ("an empty cell (or NaN)" if pd.isna(value) else
                 f"{number:g}" if math.isfinite(number) or isinstance(value, float) else
                 repr(value))
        raise DataError(f"got {shown}; expected {expected} {ROW_NOTE}", file=path,
                        row=csv_line(index), column=column)
    return number


def read_fitted_parameters(path: str | Path, n_elements: int = 4) -> dict[float, VoigtChain]:
    """The ``n_elements`` rows of a fit stage's ``parameters.csv`` as {load_N: VoigtChain}.

    Every cell a chain is built from is checked where it is read (a finite number > 0;
    ``n_elements`` a whole number), and a load with two rows of the same chain length is
    refused: each message names the file, its line and the column."""
    path = Path(path)
    if not path.exists():
        raise DataError("fitted parameter file not found; run `lapcam fit` first", file=path)
    try:
        frame = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise DataError(f"not a readable CSV table ({str(exc).strip()}); expected `lapcam "
                        f"fit`'s parameters.csv", file=path) from None
    stiffness = [f"E{i}_N_per_m" for i in range(1, n_elements + 1)]
    viscosity = [f"eta{i}_Ns_per_m" for i in range(1, n_elements + 1)]
    needed = ["load_N", "n_elements"] + stiffness + viscosity
    missing = [c for c in needed if c not in frame.columns]
    if missing:
        raise DataError(f"missing column(s) {missing}", file=path)
    loads, lengths = {}, {}
    for index in frame.index:
        loads[index] = _positive_cell(frame, index, "load_N", path, "a normal force > 0 in N")
        length = _positive_cell(frame, index, "n_elements", path,
                                "a whole number of chain elements >= 1")
        if not length.is_integer():
            raise DataError(f"got {length:g}; expected a whole number of "
                            f"chain elements >= 1 {ROW_NOTE}", file=path, row=csv_line(index),
                            column="n_elements")
        lengths[index] = int(length)
    rows = [i for i in frame.index if lengths[i] == n_elements]
    if not rows:
        raise DataError(f"no row with n_elements == {n_elements}", file=path)
    # a load with other chains but not this one would be interpolated from its neighbours
    # in silence: its own data would be replaced
    lacking = sorted(set(loads.values()) - {loads[i] for i in rows})
    if lacking:
        load = lacking[0]
        has = sorted(lengths[i] for i in frame.index if loads[i] == load)
        raise DataError(f"load {load:g} N has rows with n_elements {has} but none with "
                        f"{n_elements}; expected the {n_elements}-element chain of every load "
                        f"in the file (fit with fit.max_elements: {n_elements}, or remove the "
                        f"load's rows)", file=path)
    chains, line_of = {}, {}
    for i in rows:
        load = loads[i]
        if load in chains:      # the last would win in silence
            raise DataError(f"load {load:g} N has a second {n_elements}-element row (the first "
                            f"is line {line_of[load]}); expected one row per load and chain "
                            f"length {ROW_NOTE}", file=path, row=csv_line(i), column="load_N")
        E = tuple(_positive_cell(frame, i, c, path, "a stiffness > 0 in N/m") for c in stiffness)
        eta = tuple(_positive_cell(frame, i, c, path, "a damping > 0 in N s/m")
                    for c in viscosity)
        chains[load], line_of[load] = VoigtChain(E, eta), csv_line(i)
    return chains


#: The one rule for a normal force outside the loads of the parameter table (docs/models.md 1,
#: "Loads the data do not cover"): the chain of the nearest tabulated load, held constant.
EXTRAPOLATION_RULE = ("outside the fitted loads the tissue is the chain of the nearest fitted "
                      "load (the load dependence is not extrapolated)")


@dataclass(frozen=True)
class TissueAtLoad:
    """The chain a stage uses at a normal force, and where it comes from.

    ``extrapolated`` is true when ``load_N`` lies outside the table's loads; ``from_load_N`` is
    then the nearest tabulated load whose chain is used, else ``load_N`` itself."""

    load_N: float
    chain: VoigtChain
    extrapolated: bool
    from_load_N: float


def tissue_at_load(load_N: float, chains: dict[float, VoigtChain]) -> TissueAtLoad:
    """The chain for a nominal normal force (docs/models.md 1, quasi-linear viscoelasticity).

    Between tabulated loads, compliance 1/E_i and retardation time tau_i are interpolated
    linearly, element by element (elements sorted by tau first). Outside the table the chain
    of the nearest tabulated load is used (:data:`EXTRAPOLATION_RULE`) and the result says so:
    a linear extrapolation of compliance can turn negative and, on Table I, misses by more
    than holding the edge row does (docs/models.md 1)."""
    try:
        load_N = float(load_N)
    except (TypeError, ValueError):
        raise ParameterError(f"nominal load must be a force in N, got {load_N!r}") from None
    if not (math.isfinite(load_N) and load_N > 0):
        raise ParameterError(f"nominal load must be a finite force > 0 N, got {load_N!r}")
    if not chains:
        raise ParameterError("the parameter table has no load rows")
    loads = sorted(chains)
    sorted_chains = [chains[load].sorted_by_retardation() for load in loads]
    n = {c.n_elements for c in sorted_chains}
    if len(n) != 1:
        raise ParameterError(f"parameter rows have different numbers of elements: {sorted(n)}")
    extrapolated = not loads[0] <= load_N <= loads[-1]
    if extrapolated:
        nearest = loads[0] if load_N < loads[0] else loads[-1]
        return TissueAtLoad(load_N, chains[nearest], True, float(nearest))
    compliance = np.array([[1.0 / E for E in c.stiffness_N_per_m] for c in sorted_chains])
    tau = np.array([c.retardation_time_s for c in sorted_chains])
    c_i = [np.interp(load_N, loads, compliance[:, i]) for i in range(compliance.shape[1])]
    t_i = [np.interp(load_N, loads, tau[:, i]) for i in range(tau.shape[1])]
    return TissueAtLoad(load_N, VoigtChain.from_tau([1.0 / c for c in c_i], t_i), False, load_N)


def chain_for_load(load_N: float, chains: dict[float, VoigtChain]) -> VoigtChain:
    """The chain of :func:`tissue_at_load` (interpolated inside the table, nearest row outside)."""
    return tissue_at_load(load_N, chains).chain


def extrapolated_loads(loads, chains: dict[float, VoigtChain]) -> list[float]:
    """The loads among ``loads`` that the table does not cover, sorted, each once."""
    lo, hi = min(chains), max(chains)
    return sorted({float(F) for F in loads if not lo <= F <= hi})


def warn_extrapolated(logger, where: str, loads, chains: dict[float, VoigtChain]) -> list[float]:
    """One WARNING naming the forces ``where`` needs outside the table and the rule applied to
    them; returns those forces (empty: nothing said)."""
    outside = extrapolated_loads(loads, chains)
    if outside:
        table = sorted(chains)
        used = {F: tissue_at_load(F, chains).from_load_N for F in outside}
        logger.warning("%s: tissue needed at %s N, outside the fitted loads %s N; %s (the "
                       "rule: %s); the values computed there are flagged tissue_extrapolated",
                       where, ", ".join(f"{F:g}" for F in outside),
                       ", ".join(f"{F:g}" for F in table),
                       ", ".join(f"{F:g} N takes the {u:g} N row" for F, u in used.items()),
                       EXTRAPOLATION_RULE)
    return outside
