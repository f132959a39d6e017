"""FMI unit strings -> SI base-unit exponents, for the modelDescription's ``<UnitDefinitions>``.

A unit string is ``numerator[/denominator]``; each side is a product of factors joined by ``.``,
each factor a symbol with an optional integer exponent (``m2``, ``s-1``); ``1`` is
dimensionless. Examples: ``N``, ``N/m``, ``N.s/m``, ``A.m2``, ``kg.m2``, ``rad/s``, ``m/s2``.
FMI 3.0 (section 2.4.3) describes a unit by the exponents of kg, m, s, A, K, mol, cd and rad
plus ``factor`` and ``offset``: value_SI = factor * value + offset.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from lapcam.models.errors import FmuExportError

BASE = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


def _e(**exponents) -> dict[str, int]:
    return exponents


# symbol: (factor to SI, exponents of the SI base units)
_SYMBOLS: dict[str, tuple[float, dict[str, int]]] = {
    "kg": (1.0, _e(kg=1)), "g": (1e-3, _e(kg=1)),
    "m": (1.0, _e(m=1)), "mm": (1e-3, _e(m=1)), "um": (1e-6, _e(m=1)), "cm": (1e-2, _e(m=1)),
    "km": (1e3, _e(m=1)),
    "s": (1.0, _e(s=1)), "ms": (1e-3, _e(s=1)), "min": (60.0, _e(s=1)), "h": (3600.0, _e(s=1)),
    "A": (1.0, _e(A=1)), "mA": (1e-3, _e(A=1)),
    "K": (1.0, _e(K=1)), "mol": (1.0, _e(mol=1)), "cd": (1.0, _e(cd=1)),
    "rad": (1.0, _e(rad=1)), "mrad": (1e-3, _e(rad=1)), "deg": (math.pi / 180.0, _e(rad=1)),
    "sr": (1.0, _e()),
    "Hz": (1.0, _e(s=-1)),
    "N": (1.0, _e(kg=1, m=1, s=-2)), "mN": (1e-3, _e(kg=1, m=1, s=-2)),
    "kN": (1e3, _e(kg=1, m=1, s=-2)),
    "Pa": (1.0, _e(kg=1, m=-1, s=-2)), "kPa": (1e3, _e(kg=1, m=-1, s=-2)),
    "J": (1.0, _e(kg=1, m=2, s=-2)), "W": (1.0, _e(kg=1, m=2, s=-3)),
    "V": (1.0, _e(kg=1, m=2, s=-3, A=-1)), "Ohm": (1.0, _e(kg=1, m=2, s=-3, A=-2)),
    "T": (1.0, _e(kg=1, s=-2, A=-1)), "mT": (1e-3, _e(kg=1, s=-2, A=-1)),
    "Wb": (1.0, _e(kg=1, m=2, s=-2, A=-1)), "H": (1.0, _e(kg=1, m=2, s=-2, A=-2)),
    "%": (1e-2, _e()), "1": (1.0, _e()),
}
_FACTOR = re.compile(r"^([A-Za-z%]+)(-?[0-9]+)?$")


@dataclass(frozen=True)
class UnitDefinition:
    """One ``<Unit>``: value in SI base units = factor * value (offset is always 0 here)."""

    name: str
    factor: float
    exponents: dict[str, int]


def parse_unit(unit: str) -> UnitDefinition:
    """SI base-unit exponents and factor of ``unit``; unknown symbols are an FmuExportError."""
    if not unit or unit.count("/") > 1:
        raise FmuExportError(f"unit {unit!r}: expected 'a.b/c.d' with at most one '/'")
    factor, exponents = 1.0, dict.fromkeys(BASE, 0)
    for sign, side in zip((1, -1), unit.split("/")):
        for token in side.split("."):
            if token == "1":
                continue
            match = _FACTOR.match(token)
            if not match or match.group(1) not in _SYMBOLS:
                raise FmuExportError(f"unit {unit!r}: unknown factor {token!r}; known symbols: "
                                     f"{sorted(_SYMBOLS)} with an optional integer exponent")
            power = sign * int(match.group(2) or 1)
            symbol_factor, symbol_exponents = _SYMBOLS[match.group(1)]
            factor *= symbol_factor ** power
            for base, e in symbol_exponents.items():
                exponents[base] += power * e
    return UnitDefinition(unit, factor, {b: e for b, e in exponents.items() if e})


def derivative_unit(unit: str) -> str:
    """Unit of the time derivative of a quantity in ``unit`` (``m`` -> ``m/s``, ``m/s`` -> ``m/s2``)."""
    if "/" not in unit:
        return f"{unit}/s"
    numerator, denominator = unit.split("/")
    tokens = denominator.split(".")
    for i, token in enumerate(tokens):
        match = _FACTOR.match(token)
        if match and match.group(1) == "s":
            power = int(match.group(2) or 1) + 1
            tokens[i] = "s" if power == 1 else f"s{power}"
            return f"{numerator}/{'.'.join(t for t in tokens if t)}" if power else numerator
    return f"{numerator}/{denominator}.s"
