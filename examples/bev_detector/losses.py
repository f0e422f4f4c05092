"""The paper's training losses (torch). Shapes: spike trains ``[T, B, C, H, W]`` in {0, 1},
rates ``[B, C, H, W]`` in [0, 1]; targets as produced by :mod:`.targets` (batched).

* :func:`focal_loss` - CornerNet/CenterNet Gaussian focal loss (``alpha = 2``, ``beta = 4``),
  summed over pixels and divided by ``max(1, #positives)`` (positives: ``y == 1``).
* :func:`two_point_focal_loss` - the loss on the early-window rate (first ``T_e =
  floor(alpha_t * T)`` steps) and the full-window rate, ``(w_e L_e + w_f L_f) / (w_e + w_f)``.
* :func:`masked_dice_loss` - soft Dice restricted to the ROI obtained by max-pool dilation (odd
  kernel ``k~ >= k``) of the peak mask; :func:`keypoint_loss` adds ``lambda_d * Dice`` from epoch
  ``e_gate`` on.
* :func:`box_loss` - population-coded L1 on ``log10`` box dims: ``k x k`` average pooling of the
  rate map, L1 at keypoint pixels; ``reduction="mean"`` averages over masked elements (``"sum"``
  is the paper's Eq. literally); an empty scene gives ``0 * rates.sum()`` (graph kept).
* :func:`rotation_loss` - cross-entropy with label smoothing 0.1 over the 31 bins at keypoint
  pixels, rates as logits (softmax inside CE), uniform class weights; empty -> graph-keeping 0.

Rates are clamped to ``[eps, 1 - eps]`` before the logarithms. The clamp is *straight-through*
by default (value clamped, gradient passed unchanged): with binary spikes a silent positive pixel
has rate exactly 0, where an ordinary clamp would have zero gradient and the positive could
never learn to fire. ``straight_through=False`` gives the plain ``torch.clamp``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def clamp_rate(p: torch.Tensor, eps: float = 1e-4, straight_through: bool = True) -> torch.Tensor:
    """Clamp to ``[eps, 1 - eps]``; straight-through keeps the identity gradient."""
    c = p.clamp(eps, 1.0 - eps)
    return p + (c - p).detach() if straight_through else c


def focal_loss(pred: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0,
               eps: float = 1e-4, straight_through: bool = True) -> torch.Tensor:
    """Gaussian focal loss (CornerNet form) of probabilities ``pred`` vs heatmap ``target``
    (same shape); total over all pixels divided by ``max(1, number of y == 1 pixels)``."""
    p = clamp_rate(pred, eps, straight_through)
    pos = target.eq(1).to(p.dtype)
    neg = 1.0 - pos
    pos_l = -((1 - p) ** alpha) * torch.log(p) * pos
    neg_l = -((1 - target) ** beta) * (p ** alpha) * torch.log(1 - p) * neg
    n_pos = pos.sum().clamp(min=1.0)
    return (pos_l.sum() + neg_l.sum()) / n_pos


def window_rates(spikes: torch.Tensor, alpha_t: float = 0.5):
    """Early-window (first ``T_e = max(1, floor(alpha_t T))`` steps) and full-window mean rates."""
    T = spikes.shape[0]
    Te = max(1, int(alpha_t * T))
    return spikes[:Te].mean(0), spikes.mean(0)


def two_point_focal_loss(spikes: torch.Tensor, target: torch.Tensor, alpha_t: float = 0.5,
                         w_e: float = 0.3, w_f: float = 0.7, **kw) -> torch.Tensor:
    """``(w_e FL(R_e, Y) + w_f FL(R_f, Y)) / (w_e + w_f)`` for keypoint spikes ``[T, B, 1, H, W]``
    and Gaussian target ``[B, 1, H, W]``; requires ``w_e < w_f``."""
    if not w_e < w_f:
        raise ValueError("the early window weight must be smaller: w_e < w_f")
    r_e, r_f = window_rates(spikes, alpha_t)
    return (w_e * focal_loss(r_e, target, **kw) + w_f * focal_loss(r_f, target, **kw)) / (w_e + w_f)


def roi_mask(target: torch.Tensor, k: int = 5) -> torch.Tensor:
    """Dilate the peak mask ``target == 1`` (``[B, 1, H, W]``) by max-pool with the smallest odd
    kernel ``>= k``, stride 1, padding ``k~ // 2``."""
    kk = k if k % 2 == 1 else k + 1
    return F.max_pool2d(target.eq(1).float(), kk, stride=1, padding=kk // 2)


def masked_dice_loss(rate: torch.Tensor, target: torch.Tensor, k: int = 5,
                     eps: float = 1.0) -> torch.Tensor:
    """``1 - mean_b (2 <r~_b, y~_b> + eps) / (|r~_b|_1 + |y~_b|_1 + eps)`` over the ROI."""
    m = roi_mask(target, k)
    r = (rate * m).flatten(1)
    y = (target * m).flatten(1)
    dice = (2 * (r * y).sum(1) + eps) / (r.abs().sum(1) + y.abs().sum(1) + eps)
    return 1.0 - dice.mean()


def keypoint_loss(spikes, target, epoch: int, e_gate: int = 40, lambda_d: float = 0.1,
                  dice_k: int = 5, **kw) -> torch.Tensor:
    """``L_FL`` before epoch ``e_gate``, ``L_FL + lambda_d * L_Dice`` (full-window rate) from it."""
    loss = two_point_focal_loss(spikes, target, **kw)
    if epoch >= e_gate:
        loss = loss + lambda_d * masked_dice_loss(spikes.mean(0), target, dice_k)
    return loss


def population(values: torch.Tensor, k: int = 3) -> torch.Tensor:
    """``k x k`` average pooling, stride 1, zero padding ``k // 2`` (``count_include_pad``:
    border pixels average with zeros, as the mean over a fixed k^2 population)."""
    return F.avg_pool2d(values, k, stride=1, padding=k // 2, count_include_pad=True)


def box_loss(box_values: torch.Tensor, box_target: torch.Tensor, mask: torch.Tensor, k: int = 3,
             reduction: str = "mean") -> torch.Tensor:
    """Population-coded L1 between pooled ``box_values [B, 3, H, W]`` (rates, or membranes for
    the vmem readout) and ``box_target`` (log10 h, w, l) at ``mask [B, H, W]`` pixels."""
    pop = population(box_values, k)
    m = mask.unsqueeze(1).expand_as(pop)
    if not bool(m.any()):
        return box_values.sum() * 0.0
    err = (pop - box_target).abs()[m]
    return err.sum() if reduction == "sum" else err.mean()


def rotation_loss(rot_values: torch.Tensor, rot_target: torch.Tensor, mask: torch.Tensor,
                  label_smoothing: float = 0.1, class_weight: torch.Tensor | None = None,
                  scale: float = 1.0) -> torch.Tensor:
    """CE over bins of ``scale * rot_values [B, C, H, W]`` (logits) at ``mask`` pixels."""
    if not bool(mask.any()):
        return rot_values.sum() * 0.0
    logits = (scale * rot_values).permute(0, 2, 3, 1)[mask]          # [N, C]
    C = logits.shape[1]
    w = class_weight if class_weight is not None else torch.ones(C, dtype=logits.dtype)
    return F.cross_entropy(logits, rot_target[mask], weight=w.to(logits.device),
                           label_smoothing=label_smoothing)
