"""``nircompile validate MODEL --data FRAMES -o OUTDIR [--workers N] [--ray ADDRESS]``.

Compiles the model once (the loihi2-sim pipeline: fold, lower, quantize), builds one
simulator (lowering and the engine's method timing done once), then simulates every frame
bit-accurately and compares it with the float model, as ``--target loihi2-sim`` does for one
input. FRAMES is an ``.npy`` of ``[N, C, H, W]`` frames (names ``frame-00000`` ...) or a
directory of ``.npy`` frames ``[C, H, W]`` (names: file stems).

Work is spread over ``--workers`` local processes or over a Ray cluster with ``--ray
ADDRESS`` (``auto``: the cluster ``ray start`` runs here; ``local``: a Ray instance started
for this run; already initialised in this process: that one). Workers are started once per
run, get the compiled network (not the model) and a stream of frames
(:mod:`nircompile.validate_pool`); while some worker is still starting the parent simulates
frames of the same stream itself (``run.frames_while_waiting``; ``run.worker_startup``: per
worker ``started_s``, ``waited_s`` from the end of the compile to ready, ``import_s``,
``build_s``, ``frames``). The results are the same for any worker count.

Resume: every finished frame is appended to ``OUTDIR/frames.jsonl`` at once, a checked
record of the run (:mod:`nircompile.validate_journal`: model, data with a hash of every
frame, options, profile content); a rerun on the same input skips the frames it holds, one
on other input is refused naming the difference, unless ``--restart``. One run per OUTDIR at
a time (``OUTDIR/validate.lock``). At the end ``OUTDIR/validation.json`` (per-frame records,
aggregate mean/min/max/percentiles, the worst frames by name) and ``OUTDIR/validation.csv``
(one row per frame) are written atomically with the user's umask. ``--save-outputs`` also
writes ``OUTDIR/outputs/NAME.npz`` per frame (the output populations' spikes), from which
task metrics are computed (the detector example decodes its boxes from them). Exit codes as
the compile command (2 bad input, 130 interrupted, 143 SIGTERM).
"""

from __future__ import annotations

import csv
import io
import json
import os
import stat
import tempfile
import time
from pathlib import Path
import hashlib

import numpy as np

from . import __version__
from .api import load_model
from .data import as_float_frames, frame_names
from .errors import OptionError, UserError
from .inputs import regular_file
from .options import CompileOptions
from .outputs import current_umask, json_text, replace_file
from .validate_journal import (JOURNAL, OUTPUTS, Journal, Lock, check_outdir, check_resume,
                               escaped, sha256_file)

from .passes.pipelines import PipelineConfig
from .targets import VALIDATE_SIMULATOR as SIMULATOR, VALIDATE_TARGET

#: the options of the loihi2-sim target that validate takes (its runs write no spike files,
#: IR dumps or energy model, cannot stop the passes, and gate nothing per frame)
OPTIONS = tuple(o for o in VALIDATE_TARGET.accepts if o.name not in (
    "save_spikes", "dump_ir", "stop_after", "firing_rates", "parity_threshold"))
METRICS = ("agreement", "min_layer_agreement", "agreement_groupnorm", "output_rate_mae",
           "keypoint_f1", "firing_rate", "synaptic_events", "seconds")
PERCENTILES = (5, 25, 50, 75, 95)
WORST = 10
#: options recorded in the journal header: a resume with another value is refused
HEADER_OPTIONS = ("arch", "arch_kwargs", "input_shape", "gn_estimator", "quant_mode",
                  "input_bits", "schedule", "trust_pickle", "maxpool_currents", "strict")


