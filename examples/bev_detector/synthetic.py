"""Synthetic LiDAR-like scenes with cars, deterministic by seed, in KITTI layout.

A scene is drawn by :func:`generate_scene` from ``numpy.random.default_rng(seed)``:

* **ground**: points on the road plane ``z = ground_z`` (+ 3 cm noise), range ``r`` log-uniform
  in ``[2.5 m, max range]`` (density falls with range like a spinning LiDAR), azimuth over the
  forward half plane, reflectance 0-0.25;
* **cars** (``n_cars`` uniform in ``cars``): box surfaces of sensible sizes (l 3.6-4.8 m,
  w 1.55-1.95 m, h 1.4-1.75 m) resting on the road, heading uniform (or road-aligned,
  ``yaw_mode="road"``); only faces whose outward normal
  points towards the sensor (at the origin) are sampled (self-occlusion); points per face
  ``= density * area * cos(incidence) / range^2`` (range-dependent density); one reflectance per
  car (0.1-0.6) plus noise;
* **clutter**: walls (5-15 m long vertical planes, 2-4 m high), poles (thin vertical cylinders,
  3-6 m high) and small boxes (bins / bushes, 0.4-1.2 m), all kept clear of the cars;
* **occlusion**: cars and walls cast shadows: any point behind them (larger horizontal range)
  within their azimuth span and below the ray that grazes their top is removed.

Points are ``float32 [N, 4]`` ``(x, y, z, reflectance)`` in the LiDAR frame (m); boxes are
``float64 [M, 7]`` ``(x, y, z, h, w, l, yaw)`` (see :mod:`.kitti`). :func:`write_dataset` writes
a KITTI-layout folder; :class:`SyntheticBEVDataset` yields ``(bev [11, H, W], targets)`` tensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import kitti
from .bev import BEVConfig, points_to_bev, reduced_bev
from .geometry import corners
from .targets import make_targets


@dataclass(frozen=True)
class SceneConfig:
    """Scene distribution. ``area`` is the (x_min, x_max, y_min, y_max) region (m) cars are
    placed in (their centres at least ``margin`` m inside); ``density`` is points per m^2 of a
    surface facing the sensor at 1 m range."""

    area: tuple[float, float, float, float] = (0.0, 60.0, -30.0, 30.0)
    margin: float = 2.0
    min_range: float = 4.0
    cars: tuple[int, int] = (1, 5)
    walls: tuple[int, int] = (0, 2)
    poles: tuple[int, int] = (0, 4)
    small: tuple[int, int] = (0, 4)
    density: float = 20000.0
    ground_points: int = 6000
    ground_z: float = -1.73
    max_points_per_face: int = 3000
    #: heading distribution: "uniform" over [-pi, pi), or "road": along a road (+x or -x,
    #: probability 0.7) or across it (+-y, 0.3), plus Gaussian jitter of ``yaw_jitter_deg``
    yaw_mode: str = "uniform"
    yaw_jitter_deg: float = 10.0

    @classmethod
    def for_bev(cls, cfg: BEVConfig, **kw) -> "SceneConfig":
        return cls(area=(cfg.x_range[0], cfg.x_range[1], cfg.y_range[0], cfg.y_range[1]),
                   ground_z=cfg.ground_z, **kw)


def _face_points(rng, centre, u, v, normal, cfg: SceneConfig):
    """Points on a rectangle ``centre + a*u + b*v`` (a, b in [-1, 1]) if it faces the sensor."""
    to_sensor = -centre
    dist = float(np.linalg.norm(to_sensor))
    cosi = float(np.dot(normal, to_sensor)) / max(dist, 1e-6)
    if cosi <= 0:
        return np.zeros((0, 3))
    area = 4 * np.linalg.norm(u) * np.linalg.norm(v)
    n = min(cfg.max_points_per_face, int(rng.poisson(cfg.density * area * cosi / dist ** 2)))
    ab = rng.uniform(-1, 1, size=(n, 2))
    p = centre + ab[:, :1] * u + ab[:, 1:] * v
    return p + rng.normal(0, 0.02, size=p.shape)


def _box_surface(rng, box, cfg: SceneConfig, top=True):
    """Visible-face points of a 3-D box ``(x, y, z, h, w, l, yaw)``."""
    x, y, z, h, w, l, yaw = box
    c = np.array([x, y, z])
    f = np.array([math.cos(yaw), math.sin(yaw), 0.0])      # heading
    s = np.array([-math.sin(yaw), math.cos(yaw), 0.0])     # left
    up = np.array([0.0, 0.0, 1.0])
    faces = [(c + f * l / 2, s * w / 2, up * h / 2, f), (c - f * l / 2, s * w / 2, up * h / 2, -f),
             (c + s * w / 2, f * l / 2, up * h / 2, s), (c - s * w / 2, f * l / 2, up * h / 2, -s)]
    if top:
        faces.append((c + up * h / 2, f * l / 2, s * w / 2, up))
    pts = [_face_points(rng, *fc, cfg) for fc in faces]
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def _shadow_mask(pts, occ_corners, z_top, self_mask=None):
    """True where points lie in the LiDAR shadow of an occluder with BEV ``occ_corners [4, 2]``
    and top height ``z_top`` (sensor frame)."""
    az = np.arctan2(occ_corners[:, 1], occ_corners[:, 0])
    r_far = float(np.max(np.hypot(occ_corners[:, 0], occ_corners[:, 1])))
    paz = np.arctan2(pts[:, 1], pts[:, 0])
    pr = np.hypot(pts[:, 0], pts[:, 1])
    m = (paz > az.min()) & (paz < az.max()) & (pr > r_far) & (pts[:, 2] < z_top * pr / r_far)
    if self_mask is not None:
        m &= ~self_mask
    return m


def _seg_dist(p, a, b):
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-9), 0, 1)
    return float(np.linalg.norm(p - (a + t * ab)))


def generate_scene(seed, cfg: SceneConfig = SceneConfig()):
    """One scene: ``(points float32 [N, 4], boxes float64 [M, 7])``, deterministic by ``seed``
    (an int or a sequence of ints for ``numpy.random.default_rng``)."""
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = cfg.area
    gz = cfg.ground_z
    x0c = max(x0 + cfg.margin, cfg.min_range)
    # ---- cars, placed without overlap
    boxes = []
    n_cars = int(rng.integers(cfg.cars[0], cfg.cars[1] + 1))
    tries = 0
    while len(boxes) < n_cars and tries < 200:
        tries += 1
        l, w, h = rng.uniform(3.6, 4.8), rng.uniform(1.55, 1.95), rng.uniform(1.4, 1.75)
        x, y = rng.uniform(x0c, x1 - cfg.margin), rng.uniform(y0 + cfg.margin, y1 - cfg.margin)
        if math.hypot(x, y) < cfg.min_range:
            continue
        diag = math.hypot(l, w) / 2
        if any(math.hypot(x - b[0], y - b[1]) < diag + math.hypot(b[4], b[5]) / 2 + 0.4
               for b in boxes):
            continue
        if cfg.yaw_mode == "road":
            base = rng.choice([0.0, math.pi]) if rng.random() < 0.7 else rng.choice(
                [math.pi / 2, -math.pi / 2])
            yaw = (base + math.radians(cfg.yaw_jitter_deg) * rng.normal() + math.pi) % (
                2 * math.pi) - math.pi
        else:
            yaw = rng.uniform(-math.pi, math.pi)
        boxes.append([x, y, gz + h / 2, h, w, l, yaw])
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)

    def clear_of_cars(px, py, rad):
        return all(math.hypot(px - b[0], py - b[1]) > rad + math.hypot(b[4], b[5]) / 2 + 0.5
                   for b in boxes)

    parts, occluders = [], []          # parts: (xyz, reflectance, owner id or -1)
    # ---- ground
    rmax = math.hypot(max(abs(x0), abs(x1)), max(abs(y0), abs(y1)))
    n = cfg.ground_points
    r = np.exp(rng.uniform(math.log(2.5), math.log(rmax), n))
    a = rng.uniform(-math.pi / 2, math.pi / 2, n)
    g = np.stack([r * np.cos(a), r * np.sin(a), gz + rng.normal(0, 0.03, n)], 1)
    parts.append((g, rng.uniform(0.0, 0.25, n), -1))
    # ---- cars
    cc = corners(boxes)
    for i, b in enumerate(boxes):
        p = _box_surface(rng, b, cfg)
        refl = np.clip(rng.uniform(0.1, 0.6) + rng.normal(0, 0.05, len(p)), 0, 1)
        parts.append((p, refl, i))
        occluders.append((cc[i], b[2] + b[3] / 2, i))
    # ---- walls
    for _ in range(int(rng.integers(cfg.walls[0], cfg.walls[1] + 1))):
        for _t in range(20):
            L, Hh = rng.uniform(5, 15), rng.uniform(2, 4)
            cx, cy = rng.uniform(x0c, x1), rng.uniform(y0, y1)
            th = rng.uniform(-math.pi, math.pi)
            d = np.array([math.cos(th), math.sin(th)])
            a_, b_ = np.array([cx, cy]) - d * L / 2, np.array([cx, cy]) + d * L / 2
            if all(_seg_dist(bx[:2], a_, b_) > math.hypot(bx[4], bx[5]) / 2 + 0.8 for bx in boxes):
                break
        else:
            continue
        nrm = np.array([-d[1], d[0], 0.0])
        centre = np.array([cx, cy, gz + Hh / 2])
        if np.dot(nrm, -centre) < 0:
            nrm = -nrm
        p = _face_points(rng, centre, np.array([d[0], d[1], 0.0]) * L / 2,
                         np.array([0, 0, Hh / 2]), nrm, cfg)
        parts.append((p, np.clip(rng.uniform(0.2, 0.6) + rng.normal(0, 0.05, len(p)), 0, 1), -2))
        occluders.append((np.stack([a_, b_, a_ + 0.1 * nrm[:2], b_ + 0.1 * nrm[:2]]), gz + Hh, -2))
    # ---- poles and small boxes
    for _ in range(int(rng.integers(cfg.poles[0], cfg.poles[1] + 1))):
        px, py = rng.uniform(x0c, x1), rng.uniform(y0, y1)
        if not clear_of_cars(px, py, 0.3):
            continue
        rad, Hh = rng.uniform(0.08, 0.2), rng.uniform(3, 6)
        rr = math.hypot(px, py)
        n = min(cfg.max_points_per_face, int(rng.poisson(cfg.density * 2 * rad * Hh / rr ** 2)))
        ang = math.atan2(-py, -px) + rng.uniform(-math.pi / 2, math.pi / 2, n)
        p = np.stack([px + rad * np.cos(ang), py + rad * np.sin(ang),
                      gz + rng.uniform(0, Hh, n)], 1)
        parts.append((p, np.clip(rng.uniform(0.3, 0.8) + rng.normal(0, 0.05, n), 0, 1), -3))
    for _ in range(int(rng.integers(cfg.small[0], cfg.small[1] + 1))):
        px, py = rng.uniform(x0c, x1), rng.uniform(y0, y1)
        sz = rng.uniform(0.4, 1.2, 3)
        if not clear_of_cars(px, py, sz.max()):
            continue
        sb = np.array([px, py, gz + sz[2] / 2, sz[2], sz[1], sz[0], rng.uniform(-math.pi, math.pi)])
        p = _box_surface(rng, sb, cfg)
        parts.append((p, np.clip(rng.uniform(0.05, 0.5) + rng.normal(0, 0.05, len(p)), 0, 1), -4))

    xyz = np.concatenate([p for p, _, _ in parts])
    refl = np.concatenate([q for _, q, _ in parts])
    owner = np.concatenate([np.full(len(p), o) for p, _, o in parts])
    # ---- road hidden under cars, then shadows
    keep = np.ones(len(xyz), bool)
    if len(boxes):
        gpts = owner == -1
        rel = xyz[:, None, :2] - boxes[None, :, :2]
        c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        lon = rel[..., 0] * c + rel[..., 1] * s
        lat = -rel[..., 0] * s + rel[..., 1] * c
        under = (np.abs(lon) < boxes[:, 5] / 2) & (np.abs(lat) < boxes[:, 4] / 2)
        keep &= ~(gpts & under.any(1))
    for oc, ztop, oid in occluders:
        keep &= ~_shadow_mask(xyz, oc, ztop, owner == oid)
    pts = np.concatenate([xyz[keep], refl[keep, None]], 1).astype(np.float32)
    return pts, boxes


def scene_seed(seed: int, index: int):
    """Seed sequence of scene ``index`` of the dataset with base ``seed``."""
    return [int(seed), int(index)]


def write_dataset(root, n: int, seed: int, cfg: SceneConfig = SceneConfig(),
                  split: str = "training", calib: kitti.Calib = kitti.DEFAULT_CALIB) -> Path:
    """Write ``n`` scenes as ``root/split/{velodyne,label_2,calib}/%06d.*`` (KITTI layout)."""
    d = Path(root) / split
    for i in range(n):
        pts, boxes = generate_scene(scene_seed(seed, i), cfg)
        fid = f"{i:06d}"
        kitti.write_velodyne(d / "velodyne" / f"{fid}.bin", pts)
        kitti.write_label(d / "label_2" / f"{fid}.txt", boxes, calib)
        kitti.write_calib(d / "calib" / f"{fid}.txt", calib)
    return d


class SyntheticBEVDataset:
    """``torch``-style dataset of ``n`` synthetic scenes (``seed``; scene ``i`` uses
    :func:`scene_seed`) projected to ``bev_cfg``. Item ``i`` is ``(bev, targets)`` with
    ``bev`` ``float32 [11, H, W]`` and ``targets`` a dict of tensors (see :mod:`.targets`) plus
    ``"boxes"`` (``float64 [M, 7]`` numpy array, for evaluation). Frames are precomputed.

    ``flip=True`` mirrors a frame left-right (``y -> -y``) with probability 0.5 per access
    (the range must be symmetric in ``y``)."""

    def __init__(self, n: int, seed: int, bev_cfg: BEVConfig | None = None,
                 scene_cfg: SceneConfig | None = None, flip: bool = False):
        import torch

        self.bev_cfg = bev_cfg or reduced_bev()
        self.scene_cfg = scene_cfg or SceneConfig.for_bev(self.bev_cfg)
        self.flip = flip
        self._rng = np.random.default_rng([int(seed), 10 ** 6])
        self.frames, self.targets, self.boxes = [], [], []
        for i in range(n):
            pts, boxes = generate_scene(scene_seed(seed, i), self.scene_cfg)
            self._add(torch, pts, boxes)

    def _add(self, torch, pts, boxes):
        self.frames.append(torch.from_numpy(points_to_bev(pts, self.bev_cfg)))
        t = make_targets(boxes, self.bev_cfg)
        self.targets.append({k: torch.from_numpy(v) for k, v in t.items()})
        self.boxes.append(boxes)

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        x, t = self.frames[i], dict(self.targets[i])
        if self.flip and self._rng.random() < 0.5:
            x = x.flip(-1)
            t = {k: v.flip(-1) for k, v in t.items()}
            m = t["mask"]
            n_bins = 31
            t["rot"] = (n_bins - 1 - t["rot"]) * m
        return x, t


def collate(items):
    """Stack ``(bev, targets)`` items into a batch: ``x [B, 11, H, W]``, targets dict of batched
    tensors."""
    import torch

    xs = torch.stack([x for x, _ in items])
    keys = items[0][1].keys()
    return xs, {k: torch.stack([t[k] for _, t in items]) for k in keys}
