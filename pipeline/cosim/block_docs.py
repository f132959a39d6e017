"""The table of block types in docs/block_types.md, made from the registry and the classes.

Each registered type (:data:`~lapcam.pipeline.cosim.block_types.BLOCK_TYPES`) with the first
line of its class's docstring, and each keyword parameter of its class's signature with its
default, its unit and the kind of value a file gives it. The unit comes from the parameter's
name (the project names units in keys: ``sample_time_s``, ``set_point_N``, ``kp_m_per_N``),
or from :data:`UNITS` for the parameters whose name does not carry one.

``python -m lapcam.pipeline.cosim.block_docs`` rewrites the table in docs/block_types.md (the
text between :data:`BEGIN` and :data:`END`); ``tests/cosim/test_block_docs.py`` fails when the
file's table is not the one the registry gives.
"""

from __future__ import annotations

import importlib
import inspect
import re
import sys
from pathlib import Path

from lapcam.pipeline.cosim.block_types import BLOCK_TYPES
from lapcam.pipeline.cosim.system_file import NESTED_BLOCK_ARGUMENTS as GROUPS

DOC = Path(__file__).resolve().parents[2] / "docs" / "block_types.md"
BEGIN = "<!-- block table: python -m lapcam.pipeline.cosim.block_docs -->"
END = "<!-- end of block table -->"

#: Unit suffixes of parameter names, the longest first.
SUFFIXES = (("_m_s_per_N", "m s/N"), ("_m_per_Ns", "m/(N s)"), ("_m_per_N", "m/N"),
            ("_m_per_s", "m/s"), ("_per_decade", "1/decade"), ("_Hz", "Hz"), ("_rad", "rad"),
            ("_samples", "samples"), ("_N", "N"), ("_m", "m"), ("_s", "s"))

#: The unit (or what the value is) of the parameters whose name carries no unit suffix.
UNITS = {
    "name": "block name (outputs `<name>.<signal>`)",
    "seed": "random seed",
    "damping": "1",
    "gain_error": "1 (fraction; null: drawn)",
    "max_gain_error": "1 (fraction)",
    "dropouts": "[[t0 s, t1 s, nan or stale], ...]",
    "noise_bursts": "[[t0 s, t1 s, sigma N], ...]",
    "signals": "[signal names]",
    "units": "{signal: unit}",
    "schedule_limits": "1 (gain-schedule factors, low and high)",
    "design": "controller.json path, or its content",
    "safety": "{safety-layer settings}",
    "magnet": "Python only (MagnetModel)",
    "hold_gap": "true or false",
    "continuous_motion": "true or false",
}

def block_class(type_name: str):
    module, _, cls = BLOCK_TYPES[type_name].partition(":")
    return getattr(importlib.import_module(module), cls)


def unit_of(type_name: str, parameter: str) -> str:
    """The unit of a block parameter, from its name or :data:`UNITS`."""
    if (type_name, parameter) in GROUPS:
        return f"{{parameters of `{GROUPS[type_name, parameter]}`}}"
    if parameter.endswith("_input"):
        return "signal name"
    if parameter in UNITS:
        return UNITS[parameter]
    for suffix, unit in SUFFIXES:
        if parameter.endswith(suffix):
            return unit
    raise KeyError(f"block type {type_name}: parameter {parameter!r} names no unit; add it to "
                   f"lapcam.pipeline.cosim.block_docs.UNITS")


def _default(param: inspect.Parameter) -> str:
    if param.default is inspect.Parameter.empty:
        return "required"
    value = param.default
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return "[" + ", ".join(str(v) for v in value) + "]"
    return str(value)


def _summary(cls) -> str:
    """The first paragraph of the class's docstring, its reStructuredText as Markdown."""
    text = " ".join((inspect.getdoc(cls) or "").split("\n\n")[0].split())
    text = re.sub(r":\w+:`~?([^`]+)`", r"`\1`", text).replace("``", "`")
    return text.replace("|", "\\|")


def table() -> str:
    """The Markdown tables of every registered type and its parameters."""
    lines = ["| type | what it is | class |", "| --- | --- | --- |"]
    for name in sorted(BLOCK_TYPES):
        lines.append(f"| `{name}` | {_summary(block_class(name))} | `{BLOCK_TYPES[name]}` |")
    lines += ["", "| type | parameter | default | unit |", "| --- | --- | --- | --- |"]
    for name in sorted(BLOCK_TYPES):
        for param in inspect.signature(block_class(name)).parameters.values():
            lines.append(f"| `{name}` | `{param.name}` | {_default(param)} | "
                         f"{unit_of(name, param.name)} |")
    return "\n".join(line.replace("|  |", "| |") for line in lines) + "\n"


def document_with_table(text: str) -> str:
    """``text`` (docs/block_types.md) with the table between its markers replaced."""
    head, begin, rest = text.partition(BEGIN)
    _, end, tail = rest.partition(END)
    if not (begin and end):
        raise ValueError(f"{DOC}: the markers {BEGIN!r} and {END!r} are missing")
    return f"{head}{BEGIN}\n{table()}{END}{tail}"


def main() -> int:
    from lapcam.pipeline.files import atomic_write
    text = document_with_table(DOC.read_text())
    atomic_write(DOC, lambda tmp: Path(tmp).write_text(text))
    print(f"{DOC}: block table written ({len(BLOCK_TYPES)} types)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
