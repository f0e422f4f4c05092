"""numba kernels of the project: one decorator, one cache place.

:func:`kernel` is ``@njit(cache=True, nogil=True)``: serial, releasing the GIL (callers run
one call per thread of their own pool, so no numba thread team meets a oneDNN one), cached
in the per-user cache (:mod:`nircompile.cachedir`), never in the package folder; without a
cache folder the kernel is compiled once per process. numba reads ``config.CACHE_DIR``
when the decorator runs; a folder the user chose for numba (``NUMBA_CACHE_DIR``) is kept.
No fastmath: float kernels round every operation as numpy and torch do. ``numba`` is None
where numba is not installed; callers then use their numpy or torch path.
"""

from __future__ import annotations

import threading

from nircompile.cachedir import user_cache_dir

try:
    import numba
    from numba import njit
except ImportError:          # callers fall back to their numpy / torch code
    numba = None
    njit = None


#: ``numba.config.CACHE_DIR`` is process-wide: kernels are decorated one at a time (a float
#: reference run on another thread may compile its kernels meanwhile)
_LOCK = threading.Lock()


def kernel(f):
    """``f`` compiled with ``@njit(cache=True, nogil=True)`` (module docstring)."""
    with _LOCK:
        prev = numba.config.CACHE_DIR
        folder = prev or user_cache_dir("numba")
        if folder is None:
            return njit(nogil=True)(f)
        numba.config.CACHE_DIR = str(folder)
        try:
            return njit(cache=True, nogil=True)(f)
        finally:
            numba.config.CACHE_DIR = prev
