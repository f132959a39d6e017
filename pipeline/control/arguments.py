"""Argument checks shared by the discrete-time blocks.
"""

from __future__ import annotations

import math

from lapcam.models.errors import ParameterError


def positive(owner, name, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value <= 0:
        raise ParameterError(f"{owner}.{name} must be a finite number > 0, got {value!r}")
    return float(value)


def intervals(owner, name, spec):
    """[[t_start_s, t_end_s], ...] (or with a third entry) validated."""
    out = []
    for i, item in enumerate(spec or ()):
        if not isinstance(item, (list, tuple)) or len(item) < 2 or not item[0] < item[1]:
            raise ParameterError(f"{owner}.{name}[{i}] must be [t_start_s, t_end_s, ...] with "
                                 f"t_start_s < t_end_s, got {item!r}")
        out.append((float(item[0]), float(item[1])) + tuple(item[2:]))
    return tuple(out)

