"""BEV average precision of a checkpoint on the synthetic validation set (Car, IoU 0.5).

``python -m nircompile.examples.bev_detector.evaluate --checkpoint examples/bev_detector/checkpoint.pt``
builds the model from the checkpoint, draws ``--scenes`` held-out synthetic scenes with seed
``--seed`` (default :data:`VAL_SEED`, never used for training), runs ``T`` steps, decodes both
readouts (:mod:`.decode`) and prints AP@0.5 for the ``vmem`` and ``spike`` variants; the results
go to a JSON file (``--json PATH``, default ``<checkpoint stem>.<engine>.eval.json`` in the
working directory, so that each engine has its own file and nothing is written next to the
installed example). On a terminal, progress bars show the compile and evaluation steps.

AP: detections of all frames are ranked by score; each is a true positive if its rotated BEV
IoU (:func:`geometry.iou_bev`) with a not-yet-matched ground-truth box of its frame is
``>= iou_thr`` (greedy, best IoU). ``ap_voc``: area under the monotone precision envelope at every
recall point (VOC 2010+ "all points"); ``ap_r40``: KITTI's 40 recall positions.
"""

from __future__ import annotations

import argparse
import importlib
import json
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console

from nircompile.reports.progress import progress_bar, status

from .bev import BEVConfig
from .decode import decode_batch, head_lif_params
from .geometry import iou_bev
from .synthetic import SceneConfig, SyntheticBEVDataset

VAL_SEED = 1000     #: seed of the synthetic validation set
CALIB_SEED = 2000   #: seed of the calibration frames
TUNE_SEED = 5000    #: seed of the scenes the decoder defaults below were chosen on
#: default decoder settings of the evaluation CLI (chosen on TUNE_SEED scenes, see README)
DECODE = {"refine_k": 3, "box_k": 5, "nms_iou": 0.2, "yaw_window": 4}


def match_detections(dets, gts, iou_thr: float = 0.5):
    """``(scores [D], tp [D] bool, n_gt)`` over frames; ``dets``: list of (boxes, scores)."""
    all_s, all_tp, n_gt = [], [], 0
    for (boxes, scores), gt in zip(dets, gts):
        gt = np.asarray(gt, np.float64).reshape(-1, 7)
        n_gt += len(gt)
        order = np.argsort(-np.asarray(scores), kind="stable")
        ious = iou_bev(np.asarray(boxes)[order], gt) if len(boxes) else np.zeros((0, len(gt)))
        used = np.zeros(len(gt), bool)
        for k, i in enumerate(order):
            tp = False
            if len(gt):
                cand = np.where(used, -1.0, ious[k])
                j = int(np.argmax(cand))
                if cand[j] >= iou_thr:
                    used[j], tp = True, True
            all_s.append(float(scores[i]))
            all_tp.append(tp)
    return np.asarray(all_s), np.asarray(all_tp, bool), n_gt


def average_precision(dets, gts, iou_thr: float = 0.5) -> dict:
    """``{"ap_voc", "ap_r40", "n_gt", "n_det", "precision", "recall"}`` (final P/R)."""
    s, tp, n_gt = match_detections(dets, gts, iou_thr)
    if n_gt == 0:
        return {"ap_voc": float("nan"), "ap_r40": float("nan"), "n_gt": 0, "n_det": len(s)}
    if len(s) == 0:
        return {"ap_voc": 0.0, "ap_r40": 0.0, "n_gt": n_gt, "n_det": 0, "precision": 0.0,
                "recall": 0.0}
    order = np.argsort(-s, kind="stable")
    tpc = np.cumsum(tp[order])
    fpc = np.cumsum(~tp[order])
    rec = tpc / n_gt
    prec = tpc / np.maximum(tpc + fpc, 1)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    ap_voc = float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))
    r40 = np.linspace(1 / 40, 1, 40)
    env = np.array([prec[rec >= r].max() if np.any(rec >= r) else 0.0 for r in r40])
    return {"ap_voc": ap_voc, "ap_r40": float(env.mean()), "n_gt": int(n_gt), "n_det": int(len(s)),
            "precision": float(prec[-1]), "recall": float(rec[-1])}


def load_checkpoint(path, variant: str | None = None):
    """``(model, checkpoint dict)``; the model is built from ``arch`` + ``kwargs``."""
    ck = torch.load(path, map_location="cpu", weights_only=True)
    mod, cls = ck["arch"].split(":")
    kwargs = dict(ck["kwargs"])
    if variant:
        kwargs["variant"] = variant
    model = getattr(importlib.import_module(mod), cls)(**kwargs)
    model.load_state_dict(ck["state_dict"])
    model.eval()
    return model, ck


@torch.no_grad()
def run(model, frames, T: int, batch: int = 8):
    """Forward ``frames [N, 11, H, W]`` in batches; returns per-batch (spikes, mems) pairs."""
    for i in range(0, len(frames), batch):
        yield model(frames[i:i + batch], T)


HEAD_LIFS = ("kp.b.lif", "box.b.lif", "rot.b.lif")


def run_loihi2_sim(model, frames, T: int, calib: np.ndarray, batch: int = 8, console=None):
    """Like :func:`run`, but through the deployed network: trace, compile (GroupNorm fold
    calibrated on ``calib``, Loihi-2 fixed-point quantization) and run the bit-exact integer
    simulator. Yields ``(spikes, None)``: the chip gives the spike variant only."""
    from nircompile.backends.loihi2_sim import build_network
    from nircompile.backends.loihi2_sim.fast import FastSimulator
    from nircompile.frontends.snntorch_fx import trace
    from nircompile.passes.pipelines import compile_graph
    with status(console, "compiling the network for loihi2-sim"):
        graph = trace(model, tuple(frames.shape[1:]))
        res = compile_graph(graph, calib=calib, x_default=frames[:1].numpy(), timesteps=T)
        sim = FastSimulator(build_network(res.graph))
    for i in range(0, len(frames), batch):
        out = sim.run(frames[i:i + batch].numpy(), T, keep_spikes=list(HEAD_LIFS))
        yield tuple(torch.from_numpy(out.spikes[n].astype(np.float32)) for n in HEAD_LIFS), None


