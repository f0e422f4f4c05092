"""The integer semantics of :mod:`nircompile.intsem`: each piece against its exact
mathematical definition, and a single definition in the code base."""

from __future__ import annotations

import re
from fractions import Fraction
from pathlib import Path

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from nircompile import intsem
from nircompile.passes.limits import load_profile

ROOT = Path(__file__).resolve().parents[1]
STATE = st.integers(-(2 ** 30), 2 ** 30)


def _trunc(q: Fraction) -> int:
    """Round a rational toward zero."""
    return int(q)  # int() of a Fraction truncates toward zero


@given(STATE, st.integers(0, 4096))
def test_decay_is_the_rational_product_rounded_toward_zero(x, f):
    got = int(intsem.decay(np.int64(x), f))
    assert got == _trunc(Fraction(x * f, 4096))


@given(st.lists(STATE, min_size=1, max_size=20), st.integers(0, 4096), st.integers(1, 16))
def test_decay_vectorised_and_other_widths(xs, f, bits):
    f = min(f, 2 ** bits)
    got = intsem.decay(np.array(xs, np.int64), f, bits)
    assert got.dtype == np.int64
    assert got.tolist() == [_trunc(Fraction(x * f, 2 ** bits)) for x in xs]


@given(st.integers(-(2 ** 40), 2 ** 40), st.integers(2, 32))
def test_wrap_is_twos_complement(x, bits):
    w = int(intsem.wrap(np.int64(x), bits))
    assert -(2 ** (bits - 1)) <= w < 2 ** (bits - 1)
    assert (w - x) % 2 ** bits == 0
    # the same as reinterpreting the low `bits` bits as a signed integer
    low = x & (2 ** bits - 1)
    assert w == (low - 2 ** bits if low >= 2 ** (bits - 1) else low)


@given(st.integers(-(2 ** 40), 2 ** 40), st.integers(-12, 12))
def test_shift_is_floor_of_power_of_two(x, e):
    assert int(intsem.shift(np.int64(x), e)) == Fraction(x) * Fraction(2) ** e // 1


@given(st.integers(-(2 ** 30), 2 ** 30))
def test_saturate(x):
    assert int(intsem.saturate(np.int64(x))) == max(-intsem.V_MAX, min(intsem.V_MAX, x))


@given(st.lists(st.floats(-2, 3, allow_nan=False, width=32), min_size=1, max_size=30),
       st.integers(1, 16))
