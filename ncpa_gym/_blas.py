"""One BLAS thread for the single env's small matrix products.

A single env multiplies matrices of a few thousand elements: a second BLAS thread gains nothing
there, and idle OpenBLAS threads spin, which slows the env (and every other process) by an order of
magnitude on a busy machine. The limit is set around each call and restored after it (~5 us).
"""

from __future__ import annotations

import contextlib
import functools

from threadpoolctl import ThreadpoolController


@functools.lru_cache(maxsize=1)
def _blas_controllers():
    return [lib for lib in ThreadpoolController().lib_controllers if lib.user_api == "blas"]


@contextlib.contextmanager
def single_blas_thread():
    libs = _blas_controllers()
    previous = [lib.get_num_threads() for lib in libs]
    if all(n == 1 for n in previous):  # already one thread (threadpool_limits(1), OMP_NUM_THREADS=1)
        yield
        return
    for lib in libs:
        lib.set_num_threads(1)
    try:
        yield
    finally:
        for lib, n in zip(libs, previous):
            lib.set_num_threads(n)
