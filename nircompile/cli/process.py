"""The ``nircompile`` console script's process: the allocator set up,
:func:`nircompile.cli.app.main`, then the process ended without the interpreter's teardown.

Only the console script changes these process-wide settings; :func:`~nircompile.cli.app.main`
called in-process (tests, the Python API) leaves the caller's process alone.
"""

from __future__ import annotations

import atexit
import ctypes
import os
import sys

#: glibc ``mallopt`` parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8


def entry() -> None:
    """The ``nircompile`` console script: :func:`keep_freed_memory`,
    :func:`~nircompile.cli.app.main`, then :func:`exit_now`."""
    keep_freed_memory()
    from .app import main
    exit_now(main())


def keep_freed_memory() -> None:
    """Let glibc's allocator keep freed memory for reuse: no block is mapped on its own
    (``M_MMAP_MAX`` 0: every block comes from the heap, and a freed one serves the next
    request instead of going back to the kernel), and free heap memory is handed back to the
    kernel only once 1 GiB of it lies unused at its top (``M_TRIM_THRESHOLD``), and every
    thread allocates from that one heap (``M_ARENA_MAX`` 1): a thread of its own would get
    arenas of at most 64 MiB each, mapped and unmapped on their own, and the float reference
    runs' threads allocate the largest activations.

    A float reference step allocates its activations afresh, tens of MB each at full width,
    and fresh memory costs a page fault and a zeroed page per 4 KiB touched. On the full-width
    main job (2-core AMD EPYC, alternating runs) this took the minor page faults from 2.3-2.7 M
    to 1.1-1.6 M and the system time from 6.8-8.4 s to 4.2-5.8 s, peak RSS +3-5 %. The
    loihi2-sim target still returns freed memory explicitly (``malloc_trim``) where the peak
    needs it. The one arena (with the simulator's spike trains handed over instead of
    copied) took the main job to 0.93x the wall time, 0.92x the CPU time and 0.88x the peak
    RSS (medians of 4 alternating pairs; system time 4.6 against 6.3 s) on the same
    machine. Nothing happens on other C libraries."""
    try:
        libc = ctypes.CDLL(None)
        libc.mallopt(_M_MMAP_MAX, 0)
        libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30)
        libc.mallopt(_M_ARENA_MAX, 1)
    except (OSError, AttributeError):
        pass


def exit_now(code) -> None:
    """End the process with exit status ``code`` (``None`` is 0) without the interpreter's
    teardown.

    After a full-width main job the heap holds a few GB of arrays and every imported module
    (torch, numba's compiled kernels); tearing those down object by object took 0.7-1.5 s on a
    2-core AMD EPYC, after every output was written. Nothing is skipped that has an effect
    outside the process: the exit handlers run (Ray's shutdown, temporary directories,
    logging), the standard streams are flushed, then ``os._exit`` hands the memory back to
    the kernel at once."""
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):   # a closed pipe or stream: nothing left to write
            pass
    os._exit(0 if code is None else code if isinstance(code, int) else 1)
