"""Training targets on the BEV grid (CenterNet style), from LiDAR-frame boxes ``[M, 7]``.

* ``heatmap`` ``float32 [1, H, W]``: per car a Gaussian with **unit peak** at the cell that
  contains the box centre (paper's floor formula), ``sigma = (2 r + 1) / 6`` with the CenterNet
  radius ``r = max(min_radius, int(gaussian_radius((l/d, w/d), min_overlap)))``; overlapping
  Gaussians combine by element-wise max.
* ``box`` ``float32 [3, H, W]``: ``log10(h), log10(w), log10(l)`` (metres) at centre cells, else 0.
* ``rot`` ``int64 [H, W]``: rotation bin at centre cells (else 0), see :func:`yaw_to_bin`.
* ``mask`` ``bool [H, W]``: centre cells (``heatmap == 1``).

Rotation bins: ``n_bins = 31`` bins of ``pi / (n_bins - 1) = 6 deg``; bin ``k`` is centred at
``k * 6 deg`` and ``k = round(theta / 6 deg)`` with ``theta = yaw mod pi in [0, pi)`` (a car's
footprint is symmetric under a half turn). Bins 0 and 30 are centred at 0 and 180 deg, the same
footprint orientation; 31 bins of 6 deg therefore cover ``[0, pi]`` as in the paper.
"""

from __future__ import annotations

import math

import numpy as np

from .bev import BEVConfig

ROT_BINS = 31


def yaw_to_bin(yaw, n_bins: int = ROT_BINS):
    """Heading (rad) -> bin index in ``[0, n_bins - 1]`` (see module docstring)."""
    step = math.pi / (n_bins - 1)
    theta = np.mod(np.asarray(yaw, np.float64), math.pi)
    return np.clip(np.round(theta / step), 0, n_bins - 1).astype(np.int64)


def bin_to_yaw(k, n_bins: int = ROT_BINS):
    """Bin index -> yaw (rad) of the bin centre, in ``[0, pi]``."""
    return np.asarray(k, np.float64) * (math.pi / (n_bins - 1))


def gaussian_radius(det_size, min_overlap: float = 0.7) -> float:
    """CenterNet's radius (cells) such that a box shifted by it keeps IoU >= ``min_overlap``."""
    height, width = det_size
    a1, b1 = 1, height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1 ** 2 - 4 * a1 * c1)) / 2
    a2, b2 = 4, 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(b2 ** 2 - 4 * a2 * c2)) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def draw_gaussian(heat: np.ndarray, r: int, c: int, radius: int) -> None:
    """Max-combine a unit-peak Gaussian of ``radius`` cells at ``(r, c)`` into ``heat [H, W]``."""
    sigma = (2 * radius + 1) / 6.0
    H, W = heat.shape
    ys, xs = np.ogrid[-radius:radius + 1, -radius:radius + 1]
    g = np.exp(-(xs * xs + ys * ys) / (2 * sigma * sigma))
    g[radius, radius] = 1.0
    t, b = min(r, radius), min(H - r, radius + 1)
    le, ri = min(c, radius), min(W - c, radius + 1)
    win = heat[r - t:r + b, c - le:c + ri]
    np.maximum(win, g[radius - t:radius + b, radius - le:radius + ri], out=win)


def make_targets(boxes, cfg: BEVConfig, n_bins: int = ROT_BINS, min_overlap: float = 0.7,
                 min_radius: int = 1) -> dict:
    """Targets dict (numpy) for one frame; boxes whose centre cell is off the grid are skipped."""
    H, W = cfg.H, cfg.W
    heat = np.zeros((H, W), np.float32)
    box = np.zeros((3, H, W), np.float32)
    rot = np.zeros((H, W), np.int64)
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    if len(b):
        rr, cc = cfg.cell_of(b[:, 0], b[:, 1])
        for (x, y, z, h, w, l, yaw), r, c in zip(b, rr, cc):
            if not (0 <= r < H and 0 <= c < W):
                continue
            rad = max(min_radius, int(gaussian_radius((l / cfg.resolution, w / cfg.resolution),
                                                      min_overlap)))
            draw_gaussian(heat, int(r), int(c), rad)
            box[:, r, c] = np.log10([h, w, l])
            rot[r, c] = yaw_to_bin(yaw, n_bins)
    return {"heatmap": heat[None], "box": box, "rot": rot, "mask": heat == 1.0}
