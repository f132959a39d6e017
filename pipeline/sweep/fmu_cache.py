"""FMUs shipped to the dask workers once, by content hash, into a cache folder on each worker.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin
from lapcam.models.errors import LapcamError
from lapcam.pipeline.files import atomic_write

log = logging.getLogger(__name__)


class FmuCacheError(LapcamError):
    """A cached or shipped FMU whose bytes do not have the SHA-256 they were sent under."""


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def cached_fmu(cache_dir: str | Path, sha256: str, data: bytes | None = None) -> Path:
    """Path of the FMU with SHA-256 ``sha256`` in ``cache_dir``, its hash checked now.

    A missing or corrupt cached file is (re)written from ``data`` (atomically: workers on one
    machine share the folder), after checking that ``data`` itself has that hash. Without
    ``data`` a missing or corrupt file is a :class:`FmuCacheError`.
    """
    path = Path(cache_dir) / f"{sha256}.fmu"
    if path.is_file():
        actual = sha256_file(path)
        if actual == sha256:
            return path
        if data is None:
            raise FmuCacheError(f"{path}: cached FMU has SHA-256 {actual}, expected {sha256} "
                                f"(corrupt or replaced); delete it and rerun")
        log.warning("%s: SHA-256 %s, expected %s: rewriting it from the shipped bytes", path,
                    actual, sha256)
    elif data is None:
        raise FmuCacheError(f"{path}: FMU {sha256} is not in the cache and no bytes were "
                            f"shipped for it")
    actual = sha256_bytes(data)
    if actual != sha256:
        raise FmuCacheError(f"shipped FMU bytes have SHA-256 {actual}, not the {sha256} they "
                            f"were sent under")
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))
    actual = sha256_file(path)
    if actual != sha256:
        raise FmuCacheError(f"{path}: SHA-256 {actual} right after writing, expected {sha256}")
    return path


class FmuShipment(WorkerPlugin):
    """Worker plugin carrying the sweep's FMUs as bytes ({sha256: bytes}).

    ``client.register_plugin`` stores it on the scheduler, which installs it on every worker,
    including those that start later (a nanny's restart after a crash): ``setup`` writes the
    FMUs to the worker's cache, ``path(sha)`` returns a cached file after checking its hash.
    """

    name = "lapcam-fmus"

    def __init__(self, files: dict[str, bytes], cache_dir: str):
        for sha, data in files.items():
            if sha256_bytes(data) != sha:
                raise FmuCacheError(f"FMU bytes sent under {sha} have another SHA-256")
        self.files, self.cache_dir = dict(files), str(cache_dir)

    def setup(self, worker=None):
        for sha, data in self.files.items():
            cached_fmu(self.cache_dir, sha, data)

    def path(self, sha256: str) -> Path:
        return cached_fmu(self.cache_dir, sha256, self.files.get(sha256))


def _worker_fmu_path(sha256: str, cache_dir: str) -> Path:
    try:
        from distributed import get_worker
        plugin = get_worker().plugins.get(FmuShipment.name)
    except (ImportError, ValueError):                 # not on a dask worker: in-process run
        plugin = None
    if plugin is not None:
        return plugin.path(sha256)
    return cached_fmu(cache_dir, sha256)

