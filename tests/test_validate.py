"""nircompile validate: the shipped detector over its calibration frames, in worker
processes and on a local Ray instance; an interrupted run resumes."""

import csv
import time
import json
from pathlib import Path

import numpy as np
import pytest

import nircompile.backends.loihi2_sim.frames as frames_mod
from nircompile.cli.validate import main
from nircompile.validate import FrameSet

EX = Path(__file__).resolve().parents[1] / "examples" / "bev_detector"
CK = EX / "checkpoint.pt"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Three of the shipped calibration frames to validate, two others to calibrate (one
    timestep keeps the test short; the command is the same for the full set)."""
    d = tmp_path_factory.mktemp("val")
    cal = np.load(EX / "calib_frames.npy")
    np.save(d / "frames.npy", cal[:3])
    np.save(d / "calib.npy", cal[6:8])
    return d


def _argv(d, out, *extra):
    return [str(CK), "--data", str(d / "frames.npy"), "--calib", str(d / "calib.npy"),
            "--timesteps", "1", "-o", str(out), "--json", *extra]


def test_interrupted_run_resumes_on_two_workers(data, tmp_path, monkeypatch, capsys):
    out = tmp_path / "v"
    real_run, calls = frames_mod.FrameSimulator.run, []

    def interrupt_second(self, x, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_run(self, x, **kw)

    monkeypatch.setattr(frames_mod.FrameSimulator, "run", interrupt_second)
    assert main(_argv(data, out)) == 130          # in-process, stopped after one frame
    assert not (out / "validation.json").exists()
    journal = (out / "frames.jsonl").read_text().splitlines()
    assert len(journal) == 2 and json.loads(journal[1])["name"] == "frame-00000"
    monkeypatch.setattr(frames_mod.FrameSimulator, "run", real_run)
    capsys.readouterr()
    assert main(_argv(data, out, "--workers", "2")) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["run"]["frames_resumed"] == 1 and doc["run"]["frames_simulated"] == 2
    assert doc["run"]["backend"] == "2 local process(es)"
    assert [r["name"] for r in doc["frames"]] == ["frame-00000", "frame-00001", "frame-00002"]
    assert doc == json.loads((out / "validation.json").read_text())
    agg = doc["aggregate"]["agreement"]
    vals = [r["agreement"] for r in doc["frames"]]
    assert agg["mean"] == pytest.approx(np.mean(vals)) and agg["min"] == min(vals)
    assert agg["p5"] <= agg["p50"] <= agg["p95"] and 0.5 < agg["min"] <= 1.0
    assert doc["worst_frames"][0]["agreement"] == min(vals)
    with open(out / "validation.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["name"] for r in rows] == [r["name"] for r in doc["frames"]]
    assert float(rows[1]["agreement"]) == pytest.approx(doc["frames"][1]["agreement"])
    # a rerun simulates nothing; other options are refused until --restart
    assert main(_argv(data, out)) == 0
    assert json.loads(capsys.readouterr().out)["run"]["frames_simulated"] == 0
    assert main(_argv(data, out, "--quant-mode", "per-population")) == 2
    assert "--restart" in capsys.readouterr().err


def test_ray_on_a_local_instance(data, tmp_path, capsys):
    ray = pytest.importorskip("ray", reason="Ray is the optional extra nircompile[ray]; "
                                            "pip install 'nircompile[ray]' to run this test")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        assert main(_argv(data, tmp_path / "r", "--ray", "auto", "--workers", "2",
                          "--save-outputs")) == 0
    finally:
        ray.shutdown()
    doc = json.loads(capsys.readouterr().out)
    assert doc["run"]["backend"] == "ray auto" and doc["run"]["frames_simulated"] == 3
    assert [r["name"] for r in doc["frames"]] == ["frame-00000", "frame-00001", "frame-00002"]
    assert all(0.5 < r["agreement"] <= 1.0 for r in doc["frames"])
    for r in doc["frames"]:     # the detector heads' spikes, one timestep, one frame
        with np.load(tmp_path / "r" / "outputs" / f"{r['name']}.npz") as z:
            assert set(z.files) == {"kp.b.lif", "box.b.lif", "rot.b.lif"}
            assert z["kp.b.lif"].shape == (1, 1, 1, 64, 64) and z["kp.b.lif"].dtype == np.uint8


def test_bad_data_one_line(tmp_path, capsys):
    np.save(tmp_path / "wrong.npy", np.zeros((2, 3, 8, 8), np.float32))
    assert main([str(CK), "--data", str(tmp_path / "wrong.npy"), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "[N, 11, 64, 64]" in err[0]
    assert main([str(CK), "--data", str(tmp_path / "none"), "-o", str(tmp_path / "o")]) == 2
    assert main([str(CK), "--data", str(tmp_path / "wrong.npy"), "-o", str(tmp_path / "o"),
                 "--workers", "0"]) == 2
    assert "--workers 0" in capsys.readouterr().err


def test_frame_directory_names_and_shapes(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for name in ("b", "a"):
        np.save(d / f"{name}.npy", np.full((1, 2, 4, 4), ord(name), np.float32))
    (d / "notes.txt").write_text("not a frame")
    fs = FrameSet(d, (2, 4, 4))
    assert fs.names == ["a", "b"] and fs.frame(1).shape == (2, 4, 4)
    assert fs.frame(0)[0, 0, 0] == ord("a")
    np.save(d / "c.npy", np.zeros((3, 4, 4), np.float32))
    with pytest.raises(Exception, match="c.npy has shape"):
        FrameSet(d, (2, 4, 4)).frame(2)


# ---------------------------------------------------------------- the pool's frame stream
class _Call:
    """Unpickles as ``fn(*args)``: a payload entry that makes a worker's build slow
    (``time.sleep``) or end it (``os._exit``) without any hook in the shipped code."""

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


@pytest.fixture(scope="module")
def tiny_compiled():
    """A two-population model compiled as validate compiles it: ``(simulator, payload,
    frames)``."""
    import torch
    import zoo
    from nircompile.api import load_model
    from nircompile.options import CompileOptions
    from nircompile.passes.pipelines import PipelineConfig, compile_graph
    from nircompile.targets import VALIDATE_SIMULATOR as SIM
    from nircompile.validate_pool import payload
    torch.manual_seed(0)
    opts = CompileOptions(target="loihi2-sim", outdir=None, input_shape=[2, 8, 8],
                          timesteps=2).check()
    loaded = load_model(zoo.ConvLinear(), opts)
    frames = np.random.default_rng(0).random((8, 2, 8, 8), dtype=np.float32)
    comp = compile_graph(loaded.graph, calib=frames[6:], x_default=frames[:1], timesteps=2,
                         config=PipelineConfig.from_options(opts, flow=SIM.flow(opts)))
    sim = SIM(comp.graph, loaded.graph, comp.folded_graph, 2, opts.schedule, opts.device)
    blob = payload(sim, loaded.graph, comp.folded_graph, 2, opts.schedule, opts.device, False)
    return sim, blob, frames[:6]


def _with(blob, **extra):
    import pickle
    return pickle.dumps({**pickle.loads(blob), **extra})


class _Local:
    """The parent's simulator, recording the torch threads of every frame it simulates."""

    def __init__(self, sim, fail=False):
        from nircompile.validate_pool import Serial
        self.serial, self.threads, self.fail = Serial(sim, False, 1), [], fail

    def run(self, x, threads):
        if self.fail:
            raise AssertionError("the parent simulated a frame with every worker ready")
        self.threads.append(threads)
        return self.serial.run(x, threads)


