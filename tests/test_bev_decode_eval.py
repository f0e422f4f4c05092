"""Decoding, rotated BEV IoU and average precision (decode.py, geometry.py, evaluate.py)."""

import math

import numpy as np
import pytest
import torch

from nircompile.examples.bev_detector.bev import reduced_bev
from nircompile.examples.bev_detector.decode import decode_batch, decode_frame, readout
from nircompile.examples.bev_detector.evaluate import average_precision
from nircompile.examples.bev_detector.geometry import corners, iou_bev, polygon_area

CAR = [10.0, 0.0, -1.0, 1.5, 2.0, 4.0, 0.0]


def test_iou_hand_computed():
    a = np.array([CAR])
    shifted_x = np.array([[11.0, 0.0, -1.0, 1.5, 2.0, 4.0, 0.0]])     # along the length
    shifted_y = np.array([[10.0, 1.0, -1.0, 1.5, 2.0, 4.0, 0.0]])     # across
    turned = np.array([[10.0, 0.0, -1.0, 1.5, 2.0, 4.0, math.pi / 2]])
    assert iou_bev(a, a)[0, 0] == pytest.approx(1.0)
    assert iou_bev(a, shifted_x)[0, 0] == pytest.approx(6 / 10)       # 3x2 / (8 + 8 - 6)
    assert iou_bev(a, shifted_y)[0, 0] == pytest.approx(4 / 12)       # 4x1 / (16 - 4)
    assert iou_bev(a, turned)[0, 0] == pytest.approx(4 / 12)          # 2x2 / (16 - 4)
    half_turn = np.array([[10.0, 0.0, -1.0, 1.5, 2.0, 4.0, math.pi]])
    assert iou_bev(a, half_turn)[0, 0] == pytest.approx(1.0)
    far = np.array([[30.0, 0.0, -1.0, 1.5, 2.0, 4.0, 0.3]])
    assert iou_bev(a, far)[0, 0] == 0.0
    # 2 m square and the same square turned 45 deg: the octagon is the square minus four corner
    # triangles of height sqrt(2) - 1 and base 2 (sqrt(2) - 1)
    sq = np.array([[0, 0, 2, 2, 0.0]])
    d = np.array([[0, 0, 2, 2, math.pi / 4]])
    inter = 4 - 4 * (math.sqrt(2) - 1) ** 2
    assert iou_bev(sq, d)[0, 0] == pytest.approx(inter / (8 - inter))
    assert polygon_area(corners(sq)[0]) == pytest.approx(4.0)


def test_ap_perfect_none_and_ranking():
    gts = [np.array([CAR]), np.array([[20.0, 5.0, -1, 1.5, 1.8, 4.2, 1.0]])]
    perfect = [(g.copy(), np.array([0.9])) for g in gts]
    assert average_precision(perfect, gts)["ap_voc"] == pytest.approx(1.0)
    assert average_precision(perfect, gts)["ap_r40"] == pytest.approx(1.0)
    none = [(np.zeros((0, 7)), np.zeros(0)) for _ in gts]
    assert average_precision(none, gts)["ap_voc"] == 0.0
    # IoU 0.6 still counts at 0.5 but not at 0.7
    shifted = [(np.array([[11.0, 0.0, -1, 1.5, 2.0, 4.0, 0.0]]), np.array([0.8]))]
    assert average_precision(shifted, gts[:1], 0.5)["ap_voc"] == pytest.approx(1.0)
    assert average_precision(shifted, gts[:1], 0.7)["ap_voc"] == 0.0
    # a false positive ranked above the only true positive: P = 1/2 at recall 1
    fp_first = [(np.array([CAR, [30.0, 0, -1, 1.5, 2, 4, 0]]), np.array([0.5, 0.9]))]
    assert average_precision(fp_first, gts[:1])["ap_voc"] == pytest.approx(0.5)
    fp_last = [(np.array([CAR, [30.0, 0, -1, 1.5, 2, 4, 0]]), np.array([0.9, 0.5]))]
    assert average_precision(fp_last, gts[:1])["ap_voc"] == pytest.approx(1.0)
    # a duplicate detection of one car is a false positive
    dup = [(np.array([CAR, CAR]), np.array([0.9, 0.8]))] + [(gts[1], np.array([0.7]))]
    r = average_precision(dup, gts)
    # ranking: TP (0.9), FP (0.8), TP (0.7) -> envelope P = 1 to R .5, 2/3 to R 1
    assert r["ap_voc"] == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)


