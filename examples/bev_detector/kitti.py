"""KITTI object-detection file formats: velodyne ``.bin``, ``label_2`` ``.txt``, ``calib`` ``.txt``.

Layout of a KITTI-style folder (the real dataset or :func:`synthetic.write_dataset`)::

    <root>/training/velodyne/000000.bin   float32 [N, 4] = x, y, z (m, LiDAR frame), reflectance
    <root>/training/label_2/000000.txt    one object per line (camera rectified frame)
    <root>/training/calib/000000.txt      P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo

Boxes in this package are ``float [M, 7]`` arrays in the **LiDAR frame**:
``(x, y, z, h, w, l, yaw)`` with ``(x, y, z)`` the 3-D box centre (m), ``h`` height (along z),
``w`` width, ``l`` length (along the heading), and ``yaw`` the heading angle (rad) about +z
measured from +x towards +y.

A KITTI label gives ``h w l`` (m), the *bottom-centre* ``(x, y, z)`` in the rectified camera frame
(x right, y down, z forward) and ``rotation_y`` about the camera y axis. The conversion uses
``p_velo = Tr_velo_to_cam^-1 (R0_rect^-1 p_rect)`` and turns the heading vector
``(cos ry, 0, -sin ry)`` (camera frame) into the LiDAR frame. Without a calib file,
:data:`DEFAULT_CALIB` is used: the ideal axis permutation (``x_cam = -y_velo``,
``y_cam = -z_velo``, ``z_cam = x_velo``) with KITTI's typical translation (0, -0.08, -0.27) m
and ``R0_rect = I``; with it, ``yaw = -ry - pi/2``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Calib:
    """LiDAR <-> rectified-camera extrinsics (``Tr_velo_to_cam`` 3x4, ``R0_rect`` 3x3)."""

    Tr_velo_to_cam: np.ndarray = field(default_factory=lambda: np.array(
        [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]]))
    R0_rect: np.ndarray = field(default_factory=lambda: np.eye(3))

    def velo_to_rect(self, p: np.ndarray) -> np.ndarray:
        """``[N, 3]`` LiDAR points -> rectified camera frame."""
        p = np.asarray(p, np.float64).reshape(-1, 3)
        cam = p @ self.Tr_velo_to_cam[:, :3].T + self.Tr_velo_to_cam[:, 3]
        return cam @ self.R0_rect.T

    def rect_to_velo(self, p: np.ndarray) -> np.ndarray:
        """``[N, 3]`` rectified camera points -> LiDAR frame."""
        p = np.asarray(p, np.float64).reshape(-1, 3)
        cam = np.linalg.solve(self.R0_rect, p.T).T
        R, t = self.Tr_velo_to_cam[:, :3], self.Tr_velo_to_cam[:, 3]
        return np.linalg.solve(R, (cam - t).T).T

    def _rot_rect_to_velo(self) -> np.ndarray:
        return np.linalg.inv(self.R0_rect @ self.Tr_velo_to_cam[:, :3])


DEFAULT_CALIB = Calib()


def read_velodyne(path) -> np.ndarray:
    """Read a velodyne ``.bin``: ``float32 [N, 4]`` (x, y, z in m, reflectance in [0, 1])."""
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def write_velodyne(path, points: np.ndarray) -> None:
    """Write ``[N, 4]`` points as a KITTI velodyne ``.bin`` (little-endian float32)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 4))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    pts.tofile(path)


def read_calib(path) -> Calib:
    """Parse ``Tr_velo_to_cam`` and ``R0_rect`` from a KITTI ``calib/*.txt`` file."""
    vals = {}
    for line in Path(path).read_text().splitlines():
        if ":" not in line:
            continue
        k, v = line.split(":", 1)
        vals[k.strip()] = np.array([float(t) for t in v.split()])
    tr = vals.get("Tr_velo_to_cam", vals.get("Tr_velo_cam"))
    r0 = vals.get("R0_rect", vals.get("R_rect"))
    if tr is None or r0 is None:
        raise ValueError(f"{path}: needs Tr_velo_to_cam and R0_rect")
    return Calib(tr.reshape(3, 4), r0.reshape(3, 3))


def write_calib(path, calib: Calib = DEFAULT_CALIB) -> None:
    """Write a KITTI-style calib file (placeholder projection matrices, real extrinsics)."""
    P = "7.215377e+02 0.0 6.095593e+02 0.0 0.0 7.215377e+02 1.728540e+02 0.0 0.0 0.0 1.0 0.0"

    def fmt(a):
        return " ".join(f"{v:.12e}" for v in np.asarray(a).ravel())

    lines = [f"P{i}: {P}" for i in range(4)]
    lines += [f"R0_rect: {fmt(calib.R0_rect)}", f"Tr_velo_to_cam: {fmt(calib.Tr_velo_to_cam)}",
              "Tr_imu_to_velo: " + fmt(np.hstack([np.eye(3), np.zeros((3, 1))]))]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text("\n".join(lines) + "\n")


