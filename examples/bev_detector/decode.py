"""Decode the detector's head outputs into LiDAR-frame boxes ``[N, 7]`` with scores.

Readouts (:func:`readout`), per batch item, from ``forward``'s spike trains and membranes:

* ``"spike"``: keypoint score = mean firing rate over ``T`` plus ``0.01 x`` its 3x3 mean (a
  tie-breaker only: rates are multiples of ``1/T``); box values = mean box rates; rotation
  values = mean rotation-bin rates, likewise plus ``0.01 x`` their 3x3 mean (tie-breaker).
* ``"vmem"``: from the final membrane potentials ``v_T`` of the three head LIFs, read as the
  paper's "membrane potential decoding" (output layer accumulating *without reset*). The head
  LIFs reset by subtraction (snnTorch, delayed reset: ``v_t = beta v_{t-1} + I_t - theta
  S_{t-1}``), so the reset-free potential is recovered exactly from ``v_T`` and the layer's own
  spikes: ``u_T = v_T + theta * sum_{s<T} beta^(T-1-s) S_s`` (:func:`no_reset_potential`).
  Keypoint score = ``sigmoid(u_T - theta)``; rotation values = ``u_T`` (argmax); box values =
  ``scale_c * u_T + offset_c`` per channel, an affine map to log10 dims fitted by least squares
  on *training* scenes after training (``checkpoint["vmem_readout"]``, see
  :func:`train.calibrate_vmem`; identity if absent). Training itself supervises only rates.

:func:`decode_frame`: peaks of the keypoint score map by 3x3 max-pool suppression above
``threshold`` (at most ``max_det``), box dims ``10 ** population(box values, k)[peak]``
(``k x k`` mean, metres), yaw = centre of the argmax rotation bin, centre = centre of the peak
cell (or, with ``refine_k > 1``, the score-weighted centroid of the ``k x k`` window around it),
``z = ground_z + h / 2``. With ``yaw_window = w > 0`` the yaw is instead a population
readout of the rotation bins: the circular mean (period pi) of the bin angles within ``+-w``
bins of the argmax, weighted by their values (:func:`population_yaw`). Plateaus of equal
rate can give adjacent duplicate peaks, so a greedy rotated-BEV-IoU NMS (``nms_iou``, cars do
not overlap) follows.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from .bev import BEVConfig
from .geometry import iou_bev
from .losses import population
from .targets import bin_to_yaw


def head_lif_params(model) -> list:
    """``[(beta, theta)]`` (floats, beta clamped to [0, 1]) of the keypoint, box, rotation head
    LIFs of a :class:`model.SpikingBEVDetector`."""
    out = []
    for lif in model.head_lifs():
        beta = float(torch.as_tensor(lif.beta).detach().clamp(0, 1).mean())
        out.append((beta, float(torch.as_tensor(lif.threshold).detach().mean())))
    return out


def no_reset_potential(spikes: torch.Tensor, mems: torch.Tensor, beta: float,
                       theta: float) -> torch.Tensor:
    """``u_T`` ``[B, C, H, W]``: final membrane plus the charge removed by subtractive resets
    (``spikes``/``mems`` ``[T, B, C, H, W]``; 1-based ``u_T = v_T + theta sum_{s=1}^{T-1}
    beta^(T-1-s) S_s``)."""
    T = spikes.shape[0]
    # 0-based step s = 0 .. T-2 carries weight beta ** (T - 2 - s); beta may be a tensor
    w = torch.as_tensor(beta, dtype=mems.dtype) ** torch.arange(T - 2, -1, -1, dtype=mems.dtype)
    removed = (spikes[:T - 1].to(mems.dtype) * w.view(-1, 1, 1, 1, 1)).sum(0) if T > 1 else 0.0
    return mems[-1] + theta * removed


def readout(spikes, mems, variant: str = "spike", lif_params=None, vmem_map=None):
    """``(kp_score [B, H, W], box [B, 3, H, W], rot [B, C, H, W])`` from ``forward`` outputs.

    ``vmem`` needs ``lif_params`` (:func:`head_lif_params`); ``vmem_map``: optional dict with
    ``box_scale`` and ``box_offset`` (3 floats each)."""
    kp_s, box_s, rot_s = spikes
    if variant == "spike":
        kp = kp_s.float().mean(0)
        score = kp + 0.01 * F.avg_pool2d(kp, 3, 1, 1)
        rot = rot_s.float().mean(0)
        return score[:, 0], box_s.float().mean(0), rot + 0.01 * F.avg_pool2d(rot, 3, 1, 1)
    if variant == "vmem":
        if lif_params is None:
            raise ValueError("the vmem readout needs the head LIF parameters (head_lif_params)")
        u = [no_reset_potential(s, m, b, th) for s, m, (b, th) in zip(spikes, mems, lif_params)]
        score = torch.sigmoid(u[0] - lif_params[0][1])[:, 0]
        box = u[1]
        if vmem_map:
            a = torch.tensor(vmem_map["box_scale"], dtype=box.dtype).view(1, 3, 1, 1)
            b = torch.tensor(vmem_map["box_offset"], dtype=box.dtype).view(1, 3, 1, 1)
            box = a * box + b
        return score, box, u[2]
    raise ValueError(f"unknown variant {variant!r}")


def find_peaks(score: torch.Tensor, threshold: float, max_det: int = 50):
    """``(rows, cols, scores)`` of 3x3 local maxima of ``score [H, W]`` above ``threshold``,
    best first."""
    s = score[None, None]
    peak = (s == F.max_pool2d(s, 3, 1, 1)) & (s > threshold)
    r, c = torch.nonzero(peak[0, 0], as_tuple=True)
    v = score[r, c]
    order = torch.argsort(v, descending=True)[:max_det]
    return r[order].numpy(), c[order].numpy(), v[order].numpy()


def nms_bev(boxes: np.ndarray, scores: np.ndarray, iou: float = 0.1) -> np.ndarray:
    """Indices kept by greedy rotated-BEV NMS (``boxes`` sorted or not)."""
    order = np.argsort(-scores, kind="stable")
    ious = iou_bev(boxes, boxes)
    keep, dead = [], np.zeros(len(boxes), bool)
    for i in order:
        if dead[i]:
            continue
        keep.append(i)
        dead |= ious[i] > iou
    return np.asarray(keep, np.int64)


def refine_centres(score: torch.Tensor, r, c, k: int = 3):
    """Sub-cell peak positions: score-weighted centroid of the ``k x k`` window around each
    peak (population-coded position). Returns fractional ``(rows, cols)``."""
    H, W = score.shape
    h = k // 2
    pad = F.pad(score[None, None], (h, h, h, h))[0, 0].numpy()
    d = np.arange(-h, h + 1)
    rr, cc = np.empty(len(r)), np.empty(len(r))
    for i, (ri, ci) in enumerate(zip(r, c)):
        win = np.clip(pad[ri:ri + k, ci:ci + k], 0, None)
        tot = win.sum()
        rr[i] = ri + (win.sum(1) @ d) / tot if tot > 0 else ri
        cc[i] = ci + (win.sum(0) @ d) / tot if tot > 0 else ci
    return rr, cc


def population_yaw(vals: torch.Tensor, window: int) -> np.ndarray:
    """Yaw (rad, in ``[0, pi)``) from rotation-bin values ``vals [C, N]`` at ``N`` peaks: the
    circular (period ``pi``) population mean of the bins within ``+-window`` of the argmax bin,
    weighted by their non-negative values. The ``C = 31`` bins lie on a circle of ``C - 1``
    (bins 0 and ``C - 1`` are the same footprint orientation; they are merged by max)."""
    C = vals.shape[0]
    n = C - 1
    v = vals[:n].clone()
    v[0] = torch.maximum(vals[0], vals[n])
    am = v.argmax(0)
    idx = (am[None, :] + torch.arange(-window, window + 1)[:, None]) % n        # [2w+1, N]
    wgt = v.gather(0, idx).clamp(min=0)
    ang = 2 * math.pi * idx.to(v.dtype) / n                                   # doubled angle
    y = 0.5 * torch.atan2((wgt * torch.sin(ang)).sum(0), (wgt * torch.cos(ang)).sum(0))
    return np.mod(y.numpy().astype(np.float64), math.pi)


def decode_frame(kp_score, box_vals, rot_vals, cfg: BEVConfig, threshold: float = 0.1,
                 box_k: int = 3, max_det: int = 50, nms_iou: float = 0.1, refine_k: int = 0,
                 yaw_window: int = 0):
    """One frame -> ``(boxes [N, 7], scores [N])`` (see module docstring). ``yaw_window > 0``:
    yaw from :func:`population_yaw` instead of the argmax bin centre."""
    kp_score, box_vals, rot_vals = (torch.as_tensor(t).detach().float().cpu()
                                    for t in (kp_score, box_vals, rot_vals))
    r, c, v = find_peaks(kp_score, threshold, max_det)
    if len(r) == 0:
        return np.zeros((0, 7)), np.zeros(0)
    pop = population(box_vals[None], box_k)[0]
    logd = pop[:, r, c].numpy().T.astype(np.float64)          # [N, 3] log10 h, w, l
    h, w, l = (10.0 ** logd).T
    if yaw_window > 0:
        yaw = population_yaw(rot_vals[:, r, c], yaw_window)
    else:
        yaw = bin_to_yaw(rot_vals[:, r, c].argmax(0).numpy(), rot_vals.shape[0])
    if refine_k > 1:
        x, y = cfg.cell_center(*refine_centres(kp_score, r, c, refine_k))
    else:
        x, y = cfg.cell_center(r, c)
    boxes = np.stack([x, y, cfg.ground_z + h / 2, h, w, l, yaw], 1)
    scores = v.astype(np.float64)
    keep = nms_bev(boxes, scores, nms_iou)
    return boxes[keep], scores[keep]


def decode_batch(spikes, mems, cfg: BEVConfig, variant: str = "spike", lif_params=None,
                 vmem_map=None, **kw):
    """List over the batch of ``(boxes, scores)``."""
    kp, box, rot = readout(spikes, mems, variant, lif_params, vmem_map)
    return [decode_frame(kp[b], box[b], rot[b], cfg, **kw) for b in range(kp.shape[0])]
