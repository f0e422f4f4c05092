"""Dependency-driven execution of tasks on a thread pool (the layer-at-a-time run's bands).

A task starts as soon as every task it depends on is done, so the bands of the next
population start while the last bands of this one still run (a wavefront), instead of a
barrier per population that leaves threads idle. Among the ready tasks the one with the
smallest priority starts first (the run gives ``(population index, chunk, band)``: the
earliest population's bands, which the most tasks wait for). At most ``workers`` tasks are in
flight, so a newly ready task of an earlier population never queues behind later ones.

Without a pool the ready tasks run one after the other on the calling thread, in priority
order.
"""

from __future__ import annotations

import heapq
from concurrent.futures import FIRST_COMPLETED, wait


class Wavefront:
    """Tasks keyed by hashable keys. :meth:`add` a task with the keys it depends on (a key
    that is not pending is done: it finished, or was never added because it needs nothing);
    :meth:`step` starts ready tasks and returns those that finished."""

    def __init__(self, pool=None, workers: int = 1):
        self.pool, self.workers = pool, max(1, workers)
        self.pending: dict = {}          # key -> [fn, args, deps left, dependents]
        self.ready: list = []            # heap of (priority, seq, key)
        self.running: dict = {}          # future -> key
        self._seq = 0

    def add(self, key, priority, fn, *args, deps=()) -> None:
        """Task ``fn(*args)``, startable when every pending key of ``deps`` is done."""
        left = 0
        for d in set(deps):
            task = self.pending.get(d)
            if task is not None:
                task[3].append(key)
                left += 1
        self.pending[key] = [fn, args, left, [], priority]
        if left == 0:
            self._push(key)

    def _push(self, key) -> None:
        self._seq += 1
        heapq.heappush(self.ready, (self.pending[key][4], self._seq, key))

    def busy(self) -> bool:
        """Whether a task is pending (ready, running or waiting on others)."""
        return bool(self.pending)

    def _finish(self, key) -> None:
        for k in self.pending.pop(key)[3]:
            task = self.pending[k]
            task[2] -= 1
            if task[2] == 0:
                self._push(k)

    def step(self) -> list:
        """Start ready tasks (up to ``workers`` in flight), wait until at least one task
        finishes and return ``[(key, result), ...]`` of the finished ones (an exception of a
        task is raised here). Without a pool: run the first ready task now."""
        if self.pool is None:
            _, _, key = heapq.heappop(self.ready)
            fn, args = self.pending[key][:2]
            res = fn(*args)
            self._finish(key)
            return [(key, res)]
        while self.ready and len(self.running) < self.workers:
            _, _, key = heapq.heappop(self.ready)
            fn, args = self.pending[key][:2]
            self.running[self.pool.submit(fn, *args)] = key
        if not self.running:
            raise RuntimeError("wavefront: no task is ready or running (a dependency cycle)")
        finished, _ = wait(list(self.running), return_when=FIRST_COMPLETED)
        out = []
        for f in finished:
            key = self.running.pop(f)
            out.append((key, f.result()))
            self._finish(key)
        return out

    def drain(self) -> None:
        """Wait for the running tasks (after an error: they write into the run's buffers)."""
        if self.running:
            wait(list(self.running))
            self.running.clear()
