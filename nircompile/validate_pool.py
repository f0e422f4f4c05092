"""Where ``nircompile validate`` simulates its frames: in-process, in local worker processes
or on Ray actors.

The parent compiles once and builds one simulator (lowering and the engine's method timing
happen there, once); what the workers get is the *compiled* network: the lowered network,
the engine's method choice, the float graphs the parity compares with, the timesteps and
schedule (:func:`payload`), never the model file. Workers start once per run, build their
simulator from that payload without timing anything, and then take a stream of frames:
each worker holds up to :data:`IN_FLIGHT` frames, so it never waits for the parent.

Start-up is never waited for: :meth:`Processes.load` / :meth:`Ray.load` send the payload
and return at once, each worker is sent its first :data:`IN_FLIGHT` frames at once (they
wait in its queue while it builds), and for as long as some worker is not ready the parent
takes the next frame of the same stream itself, on its own simulator, with the torch
threads the workers not yet ready leave idle (:meth:`_Stream._spare`: their cores less the
one each keeps busy while it starts, at least 1), one frame at a time, checking readiness
between frames. Once every worker is ready the parent simulates nothing more
(no core runs two simulations). Every frame is simulated exactly once, by exactly one
simulator, and every simulator gives the same record (each method is exact), so the
results are those of one worker whoever simulated a frame.

Local workers (:func:`worker_main`, a fresh interpreter each) die with their parent whatever kills
it: ``PR_SET_PDEATHSIG`` (SIGKILL, Linux, via ``prctl``), a watchdog thread that exits when
the parent's end of the frame pipe closes (every platform) and a check of the parent pid
right after start. They ignore SIGINT: a Ctrl-C in the terminal reaches the whole process
group, and only the parent handles it (one line, exit 130), stopping every worker.

:attr:`Processes.startup` / :attr:`Ray.startup`, one dict per worker (``worker_startup`` in
validation.json): ``started_s`` (from the pool's start, before the model was loaded, to the
worker being ready: its simulator built), ``waited_s`` (from the payload being sent, at the
end of the compile, to the worker being ready: the time its cores did not simulate for the
run after the compile; the parent simulated frames meanwhile), ``import_s`` (the worker's
imports), ``build_s`` (its simulator built from the payload), ``frames`` (frames it
simulated); Ray also ``ray_init_s``. :attr:`frames_while_waiting`: the frames the parent
simulated itself while some worker was not ready.
"""

from __future__ import annotations

import logging
import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import deque

from .api import resolve
from .errors import MissingDependency, OptionError

