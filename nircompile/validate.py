"""``nircompile validate MODEL --data FRAMES -o OUTDIR [--workers N] [--ray ADDRESS]``.

Compiles the model once (the loihi2-sim pipeline: fold, lower, quantize), then simulates every
frame bit-accurately and compares it with the float model, as ``--target loihi2-sim`` does for
one input. FRAMES is an ``.npy`` of ``[N, C, H, W]`` frames (names ``frame-00000`` ...) or a
directory of ``.npy`` frames ``[C, H, W]`` (names: file stems).

Work is spread over ``--workers`` local processes (``concurrent.futures``, spawned) or over a
Ray cluster with ``--ray ADDRESS`` (``auto``: the cluster ``ray start`` runs here; ``local``: a
Ray instance started for this run; already initialised in this process: that one). Each
worker builds the simulator once and takes one frame at a time.

Resume: every finished frame is appended to ``OUTDIR/frames.jsonl`` at once (first line: a
fingerprint of the model file, the frame set and the options); a rerun with the same
fingerprint skips the frames it holds, a different one is refused unless ``--restart``.
At the end ``OUTDIR/validation.json`` (per-frame records, aggregate mean/min/max/percentiles,
the worst frames by name) and ``OUTDIR/validation.csv`` (one row per frame) are written
atomically. ``--save-outputs`` also writes ``OUTDIR/outputs/NAME.npz`` per frame (the output
populations' spikes), from which task metrics are computed (the detector example decodes its
boxes from them). Exit codes as the compile command (2 bad input, 130 interrupted).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import os
import pickle
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np

from . import __version__
from .api import load_model
from .data import as_float_frames, frame_names
from .errors import MissingDependency, OptionError, UserError
from .options import CompileOptions
from .outputs import json_text, replace_file
from .passes.pipelines import PipelineConfig
from .targets import VALIDATE_SIMULATOR as SIMULATOR, VALIDATE_TARGET

#: the options of the loihi2-sim target that validate takes (its runs write no spike files,
#: IR dumps or energy model, cannot stop the passes, and gate nothing per frame)
OPTIONS = tuple(o for o in VALIDATE_TARGET.accepts if o.name not in (
    "save_spikes", "dump_ir", "stop_after", "firing_rates", "parity_threshold"))
JOURNAL = "frames.jsonl"
OUTPUTS = "outputs"
METRICS = ("agreement", "min_layer_agreement", "agreement_groupnorm", "output_rate_mae",
           "keypoint_f1", "firing_rate", "synaptic_events", "seconds")
PERCENTILES = (5, 25, 50, 75, 95)
WORST = 10


# ------------------------------------------------------------------------------ frames
class FrameSet:
    """Frames by name, read on use (an ``.npy`` stack is memory-mapped)."""

    def __init__(self, path: str | Path, shape: tuple[int, ...]):
        self.path = Path(path)
        try:
            self.names, self._src = frame_names(self.path)
        except ValueError as exc:
            raise UserError(f"frames file {self.path} is not a readable .npy array ({exc}); "
                            "save [N, C, H, W] frames with numpy.save") from exc
        self.shape = tuple(shape)
        self._stack = None
        if not self.path.is_dir():
            self._stack = np.load(self.path, mmap_mode="r", allow_pickle=False)
            if tuple(self._stack.shape[1:]) != self.shape:
                raise UserError(f"frames file {self.path} has shape {list(self._stack.shape)}; "
                                f"the model needs [N, {', '.join(map(str, self.shape))}]")
        if len(set(self.names)) != len(self.names):
            raise UserError(f"frame names in {self.path} repeat; give each file its own name")

    def __len__(self) -> int:
        return len(self.names)

    def frame(self, i: int) -> np.ndarray:
        if self._stack is not None:
            a = np.array(self._stack[i])
            what = f"frame {i} of {self.path}"
        else:
            p = self._src[i]
            try:
                a = np.load(p, allow_pickle=False)
            except (ValueError, OSError, EOFError) as exc:
                raise UserError(f"frame file {p} is not a readable .npy array ({exc})") from exc
            what = f"frame file {p}"
            if a.ndim == len(self.shape) + 1 and a.shape[0] == 1:
                a = a[0]
            if tuple(a.shape) != self.shape:
                raise UserError(f"{what} has shape {list(a.shape)}; the model needs "
                                f"[{', '.join(map(str, self.shape))}]")
        return as_float_frames(a, what)

    def fingerprint(self) -> dict:
        if self._stack is not None:
            st = self.path.stat()
            return {"path": str(self.path.resolve()), "bytes": st.st_size,
                    "frames": len(self)}
        return {"path": str(self.path.resolve()), "frames": len(self),
                "names": hashlib.sha256("\n".join(self.names).encode()).hexdigest()}


# ------------------------------------------------------------------------------ workers
_WORKER = {}


def _init_worker(payload: bytes, threads: int) -> None:
    import torch
    torch.set_num_threads(max(1, threads))
    qgraph, graph, folded, T, schedule, device, keep = pickle.loads(payload)
    _WORKER["sim"] = SIMULATOR(qgraph, graph, folded, T, schedule, device)
    _WORKER["keep"] = keep


def _run_frame(x: np.ndarray) -> dict:
    return _WORKER["sim"].run(x, keep_outputs=_WORKER["keep"])


class _Serial:
    """In-process frames (``--workers 1``), with ``threads`` torch threads meanwhile."""

    def __init__(self, payload: bytes, threads: int):
        import torch
        qgraph, graph, folded, T, schedule, device, self.keep = pickle.loads(payload)
        self.sim = SIMULATOR(qgraph, graph, folded, T, schedule, device)
        self.torch, self.threads, self.saved = torch, threads, torch.get_num_threads()

    def map(self, items, on_done):
        self.torch.set_num_threads(self.threads)
        try:
            for key, x in items:
                on_done(key, self.sim.run(x, keep_outputs=self.keep))
        finally:
            self.torch.set_num_threads(self.saved)

    def close(self):
        pass


class _Processes:
    """``--workers N`` local processes (spawned: no forked torch thread pools)."""

    def __init__(self, payload: bytes, workers: int, threads: int):
        import multiprocessing as mp
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                        initializer=_init_worker, initargs=(payload, threads))
        self.workers = workers

    def map(self, items, on_done):
        items = iter(items)
        pending = {}

        def submit():
            for key, x in items:
                pending[self.pool.submit(_run_frame, x)] = key
                return True
            return False

        for _ in range(2 * self.workers):
            if not submit():
                break
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                key = pending.pop(f)
                on_done(key, f.result())
                submit()

    def close(self):
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Ray:
    """Frames on Ray actors, each holding one simulator (the compiled graphs are put in the
    object store once)."""

    def __init__(self, payload: bytes, address: str, workers: int, threads: int = 1):
        try:
            import ray
        except ImportError as exc:
            raise MissingDependency("--ray needs Ray: pip install 'nircompile[ray]'") from exc
        self.ray = ray
        self.started = False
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
        n = max(1, workers)

        @ray.remote(num_cpus=1)
        class FrameActor:
            def __init__(self, payload):
                _init_worker(payload, threads)

            def run(self, x):
                return _run_frame(x)

        ref = ray.put(payload)
        self.actors = [FrameActor.remote(ref) for _ in range(n)]

    def map(self, items, on_done):
        ray = self.ray
        items = iter(items)
        pending, idle = {}, list(self.actors)

        def submit(actor):
            for key, x in items:
                pending[actor.run.remote(x)] = (key, actor)
                return True
            return False

        while idle and submit(idle.pop()):
            pass
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            key, actor = pending.pop(ref)
            on_done(key, ray.get(ref))
            submit(actor)

    def close(self):
        for a in self.actors:
            self.ray.kill(a)
        if self.started:
            self.ray.shutdown()


def _write_outputs(path: Path, outputs: dict) -> None:
    """``OUTDIR/outputs/NAME.npz`` (written aside, then moved into place)."""
    from .outputs import write_npz
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    write_npz(tmp, outputs)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------ journal
def _read_journal(path: Path, fingerprint: str, restart: bool) -> dict[str, dict]:
    """Records of finished frames by name (an unfinished last line is ignored)."""
    if not path.is_file() or restart:
        return {}
    lines = path.read_text().splitlines()
    if not lines:
        return {}
    try:
        head = json.loads(lines[0])
    except ValueError:
        head = {}
    if head.get("fingerprint") != fingerprint:
        raise UserError(f"{path} holds frames of another model, frame set or options; pass "
                        "--restart to discard them, or choose another -o/--outdir")
    done = {}
    for line in lines[1:]:
        try:
            rec = json.loads(line)
        except ValueError:
            continue   # a line cut short by an interruption
        if isinstance(rec, dict) and "name" in rec:
            done[rec["name"]] = rec
    return done


def _summary(values) -> dict:
    v = np.asarray([x for x in values if x is not None], np.float64)
    if not len(v):
        return {"frames": 0}
    out = {"frames": int(len(v)), "mean": float(v.mean()), "min": float(v.min()),
           "max": float(v.max())}
    for q, val in zip(PERCENTILES, np.percentile(v, PERCENTILES)):
        out[f"p{q}"] = float(val)
    return out


def aggregate(records: list[dict]) -> dict:
    """Mean, min, max and percentiles (:data:`PERCENTILES`) of every metric over frames."""
    return {m: _summary(r.get(m) for r in records) for m in METRICS}


def worst_frames(records: list[dict], n: int = WORST) -> list[dict]:
    """The ``n`` frames of lowest ``agreement`` (ties by name)."""
    rows = sorted((r for r in records if r.get("agreement") is not None),
                  key=lambda r: (r["agreement"], r["name"]))[:n]
    return [{k: r.get(k) for k in ("name", "index", "agreement", "min_layer_agreement",
                                   "worst_layer", "keypoint_f1")} for r in rows]


def _csv_text(records: list[dict]) -> str:
    cols = ["index", "name", *METRICS, "worst_layer"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({c: ("" if r.get(c) is None else r.get(c)) for c in cols})
    return buf.getvalue()


# ------------------------------------------------------------------------------ run
def _options(args) -> CompileOptions:
    ns = {k: v for k, v in vars(args).items() if k in CompileOptions.names()}
    ns.update(target="loihi2-sim", outdir=None)
    return CompileOptions(**ns)


def _fingerprint(args, opts: CompileOptions, frames: FrameSet, T: int) -> str:
    h = hashlib.sha256()
    model = Path(args.model)
    with open(model, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    if opts.calib:
        h.update(Path(opts.calib).read_bytes())
    keys = ("arch", "arch_kwargs", "input_shape", "profile", "gn_estimator", "quant_mode",
            "input_bits", "schedule", "maxpool_currents")
    h.update(json.dumps({"options": {k: getattr(opts, k) for k in keys}, "timesteps": T,
                         "save_outputs": bool(args.save_outputs),
                         "frames": frames.fingerprint()}, sort_keys=True,
                        default=str).encode())
    return h.hexdigest()


def run_validate(args, console=None) -> dict:
    """The validation run of parsed ``args``; returns the validation.json dict."""
    from .api import _timesteps, frames_from
    from .passes.pipelines import compile_graph
    from .reports.progress import make_progress
    t_start = time.perf_counter()
    if args.workers < 1 or args.workers > 256:
        raise OptionError("workers", args.workers, "is out of range; use 1..256")
    if args.threads is not None and not 1 <= args.threads <= 256:
        raise OptionError("threads", args.threads, "is out of range; use 1..256")
    threads = args.threads or max(1, (os.cpu_count() or 1) // args.workers)
    opts = _options(args).check()
    loaded = load_model(args.model, opts)
    T = _timesteps(opts, loaded)
    frames = FrameSet(args.data, tuple(loaded.input_shape))
    fp = _fingerprint(args, opts, frames, T)
    outdir = Path(args.outdir)
    journal = outdir / JOURNAL
    done = _read_journal(journal, fp, args.restart)
    todo = [i for i, n in enumerate(frames.names) if n not in done]
    calib = frames_from(opts.calib, frames.shape, "calibration")[0] if opts.calib else None
    t0 = time.perf_counter()
    comp = compile_graph(loaded.graph, calib=calib, x_default=frames.frame(0)[None],
                         timesteps=T, config=PipelineConfig.from_options(
                             opts, flow=SIMULATOR.flow(opts)), console=console)
    compile_s = time.perf_counter() - t0
    warnings = list(comp.warnings)
    if calib is None:
        warnings.append("no --calib given: the model was calibrated on the first frame of "
                        "--data, which is then also validated (not held out)")
    payload = pickle.dumps((comp.graph, loaded.graph, comp.folded_graph, T, opts.schedule,
                            opts.device, bool(args.save_outputs)),
                           protocol=pickle.HIGHEST_PROTOCOL)
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        mode = "a" if done else "w"
        fh = open(journal, mode)
    except OSError as exc:
        raise OptionError("outdir", str(outdir), f"cannot be written ({exc.strerror or exc})"
                          "; choose another directory") from exc
    if mode == "w":
        fh.write(json.dumps({"fingerprint": fp, "model": loaded.source}) + "\n")
        fh.flush()
    backend = (f"ray {args.ray}" if args.ray else
               f"{args.workers} local process(es)" if args.workers > 1 else "in-process")
    t_sim, new = time.perf_counter(), []
    if todo:
        if args.ray:
            pool = _Ray(payload, args.ray, args.workers, args.threads or 1)
        elif args.workers > 1:
            pool = _Processes(payload, args.workers, threads)
        else:
            pool = _Serial(payload, threads)
        bar = make_progress(console, rate_unit="frames")
        try:
            with bar:
                task = bar.add_task(f"validate ({backend})", total=len(frames),
                                    completed=len(done), rate="-")

                def on_done(i, rec):
                    outputs = rec.pop("outputs", None)
                    if outputs is not None:   # before the journal line: a done frame has it
                        _write_outputs(outdir / OUTPUTS / f"{frames.names[i]}.npz", outputs)
                    rec = {"index": i, "name": frames.names[i], **rec}
                    fh.write(json.dumps(rec, sort_keys=True) + "\n")
                    fh.flush()
                    done[rec["name"]] = rec
                    new.append(rec)
                    rate = len(new) / max(time.perf_counter() - t_sim, 1e-9)
                    bar.update(task, advance=1, rate=f"{rate:.2f}")

                pool.map(((i, frames.frame(i)) for i in todo), on_done)
        finally:
            fh.close()
            pool.close()
    else:
        fh.close()
    sim_s = time.perf_counter() - t_sim
    records = sorted(done.values(), key=lambda r: r["index"])
    doc = {
        "tool": {"name": "nircompile", "version": __version__},
        "command": "validate",
        "model": loaded.source,
        "data": {"path": str(frames.path), "frames": len(frames)},
        "timesteps": T,
        "schedule": opts.schedule,
        "options": {k: getattr(opts, k) for k in ("profile", "gn_estimator", "quant_mode",
                                                   "input_bits", "calib", "maxpool_currents",
                                                   "strict")},
        "calibration": comp.report["calibration"],
        "quantization_fidelity": ((comp.report.get("quantization") or {}).get("fidelity")
                                  or {}).get("summary"),
        "metrics": {
            "agreement": "mean per-layer spike agreement vs the folded float model "
                         "(the loihi2-sim parity verdict basis)",
            "min_layer_agreement": "agreement of the frame's worst layer",
            "agreement_groupnorm": "mean per-layer agreement vs the traced float model "
                                   "(original GroupNorm)",
            "output_rate_mae": "mean |rate_float - rate_sim| of the output populations",
            "keypoint_f1": "keypoint peak agreement F1 (models with a keypoint head)",
            "firing_rate": "spikes / neuron / step over all populations",
            "synaptic_events": "binary synaptic events of the frame",
            "seconds": "wall time of the frame in its worker"},
        "aggregate": aggregate(records),
        "worst_frames": worst_frames(records),
        "frames": records,
        "run": {"backend": backend, "workers": args.workers,
                "threads_per_worker": (args.threads or 1) if args.ray else threads,
                "frames_resumed": len(done) -
                len(new), "frames_simulated": len(new), "compile_s": round(compile_s, 3),
                "simulate_s": round(sim_s, 3),
                "frames_per_second": round(len(new) / sim_s, 4) if new and sim_s else None,
                "total_s": round(time.perf_counter() - t_start, 3)},
        "warnings": warnings,
    }
    if args.save_outputs:
        doc["outputs"] = {"files": f"{OUTPUTS}/NAME.npz",
                          "content": "output population -> uint8 spikes [T, 1, ...]"}
    # OUTDIR is resumable (the journal and outputs/ stay), so it is updated file by file,
    # each file all or nothing
    replace_file(outdir / "validation.json", json_text(doc))
    replace_file(outdir / "validation.csv", _csv_text(records))
    return doc
