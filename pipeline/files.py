"""Atomic file output (every stage writes through here, so no reader ever sees half a file),
and reading the project's YAML input files with one error for every reader."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import yaml
from lapcam.models.errors import DataError


def atomic_write(path: str | Path, write) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it onto ``path``.

    The rename is atomic on one file system; on any error the temporary file is removed and
    ``path`` keeps its previous content. The folder is created if needed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp" + path.suffix,
                               dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)      # mkstemp creates 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_metrics_json(path: str | Path, rows: list[dict], keys: list[str],
                       values: list[str]) -> None:
    """A table as the nested JSON that ``dvc metrics show/diff`` reads, written atomically.

    ``rows`` are nested by the ``keys`` columns (``{scenario: {mode: {value: ...}}}``). JSON
    has no infinity or NaN, so a non-finite number (a run that never settles) becomes null.
    """
    import json
    import math

    def plain(v):
        if hasattr(v, "item"):                       # numpy scalar
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    doc: dict = {}
    for row in rows:
        node = doc
        for k in keys[:-1]:
            node = node.setdefault(str(row[k]), {})
        node[str(row[keys[-1]])] = {v: plain(row.get(v)) for v in values}
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=2) + "\n"))


#: PNG metadata for every figure: no "Software" (matplotlib's version) entry, so that a
#: figure's bytes depend on what it shows only.
PNG_METADATA = {"Software": None}


def save_png(fig, path, **kwargs) -> None:
    """``fig.savefig(path)`` as PNG without version metadata (:data:`PNG_METADATA`)."""
    fig.savefig(path, format="png", metadata=PNG_METADATA, **kwargs)


def timings_path(out_dir: str | Path, stage: str) -> Path:
    """Where a stage's wall and CPU times go: ``timings/<stage>.json`` beside its results
    folder (``results/timings/fit.json`` for ``results/fit``). No dvc.yaml stage declares that
    folder, so timings never change an output's hash."""
    return Path(out_dir).parent / "timings" / f"{stage}.json"


def write_timings(out_dir: str | Path, stage: str, doc: dict) -> Path:
    """Write ``doc`` (seconds) to :func:`timings_path` atomically; returns the path."""
    import json
    path = timings_path(out_dir, stage)
    atomic_write(path, lambda tmp: Path(tmp).write_text(
        json.dumps(doc, indent=2, sort_keys=True, default=float) + "\n"))
    return path


def read_timings(out_dir: str | Path, stage: str) -> dict | None:
    """The stage's timing file (:func:`write_timings`), or None when it is absent or unreadable."""
    import json
    try:
        return json.loads(timings_path(out_dir, stage).read_text())
    except (OSError, ValueError):
        return None


def read_yaml(path: str | Path, what: str):
    """The YAML document of ``path`` (a ``what``: "cohort file", "patient file", ...).

    A missing file and a YAML syntax error are :class:`DataError` naming the file (one line:
    the parser's message has its newlines folded)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{what} not found", file=str(path))
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DataError(f"not valid YAML: {exc}".replace("\n", " "), file=str(path)) from None


def _csv_cell(value):
    """A CSV cell with a fixed format: floats with 9 significant digits, booleans as True/False."""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.9g}"
    return value


def write_csv_rows(path: str | Path, rows: list[dict], columns) -> Path:
    """``rows`` (mappings) as a CSV file with the header ``columns`` (a missing key: an empty
    cell), through :func:`atomic_write`; returns the path."""
    import csv

    def write(tmp):
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(columns))
            writer.writeheader()
            for row in rows:
                writer.writerow({k: _csv_cell(row.get(k, "")) for k in columns})
    atomic_write(path, write)
    return Path(path)