def test_encode_input(xs, bits):
    top = 2 ** bits - 1
    q = intsem.encode_input(np.array(xs, np.float32), bits)
    for x, v in zip(xs, q.tolist()):
        exact = Fraction(float(np.float32(x))) * top
        lo = int(exact // 1)
        r = lo + (1 if exact - lo > Fraction(1, 2) or
                  (exact - lo == Fraction(1, 2) and lo % 2) else 0)   # half to even
        assert v == max(0, min(top, r))


def test_defaults_match_the_loihi2_profile():
    prof = load_profile("loihi2")
    assert intsem.BitWidths.from_profile(prof) == intsem.LOIHI2
    w = intsem.LOIHI2
    assert (w.v_max, w.state_modulus, w.decay_one) == (2 ** 23 - 1, 2 ** 24, 4096)
    assert (w.weight_mant_min, w.weight_mant_max, w.vth_max) == (-128, 127, 2 ** 17 - 1)
    assert (w.bias_mant_min, w.bias_mant_max, w.max_delay) == (-4096, 4095, 62)
    loihi1 = intsem.BitWidths.from_profile(load_profile("loihi1"))
    assert loihi1.weight_bits == int(load_profile("loihi1")["weight_bits"])


@given(st.integers(0, 4095), st.integers(0, 4095), st.integers(-5000, 5000),
       st.integers(1, 2 ** 17 - 1), st.sampled_from(["subtract", "zero", "none"]),
       st.lists(st.integers(-(2 ** 18), 2 ** 18), min_size=1, max_size=6))
def test_lif_step_follows_the_written_update(du, dv, bias, vth, reset, drive):
    u = v = s = np.zeros(1, np.int64)
    theta = vth << 6
    eu = ev = es = 0
    for a in drive:
        st_ = intsem.lif_step(u, v, s, np.array([a], np.int64), du=du, dv=dv, theta=theta,
                              bias=bias, reset=reset)
        pu = _trunc(Fraction(eu * (4096 - du - 1), 4096)) + a * 64
        eu = ((pu + 2 ** 23) % 2 ** 24) - 2 ** 23
        pv = _trunc(Fraction(ev * (4096 - dv), 4096)) + eu + bias - (theta * es if reset ==
                                                                    "subtract" else 0)
        vf = max(-(2 ** 23 - 1), min(2 ** 23 - 1, pv))
        es = int(vf > theta)
        ev = 0 if (reset == "zero" and es) else vf
        assert (int(st_.pre_u[0]), int(st_.u[0]), int(st_.pre_v[0])) == (pu, eu, pv)
        assert (int(st_.s[0]), int(st_.v[0]), int(st_.v_fire[0])) == (es, ev, vf)
        u, v, s = st_.u, st_.v, st_.s


def _library_sources():
    for d in ("nircompile", "backends", "frontends"):
        yield from (ROOT / d).rglob("*.py")


def test_one_definition_of_each_piece():
    """grep: the integer update pieces, the input encoding and the bit widths are defined in
    nircompile/intsem.py only; the fast engine's kernels (an optimised restatement of the
    same update, taking the widths as arguments) are tested bit for bit against it."""
    patterns = {
        "decay": r"^\s*def decay\(",
        "wrap": r"^\s*def wrap(24)?\(",
        "shift": r"^\s*def shift\(",
        "encode_input": r"^\s*def encode_input\(",
        "V_MAX": r"^\s*V_MAX\s*=",
        "U_MOD": r"^\s*U_MOD\s*=",
        "MAX_DELAY": r"^\s*MAX_DELAY\s*=",
        "encoding": r"np\.rint\([^)]*\*\s*(top|L)\b",
        "state_bits": r"2 \*\* 23\b",
        "lif_step": r"^\s*def lif_step\(",
        "BitWidths": r"^\s*class BitWidths\b",
        "width fields": r"^\s*(weight|state|decay|vth|delay)_bits:\s*int\s*=",
    }
    where: dict[str, list[str]] = {k: [] for k in patterns}
    for f in _library_sources():
        text = f.read_text()
        for k, pat in patterns.items():
            if re.search(pat, text, re.M):
                where[k].append(str(f.relative_to(ROOT)))
    for k, files in where.items():
        assert files in ([], ["nircompile/intsem.py"]), (k, files)
    assert where["decay"] == where["encode_input"] == where["V_MAX"] == ["nircompile/intsem.py"]
    assert where["lif_step"] == where["BitWidths"] == where["width fields"] == \
        ["nircompile/intsem.py"]


def test_widths_are_never_literal_constants_outside_intsem():
    """grep: no module sets a bit-width constant (a saturation bound, modulus, decay one,
    state shift, mantissa or exponent range) from a number; they all derive from
    ``intsem.BitWidths`` (the fast engine's kernels take them as arguments)."""
    pat = re.compile(r"^\s*[A-Z_]*(V_?MAX|U_MOD|DECAY_ONE|STATE_SHIFT|VTH_MAX|MANT_MAX|"
                     r"MANT_MIN|EXP_MAX|HALF|MASK)\s*=\s*[-(\s]*(\d|2 \*\*|1 <<)", re.M)
    found = [str(f.relative_to(ROOT)) for f in _library_sources() if pat.search(f.read_text())]
    assert found == []


def test_one_definition_of_the_mac_count_and_delay_balancing():
    """grep: the MAC count (paper convention and true connections) is defined in
    nircompile/geometry.py only, delay balancing in nircompile/passes/delays.py only."""
    patterns = {"nircompile/geometry.py": r"^\s*def (macs_paper|layer_counts|connections)\(",
                "nircompile/passes/delays.py": r"^\s*def (balance_delays|depths)\("}
    for home, pat in patterns.items():
        files = [str(f.relative_to(ROOT)) for f in _library_sources()
                 if re.search(pat, f.read_text(), re.M)]
        assert files == [home], (pat, files)