# ------------------------------------------------------------------------------ frames
def _frame_hash(a: np.ndarray) -> str:
    """SHA-256 of a frame as stored: dtype, shape and bytes."""
    h = hashlib.sha256(f"{a.dtype.str}{list(a.shape)}".encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


class FrameSet:
    """Frames by name, read on use (an ``.npy`` stack is memory-mapped), each with the hash
    of its content (:attr:`hashes`); a frame whose content changed since is refused."""

    def __init__(self, path: str | Path, shape: tuple[int, ...]):
        self.path = Path(path)
        self.shape = tuple(shape)
        self._stack = None
        if not self.path.is_dir():
            regular_file(self.path, "frames file")
            try:
                stack = np.load(self.path, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError, EOFError) as exc:
                raise UserError(f"frames file {escaped(self.path)} is not a readable .npy "
                                f"array ({escaped(exc)}); save [N, C, H, W] frames with "
                                "numpy.save") from None
            if not isinstance(stack, np.ndarray):
                if hasattr(stack, "close"):
                    stack.close()
                raise UserError(f"frames file {escaped(self.path)} is an archive (.npz), not "
                                "one array; save the [N, C, H, W] frames with numpy.save as "
                                ".npy, or a directory of .npy frames")
            if stack.ndim != len(self.shape) + 1 or tuple(stack.shape[1:]) != self.shape:
                raise UserError(f"frames file {escaped(self.path)} has shape "
                                f"{list(stack.shape)}; the model needs "
                                f"[N, {', '.join(map(str, self.shape))}]")
            self._stack = stack
            self.names = [f"frame-{i:05d}" for i in range(stack.shape[0])]
            self._src = list(range(stack.shape[0]))
        else:
            self.names, self._src = frame_names(self.path)
        if not self.names:
            raise UserError(f"frames {escaped(self.path)} hold no frames; pass at least one")
        if len(set(self.names)) != len(self.names):
            raise UserError(f"frame names in {escaped(self.path)} repeat; give each file its "
                            "own name")
        self.hashes = []
        #: whether some frame holds a negative value: the compiled Input is then signed
        self.signed = False
        for i in range(len(self.names)):
            a = self._raw(i)
            if a.size and float(np.nanmin(a)) < 0:
                self.signed = True
            self.hashes.append(_frame_hash(a))

    def __len__(self) -> int:
        return len(self.names)

    def _raw(self, i: int) -> np.ndarray:
        if self._stack is not None:
            return np.asarray(self._stack[i])
        p = regular_file(self._src[i], "frame file")
        try:
            a = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise UserError(f"frame file {escaped(p)} is not a readable .npy array "
                            f"({escaped(exc)})") from None
        if not isinstance(a, np.ndarray):
            raise UserError(f"frame file {escaped(p)} is an archive, not one .npy array")
        if a.ndim == len(self.shape) + 1 and a.shape[0] == 1:
            a = a[0]
        if tuple(a.shape) != self.shape:
            raise UserError(f"frame file {escaped(p)} has shape {list(a.shape)}; the model "
                            f"needs [{', '.join(map(str, self.shape))}]")
        return a

    def frame(self, i: int) -> np.ndarray:
        a = self._raw(i)
        if _frame_hash(a) != self.hashes[i]:
            raise UserError(f"frame {i} ({escaped(self.names[i])}) of {escaped(self.path)} "
                            "changed during the run; rerun on data that stays the same")
        return as_float_frames(a, f"frame {escaped(self.names[i])} of {escaped(self.path)}")

    def header(self) -> dict:
        return {"path": str(self.path.resolve()), "frames": len(self),
                "names": list(self.names), "sha256": list(self.hashes)}


def _write_outputs(path: Path, outputs: dict) -> None:
    """``OUTDIR/outputs/NAME.npz`` (written to a new hidden file, then moved into place; no
    symbolic link is followed)."""
    from .outputs import write_npz
    try:
        os.mkdir(path.parent)
    except FileExistsError:
        if not stat.S_ISDIR(os.lstat(path.parent).st_mode):
            raise UserError(f"{escaped(path.parent)} is not a directory; remove it") from None
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.partial-", dir=path.parent)
    os.close(fd)
    try:
        write_npz(tmp, outputs)
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ------------------------------------------------------------------------------ summary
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


def _header(args, opts: CompileOptions, frames: FrameSet, T: int) -> dict:
    """The journal header of this run (:mod:`nircompile.validate_journal`)."""
    from .profile import load_profile
    prof = load_profile(opts.profile)
    return {"format": "nircompile-validate-journal", "version": 1,
            "model": {"path": str(Path(args.model).resolve()),
                      "sha256": sha256_file(args.model)},
            "calib": ({"path": str(Path(opts.calib).resolve()),
                       "sha256": sha256_file(opts.calib)} if opts.calib else None),
            "profile": {"name": str(opts.profile), "sha256": hashlib.sha256(json.dumps(
                prof.raw, sort_keys=True, default=str).encode()).hexdigest()},
            "options": json.loads(json.dumps({k: getattr(opts, k) for k in HEADER_OPTIONS},
                                             default=str)),
            "timesteps": T, "save_outputs": bool(args.save_outputs),
            "data": frames.header()}


def _check_inputs(args) -> None:
    """Every check that needs no model: option ranges, file kinds, OUTDIR (exit 2 before
    any work)."""
    if args.workers < 1 or args.workers > 256:
        raise OptionError("workers", args.workers, "is out of range; use 1..256")
    if args.threads is not None and not 1 <= args.threads <= 256:
        raise OptionError("threads", args.threads, "is out of range; use 1..256")
    check_outdir(args.outdir, args.restart)
    regular_file(args.model, "model file")
    if not Path(args.data).is_dir():
        regular_file(args.data, "frames file")
    if args.calib:
        regular_file(args.calib, "--calib file")
    if args.profile and args.profile not in ("loihi1", "loihi2", "loihi2-optimistic") and \
            os.path.lexists(args.profile):
        regular_file(args.profile, "--profile file")


def _open_outdir(outdir: Path, restart: bool) -> tuple[Lock, list[Path]]:
    """Create OUTDIR (and missing parents) and lock it; the directories made are returned
    so that a run refused before its first record leaves nothing behind."""
    made = []
    for d in reversed([outdir, *outdir.absolute().parents]):
        if not os.path.lexists(d):
            try:
                os.mkdir(d)
            except OSError as exc:
                raise UserError(f"cannot create output directory {escaped(outdir)} "
                                f"({exc.strerror or exc}); choose another -o/--outdir") from None
            made.append(d)
    lock = Lock(outdir)
    try:
        check_outdir(outdir, restart)        # again, under the lock
    except BaseException:
        lock.release()
        raise
    return lock, made


def _discard_results(outdir: Path) -> None:
    """Remove validation.json/.csv and outputs/ files of an earlier run (regular files, as
    :func:`check_outdir` checked)."""
    for name in ("validation.json", "validation.csv"):
        (outdir / name).unlink(missing_ok=True)
    if (outdir / OUTPUTS).is_dir() and not (outdir / OUTPUTS).is_symlink():
        for f in (outdir / OUTPUTS).iterdir():
            if f.is_file() and not f.is_symlink():
                f.unlink()


def _eta(new: int, remaining: int, elapsed: float) -> str:
    """Time left as h:mm:ss from the frames simulated in this run so far (``-`` before the
    first)."""
    if new <= 0 or elapsed <= 0:
        return "-"
    left = int(round(remaining * elapsed / new))
    return f"{left // 3600}:{left // 60 % 60:02d}:{left % 60:02d}"


def _progress(console):
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn,
                               TextColumn, TimeElapsedColumn)

    from .reports.progress import enabled
    return Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                    MofNCompleteColumn(), TextColumn("{task.fields[rate]} frames/s"),
                    TimeElapsedColumn(), TextColumn("ETA {task.fields[eta]}"),
                    console=console, transient=True, disable=not enabled(console))


