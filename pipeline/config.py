"""Reading a stage's section of params.yaml into a frozen dataclass; unknown keys are errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

from lapcam.models.errors import ParameterError


def load_section(path: str | Path, section: str, config_cls):
    """Return ``config_cls(**params[section])``; defaults of the dataclass fill missing keys.

    A missing file or section gives the defaults. An unknown key is a :class:`ParameterError`
    naming the file, section and the keys that would be accepted.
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
    allowed = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(values) - allowed)
    if unknown:
        raise ParameterError(f"{path}: section '{section}': unknown key(s) {unknown}; "
                             f"expected some of {sorted(allowed)}")
    return config_cls(**values)
