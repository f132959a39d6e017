"""Signal names: connection sources written as linear combinations of signals."""

from __future__ import annotations

import re

from lapcam.models.errors import ParameterError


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
