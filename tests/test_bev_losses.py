"""Losses and targets (examples/bev_detector/losses.py, targets.py) on hand-computed cases."""

import math

import numpy as np
import pytest
import torch

from nircompile.examples.bev_detector import losses as L
from nircompile.examples.bev_detector.bev import reduced_bev
from nircompile.examples.bev_detector.targets import bin_to_yaw, make_targets, yaw_to_bin


def test_focal_loss_hand_computed():
    pred = torch.tensor([0.5, 0.2, 0.1]).view(1, 1, 1, 3)
    y = torch.tensor([1.0, 0.5, 0.0]).view(1, 1, 1, 3)
    pos = 0.25 * math.log(2)
    n1 = 0.5 ** 4 * 0.2 ** 2 * -math.log(0.8)
    n2 = 0.1 ** 2 * -math.log(0.9)
    assert float(L.focal_loss(pred, y)) == pytest.approx(pos + n1 + n2, rel=1e-6)
    # two positives: normalised by 2
    pred2 = torch.tensor([0.5, 0.5]).view(1, 1, 1, 2)
    y2 = torch.ones(1, 1, 1, 2)
    assert float(L.focal_loss(pred2, y2)) == pytest.approx(pos, rel=1e-6)


def test_focal_clamp_and_empty_scene():
    # no positives: normalised by max(1, 0) = 1; a rate of exactly 1 on background is clamped
    pred = torch.tensor([1.0, 0.0]).view(1, 1, 1, 2).requires_grad_()
    y = torch.zeros(1, 1, 1, 2)
    loss = L.focal_loss(pred, y, eps=1e-4)
    assert float(loss.detach()) == pytest.approx((1 - 1e-4) ** 2 * -math.log(1e-4), rel=1e-3)
    assert torch.isfinite(loss)
    # straight-through clamp: a silent positive still receives a gradient
    p = torch.zeros(1, 1, 1, 1, requires_grad=True)
    L.focal_loss(p, torch.ones(1, 1, 1, 1)).backward()
    assert p.grad.item() < 0
    p2 = torch.zeros(1, 1, 1, 1, requires_grad=True)
    L.focal_loss(p2, torch.ones(1, 1, 1, 1), straight_through=False).backward()
    assert p2.grad.item() == 0


def test_two_point_focal():
    spikes = torch.tensor([1.0, 0.0, 1.0, 1.0]).view(4, 1, 1, 1, 1)   # R_e = 0.5, R_f = 0.75
    y = torch.ones(1, 1, 1, 1)
    fe, ff = 0.25 * math.log(2), 0.0625 * -math.log(0.75)
    got = L.two_point_focal_loss(spikes, y, alpha_t=0.5, w_e=0.3, w_f=0.7)
    assert float(got) == pytest.approx((0.3 * fe + 0.7 * ff) / 1.0, rel=1e-6)
    # T_e = floor(alpha_t * T): alpha_t = 0.3, T = 4 -> T_e = 1 -> R_e = 1
    got = L.two_point_focal_loss(spikes, y, alpha_t=0.3, w_e=1.0, w_f=3.0)
    fe1 = (1e-4) ** 2 * -math.log(1 - 1e-4)
    assert float(got) == pytest.approx((fe1 + 3 * ff) / 4, rel=1e-4)
    with pytest.raises(ValueError):
        L.two_point_focal_loss(spikes, y, w_e=0.7, w_f=0.3)


def test_masked_dice_and_gate():
    y = torch.zeros(1, 1, 5, 5)
    y[0, 0, 2, 2], y[0, 0, 2, 3] = 1.0, 0.5
    r = torch.zeros(1, 1, 5, 5)
    r[0, 0, 2, 2], r[0, 0, 2, 3], r[0, 0, 0, 0] = 0.5, 1.0, 1.0    # (0, 0) is outside the ROI
    # <r, y> = 1, |r| = |y| = 1.5, eps = 1: dice = 3 / 4
    assert float(L.masked_dice_loss(r, y, k=3, eps=1.0)) == pytest.approx(0.25)
    assert float(L.masked_dice_loss(r, y, k=2, eps=1.0)) == pytest.approx(0.25)   # k~ = 3
    roi = L.roi_mask(y, 3)
    assert roi.sum() == 9 and roi[0, 0, 0, 0] == 0
    spikes = r.expand(4, 1, 1, 5, 5)
    before = L.keypoint_loss(spikes, y, epoch=3, e_gate=4, lambda_d=0.1, dice_k=3)
    after = L.keypoint_loss(spikes, y, epoch=4, e_gate=4, lambda_d=0.1, dice_k=3)
    assert float(after - before) == pytest.approx(0.1 * 0.25, abs=1e-5)


