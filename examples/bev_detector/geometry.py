"""Rotated-box geometry in the BEV plane (numpy, no shapely).

A BEV box is ``(x, y, w, l, yaw)`` in metres / radians (LiDAR frame): centre ``(x, y)``, width
``w`` across and length ``l`` along the heading ``yaw`` (from +x towards +y). 3-D boxes
``(x, y, z, h, w, l, yaw)`` are accepted wherever BEV boxes are, by :func:`bev_of`.
"""

from __future__ import annotations

import numpy as np


def bev_of(boxes) -> np.ndarray:
    """``[M, 7]`` 3-D boxes or ``[M, 5]`` BEV boxes -> ``[M, 5]`` ``(x, y, w, l, yaw)``."""
    b = np.asarray(boxes, np.float64)
    b = b.reshape(-1, b.shape[-1]) if b.size else np.zeros((0, 5))
    if b.shape[1] == 7:
        return b[:, [0, 1, 4, 5, 6]]
    if b.shape[1] == 5:
        return b
    raise ValueError(f"boxes must be [M, 7] or [M, 5], got {b.shape}")


def corners(boxes) -> np.ndarray:
    """BEV corners ``[M, 4, 2]``, counter-clockwise."""
    b = bev_of(boxes)
    x, y, w, l, yaw = b.T
    dl = np.array([1, -1, -1, 1])[None] * (l[:, None] / 2)
    dw = np.array([1, 1, -1, -1])[None] * (w[:, None] / 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([x[:, None] + dl * c - dw * s, y[:, None] + dl * s + dw * c], axis=-1)


def polygon_area(poly: np.ndarray) -> float:
    """Shoelace area of a simple polygon ``[K, 2]`` (0 for fewer than 3 vertices)."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: intersection polygon of convex ``subject`` and counter-clockwise
    convex ``clip`` (both ``[K, 2]``); exact up to floating point."""
    out = subject
    n = len(clip)
    for i in range(n):
        if len(out) == 0:
            break
        a, b = clip[i], clip[(i + 1) % n]
        e = b - a
        side = e[0] * (out[:, 1] - a[1]) - e[1] * (out[:, 0] - a[0])   # >= 0: inside (left)
        nxt = np.roll(out, -1, axis=0)
        side_n = np.roll(side, -1)
        pts = []
        for p, q, sp, sq in zip(out, nxt, side, side_n):
            if sp >= 0:
                pts.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                pts.append(p + t * (q - p))
        out = np.asarray(pts).reshape(-1, 2)
    return out


def iou_bev(a, b) -> np.ndarray:
    """Pairwise rotated BEV IoU ``[len(a), len(b)]`` by exact convex polygon intersection."""
    ba, bb = bev_of(a), bev_of(b)
    out = np.zeros((len(ba), len(bb)))
    if len(ba) == 0 or len(bb) == 0:
        return out
    ca, cb = corners(ba), corners(bb)
    area_a, area_b = ba[:, 2] * ba[:, 3], bb[:, 2] * bb[:, 3]
    # cheap circumscribed-circle rejection, vectorised
    ra, rb = np.hypot(ba[:, 2], ba[:, 3]) / 2, np.hypot(bb[:, 2], bb[:, 3]) / 2
    d = np.hypot(ba[:, None, 0] - bb[None, :, 0], ba[:, None, 1] - bb[None, :, 1])
    for i, j in zip(*np.nonzero(d < ra[:, None] + rb[None])):
        inter = polygon_area(clip_convex(ca[i], cb[j]))
        union = area_a[i] + area_b[j] - inter
        out[i, j] = inter / union if union > 0 else 0.0
    return out
