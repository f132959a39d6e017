"""Reading a stage's section of params.yaml into a frozen dataclass; unknown keys are errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml
from lapcam.models.errors import ParameterError


def load_section(path: str | Path, section: str, config_cls, inherited: dict | None = None):
    """Return ``config_cls(**params[section])``; defaults of the dataclass fill missing keys.

    A missing file or section gives the defaults. An unknown key is a :class:`ParameterError`
    naming the file, section and the keys that would be accepted. ``inherited``: {field:
    (other section, value)} for fields whose value belongs to another section (one place for
    each number): the value is passed, and the key in this section is an error.
    """
    path = Path(path)
    values = {}
    if path.exists():
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise ParameterError(f"{path}: expected a mapping of sections, got {type(data).__name__}")
        values = data.get(section) or {}
        if not isinstance(values, dict):
            raise ParameterError(f"{path}: section '{section}' must be a mapping")
    inherited = inherited or {}
    moved = sorted(set(values) & set(inherited))
    if moved:
        raise ParameterError(f"{path}: section '{section}': {moved} are set in section "
                             f"'{inherited[moved[0]][0]}' (one value for every stage); remove "
                             f"them here")
    allowed = {f.name for f in dataclasses.fields(config_cls)} - set(inherited)
    unknown = sorted(set(values) - allowed)
    if unknown:
        raise ParameterError(f"{path}: section '{section}': unknown key(s) {unknown}; "
                             f"expected some of {sorted(allowed)}")
    return config_cls(**values, **{k: v for k, (_, v) in inherited.items()})


def add_params_argument(parser, *sections: str) -> None:
    """The ``--params`` option every stage takes: the parameter file and the sections it reads."""
    names = ", ".join(f"`{s}:`" for s in sections)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"),
                        help=f"parameter file; its {names} section{'s' if len(sections) > 1 else ''}"
                             f" (default: params.yaml)")