def _stream(pool, frames, local):
    out = {}
    pool.map(enumerate(frames), lambda k, rec: out.setdefault(k, rec))
    return {k: {n: v for n, v in r.items() if n != "seconds"} for k, r in out.items()}


def _serial(sim, frames):
    from nircompile.validate_pool import Serial
    out = {}
    Serial(sim, False, 1).map(enumerate(frames), lambda k, rec: out.setdefault(k, rec))
    return {k: {n: v for n, v in r.items() if n != "seconds"} for k, r in out.items()}


def _slow_start(pool, sim, blob, frames):
    """``(pool, parent, results)`` of streaming ``frames`` to ``pool`` whose workers take
    3 s to build their simulator, the parent (:class:`_Local`) simulating meanwhile."""
    try:
        local = _Local(sim)
        pool.load(_with(blob, delay=_Call(time.sleep, 3.0)), local)
        return pool, local, _stream(pool, frames, local)
    finally:
        pool.close()


def test_parent_simulates_while_workers_start(tiny_compiled):
    """Workers slow to build (3 s): the parent takes frames from the same stream meanwhile,
    on the cores the workers not ready leave idle (2 workers of 2 threads, each keeping one
    busy while it starts: 2 threads), and every result equals the in-process run's."""
    from nircompile.validate_pool import Processes
    sim, blob, frames = tiny_compiled
    pool, local, got = _slow_start(Processes(2, 2), sim, blob, frames)
    assert got == _serial(sim, frames)
    assert pool.frames_while_waiting == len(local.threads) > 0
    assert local.threads[0] == 2 and set(local.threads) <= {1, 2}
    assert pool.frames_while_waiting + sum(s["frames"] for s in pool.startup) == len(frames)
    for s in pool.startup:      # ready after the 3 s build: the run's cores were not idle
        assert s["waited_s"] >= 3.0 and s["started_s"] >= s["waited_s"]
        assert s["import_s"] > 0 and s["build_s"] >= 3.0