def labels_to_boxes(lines, calib: Calib = DEFAULT_CALIB, classes=("Car",)) -> np.ndarray:
    """KITTI label lines -> LiDAR-frame boxes ``[M, 7]`` for objects whose type is in ``classes``."""
    rows = []
    for line in lines:
        f = line.split()
        if len(f) < 15 or f[0] not in classes:
            continue
        h, w, l, x, y, z, ry = (float(v) for v in f[8:15])
        bottom = calib.rect_to_velo(np.array([[x, y, z]]))[0]
        R = calib._rot_rect_to_velo()
        up = R @ np.array([0.0, -1.0, 0.0])          # camera -y is "up"
        centre = bottom + up / np.linalg.norm(up) * (h / 2.0)
        head = R @ np.array([np.cos(ry), 0.0, -np.sin(ry)])
        yaw = float(np.arctan2(head[1], head[0]))
        rows.append([centre[0], centre[1], centre[2], h, w, l, yaw])
    return np.asarray(rows, dtype=np.float64).reshape(-1, 7)


def boxes_to_label_lines(boxes: np.ndarray, calib: Calib = DEFAULT_CALIB, cls: str = "Car",
                         scores=None) -> list[str]:
    """LiDAR-frame boxes ``[M, 7]`` -> KITTI label lines (2-D bbox written as zeros;
    ``alpha = ry - atan2(x, z)`` of the camera-frame centre; a score column if ``scores``)."""
    R = np.linalg.inv(calib._rot_rect_to_velo())     # velo -> rect rotation
    out = []
    for i, (x, y, z, h, w, l, yaw) in enumerate(np.asarray(boxes, np.float64).reshape(-1, 7)):
        up_v = np.linalg.solve(R, np.array([0.0, -1.0, 0.0]))
        bottom_v = np.array([x, y, z]) - up_v / np.linalg.norm(up_v) * (h / 2.0)
        bx, by, bz = calib.velo_to_rect(bottom_v[None])[0]
        head = R @ np.array([np.cos(yaw), np.sin(yaw), 0.0])
        ry = float(np.arctan2(-head[2], head[0]))
        ry = (ry + np.pi) % (2 * np.pi) - np.pi
        alpha = (ry - np.arctan2(bx, bz) + np.pi) % (2 * np.pi) - np.pi
        line = (f"{cls} 0.00 0 {alpha:.4f} 0.00 0.00 0.00 0.00 {h:.4f} {w:.4f} {l:.4f} "
                f"{bx:.4f} {by:.4f} {bz:.4f} {ry:.4f}")
        if scores is not None:
            line += f" {float(scores[i]):.4f}"
        out.append(line)
    return out


def read_label(path, calib: Calib = DEFAULT_CALIB, classes=("Car",)) -> np.ndarray:
    """Read a ``label_2`` file -> LiDAR-frame boxes ``[M, 7]`` (Car only by default)."""
    return labels_to_boxes(Path(path).read_text().splitlines(), calib, classes)


def write_label(path, boxes: np.ndarray, calib: Calib = DEFAULT_CALIB, cls: str = "Car") -> None:
    """Write LiDAR-frame boxes as a KITTI ``label_2`` file."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    lines = boxes_to_label_lines(boxes, calib, cls)
    Path(path).write_text("".join(l + "\n" for l in lines))


class KittiFolder:
    """Frames of a KITTI-layout folder: ``root`` may be the dataset root (with ``training/``)
    or the split folder itself (with ``velodyne/``, ``label_2/``, optional ``calib/``)."""

    def __init__(self, root, split: str = "training", ids=None):
        root = Path(root)
        self.dir = root / split if (root / split / "velodyne").is_dir() else root
        if not (self.dir / "velodyne").is_dir():
            raise FileNotFoundError(f"no velodyne/ folder under {root}")
        all_ids = sorted(p.stem for p in (self.dir / "velodyne").glob("*.bin"))
        self.ids = list(ids) if ids is not None else all_ids

    def __len__(self):
        return len(self.ids)

    def calib(self, fid) -> Calib:
        p = self.dir / "calib" / f"{fid}.txt"
        return read_calib(p) if p.exists() else DEFAULT_CALIB

    def points(self, fid) -> np.ndarray:
        return read_velodyne(self.dir / "velodyne" / f"{fid}.bin")

    def boxes(self, fid) -> np.ndarray:
        p = self.dir / "label_2" / f"{fid}.txt"
        if not p.exists():
            return np.zeros((0, 7))
        return read_label(p, self.calib(fid))

    def __getitem__(self, i):
        fid = self.ids[i]
        return self.points(fid), self.boxes(fid)


def frame_ids(root, split="training") -> list[str]:
    """Sorted frame ids of a KITTI-layout folder."""
    return KittiFolder(root, split).ids


__all__ = ["Calib", "DEFAULT_CALIB", "read_velodyne", "write_velodyne", "read_calib", "write_calib",
           "read_label", "write_label", "labels_to_boxes", "boxes_to_label_lines", "KittiFolder",
           "frame_ids"]
