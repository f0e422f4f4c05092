"""BEV projection (examples/bev_detector/bev.py) on hand-made point sets."""

import math

import numpy as np
import pytest

from nircompile.examples.bev_detector.bev import PAPER_BEV, BEVConfig, points_to_bev, reduced_bev


def welford_std(values):
    n, mean, m2 = 0, 0.0, 0.0
    for v in values:
        n += 1
        d = v - mean
        mean += d / n
        m2 += d * (v - mean)
    return math.sqrt(m2 / n)


def test_paper_grid_shape():
    assert PAPER_BEV.shape == (11, 320, 320)
    assert points_to_bev(np.zeros((0, 4)), PAPER_BEV).shape == (11, 320, 320)
    assert points_to_bev(np.zeros((0, 4))).dtype == np.float32


def test_grid_indices_follow_paper_formula():
    cfg = BEVConfig()
    # x = 59.9 -> r = floor(0.1 / 0.1875) = 0 ; y = 29.9 -> c = 0
    # x = 0.1 -> r = floor(59.9 / 0.1875) = 319 ; y = -29.9 -> c = 319
    pts = np.array([[59.9, 29.9, -1.0, 0.5], [0.1, -29.9, -1.0, 0.5], [10.0, 0.0, -1.0, 0.5]])
    bev = points_to_bev(pts, cfg)
    occ = np.argwhere(bev[1] > 0)
    r3, c3 = math.floor((60 - 10) / 0.1875), math.floor(30 / 0.1875)
    assert {tuple(v) for v in occ} == {(0, 0), (319, 319), (r3, c3)}


def test_out_of_range_points_dropped():
    cfg = reduced_bev(16, 1.0)        # x in (0, 16], y in (-8, 8]
    pts = np.array([[-0.5, 0, -1, 0.1], [16.5, 0, -1, 0.1], [5, 8.5, -1, .1], [5, -8.5, -1, .1],
                    [5, 0, -3.0, 0.1], [5, 0, 1.5, 0.1]])
    assert points_to_bev(pts, cfg).sum() == 0


def test_pillar_features_and_welford():
    cfg = reduced_bev(16, 1.0)
    zs = np.array([-1.7, -1.2, -0.5, 0.3])
    inten = np.array([0.2, 0.4, 1.5, -0.1])       # clipped to [0, 1] -> 0.2 0.4 1 0
    pts = np.stack([np.full(4, 3.5), np.full(4, 0.5), zs, inten], 1)
    bev = points_to_bev(pts, cfg)
    r, c = 16 - 4, 8 - 1                           # floor((16-3.5)/1), floor((8-0.5)/1)
    span = 4.0
    f = bev[:, r, c]
    assert f[0] == pytest.approx((0.3 + 2.73) / span, abs=1e-6)
    assert f[1] == 1.0
    assert f[2] == pytest.approx((0.2 + 0.4 + 1.0 + 0.0) / 4, abs=1e-6)
    assert f[3] == pytest.approx((-1.7 + 2.73) / span, abs=1e-6)
    assert f[4] == pytest.approx(welford_std(zs + 2.73) / (span / 2), abs=1e-6)
    # height bins of 0.4 m from road level -1.73: heights .03 .53 1.23 2.03 -> bins 0 1 3 5
    assert list(f[5:]) == [1, 1, 0, 1, 0, 1]
    # every other pillar is empty and zero
    mask = np.ones((16, 16), bool)
    mask[r, c] = False
    assert np.all(bev[:, mask] == 0)


def test_welford_equivalence_many_pillars():
    rng = np.random.default_rng(0)
    cfg = reduced_bev(16, 1.0)
    pts = np.stack([rng.uniform(0.01, 16, 3000), rng.uniform(-7.99, 8, 3000),
                    rng.uniform(-2.7, 1.2, 3000), rng.uniform(0, 1, 3000)], 1)
    bev = points_to_bev(pts, cfg)
    r, c = cfg.cell_of(pts[:, 0], pts[:, 1])
    for rr, cc in [(0, 0), (5, 7), (15, 15)]:
        sel = (r == rr) & (c == cc)
        if sel.sum() < 2:
            continue
        assert bev[4, rr, cc] == pytest.approx(welford_std(pts[sel, 2] + 2.73) / 2.0, abs=1e-5)
    assert bev.min() >= 0 and bev.max() <= 1


def test_single_point_pillar_has_zero_std_and_equal_min_max():
    cfg = reduced_bev(16, 1.0)
    bev = points_to_bev(np.array([[2.5, 2.5, -1.0, 0.3]]), cfg)
    nz = np.argwhere(bev[1])[0]
    f = bev[:, nz[0], nz[1]]
    assert f[4] == 0 and f[0] == f[3] == pytest.approx(1.73 / 4)
