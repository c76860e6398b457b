"""Compiled kernels made on first use.

numba is imported, and a kernel compiled (or loaded from numba's on-disk cache), only when a
stage first calls it, so that importing dynslam stays fast. Threads that call a kernel for the
first time at once compile it once.
"""

from __future__ import annotations

import threading

__all__ = ["LazyKernel"]

_LOCK = threading.Lock()


class LazyKernel:
    """``numba.njit(cache=True, nogil=True, **options)(fn)``, made at the first call."""

    def __init__(self, fn, **options):
        self._fn = fn
        self._options = {"cache": True, "nogil": True, **options}
        self._kernel = None

    def compiled(self):
        """The compiled kernel (made now if it is not yet)."""
        if self._kernel is None:
            with _LOCK:
                if self._kernel is None:
                    import numba

                    self._kernel = numba.njit(**self._options)(self._fn)
        return self._kernel

    def __call__(self, *args):
        return (self._kernel or self.compiled())(*args)
