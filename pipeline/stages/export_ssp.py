"""The ``lapcam export-ssp SYSTEM_FILE... --out DIR`` stage: each system file (YAML, with its
``system:`` chain merged) as ``DIR/<file name>.ssp``, an SSP 1.0 archive with its FMUs
(:mod:`lapcam.pipeline.cosim.ssp`). ``initial_states_from`` is written as the states' start
values (parameter bindings), so that the archive needs no other FMU.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from lapcam.fmus.export import write_archive
from lapcam.pipeline.cosim.ssp import archive_layout, ssd_text_of
from lapcam.pipeline.files import atomic_write


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("systems", type=Path, nargs="+", metavar="SYSTEM_FILE",
                        help="system or experiment YAML files (experiments/systems/*.yaml)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")


def system_document(path: Path) -> dict:
    """The merged document of a system file with ``initial_states_from`` resolved into
    ``start_values`` (explicit start values win). Its blocks must be registered types (the
    archive's annotation carries their type names; a Python block class is refused)."""
    from lapcam.pipeline.cosim.system_file import (
        check_registered_blocks,
        merged_document,
        state_starts,
    )
    document = merged_document(path)
    check_registered_blocks(document.get("blocks"), str(path), "an SSP archive")
    source = document.pop("initial_states_from", None)
    if source:
        document["start_values"] = {**state_starts(source),
                                    **(document.get("start_values") or {})}
    return document


def write_ssp(document: dict, path: Path, name: str) -> Path:
    """``document`` (:func:`system_document`) as the SSP archive ``path``: SystemStructure.ssd
    and resources/<FMU file>, written atomically; equal inputs give equal bytes (the FMU
    archives' fixed entry dates and order)."""
    sources, files = archive_layout(document)
    ssd = ssd_text_of(document, name, sources)

    def write(tmp):
        with tempfile.TemporaryDirectory(prefix="lapcam-ssp-") as folder:
            ssd_file = Path(folder) / "SystemStructure.ssd"
            ssd_file.write_text(ssd, encoding="utf-8")
            write_archive(Path(tmp), {"SystemStructure.ssd": ssd_file, **files})

    atomic_write(path, write)
    return path


def run(args: argparse.Namespace) -> int:
    documents = {path: system_document(path) for path in args.systems}   # all read first
    for path, document in documents.items():
        target = write_ssp(document, args.out / f"{path.stem}.ssp", path.stem)
        print(f"{target}: {len(document['fmus'])} FMUs, "
              f"{len(document.get('connections') or [])} connections")
    return 0
