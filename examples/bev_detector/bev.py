"""LiDAR point cloud -> 11-channel bird's-eye-view (BEV) frame, as in the paper's "Input Preparation".

Coordinates are the Velodyne/LiDAR frame in metres: ``x`` forward, ``y`` left, ``z`` up, sensor at
the origin. The paper's default (:data:`PAPER_BEV`) covers a 60 m x 60 m ground range at cell size
``d = 0.1875 m`` -> 320 x 320 cells, with ``x`` forward in ``(0, 60]`` and ``y`` in ``(-30, 30]``.

Grid indices follow the paper exactly::

    r = floor((x_max - x) / d)      # row 0 is the far edge (x = x_max), row H-1 next to the sensor
    c = floor((y_max - y) / d)      # column 0 is the left edge (y = y_max)

so a point is kept when ``0 <= r < H`` and ``0 <= c < W``, i.e. ``x in (x_min, x_max]`` and
``y in (y_min, y_max]`` (half-open on the lower side, a consequence of the floor formula), and when
``z_min <= z <= z_max``. The default ``z`` range is ``[-2.73, 1.27]`` m: with the KITTI sensor
1.73 m above the road (road level ``z = -1.73``), that is 1 m below the road to 3 m above it.
All heights are shifted by ``|z_min|`` (``z' = z - z_min``, so ``z' in [0, z_max - z_min]``,
a 4 m shifted range).

Channels of the output ``float32 [11, H, W]`` (all in ``[0, 1]``; empty pillars are exactly 0):

====  ==================================================================================
0     maximum shifted height / (z_max - z_min)
1     binary occupancy (1 if at least one point falls in the pillar)
2     mean reflectance, each point's reflectance clipped to [0, 1] before averaging
3     minimum shifted height / (z_max - z_min)
4     population standard deviation of z / ((z_max - z_min) / 2)
5-10  occupancy of K = 6 uniform height bins from road level (``ground_z``) to
      ``ground_z + 2.4 m`` (0.4 m each); points outside that band set no bin
====  ==================================================================================

The height standard deviation is the population standard deviation ``sqrt(M2 / n)`` that
Welford's online algorithm produces. It is computed here with a numerically stable, fully
vectorised *two-pass* per-pillar formula (per-pillar mean first, then the mean of squared
deviations from it), which equals Welford's result up to floating-point rounding (tested against a
scalar Welford reference in ``tests/test_bev_bev.py``). There is no per-point Python loop.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: Number of BEV channels (5 pillar features + 6 height-bin occupancies).
N_CHANNELS = 11
CHANNEL_NAMES = ["z_max", "occupancy", "intensity", "z_min", "z_std"] + [
    f"zbin{k}" for k in range(6)]


@dataclass(frozen=True)
class BEVConfig:
    """BEV grid definition (metres). ``H = (x_max - x_min) / resolution``, same for ``W``."""

    x_range: tuple[float, float] = (0.0, 60.0)
    y_range: tuple[float, float] = (-30.0, 30.0)
    z_range: tuple[float, float] = (-2.73, 1.27)
    resolution: float = 0.1875
    ground_z: float = -1.73        #: road level in the sensor frame (KITTI: sensor 1.73 m up)
    n_height_bins: int = 6
    height_bin_top: float = 2.4    #: top of the height bins, metres above ``ground_z``

    @property
    def H(self) -> int:
        return int(round((self.x_range[1] - self.x_range[0]) / self.resolution))

    @property
    def W(self) -> int:
        return int(round((self.y_range[1] - self.y_range[0]) / self.resolution))

    @property
    def shape(self) -> tuple[int, int, int]:
        return (N_CHANNELS, self.H, self.W)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["x_range"], d["y_range"], d["z_range"] = (list(d["x_range"]), list(d["y_range"]),
                                                    list(d["z_range"]))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "BEVConfig":
        d = dict(d)
        for k in ("x_range", "y_range", "z_range"):
            if k in d:
                d[k] = tuple(float(v) for v in d[k])
        return cls(**d)

    # ---- cell <-> metric conversions -------------------------------------------------------
    def cell_of(self, x, y):
        """Integer (row, col) of metric ``(x, y)`` by the paper's floor formula (may be out of grid)."""
        r = np.floor((self.x_range[1] - np.asarray(x, np.float64)) / self.resolution)
        c = np.floor((self.y_range[1] - np.asarray(y, np.float64)) / self.resolution)
        return r.astype(np.int64), c.astype(np.int64)

    def cell_center(self, r, c):
        """Metric ``(x, y)`` of the centre of cell ``(r, c)`` (accepts fractional indices)."""
        x = self.x_range[1] - (np.asarray(r, np.float64) + 0.5) * self.resolution
        y = self.y_range[1] - (np.asarray(c, np.float64) + 0.5) * self.resolution
        return x, y