def _maps(cfg, cells, logdims, bins, n_bins=31):
    H, W = cfg.H, cfg.W
    kp = torch.zeros(H, W)
    box = torch.zeros(3, H, W)
    rot = torch.zeros(n_bins, H, W)
    for (r, c), ld, k in zip(cells, logdims, bins):
        kp[r, c] = 1.0
        kp[r, c + 1] = 0.5
        box[:, r - 1:r + 2, c - 1:c + 2] = torch.tensor(ld).view(3, 1, 1)
        rot[k, r, c] = 0.75
        rot[(k + 3) % n_bins, r, c] = 0.25
    return kp, box, rot


def test_decode_frame_known_maps():
    cfg = reduced_bev(32, 0.5)
    cells = [(10, 5), (20, 22)]
    dims = [(1.5, 1.8, 4.0), (1.6, 2.0, 4.5)]
    kp, box, rot = _maps(cfg, cells, [np.log10(d).tolist() for d in dims], [5, 20])
    boxes, scores = decode_frame(kp, box, rot, cfg, threshold=0.3, box_k=3)
    assert len(boxes) == 2 and np.all(scores == 1.0)
    order = np.argsort(boxes[:, 0])[::-1]           # larger x = smaller row first
    for b, (r, c), d, k in zip(boxes[order], cells, dims, [5, 20]):
        x, y = cfg.cell_center(r, c)
        assert (b[0], b[1]) == pytest.approx((x, y))
        np.testing.assert_allclose(b[3:6], d, rtol=1e-5)
        assert b[6] == pytest.approx(k * math.pi / 30)
        assert b[2] == pytest.approx(cfg.ground_z + d[0] / 2)
    # the threshold removes everything
    assert len(decode_frame(kp, box, rot, cfg, threshold=1.0)[0]) == 0


def test_decode_plateau_gives_one_box():
    cfg = reduced_bev(32, 0.5)
    kp, box, rot = _maps(cfg, [(10, 5)], [np.log10([1.5, 1.8, 4.0]).tolist()], [0])
    kp[10, 6] = 1.0                                 # equal-rate neighbour: plateau of 2 peaks
    boxes, _ = decode_frame(kp, box, rot, cfg, threshold=0.3)
    assert len(boxes) == 1


def test_readout_variants():
    T, B, H, W = 4, 2, 16, 16
    kp = torch.zeros(T, B, 1, H, W)
    kp[:, 0, 0, 3, 3] = 1
    kp[:2, 1, 0, 5, 5] = 1
    box = torch.rand(T, B, 3, H, W).round()
    rot = torch.rand(T, B, 31, H, W).round()
    mems = (torch.randn(T, B, 1, H, W), torch.randn(T, B, 3, H, W), torch.randn(T, B, 31, H, W))
    s, b, r = readout((kp, box, rot), mems, "spike")
    assert s[0, 3, 3] == pytest.approx(1.0 + 0.01 / 9)
    assert s[1, 5, 5] == pytest.approx(0.5 + 0.01 * 0.5 / 9)
    torch.testing.assert_close(b, box.mean(0))
    rr = rot.mean(0)
    torch.testing.assert_close(r, rr + 0.01 * torch.nn.functional.avg_pool2d(rr, 3, 1, 1))
    with pytest.raises(ValueError):
        readout((kp, box, rot), mems, "vmem")
    # beta = 0: the reset-free potential is v_T + theta * S_{T-1}
    lif = [(0.0, 1.0), (0.0, 0.5), (0.0, 1.0)]
    vmap = {"box_scale": [2.0, 1.0, 1.0], "box_offset": [0.1, 0.0, 0.0]}
    s, b, r = readout((kp, box, rot), mems, "vmem", lif, vmap)
    torch.testing.assert_close(s, torch.sigmoid(mems[0][-1] + kp[-2] - 1.0)[:, 0])
    torch.testing.assert_close(r, mems[2][-1] + rot[-2])
    torch.testing.assert_close(b[:, 0], 2.0 * (mems[1][-1] + 0.5 * box[-2])[:, 0] + 0.1)
    cfg = reduced_bev(16, 1.0)
    dets = decode_batch((kp, box, rot), mems, cfg, "spike", threshold=0.3)
    assert len(dets) == 2 and len(dets[0][0]) == 1 and len(dets[1][0]) == 1


