"""One BLAS thread for the single env's small matrix products.

A single env multiplies matrices of a few thousand elements: a second BLAS thread gains nothing
there, and idle OpenBLAS threads spin, which slows the env (and every other process) by an order of
magnitude on a busy machine. The limit is set around each call and restored after it (a few us).
"""

from __future__ import annotations

import functools

from threadpoolctl import ThreadpoolController


@functools.lru_cache(maxsize=1)
def _blas_controllers():
    return [lib for lib in ThreadpoolController().lib_controllers if lib.user_api == "blas"]


class single_blas_thread:
    """Context manager: every BLAS library on one thread inside, the previous counts restored after."""

    __slots__ = ("_previous",)

    def __enter__(self):
        previous = [lib.get_num_threads() for lib in _blas_controllers()]
        if all(n == 1 for n in previous):
            self._previous = None
            return self
        self._previous = previous
        for lib in _blas_controllers():
            lib.set_num_threads(1)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            for lib, n in zip(_blas_controllers(), self._previous):
                lib.set_num_threads(n)
        return False
