"""Training entry point, checkpoint format and shipped artifacts (train.py, evaluate.py)."""

import json
from pathlib import Path

import numpy as np
import torch

from nircompile.examples.bev_detector import evaluate, train

HERE = Path(__file__).resolve().parents[1] / "examples" / "bev_detector"


def _check_format(ck):
    assert ck["arch"] == "nircompile.examples.bev_detector.model:SpikingBEVDetector"
    assert set(ck["kwargs"]) >= {"width", "in_channels", "input_size", "timesteps"}
    assert ck["input_shape"][0] == 11 and isinstance(ck["timesteps"], int)
    assert "command" in ck["training"] and "seed" in ck["training"]


def test_tiny_training_run_and_evaluate(tmp_path):
    out = tmp_path / "ck.pt"
    train.main(["--out", str(out), "--size", "32", "--width", "0.125", "--epochs", "1",
                "--timesteps", "2", "--scenes", "8", "--batch", "4", "--calib-scenes", "4",
                "--sample-input", str(tmp_path / "s.npy"), "--calib-frames",
                str(tmp_path / "c.npy"), "--n-calib", "3"])
    ck = torch.load(out, weights_only=True)
    _check_format(ck)
    assert ck["input_shape"] == [11, 32, 32] and ck["timesteps"] == 2
    assert len(ck["vmem_readout"]["box_scale"]) == 3
    assert np.load(tmp_path / "s.npy").shape == (1, 11, 32, 32)
    c = np.load(tmp_path / "c.npy")
    assert c.shape == (3, 11, 32, 32) and c.dtype == np.float32
    res = evaluate.main(["--checkpoint", str(out), "--scenes", "4",
                         "--json", str(tmp_path / "e.json")])
    js = json.loads((tmp_path / "e.json").read_text())
    for v in ("vmem", "spike"):
        assert 0.0 <= js["results"][v]["ap_voc"] <= 1.0
    assert res["val_seed"] == evaluate.VAL_SEED
    # stage 4: deployment-aware fine-tuning of that checkpoint writes the folded form
    ft = tmp_path / "ft.pt"
    train.main(["--out", str(ft), "--init-from", str(out), "--deployable",
                str(tmp_path / "c.npy"), "--seed", "6", "--size", "32", "--width", "0.125",
                "--epochs", "1", "--timesteps", "2", "--scenes", "4", "--batch", "4",
                "--calib-scenes", "4", "--refresh-every", "1"])
    ck = torch.load(ft, weights_only=True)
    _check_format(ck)
    assert ck["kwargs"]["gn_groups"] == 0 and ck["training"]["deployable"]["refreshes"] >= 3
    assert not any(".gn." in k or "parametrizations" in k for k in ck["state_dict"])
    model, _ = evaluate.load_checkpoint(ft)
    assert not any(isinstance(m, torch.nn.GroupNorm) for m in model.modules())
    train.main(["--vmem-only", "--init-from", str(ft), "--out", str(tmp_path / "v.pt"),
                "--calib-scenes", "2"])
    assert len(torch.load(tmp_path / "v.pt", weights_only=True)["vmem_readout"]["box_scale"]) == 3


def test_shipped_checkpoint_and_frames():
    path = HERE / "checkpoint.pt"
    assert path.stat().st_size <= 5 * 1024 * 1024
    ck = torch.load(path, weights_only=True)
    _check_format(ck)
    model, _ = evaluate.load_checkpoint(path)
    C, H, W = ck["input_shape"]
    x = np.load(HERE / "sample_input.npy")
    assert x.shape == (1, C, H, W) and x.dtype == np.float32
    cal = np.load(HERE / "calib_frames.npy")
    assert cal.shape[1:] == (C, H, W) and cal.dtype == np.float32 and len(cal) >= 4
    assert not np.array_equal(cal[0], x[0])
    with torch.no_grad():
        (kp, box, rot), _ = model(torch.from_numpy(x), 2)
    assert kp.shape == (2, 1, 1, H, W) and rot.shape[2] == 31