def test_no_reset_potential_matches_reset_free_lif():
    import snntorch as snn

    from nircompile.examples.bev_detector.decode import no_reset_potential

    torch.manual_seed(0)
    beta, th, T = 0.8, 0.7, 6
    cur = torch.rand(T, 2, 3, 4, 4) * 0.8
    sub = snn.Leaky(beta=beta, threshold=th, reset_mechanism="subtract", init_hidden=True)
    free = snn.Leaky(beta=beta, threshold=th, reset_mechanism="none", init_hidden=True)
    spk, mem, fm = [], [], []
    for t in range(T):
        spk.append(sub(cur[t]))
        mem.append(sub.mem)
        free(cur[t])
        fm.append(free.mem)
    spk, mem = torch.stack(spk), torch.stack(mem)
    assert spk.sum() > 0
    torch.testing.assert_close(no_reset_potential(spk, mem, beta, th), fm[-1])


def test_refined_centre_is_score_centroid():
    from nircompile.examples.bev_detector.decode import refine_centres

    s = torch.zeros(8, 8)
    s[3, 3], s[3, 4], s[4, 3] = 1.0, 0.5, 0.5
    rr, cc = refine_centres(s, np.array([3]), np.array([3]), 3)
    assert rr[0] == pytest.approx(3 + 0.5 / 2) and cc[0] == pytest.approx(3 + 0.5 / 2)
    rr, cc = refine_centres(s, np.array([0]), np.array([7]), 3)     # empty window: unchanged
    assert (rr[0], cc[0]) == (0, 7)


def test_population_yaw():
    from nircompile.examples.bev_detector.decode import population_yaw
    n_bins = 31
    v = torch.zeros(n_bins, 3)
    v[5, 0] = 1.0                                   # single bin: its centre
    v[5, 1], v[6, 1] = 1.0, 1.0                     # two equal bins: half way
    v[30, 2], v[1, 2] = 1.0, 1.0                    # across the 0 == 180 deg wrap: 3 deg
    y = population_yaw(v, 4)
    step = math.pi / (n_bins - 1)
    np.testing.assert_allclose(y, [5 * step, 5.5 * step, 0.5 * step], atol=1e-6)
    cfg = reduced_bev(32, 0.5)
    kp, box, rot = _maps(cfg, [(10, 5)], [np.log10([1.5, 1.8, 4.0]).tolist()], [7])
    boxes, _ = decode_frame(kp, box, rot, cfg, threshold=0.3, yaw_window=4)
    assert boxes[0, 6] == pytest.approx(7.75 * step, abs=0.05 * step)   # bins 7 (0.75), 10 (0.25)


def test_evaluate_through_the_simulator(tmp_path):
    """The shipped checkpoint, compiled and run bit-exactly in loihi2-sim, decodes to cars."""
    from pathlib import Path

    from nircompile.examples.bev_detector import evaluate as ev
    ck = Path(ev.__file__).with_name("checkpoint.pt")
    import torch
    threads = torch.get_num_threads()
    try:  # main() pins torch to one thread, as the CLI does
        out = ev.main(["--checkpoint", str(ck), "--scenes", "6", "--engine", "loihi2-sim",
                       "--json", str(tmp_path / "e.json")])
    finally:
        torch.set_num_threads(threads)
    assert set(out["results"]) == {"spike"} and out["engine"] == "loihi2-sim"
    assert out["results"]["spike"]["n_det"] > 0 and out["results"]["spike"]["ap_voc"] > 0.2
