"""Thread count of a simulation run from the machine's current load.

Parallel regions (oneDNN's convolutions through torch's OpenMP threads, the numba neuron
kernel) end at a barrier: with more threads than idle cores, a thread that the scheduler
parks holds every other thread at the barrier, and a run with two threads on a two-core
machine beside one busy process was measured 5-30x slower than with one thread (issue 17).
So a run uses at most as many threads as cores were idle just before it started.
"""

from __future__ import annotations

import os
import time

SAMPLE_S = 0.05


def _cpu_times() -> tuple[int, int] | None:
    """``(idle + iowait, total)`` jiffies over all CPUs from ``/proc/stat`` (Linux), or None."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    vals = [int(v) for v in fields[1:]]
    return vals[3] + (vals[4] if len(vals) > 4 else 0), sum(vals[:8])


def idle_cpus(sample_s: float = SAMPLE_S) -> float | None:
    """Cores idle on average over ``sample_s`` seconds (this process sleeps meanwhile), or
    None where ``/proc/stat`` is not available."""
    a = _cpu_times()
    if a is None:
        return None
    time.sleep(sample_s)
    b = _cpu_times()
    if b is None or b[1] <= a[1]:
        return None
    ncpu = os.cpu_count() or 1
    return ncpu * (b[0] - a[0]) / (b[1] - a[1])


def choose_threads(default: int, sample_s: float = SAMPLE_S) -> int:
    """``default`` threads, but no more than the cores idle now (a core counts when at least
    70% of it is idle; at least 1): never more threads than cores that can run them."""
    idle = idle_cpus(sample_s)
    if idle is None:
        return max(1, default)
    try:
        allowed = len(os.sched_getaffinity(0))
    except AttributeError:
        allowed = default
    return int(max(1, min(default, allowed, int(idle + 0.3))))
