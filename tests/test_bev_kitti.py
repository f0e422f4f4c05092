"""KITTI file formats (examples/bev_detector/kitti.py): write small files and read them back."""

import math

import numpy as np
import pytest

from nircompile.examples.bev_detector import kitti


def test_velodyne_roundtrip(tmp_path):
    pts = np.arange(40, dtype=np.float32).reshape(10, 4) / 7
    kitti.write_velodyne(tmp_path / "velodyne" / "000000.bin", pts)
    assert (tmp_path / "velodyne" / "000000.bin").stat().st_size == 160
    np.testing.assert_array_equal(kitti.read_velodyne(tmp_path / "velodyne" / "000000.bin"), pts)


def test_default_calib_label_conversion(tmp_path):
    # camera rect bottom centre (x=-2, y=1.57, z=9.73), ry = -1.8708 -> velo (10, 2), yaw 0.3
    line = "Car 0.00 0 -1.67 0 0 0 0 1.5 1.8 4.2 -2.0 1.57 9.73 -1.8708"
    p = tmp_path / "000000.txt"
    p.write_text(line + "\nPedestrian 0 0 0 0 0 0 0 1.7 0.6 0.8 1 1.5 8 0\nDontCare -1 -1 -10 0 0 0 0 -1 -1 -1 -1000 -1000 -1000 -10\n")
    b = kitti.read_label(p)
    assert b.shape == (1, 7)
    x, y, z, h, w, l, yaw = b[0]
    assert (x, y) == pytest.approx((10.0, 2.0), abs=1e-6)
    assert z == pytest.approx(-(1.57 + 0.08) + 0.75, abs=1e-6)    # y_cam = -z - 0.08; + h/2
    assert (h, w, l) == (1.5, 1.8, 4.2)
    assert yaw == pytest.approx(-(-1.8708) - math.pi / 2, abs=1e-6)


def test_label_roundtrip_with_calib_file(tmp_path):
    th = 0.02
    R = np.array([[math.cos(th), 0, math.sin(th)], [0, 1, 0], [-math.sin(th), 0, math.cos(th)]])
    calib = kitti.Calib(np.array([[0.01, -1, 0, 0.02], [0, 0.01, -1, -0.07], [1, 0, 0.01, -0.3]]),
                        R)
    kitti.write_calib(tmp_path / "calib" / "000003.txt", calib)
    c2 = kitti.read_calib(tmp_path / "calib" / "000003.txt")
    np.testing.assert_allclose(c2.Tr_velo_to_cam, calib.Tr_velo_to_cam)
    np.testing.assert_allclose(c2.R0_rect, calib.R0_rect)
    boxes = np.array([[12.0, -3.0, -0.9, 1.5, 1.7, 4.0, 2.5], [25.0, 7.0, -0.8, 1.6, 1.9, 4.5, -1.0]])
    kitti.write_label(tmp_path / "label_2" / "000003.txt", boxes, c2)
    kitti.write_velodyne(tmp_path / "velodyne" / "000003.bin", np.zeros((3, 4), np.float32))
    folder = kitti.KittiFolder(tmp_path)
    assert folder.ids == ["000003"]
    pts, back = folder[0]
    assert pts.shape == (3, 4)
    # positions / dims to the 4 decimals written; yaw modulo 2 pi
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=2e-3)
    dyaw = (back[:, 6] - boxes[:, 6] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(dyaw, 0, atol=2e-3)


def test_folder_with_training_split(tmp_path):
    kitti.write_velodyne(tmp_path / "training" / "velodyne" / "000001.bin", np.ones((2, 4)))
    f = kitti.KittiFolder(tmp_path)
    assert len(f) == 1 and f.boxes("000001").shape == (0, 7)
