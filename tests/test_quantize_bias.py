"""``quantize_bias``: the smallest exponent whose rounded mantissas fit, found from the
bias's extremes only (rounding ``v / 2**e`` to the nearest integer never decreases with v)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from nircompile.intsem import LOIHI2
from nircompile.passes.quantize import quantize_bias

W = LOIHI2


def _fits(b, e):
    m = np.rint(b / 2.0 ** e)
    return m.min() >= W.bias_mant_min and m.max() <= W.bias_mant_max


@settings(max_examples=300, deadline=None)
@given(arrays(np.float64, st.integers(1, 40),
              elements=st.floats(-1e12, 1e12, allow_nan=False, allow_infinity=False)))
def test_smallest_exponent_that_fits(b):
    mant, e = quantize_bias(b)
    assert mant.dtype == np.int64
    if _fits(b, e):
        assert np.array_equal(mant, np.rint(b / 2.0 ** e).astype(np.int64))
        assert e == 0 or not _fits(b, e - 1)
    else:   # nothing fits: the largest exponent, clipped
        assert e == W.bias_exp_max and all(not _fits(b, k) for k in range(e + 1))
        assert np.array_equal(mant, np.clip(np.rint(b / 2.0 ** e), W.bias_mant_min,
                                            W.bias_mant_max).astype(np.int64))


def test_ties_and_empty():
    mant, e = quantize_bias(np.array([0.5, -0.5, 1.5, 2.5]))
    assert e == 0 and mant.tolist() == [0, 0, 2, 2]       # round half to even
    mant, e = quantize_bias(np.zeros((0,)))
    assert e == 0 and mant.size == 0
