"""The wavefront scheduler of the layer-at-a-time run: dependencies, priority, errors."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from hypothesis import given, settings, strategies as st

from nircompile.backends.loihi2_sim.wavefront import Wavefront


def _run_all(wf: Wavefront) -> list:
    out = []
    while wf.busy():
        out += wf.step()
    return out


@st.composite
def dags(draw):
    """Up to 30 tasks; task i depends on some of the tasks before it."""
    n = draw(st.integers(1, 30))
    return [draw(st.sets(st.integers(0, i - 1), max_size=4)) if i else set() for i in range(n)]


@settings(max_examples=25, deadline=None)
@given(dags(), st.integers(1, 3))
def test_tasks_start_after_their_dependencies(deps, workers):
    """Every task starts after each of its dependencies finished, runs once, and
    :meth:`Wavefront.step` hands back every result."""
    lock = threading.Lock()
    log = []

    def task(i):
        with lock:
            log.append(("start", i))
        time.sleep(0.0005 * (i % 3))
        with lock:
            log.append(("end", i))
        return i * i

    pool = ThreadPoolExecutor(workers) if workers > 1 else None
    try:
        wf = Wavefront(pool, workers)
        for i, d in enumerate(deps):
            wf.add(i, (i,), task, i, deps=d)
        results = dict(_run_all(wf))
    finally:
        if pool is not None:
            pool.shutdown()
    assert results == {i: i * i for i in range(len(deps))}
    when = {(kind, i): k for k, (kind, i) in enumerate(log)}
    assert len(when) == 2 * len(deps)
    for i, d in enumerate(deps):
        for j in d:
            assert when[("end", j)] < when[("start", i)]


def test_ready_tasks_start_in_priority_order():
    """Without a pool the ready task with the smallest priority runs first; a task whose
    dependency is not pending (done, or never added) is ready."""
    order = []
    wf = Wavefront()
    wf.add("late", (2,), order.append, "late")
    wf.add("early", (0,), order.append, "early", deps=["never-added"])
    wf.add("after-early", (1,), order.append, "after-early", deps=["early"])
    _run_all(wf)
    assert order == ["early", "after-early", "late"]


def test_at_most_workers_tasks_in_flight():
    """A pool larger than ``workers`` still runs at most ``workers`` tasks at once."""
    lock = threading.Lock()
    now = [0, 0]

    def task():
        with lock:
            now[0] += 1
            now[1] = max(now[1], now[0])
        time.sleep(0.002)
        with lock:
            now[0] -= 1

    with ThreadPoolExecutor(4) as pool:
        wf = Wavefront(pool, 2)
        for i in range(12):
            wf.add(i, (i,), task)
        _run_all(wf)
    assert now[1] == 2


def test_a_failing_task_raises_in_step_and_drain_waits():
    """A task's exception comes out of :meth:`Wavefront.step`; :meth:`Wavefront.drain`
    then waits for the tasks still running."""
    done = threading.Event()

    def slow():
        time.sleep(0.05)
        done.set()

    def fail():
        raise ValueError("bad band")

    with ThreadPoolExecutor(2) as pool:
        wf = Wavefront(pool, 2)
        wf.add("slow", (0,), slow)
        wf.add("fail", (1,), fail)
        with pytest.raises(ValueError, match="bad band"):
            _run_all(wf)
        wf.drain()
        assert done.is_set() and not wf.running
