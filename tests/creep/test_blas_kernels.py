"""The fit's outputs do not depend on the BLAS kernel (pipeline/creep/fit.py, "Digits").

OpenBLAS chooses its kernels by CPU when it loads: a machine with AVX-512 runs the SkylakeX
kernels, one without runs the Haswell ones, and the two round their sums differently.
``OPENBLAS_CORETYPE`` forces the choice, so a CPU with AVX-512 runs both and shows here what two
machines would. Each run is a subprocess (the core type is read when the library loads), on
two loads of the bundled data made by the pipeline's own steps (make-creep-data, ingest).
"""

from __future__ import annotations

import difflib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from lapcam.pipeline.config import load_section
from lapcam.pipeline.creep.ingest import ingest
from lapcam.pipeline.creep.synthetic import CreepDataConfig, bundled_creep_frame, write_raw_folder

PARAMS = Path(__file__).resolve().parents[2] / "params.yaml"
CORE_TYPES = ("Haswell", "SkylakeX")
OUTPUTS = ("parameters.csv", "metrics.json", "creep_fit.png", "residuals.png")
#: Two loads of the bundled data: the old fit's outputs differed between the kernels in 5 of
#: their 8 rows, from the 7th significant digit on.
LOADS_N = (2.0, 5.0)

#: Prints the name of the kernels numpy's OpenBLAS runs (its openblas_get_corename), or nothing
#: when numpy's BLAS is not a bundled OpenBLAS.
CORE_IN_USE = """
import ctypes, glob, os, numpy
libs = glob.glob(os.path.join(os.path.dirname(numpy.__file__), os.pardir, "numpy.libs", "*openblas*"))
for lib in libs:
    for symbol in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename"):
        name = getattr(ctypes.CDLL(lib), symbol, None)
        if name is not None:
            name.restype = ctypes.c_char_p
            print(name().decode())
            raise SystemExit
"""


def blas_env(core: str) -> dict[str, str]:
    return dict(os.environ, OPENBLAS_CORETYPE=core, OPENBLAS_NUM_THREADS="1")


@pytest.fixture(scope="module")
def core_types() -> tuple[str, str]:
    """The two core types, or a skip that says why this machine cannot run both."""
    for core in CORE_TYPES:
        proc = subprocess.run([sys.executable, "-c", CORE_IN_USE], env=blas_env(core),
                              capture_output=True, text=True, timeout=60)
        used = proc.stdout.strip()
        if not used:
            pytest.skip(f"numpy's BLAS is not a bundled OpenBLAS ({proc.stderr.strip()[-200:]}): "
                        "OPENBLAS_CORETYPE cannot choose its kernels")
        if used.lower() != core.lower():
            pytest.skip(f"OPENBLAS_CORETYPE={core} runs OpenBLAS's {used} kernels on this CPU: "
                        f"the CPU does not support {core}'s instructions")
    return CORE_TYPES


def first_difference(a: bytes, b: bytes) -> str:
    try:
        lines = difflib.unified_diff(a.decode().splitlines(), b.decode().splitlines(), n=0,
                                     lineterm="")
        return "\n".join(list(lines)[2:6])
    except UnicodeDecodeError:
        return f"{len(a)} and {len(b)} bytes"


def test_the_fit_writes_the_same_bytes_under_two_blas_kernels(core_types, tmp_path):
    frame = bundled_creep_frame(load_section(PARAMS, "make_creep_data", CreepDataConfig))
    write_raw_folder(frame[frame["load_N"].isin(LOADS_N)], tmp_path / "raw")
    ingest(tmp_path / "raw", tmp_path / "creep.h5")
    written = {}
    for core in core_types:
        out = tmp_path / core
        proc = subprocess.run([sys.executable, "-m", "lapcam.pipeline.cli", "fit", "--data",
                               str(tmp_path / "creep.h5"), "--out", str(out), "--params",
                               str(PARAMS)], env=blas_env(core), capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 0, proc.stderr
        written[core] = {name: (out / name).read_bytes() for name in OUTPUTS}
    first, second = core_types
    differ = [f"{name}:\n{first_difference(written[first][name], written[second][name])}"
              for name in OUTPUTS if written[first][name] != written[second][name]]
    assert not differ, f"the fit's outputs under {first} and {second} differ: " + "\n".join(differ)
