"""A content-addressed cache of compiled, validated FMU libraries (opt-in: ``LAPCAM_BUILD_CACHE``).

The fmus stage reruns whenever its inputs change, and most reruns generate the very same code: a
new creep data set that leaves the 2 N fit row unchanged, a second clone, the pipeline test's
reruns. gcc and FMPy's validation take about a minute for each large FMU, so the library of a
build is kept under the SHA-256 of everything that goes into it and out of the validation: the
model description, the C sources, the compile command, the compiler's version and the CasADi and
FMPy versions. A library is stored only after it compiled and its model description passed the
validation, so a hit stands for both. The same idea as ccache, for one compile command per FMU.

``LAPCAM_BUILD_CACHE`` unset or empty: no cache (every export compiles and validates).
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from lapcam.models.errors import FmuExportError

ENVIRONMENT_VARIABLE = "LAPCAM_BUILD_CACHE"


def cache_dir() -> Path | None:
    folder = os.environ.get(ENVIRONMENT_VARIABLE, "").strip()
    return Path(folder) if folder else None


@functools.cache
def _tool_versions(compiler: str) -> str:
    import casadi
    import fmpy
    result = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=False)
    first_line = (result.stdout or result.stderr).splitlines()[:1]
    return f"{first_line} casadi {casadi.__version__} fmpy {fmpy.__version__}"


def build_key(command: list[str], inputs: list[Path]) -> str:
    """SHA-256 (hex) of the compile command, the tools' versions and the bytes of ``inputs``."""
    digest = hashlib.sha256()
    digest.update(_tool_versions(command[0]).encode())
    digest.update("\0".join(command).encode())
    for path in inputs:
        data = Path(path).read_bytes()
        digest.update(f"\0{Path(path).name}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


def fetch(key: str, library: Path) -> bool:
    """Copy the cached library of ``key`` to ``library``; False when there is none (or no cache)."""
    folder = cache_dir()
    cached = folder / f"{key}{library.suffix}" if folder else None
    if cached is None or not cached.is_file():
        return False
    shutil.copyfile(cached, library)
    return True


def store(key: str, library: Path) -> None:
    """Keep ``library`` under ``key`` (atomically: a reader never sees a partial file)."""
    folder = cache_dir()
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, partial = tempfile.mkstemp(prefix=f".{key[:16]}.", suffix=".part", dir=folder)
        os.close(fd)
    except OSError as err:
        raise FmuExportError(f"{ENVIRONMENT_VARIABLE}={folder}: cannot write the FMU build cache "
                             f"({err.strerror}); expected a writable folder, or unset it") from err
    try:
        shutil.copyfile(library, partial)
        os.replace(partial, folder / f"{key}{library.suffix}")
    except BaseException:
        Path(partial).unlink(missing_ok=True)
        raise
