"""The quantizer's scale search: never worse than the default scale by its own error estimate,
every weight still rounded to nearest on the kept exponent, every range kept."""

import numpy as np

from nircompile.ir import Linear
from nircompile.passes.quantize import quantize_mantissa
from nircompile.passes.scale_search import SEARCH_STEPS, SEARCH_SPAN, search_scales


def _error(node, S, e, var, thr):
    t = node.weight.astype(np.float64) * S[:, None]
    mant = np.rint(t / 2.0 ** e)
    dw = (mant * 2.0 ** e - t) / S[:, None]
    return (dw * dw * var[None]).sum(axis=1) / thr ** 2


def test_search_lowers_the_estimated_error_and_keeps_the_grid():
    rng = np.random.default_rng(0)
    node = Linear(weight=rng.uniform(-1, 1, (6, 40)).astype(np.float32))
    S = np.full(6, 1000.0)
    _, e = quantize_mantissa(node.weight * S[:, None])
    mean = rng.uniform(0.05, 0.5, 40)
    var = mean * (1 - mean)
    thr = np.ones(6)
    S2, fac = search_scales(["fc"], {"fc": node}, {"fc": 1.0}, S, thr,
                            {"fc": (mean, var, 40)}, False, {"fc": e}, 127)
    assert np.all(fac <= 1) and np.all(fac >= 2.0 ** -SEARCH_SPAN)
    assert np.all(_error(node, S2, e, var, thr) <= _error(node, S, e, var, thr))
    mant, e2 = quantize_mantissa(node.weight * S2[:, None], 127, e)
    assert e2 == e and np.abs(mant).max() <= 127
    assert np.all(np.abs(mant * 2.0 ** e - node.weight * S2[:, None]) <= 2.0 ** (e - 1))
    assert SEARCH_STEPS >= 2


def test_one_factor_per_population():
    rng = np.random.default_rng(1)
    node = Linear(weight=rng.uniform(-1, 1, (5, 30)).astype(np.float32))
    S = np.full(5, 300.0)
    _, e = quantize_mantissa(node.weight * S[:, None])
    m = np.full(30, 0.2)
    _, fac = search_scales(["fc"], {"fc": node}, {"fc": 1.0}, S, np.ones(5),
                           {"fc": (m, m * 0.8, 30)}, True, {"fc": e}, 127)
    assert np.all(fac == fac[0])


def test_no_statistics_no_search():
    node = Linear(weight=np.ones((2, 3), np.float32))
    S = np.array([5.0, 7.0])
    S2, fac = search_scales(["fc"], {"fc": node}, {"fc": 1.0}, S, np.ones(2), {"fc": None},
                            False, {"fc": 0}, 127)
    assert np.array_equal(S2, S) and np.all(fac == 1)
