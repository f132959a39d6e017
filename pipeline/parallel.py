"""A process pool for the stages' independent runs (interaction runs, closed-loop scenarios,
virtual patients).

Processes are spawned, not forked: CasADi and FMU libraries loaded in the parent are not
fork-safe. Each worker is single-threaded (OMP/OpenBLAS/MKL threads = 1, set in the
environment the workers inherit and restored afterwards): the runs are the parallelism, and
threaded BLAS inside two workers on two cores would only oversubscribe them.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def process_pool(workers: int):
    """``ProcessPoolExecutor`` of ``workers`` spawned, single-threaded processes."""
    saved = {k: os.environ.get(k) for k in _THREAD_VARIABLES}
    for k in _THREAD_VARIABLES:
        os.environ.setdefault(k, "1")
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            yield pool
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