def _start_pool(args, threads: int):
    """Local workers or Ray actors, started before the model is loaded so that their start-up
    overlaps the compile (None for ``--workers 1``: frames run in this process)."""
    from . import validate_pool as vp
    if args.ray:
        return vp.Ray(args.ray, args.workers, args.threads or 1)
    if args.workers > 1:
        return vp.Processes(args.workers, threads)
    return None


def run_validate(args, console=None) -> dict:
    """The validation run of parsed ``args``; returns the validation.json dict."""
    t_start = time.perf_counter()
    _check_inputs(args)
    threads = args.threads or max(1, (os.cpu_count() or 1) // args.workers)
    opts = _options(args).check()
    pool = _start_pool(args, threads)
    try:
        return _validate(args, opts, threads, pool, t_start, console)
    finally:
        if pool is not None:
            pool.close()


def _validate(args, opts, threads, pool, t_start, console) -> dict:
    from .api import _timesteps, check_trace, frames_from
    from .passes.pipelines import compile_graph
    from .validate_pool import Serial, payload
    loaded = load_model(args.model, opts)
    T = _timesteps(opts, loaded)
    frames = FrameSet(args.data, tuple(loaded.input_shape))
    pending = check_trace(loaded, frames.frame(0)[None], T)    # before anything is written
    if pending is not None:
        pending.finish()
    calib = frames_from(opts.calib, frames.shape, "calibration")[0] if opts.calib else None
    header = _header(args, opts, frames, T)
    outdir = Path(args.outdir)
    check_resume(outdir / JOURNAL, header, args.restart)     # before anything is written
    lock, made = _open_outdir(outdir, args.restart)
    journal = None
    try:
        journal = Journal(outdir / JOURNAL, header, args.restart)
        if args.restart:        # nothing of the discarded run stays beside the new journal
            _discard_results(outdir)
        made = []       # OUTDIR now holds a journal: it stays
        done = journal.done
        todo = [i for i in range(len(frames)) if i not in done]
        t0 = time.perf_counter()
        comp = compile_graph(loaded.graph, calib=calib, x_default=frames.frame(0)[None],
                             timesteps=T, config=PipelineConfig.from_options(
                                 opts, flow=SIMULATOR.flow(opts),
                                 signed_input=frames.signed), console=console)
        warnings = list(comp.warnings)
        if calib is None:
            warnings.append("no --calib given: the model was calibrated on the first frame "
                            "of --data, which is then also validated (not held out)")
        keep = bool(args.save_outputs)
        sim = SIMULATOR(comp.graph, loaded.graph, comp.folded_graph, T,
                                 opts.schedule, opts.device) if todo else None
        compile_s = time.perf_counter() - t0
        backend = (f"ray {args.ray}" if args.ray else
                   f"{args.workers} local process(es)" if args.workers > 1 else "in-process")
        t_sim, new, startup, waiting = time.perf_counter(), [], [], 0
        if todo:
            bar = _progress(console)
            try:
                with bar:
                    task = bar.add_task(f"validate ({backend})", total=len(frames),
                                        completed=len(done), rate="-", eta="-")
                    local = Serial(sim, keep, threads)
                    if pool is None:
                        pool = local
                    else:       # returns at once: the parent simulates while they build
                        pool.load(payload(sim, loaded.graph, comp.folded_graph, T,
                                          opts.schedule, opts.device, keep), local)
                    t_first = time.perf_counter()

                    def on_done(i, rec):
                        outputs = rec.pop("outputs", None)
                        if outputs is not None:   # before the journal line: a done frame has it
                            _write_outputs(outdir / OUTPUTS / f"{frames.names[i]}.npz", outputs)
                        new.append(journal.append({"index": i, "name": frames.names[i], **rec}))
                        el = time.perf_counter() - t_first
                        bar.update(task, advance=1, rate=f"{len(new) / max(el, 1e-9):.2f}",
                                   eta=_eta(len(new), len(todo) - len(new), el))

                    pool.map(((i, frames.frame(i)) for i in todo), on_done)
                    startup, waiting = pool.startup, pool.frames_while_waiting
            finally:
                pool.close()
        sim_s = time.perf_counter() - t_sim
        records = sorted(done.values(), key=lambda r: r["index"])
        records = [{k: v for k, v in r.items() if k != "journal"} for r in records]
        doc = _document(args, loaded, frames, T, opts, comp, records, warnings, {
            "backend": backend, "workers": args.workers,
            "threads_per_worker": (args.threads or 1) if args.ray else threads,
            "frames_resumed": len(done) - len(new), "frames_simulated": len(new),
            "torn_record_redone": journal.dropped_torn,
            "compile_s": round(compile_s, 3), "simulate_s": round(sim_s, 3),
            "worker_startup": startup, "frames_while_waiting": waiting,
            "frames_per_second": round(len(new) / sim_s, 4) if new and sim_s else None,
            "total_s": round(time.perf_counter() - t_start, 3)})
        # OUTDIR is resumable (the journal and outputs/ stay), so it is updated file by file,
        # each file all or nothing
        replace_file(outdir / "validation.json", json_text(doc))
        replace_file(outdir / "validation.csv", _csv_text(records))
        return doc
    finally:
        if journal is not None:
            journal.close()
        lock.release()
        for d in reversed(made):
            try:
                d.rmdir()
            except OSError:
                pass


def _document(args, loaded, frames, T, opts, comp, records, warnings, run) -> dict:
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
            "seconds": "wall time of the frame in its worker",
            "frame_sha256": "SHA-256 of the frame as stored (dtype, shape, bytes)"},
        "aggregate": aggregate(records),
        "worst_frames": worst_frames(records),
        "frames": records,
        "run": run,
        "warnings": warnings,
    }
    if args.save_outputs:
        doc["outputs"] = {"files": f"{OUTPUTS}/NAME.npz",
                          "content": "output population -> uint8 spikes [T, 1, ...]"}
    return doc