def test_box_loss_population_hand_computed():
    rates = torch.full((1, 3, 3, 3), 0.5)
    rates[0, 0, 1, 1] = 0.8
    tgt = torch.zeros(1, 3, 3, 3)
    tgt[0, :, 1, 1] = torch.tensor(np.log10([1.5, 1.8, 4.0]), dtype=torch.float32)
    mask = torch.zeros(1, 3, 3, dtype=torch.bool)
    mask[0, 1, 1] = True
    errs = [abs((8 * 0.5 + 0.8) / 9 - math.log10(1.5)), abs(0.5 - math.log10(1.8)),
            abs(0.5 - math.log10(4.0))]
    assert float(L.box_loss(rates, tgt, mask, k=3)) == pytest.approx(sum(errs) / 3, rel=1e-5)
    assert float(L.box_loss(rates, tgt, mask, k=3, reduction="sum")) == pytest.approx(sum(errs),
                                                                                       rel=1e-5)
    # k = 1: the single neuron
    assert float(L.box_loss(rates, tgt, mask, k=1)) == pytest.approx(
        (abs(0.8 - math.log10(1.5)) + errs[1] + errs[2]) / 3, rel=1e-5)


def test_box_and_rot_loss_empty_keep_graph():
    x = torch.rand(2, 3, 4, 4, requires_grad=True)
    empty = torch.zeros(2, 4, 4, dtype=torch.bool)
    lb = L.box_loss(x, torch.zeros(2, 3, 4, 4), empty)
    assert float(lb.detach()) == 0.0 and lb.requires_grad
    lb.backward()
    assert x.grad is not None and float(x.grad.abs().sum()) == 0.0
    r = torch.rand(2, 31, 4, 4, requires_grad=True)
    lr = L.rotation_loss(r, torch.zeros(2, 4, 4, dtype=torch.long), empty)
    assert float(lr.detach()) == 0.0 and lr.requires_grad


def test_rotation_loss_hand_computed():
    r = torch.zeros(1, 31, 2, 2)
    r[0, 3, 0, 1] = 1.0
    r[0, 7, 1, 1] = 1.0                    # not a keypoint pixel: ignored
    tgt = torch.zeros(1, 2, 2, dtype=torch.long)
    tgt[0, 0, 1] = 3
    mask = torch.zeros(1, 2, 2, dtype=torch.bool)
    mask[0, 0, 1] = True
    z = math.e + 30
    lp3, lpj = math.log(math.e / z), math.log(1 / z)
    want = -(0.9 + 0.1 / 31) * lp3 - 30 * (0.1 / 31) * lpj
    assert float(L.rotation_loss(r, tgt, mask, label_smoothing=0.1)) == pytest.approx(want, rel=1e-5)


def test_rotation_bins():
    d = math.pi / 180
    assert list(yaw_to_bin(np.array([0, 6 * d, 8.9 * d, 179 * d, -90 * d, math.pi, 2.5 * d]))) == \
        [0, 1, 1, 30, 15, 0, 0]
    assert bin_to_yaw(15) == pytest.approx(math.pi / 2)


def test_targets():
    cfg = reduced_bev(32, 0.5)
    boxes = np.array([[8.1, 2.2, -1.0, 1.5, 1.8, 4.0, 0.5]])
    t = make_targets(boxes, cfg)
    r, c = int((16 - 8.1) // 0.5), int((8 - 2.2) // 0.5)
    assert t["heatmap"].shape == (1, 32, 32) and t["heatmap"][0, r, c] == 1.0
    assert t["mask"].sum() == 1 and t["mask"][r, c]
    assert 0 < t["heatmap"][0, r, c + 1] < 1
    np.testing.assert_allclose(t["box"][:, r, c], np.log10([1.5, 1.8, 4.0]), rtol=1e-6)
    assert t["rot"][r, c] == round(0.5 / (math.pi / 30))
    off = make_targets(np.array([[30.0, 0.0, -1, 1.5, 1.8, 4.0, 0.0]]), cfg)
    assert off["mask"].sum() == 0