#: The paper's grid: 60 m x 60 m at 0.1875 m -> 320 x 320.
PAPER_BEV = BEVConfig()


def points_to_bev(points: np.ndarray, cfg: BEVConfig = PAPER_BEV) -> np.ndarray:
    """Project ``points`` (``[N, >=4]``: x, y, z in metres, reflectance) to ``float32 [11, H, W]``.

    See the module docstring for the channel definitions and normalisation bounds.
    """
    pts = np.asarray(points, dtype=np.float64)
    H, W = cfg.H, cfg.W
    out = np.zeros((N_CHANNELS, H, W), dtype=np.float32)
    if pts.ndim != 2 or pts.shape[0] == 0:
        return out
    if pts.shape[1] < 4:
        raise ValueError(f"points must be [N, 4] (x, y, z, reflectance), got {pts.shape}")
    x, y, z, inten = pts[:, 0], pts[:, 1], pts[:, 2], pts[:, 3]
    zmin_b, zmax_b = cfg.z_range
    r, c = cfg.cell_of(x, y)
    keep = (r >= 0) & (r < H) & (c >= 0) & (c < W) & (z >= zmin_b) & (z <= zmax_b)
    if not keep.any():
        return out
    r, c, z, inten = r[keep], c[keep], z[keep], inten[keep]
    zs = z - zmin_b                       # shifted by |z_min| (z_min < 0) -> starts at 0
    zspan = zmax_b - zmin_b
    inten = np.clip(inten, 0.0, 1.0)
    pid = r * W + c                       # flat pillar id
    n_cells = H * W

    cnt = np.bincount(pid, minlength=n_cells).astype(np.float64)
    occ = cnt > 0
    safe = np.where(occ, cnt, 1.0)
    mean_z = np.bincount(pid, weights=zs, minlength=n_cells) / safe
    # second pass: population variance M2 / n (what Welford's algorithm returns)
    dev = zs - mean_z[pid]
    var = np.bincount(pid, weights=dev * dev, minlength=n_cells) / safe
    mean_i = np.bincount(pid, weights=inten, minlength=n_cells) / safe

    zmax = np.full(n_cells, -np.inf)
    np.maximum.at(zmax, pid, zs)
    zmin = np.full(n_cells, np.inf)
    np.minimum.at(zmin, pid, zs)

    feats = np.stack([
        zmax / zspan,
        occ.astype(np.float64),
        mean_i,
        zmin / zspan,
        np.sqrt(np.maximum(var, 0.0)) / (zspan / 2.0),
    ])
    feats = np.clip(np.where(occ[None], feats, 0.0), 0.0, 1.0)   # empty pillars zeroed
    out[:5] = feats.reshape(5, H, W).astype(np.float32)

    # height-bin occupancy from road level to road level + height_bin_top
    K = cfg.n_height_bins
    hz = z - cfg.ground_z
    kb = np.floor(hz / (cfg.height_bin_top / K)).astype(np.int64)
    inb = (kb >= 0) & (kb < K)
    bins = np.zeros(K * n_cells, dtype=bool)
    bins[kb[inb] * n_cells + pid[inb]] = True
    out[5:5 + K] = bins.reshape(K, H, W).astype(np.float32)
    return out


def reduced_bev(size: int = 64, cell: float = 0.5) -> BEVConfig:
    """A smaller grid with the sensor at the bottom centre: ``x in (0, size*cell]``,
    ``y in (-size*cell/2, size*cell/2]`` (used for fast CPU training)."""
    span = size * cell
    return BEVConfig(x_range=(0.0, span), y_range=(-span / 2.0, span / 2.0), resolution=cell)

