"""Parity that predicts accuracy: the deployed detector against its float models.

``python -m nircompile.examples.bev_detector.parity --checkpoint examples/bev_detector/checkpoint.pt``
builds the deployable module of the checkpoint (:func:`nircompile.finetune.deployable`, the
calibration frames next to the checkpoint, as the deployment compile uses them), compiles it,
runs the bit-exact simulator on held-out frames (``--scenes`` validation scenes of seed
``--seed`` plus the calibration file's held-out frame) and reports against

* ``module``: the fake-quantized deployable module (for a fine-tuned checkpoint: what was
  trained),
* ``float_folded``: the checkpoint's float weights with the norms folded (the compiler's
  folded float graph),
* ``float_model``: the checkpoint as it is (GroupNorm, when it has one), via the tracer;

per-layer spike agreement (mean, min), keypoint-peak F1, and the detection agreement of
:func:`.agreement.detection_agreement` (keypoint F1, box IoU, rotation). JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import numpy as np
import torch

from .agreement import detection_agreement
from .bev import BEVConfig
from .evaluate import VAL_SEED, load_checkpoint
from .synthetic import SceneConfig, SyntheticBEVDataset


def heldout_frames(ck: dict, calib: np.ndarray, scenes: int, seed: int,
                   max_calib_frames: int = 4) -> np.ndarray:
    """``scenes`` validation frames of ``seed`` plus the calibration file's held-out
    frame(s) (the last quarter of its first ``max_calib_frames``)."""
    cfg = BEVConfig.from_dict(ck["bev"])
    over = dict(ck.get("scene", {}))
    if "cars" in over:
        over["cars"] = tuple(over["cars"])
    ds = SyntheticBEVDataset(scenes, seed, cfg, SceneConfig.for_bev(cfg, **over))
    c = calib[:max_calib_frames]
    k = max(1, len(c) // 4)
    return np.concatenate([torch.stack(ds.frames).numpy(), c[-k:]]).astype(np.float32)


def main(argv=None):
    from nircompile.backends.loihi2_sim.parity import deployable_parity
    from nircompile.executor import run_float
    from nircompile.finetune import deployable
    from nircompile.frontends.snntorch_fx import trace
    from nircompile.passes.fidelity import compare_spikes, summarize

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--calib", default=None, help="default: calib_frames.npy next to it")
    ap.add_argument("--scenes", type=int, default=16, help="validation scenes (held out)")
    ap.add_argument("--seed", type=int, default=VAL_SEED)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.time()
    model, ck = load_checkpoint(a.checkpoint)
    T = int(ck["timesteps"])
    calib = np.load(a.calib or Path(a.checkpoint).with_name("calib_frames.npy"))
    frames = heldout_frames(ck, calib, a.scenes, a.seed)
    cfg = BEVConfig.from_dict(ck["bev"])
    hook = functools.partial(detection_agreement, cfg=cfg)
    dm = deployable(model, calib, T)
    rep = deployable_parity(dm, frames, readout_agreement=hook)
    # the checkpoint as given (GroupNorm model, or the folded one) against the simulator
    res = dm.last_compile
    graph = trace(model, tuple(ck["input_shape"]))
    from nircompile.backends.loihi2_sim import simulate
    sim = simulate(res.graph, frames, T)
    sim_sp = {n: sim.window(n) for n in sim.spikes}
    ref = run_float(graph, frames, T).spikes
    per = compare_spikes(ref, sim_sp)
    outs = rep["output_layers"]
    rep["references"]["float_model"] = {
        "summary": summarize(per, outs), "per_layer": per,
        "readout": hook({n: ref[n] for n in outs}, {n: sim_sp[n] for n in outs})}
    rep["checkpoint"] = str(a.checkpoint)
    rep["frames_source"] = (f"{a.scenes} validation scenes (seed {a.seed}) + the calibration "
                            "file's held-out frame")
    rep["seconds"] = round(time.time() - t0, 1)
    print(f"{'reference':14s} {'mean':>7s} {'min':>7s} {'kp F1':>6s} {'box IoU':>7s} "
          f"{'IoU>=.5':>7s} {'yaw med':>7s} {'1 bin':>6s}")
    for k, r in rep["references"].items():
        s, d = r["summary"], r["readout"]
        print(f"{k:14s} {s['mean_agreement']:7.4f} {s['min_agreement']:7.4f} "
              f"{d['keypoint_f1']:6.3f} {d['box_iou_mean'] or 0:7.3f} "
              f"{d['box_iou_ge_0.5'] or 0:7.3f} {d['yaw_diff_deg_median'] or 0:7.2f} "
              f"{d['yaw_within_1_bin'] or 0:6.3f}")
    print(f"{len(frames)} held-out frames; {rep['seconds']} s")
    if a.json:
        Path(a.json).write_text(json.dumps(rep, indent=1, default=float) + "\n")
        print(f"wrote {a.json}")
    return rep


if __name__ == "__main__":
    main()