def evaluate(model, ds: SyntheticBEVDataset, T: int, iou_thr: float = 0.5,
             threshold: float = 0.1, batch: int = 8, vmem_map=None, refine_k: int = 0,
             box_k: int = 3, nms_iou: float = 0.1, yaw_window: int = 0,
             calib: np.ndarray | None = None, console=None) -> dict:
    """AP per readout variant on dataset ``ds`` (``vmem_map``: ``checkpoint["vmem_readout"]``).
    With ``calib`` frames: the compiled network in the ``loihi2-sim`` simulator (spike
    variant only), else the snnTorch model. ``console``: progress bars there (terminal
    only)."""
    frames = torch.stack(ds.frames)
    if calib is not None:
        dets = {"spike": []}
        runs = run_loihi2_sim(model, frames, T, calib, batch, console)
        what = "evaluating (loihi2-sim): scenes"
    else:
        dets = {"vmem": [], "spike": []}
        runs = run(model, frames, T, batch)
        what = "evaluating (snntorch): scenes"
    lif = head_lif_params(model)
    with progress_bar(console, what, len(frames)) as advance:
        for i, (spikes, mems) in enumerate(runs):
            for v in dets:
                dets[v] += decode_batch(spikes, mems, ds.bev_cfg, v, lif_params=lif,
                                        vmem_map=vmem_map, threshold=threshold,
                                        refine_k=refine_k, box_k=box_k, nms_iou=nms_iou,
                                        yaw_window=yaw_window)
            advance(min(batch, len(frames) - i * batch))   # the frames of this batch
    return {v: average_precision(d, ds.boxes, iou_thr) for v, d in dets.items()}


def default_json(checkpoint, engine: str) -> Path:
    """``<checkpoint stem>.<engine>.eval.json`` in the working directory."""
    return Path.cwd() / f"{Path(checkpoint).stem}.{engine}.eval.json"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--seed", type=int, default=VAL_SEED)
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--iou", type=float, default=0.5)
    ap.add_argument("--threshold", type=float, default=0.1)
    # decoder settings: defaults chosen on 200 scenes of tuning seed TUNE_SEED (not the
    # validation seed, not a training seed), see README
    ap.add_argument("--refine-k", type=int, default=DECODE["refine_k"],
                    help="sub-cell centre by score centroid over k x k (0: peak cell centre)")
    ap.add_argument("--box-k", type=int, default=DECODE["box_k"],
                    help="k x k population of the box-dimension readout")
    ap.add_argument("--nms-iou", type=float, default=DECODE["nms_iou"])
    ap.add_argument("--yaw-window", type=int, default=DECODE["yaw_window"],
                    help="population yaw over +-w bins around the argmax (0: argmax bin)")
    ap.add_argument("--engine", choices=["snntorch", "loihi2-sim"], default="snntorch",
                    help="loihi2-sim: evaluate the compiled fixed-point network in the "
                         "bit-exact simulator (spike variant), calibrated on --calib")
    ap.add_argument("--calib", default=None,
                    help="calibration frames .npy for --engine loihi2-sim (default: "
                         "calib_frames.npy next to the checkpoint)")
    ap.add_argument("--json", default=None, metavar="PATH",
                    help="results file (default: <checkpoint stem>.<engine>.eval.json in the "
                         "working directory)")
    a = ap.parse_args(argv)
    console = Console(stderr=True, highlight=False)
    torch.set_num_threads(1)
    t0 = time.time()
    model, ck = load_checkpoint(a.checkpoint)
    cfg = BEVConfig.from_dict(ck["bev"])
    over = dict(ck.get("scene", {}))
    if "cars" in over:
        over["cars"] = tuple(over["cars"])
    scene = SceneConfig.for_bev(cfg, **over)
    ds = SyntheticBEVDataset(a.scenes, a.seed, cfg, scene)
    calib = None
    if a.engine == "loihi2-sim":
        calib = np.load(a.calib or Path(a.checkpoint).with_name("calib_frames.npy"))
    res = evaluate(model, ds, int(ck["timesteps"]), a.iou, a.threshold,
                   vmem_map=ck.get("vmem_readout"), refine_k=a.refine_k, box_k=a.box_k,
                   nms_iou=a.nms_iou, yaw_window=a.yaw_window, calib=calib, console=console)
    out = {"checkpoint": str(a.checkpoint), "val_seed": a.seed, "scenes": a.scenes,
           "iou": a.iou, "threshold": a.threshold, "refine_k": a.refine_k,
           "box_k": a.box_k, "nms_iou": a.nms_iou, "yaw_window": a.yaw_window,
           "timesteps": int(ck["timesteps"]), "engine": a.engine,
           "input_shape": list(ck["input_shape"]), "results": res,
           "seconds": round(time.time() - t0, 1)}
    for v in res:
        r = res[v]
        print(f"{v:5s}  AP@{a.iou:.1f} (VOC all-point) = {r['ap_voc']:.4f}   "
              f"AP R40 = {r['ap_r40']:.4f}   gt={r['n_gt']} det={r['n_det']}")
    path = Path(a.json) if a.json else default_json(a.checkpoint, a.engine)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main()
