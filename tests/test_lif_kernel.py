"""The int32 neuron kernel (``lif_kernel.plain32``) equals the general int64 one (``lif_steps``)
bit for bit at the edges of its exactness condition (``fits_int32``), and the merged
convolution of a lowered concatenation (``fast.concat_kernel``) is taken only where exact."""

import dataclasses

import numpy as np
import pytest

from nircompile.backends.loihi2_sim import lif_kernel as lk
from nircompile.intsem import LOIHI2

pytestmark = pytest.mark.skipif(not lk.available(), reason="numba is not installed")

T = 5


def _case(rng, C, H, W, ngroups, phase, in_dtype, a_bound, fv, subtract, zero):
    """Group outputs whose shifted sum reaches +-a_bound, thresholds and biases at the
    largest magnitudes fits_int32 allows for them."""
    S = LOIHI2.state_bits
    lim = 2 ** 31 - 2 ** S - 1
    theta = rng.integers(1, 2 ** (S - 1), C).astype(np.int64)
    theta[0] = lim // 2                     # never reached: channel 0 does not spike
    bias = rng.integers(-(2 ** (S - 2)), 2 ** (S - 2), C).astype(np.int64)
    bias[-1] = -(lim // 2)                  # saturates v at -V_MAX
    exps = rng.integers(-3, 3, ngroups)
    xs, geo = [], []
    share = a_bound // ngroups
    for g in range(ngroups):
        kh, kw = (2, 2) if (phase and g == 0) else (1, 1)
        e = int(exps[g])
        # |x << e| (or |x >> -e|) <= share
        xb = share >> e if e >= 0 else share << -e
        xb = min(xb, 2 ** 24 - 1)
        x = rng.integers(-xb, xb + 1, (T, C * H * W))
        x[:, :4] = [xb, -xb, xb, -xb]
        xs.append(x.astype(in_dtype))
        geo.append((kh, kw, e))
    bound = sum((int(np.abs(x).max()) << e) if e >= 0 else -(-int(np.abs(x).max()) >> -e)
                for x, (_, _, e) in zip(xs, geo))
    return xs, geo, theta, bias, bound


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("fv", [0, 1, 3686, 4096])
def test_plain32_equals_int64_kernel(seed, fv):
    rng = np.random.default_rng(seed)
    C, H, W = [(8, 4, 6), (3, 2, 10), (16, 2, 2)][seed % 3]
    ngroups = 1 + seed % 4                  # 4: one group through acc
    phase = seed % 2 == 1
    in_dtype = [np.float32, np.int32][seed % 2]
    subtract, zero = seed % 3 != 0, seed % 3 == 0
    K = LOIHI2.state_shift
    a_bound = ((2 ** 31 - 1) >> K) if seed < 3 else 2 ** 20
    xs, geo, theta, bias, bound = _case(rng, C, H, W, ngroups, phase, in_dtype, a_bound, fv,
                                        subtract, zero)
    assert lk.fits_int32(LOIHI2, bound, int(np.abs(theta).max()), int(np.abs(bias).max()), fv)
    assert not lk.fits_int32(LOIHI2, 2 ** 31 >> K, 0, 0, fv)
    direct, rest = xs[:3], xs[3:]
    g3 = np.array(geo[:3] + [(1, 1, 0)] * (3 - len(direct)), np.int64)
    d3 = direct + [direct[0]] * (3 - len(direct))
    nel, npix = C * H * W, H * W
    wid = lk.widths(LOIHI2)
    k32 = lk.plain32(*(int(w) for w in wid))
    v0 = rng.integers(-(2 ** 23 - 1), 2 ** 23, nel).astype(np.int32)
    s0 = (rng.random(nel) < 0.5).astype(np.int8)
    out = []
    for i32 in (False, True):
        # int32: three groups read in place, the rest summed into acc; int64 (the general
        # kernel, lif_steps): the first in place
        first = 3 if i32 else 1
        acc = np.zeros((T, nel) if xs[first:] else (1, 1), np.int32 if i32 else np.int64)
        for j, x in enumerate(xs[first:]):
            kh, kw, e = geo[first + j]
            lk.accumulate(acc, x, kh, kw, e, H, W, C, j == 0, 0, npix)
        v, so = v0.copy(), np.empty((T, nel), np.int8)
        pix, st = np.empty((T, npix), np.int32), np.zeros(3, np.int64)
        for p0, p1 in ((0, npix // 2), (npix // 2, npix)):      # two pixel ranges
            if i32:
                sc = np.ldexp(np.float32(1), g3[:, 2].astype(np.int32)).astype(np.float32)
                k32(*d3, g3, sc, len(direct), acc, bool(rest), H, W, C, v, s0, subtract, zero,
                    lk.tile(theta, C).astype(np.int32), lk.tile(bias, C).astype(np.int32), fv,
                    *lk.flat_rows(so), T, pix, st, p0, p1, False)
            else:
                kh, kw, e = geo[0]
                lk.lif_steps(xs[0], kh, kw, e, acc, len(xs) > 1, H, W, C, v,
                             np.zeros(1, np.int32), 0, s0, subtract, zero, theta, bias, fv, so,
                             np.zeros((1, 1), np.int32), False, pix, st, p0, p1, wid)
        out.append((v, so, pix, st))
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)
    # fresh: v starts at 0 whatever the buffer holds
    res = []
    for fresh, vin in ((False, np.zeros(nel, np.int32)), (True, v0.copy())):
        v, so = vin, np.empty((T, nel), np.int8)
        pix, st = np.empty((T, npix), np.int32), np.zeros(3, np.int64)
        acc = np.zeros((T, nel) if rest else (1, 1), np.int32)
        for j, x in enumerate(rest):
            kh, kw, e = geo[3 + j]
            lk.accumulate(acc, x, kh, kw, e, H, W, C, j == 0, 0, npix)
        sc = np.ldexp(np.float32(1), g3[:, 2].astype(np.int32)).astype(np.float32)
        k32(*d3, g3, sc, len(direct), acc, bool(rest), H, W, C, v, s0, subtract, zero,
            lk.tile(theta, C).astype(np.int32), lk.tile(bias, C).astype(np.int32), fv,
            *lk.flat_rows(so), T, pix, st, 0, npix, fresh)
        res.append((v, so, pix, st))
    for a, b in zip(*res):
        np.testing.assert_array_equal(a, b)
    if seed < 3:
        assert out[0][3][2] > 0            # the bound is large enough to wrap u
    assert out[0][3][1] > 0                # and v saturates


def test_fits_int32_edges():
    K = LOIHI2.state_shift
    ok = (2 ** 31 - 1) >> K
    assert lk.fits_int32(LOIHI2, ok, 0, 0, 4096)
    assert not lk.fits_int32(LOIHI2, ok + 1, 0, 0, 4096)
    assert not lk.fits_int32(LOIHI2, 0, 0, 0, 4097)         # fv above 2**decay_bits
    assert not lk.fits_int32(LOIHI2, 0, 0, 0, -1)
    room = 2 ** 31 - 2 ** LOIHI2.state_bits
    assert lk.fits_int32(LOIHI2, 0, room // 2, room - room // 2 - 1, 0)
    assert not lk.fits_int32(LOIHI2, 0, room // 2, room - room // 2, 0)
    wide = dataclasses.replace(LOIHI2, decay_bits=16)
    assert not lk.fits_int32(wide, 0, 0, 0, 0)              # (|v| & mask) * f may overflow


def test_concat_kernel_only_where_exact():
    """Groups into one population that differ only in their source are merged into one
    convolution when their exponent is >= 0 (the floors of right shifts do not add)."""
    import torch
    from nircompile.backends.loihi2_sim.fast import concat_kernel, _HAS_QCONV
    from nircompile.ir import Conv2d
    from nircompile.lowered import Group
    if not _HAS_QCONV:
        pytest.skip("this torch build has no oneDNN int8 convolution")
    rng = np.random.default_rng(0)

    def group(name, src, ci, exp, k=3, pad=1):
        w = rng.integers(-100, 100, (6, ci, k, k))
        node = Conv2d(weight=w.astype(np.float32), stride=(1, 1), padding=(pad, pad),
                      weight_mant=w, weight_exp=exp)
        return Group(name, node, src, "t", in_shape=(ci, 8, 8), src_shape=(ci, 8, 8),
                     out_shape=(6, 8, 8))
    a, b = group("a", "x", 5, 1), group("b", "y", 3, 1)
    k = concat_kernel([a, b], 1, torch.device("cpu"))
    assert k is not None
    assert k is not None and k.g.src_shape == (8, 8, 8)
    cpu = torch.device("cpu")
    assert concat_kernel([group("a", "x", 5, -1), group("b", "y", 3, -1)], 1, cpu) is None
    assert concat_kernel([a, group("b", "y", 3, 2)], 1, cpu) is None          # exponents
    assert concat_kernel([a, group("b", "y", 3, 1, k=1, pad=0)], 1, cpu) is None
    # the merged output is the sum of the two groups' outputs
    from nircompile.backends.loihi2_sim.fast import GroupKernel
    xa = (torch.rand(2, 8, 8, 5) < 0.5).to(torch.int8)
    xb = (torch.rand(2, 8, 8, 3) < 0.5).to(torch.int8)
    want = (GroupKernel(a, 1, torch.device("cpu"), "f64")(xa)
            + GroupKernel(b, 1, torch.device("cpu"), "f64")(xb))
    for r0, r1 in ((0, 8), (0, 1), (3, 5), (7, 8)):
        got = k.rows_cat([xa, xb], r0, r1)
        np.testing.assert_array_equal(got.numpy(), want[:, r0:r1].numpy())
