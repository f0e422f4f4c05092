"""Where ``nircompile validate`` simulates its frames: in-process, in local worker processes
or on Ray actors.

The parent compiles once and builds one simulator (lowering and the engine's method timing
happen there, once); what the workers get is the *compiled* network: the lowered network,
the engine's method choice, the float graphs the parity compares with, the timesteps and
schedule (:func:`payload`), never the model file. Workers start once per run, build their
simulator from that payload without timing anything, and then take a stream of frames:
each worker holds up to :data:`IN_FLIGHT` frames, so it never waits for the parent.

Local workers (:func:`worker_main`, a fresh interpreter each) die with their parent whatever kills
it: ``PR_SET_PDEATHSIG`` (SIGKILL, Linux, via ``prctl``), a watchdog thread that exits when
the parent's end of the frame pipe closes (every platform) and a check of the parent pid
right after start. They ignore SIGINT: a Ctrl-C in the terminal reaches the whole process
group, and only the parent handles it (one line, exit 130), stopping every worker.
"""

from __future__ import annotations

import logging
import os
import pickle
import signal
import subprocess
import sys
import threading
import time

from .api import resolve
from .errors import MissingDependency, OptionError

SIMULATOR = "nircompile.backends.loihi2_sim.frames:FrameSimulator"
#: frames sent ahead to each worker (one simulated, the next waiting)
IN_FLIGHT = 2
#: a local worker's command: SIGINT ignored before anything is imported (a Ctrl-C during
#: the imports prints nothing), then :func:`worker_main`
_WORKER_BOOT = ("import signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "from nircompile.validate_pool import worker_main; worker_main(sys.argv[1:])")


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
    """Frames in this process (``--workers 1``) on the parent's simulator, with ``threads``
    torch threads meanwhile."""

    def __init__(self, sim, keep: bool, threads: int):
        import torch
        self.sim, self.keep, self.threads = sim, keep, threads
        self.torch, self.saved = torch, torch.get_num_threads()
        self.startup = []

    def map(self, items, on_done):
        self.torch.set_num_threads(self.threads)
        try:
            for key, x in items:
                on_done(key, self.sim.run(x, keep_outputs=self.keep))
        finally:
            self.torch.set_num_threads(self.saved)

    def close(self):
        pass


class WorkerError(RuntimeError):
    """A worker process failed or died (an internal error: the journal keeps the frames
    finished so far)."""


class Processes:
    """``--workers N`` local processes, started once, fed frames over pipes."""

    def __init__(self, workers: int, threads: int):
        """Start the processes (they import while the parent compiles); :meth:`load` then
        hands them the compiled network."""
        from multiprocessing.connection import Connection
        self.procs, self.conns, self.startup = [], [], []
        self._t0 = time.perf_counter()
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
        except BaseException:
            self.close()
            raise

    def load(self, blob: bytes) -> None:
        """Send every worker the compiled network and wait until each has built its
        simulator; :attr:`startup` per worker: ``started_s`` (process start to ready),
        ``waited_s`` (what the run waited for it after compiling), ``import_s``,
        ``build_s``."""
        t_load = time.perf_counter()
        try:
            for send, _ in self.conns:
                send.send_bytes(blob)
            for k in range(len(self.conns)):
                msg = self._recv(k)
                if msg[0] != "ready":
                    raise WorkerError(f"validate worker {k} failed to start: {msg[-1]}")
                now = time.perf_counter()
                self.startup.append({"started_s": round(now - self._t0, 3),
                                     "waited_s": round(now - t_load, 3), **msg[1]})
        except BaseException:
            self.close()
            raise

    def _recv(self, k: int):
        try:
            return pickle.loads(self.conns[k][1].recv_bytes())
        except (EOFError, OSError):
            code = self.procs[k].wait()
            raise WorkerError(f"validate worker {k} died (exit code {code})") from None

    def map(self, items, on_done):
        from multiprocessing.connection import wait
        items = iter(items)
        pending = {k: [] for k in range(len(self.conns))}

        def feed(k):
            while len(pending[k]) < IN_FLIGHT:
                nxt = next(items, None)
                if nxt is None:
                    return
                key, x = nxt
                self.conns[k][0].send_bytes(pickle.dumps(("frame", key, x),
                                                         protocol=pickle.HIGHEST_PROTOCOL))
                pending[k].append(key)

        for k in pending:
            feed(k)
        by_conn = {self.conns[k][1]: k for k in pending}
        while any(pending.values()):
            ready = wait([c for c, k in by_conn.items() if pending[k]])
            for c in ready:
                k = by_conn[c]
                msg = self._recv(k)
                if msg[0] != "done":
                    raise WorkerError(f"validate worker {k} failed: {msg[-1]}")
                key = pending[k].pop(0)
                on_done(key, msg[2])
                feed(k)

    def close(self):
        for send, recv in self.conns:
            for c in (send, recv):
                try:
                    c.close()
                except OSError:
                    pass
        for p in self.procs:        # a worker mid-frame does not wait for its end
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait()
        self.conns, self.procs = [], []


class Ray:
    """Frames on Ray actors, each building its simulator once from the payload (put in the
    object store once), then taking up to :data:`IN_FLIGHT` frames at a time."""

    def __init__(self, address: str, workers: int, threads: int = 1):
        """Connect to (or start) Ray and create the actors (they import while the parent
        compiles); :meth:`load` then hands them the compiled network."""
        try:
            import ray
        except ImportError as exc:
            raise MissingDependency("--ray needs Ray: pip install 'nircompile[ray]'") from exc
        self.ray, self.started, self.actors, self.startup = ray, False, [], []
        self._t0 = time.perf_counter()
        if not ray.is_initialized():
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
            self.started = True
        self._init_s = time.perf_counter() - self._t0

        @ray.remote(num_cpus=1)
        class FrameActor:
            def __init__(self):
                t0 = time.perf_counter()
                resolve(SIMULATOR)
                self.import_s = round(time.perf_counter() - t0, 3)

            def load(self, ref):
                info, self.sim, self.keep = _build(ref, threads)
                return {**info, "import_s": self.import_s}

            def run(self, x):
                return self.sim.run(x, keep_outputs=self.keep)

        try:
            self.actors = [FrameActor.remote() for _ in range(max(1, workers))]
        except BaseException:
            self.close()
            raise

    def load(self, blob: bytes) -> None:
        """Put the compiled network in the object store once; every actor builds from it."""
        ray, t_load = self.ray, time.perf_counter()
        try:
            ref = ray.put(blob)
            infos = ray.get([a.load.remote(ref) for a in self.actors])
        except BaseException:
            self.close()
            raise
        now = time.perf_counter()
        self.startup = [{"started_s": round(now - self._t0, 3),
                         "waited_s": round(now - t_load, 3),
                         "ray_init_s": round(self._init_s, 3), **i} for i in infos]

    def map(self, items, on_done):
        ray = self.ray
        items = iter(items)
        pending = {}

        def feed(actor):
            n = sum(1 for _, a in pending.values() if a is actor)
            while n < IN_FLIGHT:
                nxt = next(items, None)
                if nxt is None:
                    return
                pending[actor.run.remote(nxt[1])] = (nxt[0], actor)
                n += 1

        for a in self.actors:
            feed(a)
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            key, actor = pending.pop(ref)
            on_done(key, ray.get(ref))
            feed(actor)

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


def worker_main(argv) -> None:
    """A local worker: payload, then frames until the pipe closes (see module docstring)."""
    import queue
    from multiprocessing.connection import Connection
    t_start = time.perf_counter()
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
        t0 = time.perf_counter()
        resolve(SIMULATOR)          # the imports, while the parent compiles
        import_s = round(time.perf_counter() - t0, 3)
        info, sim, keep = _build(inbox.get(), threads)
        info["import_s"] = import_s
        info["process_s"] = round(time.perf_counter() - t_start, 3)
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