def test_no_parent_frame_once_every_worker_is_ready(tiny_compiled):
    from nircompile.validate_pool import Processes
    sim, blob, frames = tiny_compiled
    pool = Processes(2, 1)
    try:
        pool.load(blob, _Local(sim, fail=True))
        while not all(pool.ready):       # readiness only: no frame is out yet
            pool._events(iter(()), None, block=True)
        got = _stream(pool, frames, None)
    finally:
        pool.close()
    assert got == _serial(sim, frames) and pool.frames_while_waiting == 0
    assert sum(s["frames"] for s in pool.startup) == len(frames) and len(pool.startup) == 2


@pytest.mark.parametrize("bad, message", [
    (b"not a pickle", r"validate worker 0 failed to start: UnpicklingError"),
    ("exit", r"validate worker 0 died \(exit code 3\)")], ids=["error", "died"])
def test_a_worker_that_fails_to_start_fails_the_run(tiny_compiled, bad, message):
    import os

    from nircompile.validate_pool import Processes, WorkerError
    sim, blob, frames = tiny_compiled
    if bad == "exit":
        bad = _with(blob, delay=_Call(os._exit, 3))
    pool = Processes(1, 1)
    try:
        pool.load(bad, _Local(sim))
        with pytest.raises(WorkerError, match=message):
            _stream(pool, frames, None)
    finally:
        pool.close()
    assert pool.procs == []


def test_ray_parent_simulates_while_actors_start(tiny_compiled):
    pytest.importorskip("ray", reason="Ray is the optional extra nircompile[ray]; "
                                      "pip install 'nircompile[ray]' to run this test")
    from nircompile.validate_pool import Ray
    sim, blob, frames = tiny_compiled
    pool, local, got = _slow_start(Ray("local", 2, 1), sim, blob, frames)
    assert got == _serial(sim, frames)
    assert pool.frames_while_waiting == len(local.threads) > 0
    assert set(local.threads) == {1}     # actors of one thread: each keeps its core busy
    assert pool.frames_while_waiting + sum(s["frames"] for s in pool.startup) == len(frames)
    assert all(s["waited_s"] >= 3.0 and "ray_init_s" in s for s in pool.startup)


def test_a_signal_model_validates_as_the_main_job_compiles_it(tmp_path, capsys):
    """A 1-d signal model (Conv1d, frames ``[N, C, L]`` in its own layout, traced as
    ``(C, 1, L)``) validates on one and two workers, each frame's agreement the one the
    main job reports for that frame (the frames were passed on unreshaped, and the
    simulator crashed on them)."""
    import sys
    import torch
    from helpers.snn import save_checkpoint
    from nircompile.cli import main as compile_main
    sys.path.insert(0, str(Path(__file__).parent))
    from public_zoo.torch_coverage import SHDConv1dBN
    torch.manual_seed(0)
    ck = save_checkpoint(SHDConv1dBN().eval(), tmp_path / "m.pt", (16, 16), 6,
                         arch="public_zoo.torch_coverage:SHDConv1dBN")
    f = np.random.default_rng(0).random((5, 16, 16), dtype=np.float32)
    np.save(tmp_path / "frames.npy", f[:2])
    np.save(tmp_path / "one.npy", f[:1])
    np.save(tmp_path / "calib.npy", f[2:])
    docs = []
    for workers in ("1", "2"):
        assert main([str(ck), "--data", str(tmp_path / "frames.npy"), "--calib",
                     str(tmp_path / "calib.npy"), "-o", str(tmp_path / f"v{workers}"),
                     "--json", "--workers", workers]) == 0
        docs.append(json.loads(capsys.readouterr().out))
    assert [r["agreement"] for r in docs[0]["frames"]] == \
        [r["agreement"] for r in docs[1]["frames"]]
    assert compile_main([str(ck), "--target", "loihi2-sim", "--input", str(tmp_path / "one.npy"),
                         "--calib", str(tmp_path / "calib.npy"), "-o", str(tmp_path / "c"),
                         "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert docs[0]["frames"][0]["agreement"] == rep["parity"]["agreement"]
