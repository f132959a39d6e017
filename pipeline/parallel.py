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
import signal
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _exit_on_terminate(_signum, _frame):
    raise SystemExit(130)


def _worker_signals() -> None:
    """In a worker: Ctrl-C (SIGINT, sent to the whole process group) is the parent's to
    handle; SIGTERM from the parent ends the worker through its ``finally`` clauses (so a
    run's temporary folder and files are removed)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_on_terminate)


@contextmanager
def process_pool(workers: int):
    """``ProcessPoolExecutor`` of ``workers`` spawned, single-threaded processes. On an
    interrupt (or any error) in the parent, pending tasks are cancelled and the workers
    stopped at once instead of finishing their runs."""
    saved = {k: os.environ.get(k) for k in _THREAD_VARIABLES}
    for k in _THREAD_VARIABLES:
        os.environ.setdefault(k, "1")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=_worker_signals)
    try:
        yield pool
        pool.shutdown(wait=True)
    except BaseException:
        # the executor has no public "stop the running tasks": terminate its processes
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=10)
            if process.is_alive():   # stuck in native code that ignores SIGTERM
                process.kill()
                process.join(timeout=10)
        raise
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