SIMULATOR = "nircompile.backends.loihi2_sim.frames:FrameSimulator"
#: frames sent ahead to each worker (one simulated, the next waiting)
IN_FLIGHT = 2
#: a local worker's command: the boot time taken first (its imports are timed from it),
#: SIGINT ignored before anything else is imported (a Ctrl-C during the imports prints
#: nothing), then :func:`worker_main`
_WORKER_BOOT = ("import time; t = time.time(); import signal, sys; "
                "signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "from nircompile.validate_pool import worker_main; worker_main(sys.argv[1:], t)")


def payload(sim, graph, folded, T: int, schedule: str, device: str, keep: bool) -> bytes:
    """The compiled network a worker needs, pickled once (see the module docstring)."""
    return pickle.dumps({"net": sim.net, "methods": sim.methods(), "graph": graph,
                         "folded": folded, "T": T, "schedule": schedule, "device": device,
                         "keep": keep}, protocol=pickle.HIGHEST_PROTOCOL)


def simulator_from(blob: bytes):
    d = pickle.loads(blob)
    sim = resolve(SIMULATOR)(None, d["graph"], d["folded"], d["T"], d["schedule"],
                             d["device"], net=d["net"], methods=d["methods"])
    return sim, d["keep"]


class Serial:
    """Frames in this process on the parent's simulator: :meth:`map` for ``--workers 1``
    (``threads`` torch threads meanwhile), :meth:`run` for one frame of a pool's stream
    while its workers start."""

    def __init__(self, sim, keep: bool, threads: int):
        import torch
        self.sim, self.keep, self.threads = sim, keep, threads
        self.torch, self.saved = torch, torch.get_num_threads()
        self.startup = []
        self.frames_while_waiting = 0

    def map(self, items, on_done):
        self.torch.set_num_threads(self.threads)
        try:
            for key, x in items:
                on_done(key, self.sim.run(x, keep_outputs=self.keep))
        finally:
            self.torch.set_num_threads(self.saved)

    def run(self, x, threads: int) -> dict:
        """One frame's record, simulated on ``threads`` torch threads (at least 1, at most
        the machine's cores)."""
        self.torch.set_num_threads(max(1, min(threads, os.cpu_count() or 1)))
        try:
            return self.sim.run(x, keep_outputs=self.keep)
        finally:
            self.torch.set_num_threads(self.saved)

    def close(self):
        pass


class WorkerError(RuntimeError):
    """A worker process failed or died (an internal error: the journal keeps the frames
    finished so far)."""


class _Stream:
    """The frame stream of a pool: workers take :data:`IN_FLIGHT` frames each, the parent
    takes frames itself while some worker is not ready (the module docstring). A pool
    provides ``_n`` (workers), ``threads`` (torch threads per worker), ``_feed(k, items)``
    (top worker ``k`` up to :data:`IN_FLIGHT` frames), ``_busy()`` (some frame is out) and
    ``_events(items, on_done, block)`` (handle what the workers reported: readiness,
    finished frames, failures; ``block``: wait for at least one report)."""

    def _begin(self, local: Serial) -> None:
        self.local, self.ready = local, [False] * self._n
        self.frames = [0] * self._n
        self.frames_while_waiting = 0
        self._t_load = time.time()
        self.startup = [None] * self._n

    def _ready(self, k: int, info: dict) -> None:
        """Worker ``k`` reported ready at wall time ``info["ready_at"]``."""
        at = info.pop("ready_at")
        self.ready[k] = True
        self.startup[k] = {"started_s": round(at - self._t0, 3),
                           "waited_s": round(max(0.0, at - self._t_load), 3), **info}

    def _spare(self, waiting: int) -> int:
        """The parent's torch threads beside ``waiting`` workers that are not ready: their
        cores less the one each keeps busy while it starts (imports and the simulator build
        run on one thread), at least 1. Measured on 2 cores (shipped detector, T = 8)
        beside two busy single-thread processes, alternating: two parent threads 0.8-20.7 s
        a frame (parallel regions end at a barrier: a thread the scheduler parks holds the
        others), one thread 0.31-0.34 s."""
        return max(1, waiting * (self.threads - 1))

    def map(self, items, on_done):
        items = iter(items)
        for k in range(self._n):
            self._feed(k, items)
        while True:
            self._events(items, on_done, block=False)
            waiting = self._n - sum(self.ready)
            if waiting:
                nxt = next(items, None)
                if nxt is not None:
                    key, x = nxt
                    on_done(key, self.local.run(x, threads=self._spare(waiting)))
                    self.frames_while_waiting += 1
                    continue
            if not self._busy():
                break
            self._events(items, on_done, block=True)
        for k, s in enumerate(self.startup):
            if s is not None:
                s["frames"] = self.frames[k]
        # a worker that was given no frame and is not ready yet is not waited for
        self.startup = [s for s in self.startup if s is not None]


class _Sender:
    """One worker's outgoing pipe, written by a thread of its own, in order: the parent
    never blocks on a worker that does not read yet (still importing)."""

    def __init__(self, conn):
        self.conn, self.q = conn, queue.SimpleQueue()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def send(self, data: bytes) -> None:
        self.q.put(data)

    def stop(self) -> None:
        self.q.put(None)

    def _loop(self):
        while True:
            data = self.q.get()
            if data is None:
                return
            try:
                self.conn.send_bytes(data)
            except OSError:         # the worker is gone: its result pipe says how
                return


class Processes(_Stream):
    """``--workers N`` local processes, started once, fed frames over pipes."""

    def __init__(self, workers: int, threads: int):
        """Start the processes (they import while the parent compiles); :meth:`load` then
        hands them the compiled network."""
        from multiprocessing.connection import Connection
        self.procs, self.conns, self.senders, self.startup = [], [], [], []
        self.threads, self._n, self.frames_while_waiting = threads, workers, 0
        self._t0 = time.time()
        try:
            for _ in range(workers):
                to_r, to_w = os.pipe()          # parent -> worker: payload, frames
                from_r, from_w = os.pipe()      # worker -> parent: results
                proc = subprocess.Popen(
                    [sys.executable, "-c", _WORKER_BOOT, str(to_r), str(from_w),
                     str(os.getpid()), str(threads)],
                    pass_fds=(to_r, from_w), stdin=subprocess.DEVNULL)
                os.close(to_r)
                os.close(from_w)
                self.procs.append(proc)
                self.conns.append((Connection(to_w, readable=False),
                                   Connection(from_r, writable=False)))
                self.senders.append(_Sender(self.conns[-1][0]))
        except BaseException:
            self.close()
            raise

    def load(self, blob: bytes, local: Serial) -> None:
        """Send every worker the compiled network (without waiting for anything); until a
        worker is ready, ``local`` (the parent's simulator) takes frames in :meth:`map`."""
        self._begin(local)
        self.pending = [deque() for _ in range(self._n)]
        self._by_conn = {recv: k for k, (_, recv) in enumerate(self.conns)}
        for s in self.senders:
            s.send(blob)

    def _feed(self, k, items):
        while len(self.pending[k]) < IN_FLIGHT:
            nxt = next(items, None)
            if nxt is None:
                return
            key, x = nxt
            self.senders[k].send(pickle.dumps(("frame", key, x),
                                              protocol=pickle.HIGHEST_PROTOCOL))
            self.pending[k].append(key)

    def _busy(self):
        return any(self.pending)

    def _recv(self, k: int):
        try:
            return pickle.loads(self.conns[k][1].recv_bytes())
        except (EOFError, OSError):
            code = self.procs[k].wait()
            raise WorkerError(f"validate worker {k} died (exit code {code})") from None

    def _events(self, items, on_done, block):
        from multiprocessing.connection import wait
        timeout = None if block else 0
        while True:
            conns = [recv for recv, k in self._by_conn.items()
                     if not self.ready[k] or self.pending[k]]
            got = wait(conns, timeout) if conns else []
            if not got:
                return
            for c in got:
                k = self._by_conn[c]
                msg = self._recv(k)
                if msg[0] == "ready":
                    self._ready(k, msg[1])
                elif msg[0] == "done":
                    on_done(self.pending[k].popleft(), msg[2])
                    self.frames[k] += 1
                    self._feed(k, items)
                else:
                    what = "failed" if self.ready[k] else "failed to start"
                    raise WorkerError(f"validate worker {k} {what}: {msg[-1]}")
            timeout = 0

    def close(self):
        for s in self.senders:
            s.stop()
        for p in self.procs:        # a worker mid-frame does not wait for its end
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait()
        for s in self.senders:      # each ends on its sentinel or on the closed pipe
            s.thread.join(timeout=10)
        for k, (send, recv) in enumerate(self.conns):
            busy = k < len(self.senders) and self.senders[k].thread.is_alive()
            for c in ((recv,) if busy else (send, recv)):   # never close under a writer
                try:
                    c.close()
                except OSError:
                    pass
        self.conns, self.procs, self.senders = [], [], []


class Ray(_Stream):
    """Frames on Ray actors, each building its simulator once from the payload (put in the
    object store once), then taking up to :data:`IN_FLIGHT` frames at a time (an actor runs
    its calls in order: the frames sent before it is ready wait behind its build)."""

    def __init__(self, address: str, workers: int, threads: int = 1):
        """Connect to (or start) Ray and create the actors (they import while the parent
        compiles); :meth:`load` then hands them the compiled network."""
        try:
            import ray
        except ImportError as exc:
            raise MissingDependency("--ray needs Ray: pip install 'nircompile[ray]'") from exc
        self.ray, self.started, self.actors, self.startup = ray, False, [], []
        self.threads, self._n, self.frames_while_waiting = threads, max(1, workers), 0
        self._t0 = time.time()
        if not ray.is_initialized():
            # ray.init (on the main thread) replaces the SIGTERM handler with its own exit;
            # the caller's (validate's: exit 143, workers stopped, one line) is put back
            on_term = (signal.getsignal(signal.SIGTERM)
                       if threading.current_thread() is threading.main_thread() else None)
            try:
                if address == "local":
                    ray.init(num_cpus=max(1, workers), include_dashboard=False,
                             log_to_driver=False, logging_level=logging.WARNING)
                else:
                    ray.init(address=address, log_to_driver=False,
                             logging_level=logging.WARNING)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise OptionError("ray", address, f"is not a reachable Ray cluster ({exc}); "
                                  "start one with `ray start --head`, or use local") from exc
            finally:
                if on_term is not None:
                    signal.signal(signal.SIGTERM, on_term)
            self.started = True
        self._init_s = time.time() - self._t0

        @ray.remote(num_cpus=1)
        class FrameActor:
            def __init__(self):
                t0 = time.perf_counter()
                resolve(SIMULATOR)
                self.import_s = round(time.perf_counter() - t0, 3)

            def load(self, ref):
                info, self.sim, self.keep = _build(ref, threads)
                return {**info, "import_s": self.import_s, "ready_at": time.time()}

            def run(self, x):
                return self.sim.run(x, keep_outputs=self.keep)

        try:
            self.actors = [FrameActor.remote() for _ in range(self._n)]
        except BaseException:
            self.close()
            raise

    def load(self, blob: bytes, local: Serial) -> None:
        """Put the compiled network in the object store once and start every actor's build
        from it (without waiting); until an actor is ready, ``local`` (the parent's
        simulator) takes frames in :meth:`map`."""
        self._begin(local)
        self.pending = {}               # run ref -> (frame key, actor index)
        try:
            ref = self.ray.put(blob)
            self.loading = {a.load.remote(ref): k for k, a in enumerate(self.actors)}
        except BaseException:
            self.close()
            raise
        self._load_ref = {k: r for r, k in self.loading.items()}

    def _feed(self, k, items):
        n = sum(1 for _, a in self.pending.values() if a == k)
        while n < IN_FLIGHT:
            nxt = next(items, None)
            if nxt is None:
                return
            self.pending[self.actors[k].run.remote(nxt[1])] = (nxt[0], k)
            n += 1

    def _busy(self):
        return bool(self.pending)

    def _loaded(self, k: int) -> None:
        """Actor ``k``'s build finished: ready, or its failure raised as Ray reports it."""
        ref = self._load_ref[k]
        self.loading.pop(ref, None)
        self._ready(k, {**self.ray.get(ref), "ray_init_s": round(self._init_s, 3)})

    def _events(self, items, on_done, block):
        ray = self.ray
        refs = [*self.loading, *self.pending]
        if not refs:
            return
        if block:
            ray.wait(refs, num_returns=1)
        done, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        for ref in done:                # builds first: an actor's frames follow its build
            if ref in self.loading:
                self._loaded(self.loading[ref])
        for ref in done:
            if ref in self.pending:
                key, k = self.pending.pop(ref)
                if not self.ready[k]:
                    self._loaded(k)
                on_done(key, ray.get(ref))
                self.frames[k] += 1
                self._feed(k, items)

    def close(self):
        for a in self.actors:
            try:
                self.ray.kill(a)
            except Exception:       # an actor already gone: nothing to stop
                pass
        self.actors = []
        if self.started:
            self.ray.shutdown()
            self.started = False


# ------------------------------------------------------------------------------ worker side
def _build(blob: bytes, threads: int):
    """``(timings, simulator, keep_outputs)`` of a worker."""
    t0 = time.perf_counter()
    import torch
    torch.set_num_threads(max(1, threads))
    t1 = time.perf_counter()
    sim, keep = simulator_from(blob)
    return ({"import_s": round(t1 - t0, 3), "build_s": round(time.perf_counter() - t1, 3)},
            sim, keep)


def _die_with_parent(parent: int) -> None:
    """SIGKILL when the parent dies (Linux), and exit now if it already has."""
    if sys.platform.startswith("linux"):
        import ctypes
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:
        os._exit(1)


def worker_main(argv, t_boot: float | None = None) -> None:
    """A local worker: payload, then frames until the pipe closes (see module docstring);
    ``t_boot``: the wall time its interpreter began the boot command (imports timed from
    it)."""
    from multiprocessing.connection import Connection
    t_boot = time.time() if t_boot is None else t_boot
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    rfd, wfd, parent, threads = (int(a) for a in argv)
    _die_with_parent(parent)
    recv, send = Connection(rfd, writable=False), Connection(wfd, readable=False)
    inbox: queue.Queue = queue.Queue()

    def reader():               # the watchdog: the parent's end closed -> exit at once
        try:
            while True:
                inbox.put(recv.recv_bytes())
        except (EOFError, OSError):
            os._exit(0)

    threading.Thread(target=reader, daemon=True).start()
    try:
        resolve(SIMULATOR)          # the imports, while the parent compiles
        import_s = round(time.time() - t_boot, 3)
        info, sim, keep = _build(inbox.get(), threads)
        info.update(import_s=import_s, ready_at=time.time())
        send.send_bytes(pickle.dumps(("ready", info)))
        while True:
            kind, key, x = pickle.loads(inbox.get())
            rec = sim.run(x, keep_outputs=keep)
            send.send_bytes(pickle.dumps(("done", key, rec), protocol=pickle.HIGHEST_PROTOCOL))
    except (EOFError, OSError, BrokenPipeError):
        os._exit(0)
    except BaseException as exc:    # reported to the parent, which fails the run
        try:
            send.send_bytes(pickle.dumps(("error", f"{type(exc).__name__}: {exc}")))
        except OSError:
            pass
        os._exit(1)


if __name__ == "__main__":
    worker_main(sys.argv[1:])
