"""Synthetic scenes (examples/bev_detector/synthetic.py): determinism, geometry, KITTI layout."""

import math

import numpy as np
import torch

from nircompile.examples.bev_detector import kitti
from nircompile.examples.bev_detector.bev import reduced_bev
from nircompile.examples.bev_detector.synthetic import (SceneConfig, SyntheticBEVDataset,
                                                        _box_surface, collate, generate_scene,
                                                        write_dataset)

CFG = reduced_bev(32, 0.5)
SC = SceneConfig.for_bev(CFG)


def test_deterministic_by_seed():
    p1, b1 = generate_scene([3, 1], SC)
    p2, b2 = generate_scene([3, 1], SC)
    p3, _ = generate_scene([3, 2], SC)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(b1, b2)
    assert p1.shape != p3.shape or not np.array_equal(p1, p3)
    assert p1.dtype == np.float32 and p1.shape[1] == 4
    assert 0 <= p1[:, 3].min() and p1[:, 3].max() <= 1


def test_cars_sensible_and_inside_area():
    for s in range(10):
        _, b = generate_scene([7, s], SC)
        assert 1 <= len(b) <= 5
        assert np.all((b[:, 5] >= 3.6) & (b[:, 5] <= 4.8) & (b[:, 4] >= 1.55) & (b[:, 4] <= 1.95))
        assert np.all((b[:, 0] > 0) & (b[:, 0] < 16) & (np.abs(b[:, 1]) < 8))
        np.testing.assert_allclose(b[:, 2] - b[:, 3] / 2, SC.ground_z)     # on the road
        d = np.hypot(b[:, None, 0] - b[None, :, 0], b[:, None, 1] - b[None, :, 1])
        assert np.all(d[np.triu_indices(len(b), 1)] > 3.5)                  # no overlap


def test_self_occlusion_only_visible_faces():
    rng = np.random.default_rng(0)
    # car straight ahead, heading +x: only the rear face (towards the sensor) and the top
    box = np.array([10.0, 0.0, -1.0, 1.5, 1.8, 4.0, 0.0])
    p = _box_surface(rng, box, SC)
    assert len(p) > 50
    assert p[:, 0].max() < 8.0 + 0.1 or np.all(p[p[:, 0] > 8.1, 2] > -0.3)   # rear face or top
    front = p[(p[:, 0] > 11.9) & (p[:, 2] < -0.35)]
    assert len(front) == 0
    # density falls with range
    far = _box_surface(np.random.default_rng(0), box + np.array([15, 0, 0, 0, 0, 0, 0]), SC)
    assert len(far) < len(p) / 3


def test_shadow_and_road_under_car_removed():
    sc = SceneConfig.for_bev(CFG, walls=(0, 0), poles=(0, 0), small=(0, 0), cars=(1, 1),
                             ground_points=20000)
    pts, b = generate_scene([11, 0], sc)
    x, y, z, h, w, l, yaw = b[0]
    rel = pts[:, :2] - [x, y]
    lon = rel[:, 0] * math.cos(yaw) + rel[:, 1] * math.sin(yaw)
    lat = -rel[:, 0] * math.sin(yaw) + rel[:, 1] * math.cos(yaw)
    inside = (np.abs(lon) < l / 2 - 0.1) & (np.abs(lat) < w / 2 - 0.1)
    assert not np.any(inside & (pts[:, 2] < SC.ground_z + 0.1))     # no road under the car
    # behind the car, within its azimuth span, the road is hidden
    az, rng = np.arctan2(pts[:, 1], pts[:, 0]), np.hypot(pts[:, 0], pts[:, 1])
    caz, cr = math.atan2(y, x), math.hypot(x, y)
    behind = (np.abs(az - caz) < 0.02) & (rng > cr + 3) & (rng < cr + 6)
    assert behind.sum() == 0


def test_write_dataset_kitti_layout(tmp_path):
    write_dataset(tmp_path, 2, seed=5, cfg=SC)
    f = kitti.KittiFolder(tmp_path)
    assert f.ids == ["000000", "000001"]
    pts, boxes = f[1]
    p2, b2 = generate_scene([5, 1], SC)
    np.testing.assert_array_equal(pts, p2)
    np.testing.assert_allclose(boxes[:, :6], b2[:, :6], atol=2e-3)
    assert (tmp_path / "training" / "calib" / "000000.txt").exists()


def test_dataset_items_and_flip():
    ds = SyntheticBEVDataset(3, 9, CFG, SC)
    x, t = ds[0]
    assert x.shape == (11, 32, 32) and x.dtype == torch.float32
    assert t["heatmap"].shape == (1, 32, 32) and t["box"].shape == (3, 32, 32)
    assert t["rot"].dtype == torch.int64 and t["mask"].dtype == torch.bool
    assert int(t["mask"].sum()) == len(ds.boxes[0])
    xb, tb = collate([ds[i] for i in range(3)])
    assert xb.shape == (3, 11, 32, 32) and tb["mask"].shape == (3, 32, 32)
    ds.flip = True
    ds._rng = np.random.default_rng(1)
    seen = set()
    for _ in range(8):
        xf, tf = ds[0]
        flipped = not torch.equal(xf, x)
        seen.add(flipped)
        if flipped:
            torch.testing.assert_close(xf, x.flip(-1))
            m = tf["mask"]
            assert torch.equal(m, t["mask"].flip(-1))
            assert torch.equal(tf["rot"][m], 30 - t["rot"].flip(-1)[m])
    assert seen == {True, False}
