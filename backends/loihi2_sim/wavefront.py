"""Dependency-driven execution of tasks on a thread pool (the layer-at-a-time run's bands).

A task starts as soon as every task it depends on is done, so the bands of the next
population start while the last bands of this one still run (a wavefront), instead of a
barrier per population that leaves threads idle. Among the ready tasks the one with the
smallest priority starts first (the run gives ``(population index, chunk, band)``: the
earliest population's bands, which the most tasks wait for).

The workers take the next ready task themselves when they finish one: no round trip
through the thread that adds tasks, whose wake-up can take a scheduler time slice when
another process keeps the cores busy. At most ``workers`` tasks run at once. Without a pool
the ready tasks run one after the other on the calling thread, in priority order.
"""

from __future__ import annotations

import heapq
import threading


class Wavefront:
    """Tasks keyed by hashable keys. :meth:`add` a task with the keys it depends on (a key
    that is not pending is done: it finished, or was never added because it needs nothing);
    :meth:`step` waits for finished tasks and returns them."""

    def __init__(self, pool=None, workers: int = 1):
        self.pool, self.workers = pool, max(1, workers)
        self.pending: dict = {}          # key -> [fn, args, deps left, dependents, priority]
        self.ready: list = []            # heap of (priority, seq, key)
        self.finished: list = []         # (key, result) not yet returned by step()
        self.running = 0                 # worker loops on the pool
        self.error: BaseException | None = None
        self._seq = 0
        self._cv = threading.Condition()

    def add(self, key, priority, fn, *args, deps=()) -> None:
        """Task ``fn(*args)``, startable when every pending key of ``deps`` is done."""
        with self._cv:
            left = 0
            for d in set(deps):
                task = self.pending.get(d)
                if task is not None:
                    task[3].append(key)
                    left += 1
            self.pending[key] = [fn, args, left, [], priority]
            if left == 0:
                self._push(key)
                self._spawn()

    def _push(self, key) -> None:
        self._seq += 1
        heapq.heappush(self.ready, (self.pending[key][4], self._seq, key))

    def _spawn(self) -> None:
        """Start worker loops for the ready tasks, up to ``workers`` (lock held)."""
        while self.pool is not None and self.error is None and self.ready \
                and self.running < self.workers:
            self.running += 1
            self.pool.submit(self._worker)

    def set_workers(self, n: int) -> None:
        """At most ``n`` tasks at once from now on (a worker beyond it stops after its task;
        at most the pool's size)."""
        with self._cv:
            self.workers = max(1, n)
            self._spawn()

    def busy(self) -> bool:
        """Whether a task is pending (ready, running or waiting on others) or finished but
        not yet returned by :meth:`step`."""
        with self._cv:
            return bool(self.pending or self.finished)

    def _finish(self, key, res) -> None:
        """Task ``key`` is done (lock held): release its dependents."""
        for k in self.pending.pop(key)[3]:
            task = self.pending[k]
            task[2] -= 1
            if task[2] == 0:
                self._push(k)
        self.finished.append((key, res))

    def _worker(self) -> None:
        """One worker loop: run the first ready task, then the next, until none is ready."""
        with self._cv:
            while True:
                if not self.ready or self.error is not None or self.running > self.workers:
                    self.running -= 1
                    self._cv.notify_all()
                    return
                _, _, key = heapq.heappop(self.ready)
                fn, args = self.pending[key][:2]
                self._cv.release()
                try:
                    res, err = fn(*args), None
                except BaseException as e:          # handed to step(), raised there
                    res, err = None, e
                finally:
                    self._cv.acquire()
                if err is not None:
                    self.error = self.error or err
                    continue
                self._finish(key, res)
                self._spawn()
                self._cv.notify_all()

    def step(self) -> list:
        """Wait until at least one task has finished and return ``[(key, result), ...]`` of
        those finished since the last call; a task's exception is raised here. Without a
        pool: run the first ready task now."""
        if self.pool is None:
            _, _, key = heapq.heappop(self.ready)
            fn, args = self.pending[key][:2]
            res = fn(*args)
            self._finish(key, res)
            out, self.finished = self.finished, []
            return out
        with self._cv:
            while not self.finished and self.error is None:
                if not self.running and not self.ready:
                    raise RuntimeError("wavefront: no task is ready or running (a "
                                       "dependency cycle)")
                self._cv.wait()
            if self.error is not None:
                raise self.error
            out, self.finished = self.finished, []
            return out

    def drain(self) -> None:
        """Stop starting tasks and wait for the running ones (after an error: they write
        into the run's buffers)."""
        with self._cv:
            self.ready.clear()
            while self.running:
                self._cv.wait()
