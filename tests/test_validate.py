"""nircompile validate: the shipped detector over its calibration frames, in worker
processes and on a local Ray instance; an interrupted run resumes."""

import csv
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
