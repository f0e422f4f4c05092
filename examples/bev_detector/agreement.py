"""Detection-level agreement of two runs of the detector (e.g. deployed vs float).

:func:`detection_agreement` takes the output populations' spike trains of a reference and a
test run (``{"kp.b.lif": [T, B, 1, H, W], "box.b.lif": [T, B, 3, H, W], "rot.b.lif":
[T, B, 31, H, W]}``), decodes both with the spike readout (:mod:`.decode`, the evaluation's
decoder settings) and compares the detections frame by frame:

* keypoints: detection centres matched one to one (greedy, reference order by score) within
  ``radius`` BEV cells: ``precision`` (of the test detections), ``recall`` (of the
  reference detections), ``f1``;
* boxes: over the matched pairs, the mean rotated BEV IoU between the two boxes and the
  fraction with IoU >= 0.5; the mean absolute difference of ``log10`` (h, w, l);
* rotation: over the matched pairs, the median and mean absolute yaw difference (degrees,
  period 180 deg: a box's footprint) and the fraction within one bin (6 deg).

It has the signature of the ``readout_agreement`` hook of
``nircompile.backends.loihi2_sim.parity`` (bind ``cfg`` with :func:`functools.partial`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .decode import decode_batch
from .evaluate import DECODE, HEAD_LIFS
from .geometry import iou_bev

BIN_DEG = 180.0 / 30


def _decode(out: dict, cfg, threshold: float, decode: dict):
    spikes = tuple(torch.from_numpy(np.asarray(out[n], np.float32)) for n in HEAD_LIFS)
    return decode_batch(spikes, None, cfg, "spike", threshold=threshold, **decode)


def _match(ref_boxes, test_boxes, cell: float, radius: float):
    """Greedy one-to-one pairs (ref index, test index) with centre distance <= radius cells
    (Chebyshev); reference boxes in decoder (score) order."""
    used, pairs = set(), []
    for i, rb in enumerate(ref_boxes):
        best, bd = None, None
        for j, tb in enumerate(test_boxes):
            if j in used:
                continue
            d = max(abs(rb[0] - tb[0]), abs(rb[1] - tb[1])) / cell
            if d <= radius and (bd is None or d < bd):
                best, bd = j, d
        if best is not None:
            used.add(best)
            pairs.append((i, best))
    return pairs


def detection_agreement(ref: dict, test: dict, cfg, threshold: float = 0.1, radius: float = 1.0,
                        decode: dict | None = None) -> dict:
    """Agreement of the decoded detections of ``test`` with those of ``ref`` (module
    docstring). ``cfg``: the checkpoint's :class:`.bev.BEVConfig`."""
    decode = dict(DECODE if decode is None else decode)
    rd = _decode(ref, cfg, threshold, decode)
    td = _decode(test, cfg, threshold, decode)
    n_ref = n_test = n_match = 0
    ious, dlog, dyaw = [], [], []
    for (rb, _), (tb, _) in zip(rd, td):
        n_ref += len(rb)
        n_test += len(tb)
        pairs = _match(rb, tb, cfg.resolution, radius)
        n_match += len(pairs)
        for i, j in pairs:
            ious.append(float(iou_bev(rb[i:i + 1], tb[j:j + 1])[0, 0]))
            dlog.append(np.abs(np.log10(rb[i, 3:6]) - np.log10(tb[j, 3:6])))
            d = abs(rb[i, 6] - tb[j, 6]) % math.pi
            dyaw.append(math.degrees(min(d, math.pi - d)))
    prec = n_match / n_test if n_test else (1.0 if n_ref == 0 else 0.0)
    rec = n_match / n_ref if n_ref else (1.0 if n_test == 0 else 0.0)
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    ious_a, dyaw_a = np.asarray(ious), np.asarray(dyaw)
    return {
        "frames": len(rd), "ref_detections": n_ref, "test_detections": n_test,
        "matched": n_match, "precision": prec, "recall": rec, "keypoint_f1": f1,
        "box_iou_mean": float(ious_a.mean()) if len(ious) else None,
        "box_iou_ge_0.5": float((ious_a >= 0.5).mean()) if len(ious) else None,
        "log10_dims_mae": [float(v) for v in np.mean(dlog, 0)] if dlog else None,
        "yaw_diff_deg_median": float(np.median(dyaw_a)) if len(dyaw) else None,
        "yaw_diff_deg_mean": float(dyaw_a.mean()) if len(dyaw) else None,
        "yaw_within_1_bin": float((dyaw_a <= BIN_DEG).mean()) if len(dyaw) else None,
        "radius_cells": radius, "threshold": threshold, "decode": decode,
    }
