"""The DVC-run tests' shared helpers (pipeline_repo.py beside this file) and their FMU build
cache."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))       # pipeline_repo: helpers, not tests


@pytest.fixture(scope="module")
def build_cache(tmp_path_factory):
    """One FMU build cache (fmus/build_cache.py) for every DVC run of a module: make's
    (``make test`` builds the pipeline's FMUs first, from the same data and fit, so the first
    run's export finds them there), else a new one. The reruns and the runs from nothing
    export FMUs whose code was compiled and validated before: what the runs compare is
    everything lapcam writes; gcc's own determinism for the same source and flags is not these
    tests' subject."""
    folder = os.environ.get("LAPCAM_BUILD_CACHE") or str(tmp_path_factory.mktemp("build_cache"))
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("LAPCAM_BUILD_CACHE", folder)
        yield


@pytest.fixture(scope="module")
def dvc_ready():
    """Skips with the reason when DVC or git is missing (a bare pytest without make)."""
    from pipeline_repo import BIN, DVC
    if not DVC.exists():
        pytest.skip(f"dvc not installed in {BIN} (make venv installs it)")
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
