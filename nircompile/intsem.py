"""The integer semantics of the Loihi-2-style target, defined once (``docs/semantics.md``).

Every integer consumer uses these definitions: the numpy reference simulator
(``backends/loihi2_sim/reference.py``), the ONNX export's constants
(``backends/onnx_export.py``), the quantizer's ranges (``nircompile/passes/quantize.py``);
the fast engines are tested bit for bit against the reference. Per population with synapse
groups ``g`` and timestep ``t`` (all values int64, ``D = 2**decay_bits``,
``k = state_shift``)::

    a[t] = sum_g shift(sum_i weight_mant_gi * s_i, weight_exp_g)
    u[t] = wrap(decay(u[t-1], D - (du + 1)) + (a[t] << k))          # wrap: state_bits, 2's compl.
    v[t] = saturate(decay(v[t-1], D - dv) + u[t] + (bias_mant << bias_exp) - theta * s[t-1])
    s[t] = v[t] > theta,   theta = vth_mant << k                      # (subtract reset shown)

``s_i`` are binary spikes, or for groups reading the Input the graded payload
:func:`encode_input`. Bit widths are plain arguments whose defaults are the ones of
``nircompile/profiles/loihi2.json``; :meth:`BitWidths.from_profile` is the one place that
reads them from a profile. The quantizer takes the chosen profile's widths and records them
in the quantized graph (``graph.meta["bit_widths"]``); the lowered network carries them
(``Network.bits``) to the reference simulator and the ONNX export.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class BitWidths:
    """Field widths of the neuron and synapse model (defaults: the loihi2 profile).

    ``weight_bits`` signed weight mantissa, ``weight_exp_max`` the largest weight exponent
    (a group's weights are ``mant << weight_exp``); ``decay_bits`` for ``du``/``dv`` (the decay
    factors are ``f / 2**decay_bits``); ``state_bits`` for ``u`` (wraps) and ``v``
    (saturates); ``vth_bits`` unsigned threshold mantissa; ``bias_mant_bits`` signed bias
    mantissa, ``bias_exp_max`` its largest exponent; ``delay_bits``/``max_delay`` the synaptic
    delay field; ``state_shift``: ``a`` and ``vth_mant`` enter the state shifted left by it.
    """

    weight_bits: int = 8
    weight_exp_max: int = 7
    decay_bits: int = 12
    state_bits: int = 24
    vth_bits: int = 17
    bias_mant_bits: int = 13
    bias_exp_max: int = 7
    delay_bits: int = 6
    max_delay: int = 62
    state_shift: int = 6

    @classmethod
    def from_profile(cls, profile) -> "BitWidths":
        """The widths a profile declares (a mapping of constants, e.g. ``limits.Profile``);
        keys it lacks keep the loihi2 defaults."""
        base = cls()
        vals = {k: int(profile[k]) for k in base.__dataclass_fields__
                if k in profile and not isinstance(profile[k], bool)}
        return cls(**{**base.__dict__, **vals})

    def as_dict(self) -> dict[str, int]:
        """The widths as plain ints (``from_profile`` reads this back)."""
        return asdict(self)

    @property
    def v_max(self) -> int:
        """Saturation bound of ``v``: ``2**(state_bits - 1) - 1``."""
        return 2 ** (self.state_bits - 1) - 1

    @property
    def state_modulus(self) -> int:
        """``u`` wraps modulo ``2**state_bits``."""
        return 2 ** self.state_bits

    @property
    def decay_one(self) -> int:
        """The decay factor that keeps everything: ``2**decay_bits``."""
        return 2 ** self.decay_bits

    @property
    def weight_mant_max(self) -> int:
        return 2 ** (self.weight_bits - 1) - 1

    @property
    def weight_mant_min(self) -> int:
        return -(2 ** (self.weight_bits - 1))

    @property
    def vth_max(self) -> int:
        return 2 ** self.vth_bits - 1

    @property
    def bias_mant_max(self) -> int:
        return 2 ** (self.bias_mant_bits - 1) - 1

    @property
    def bias_mant_min(self) -> int:
        return -(2 ** (self.bias_mant_bits - 1))


LOIHI2 = BitWidths()
V_MAX = LOIHI2.v_max                 #: |v| saturates here (2**23 - 1)
U_MOD = LOIHI2.state_modulus         #: u wraps modulo 2**24
DECAY_BITS = LOIHI2.decay_bits       #: decay factors are f / 2**12
DECAY_ONE = LOIHI2.decay_one         #: 4096
STATE_SHIFT = LOIHI2.state_shift     #: a << 6, theta = vth_mant << 6
MAX_DELAY = LOIHI2.max_delay         #: largest synaptic delay (steps)


def decay(x, f: int, bits: int = DECAY_BITS):
    """``x * f / 2**bits`` rounded toward zero: ``sign(x) * ((|x| * f) >> bits)`` (int64)."""
    return np.sign(x) * ((np.abs(x) * f) >> bits)


def wrap(x, bits: int = LOIHI2.state_bits):
    """``x`` as a ``bits``-bit two's-complement value: ``((x + 2**(b-1)) mod 2**b) - 2**(b-1)``."""
    half = 2 ** (bits - 1)
    return ((x + half) % (2 * half)) - half


def saturate(x, v_max: int = V_MAX):
    """Clamp to ``[-v_max, v_max]``."""
    return np.clip(x, -v_max, v_max)


def shift(x, e: int):
    """``x << e`` for ``e >= 0``, arithmetic ``x >> -e`` (floor) for ``e < 0``; numpy or torch."""
    return x << e if e >= 0 else x >> (-e)


def current_factor(du, bits: int = DECAY_BITS):
    """Decay factor of ``u``: ``2**bits - (du + 1)`` (``du = 2**bits - 1``: no memory); ``du``
    an int or an int array (one per channel)."""
    return 2 ** bits - (np.asarray(du, np.int64) + 1) if np.ndim(du) else 2 ** bits - (int(du) + 1)


def voltage_factor(dv, bits: int = DECAY_BITS):
    """Decay factor of ``v``: ``2**bits - dv`` (an int, or an int array per channel)."""
    return 2 ** bits - np.asarray(dv, np.int64) if np.ndim(dv) else 2 ** bits - int(dv)


def input_levels(bits: int) -> int:
    """Largest graded input payload: ``2**bits - 1``."""
    return 2 ** int(bits) - 1


def encode_input(x, bits: int, dtype=np.int64, scale: float = 1.0,
                 signed: bool = False) -> np.ndarray:
    """Graded input spikes of float frames ``x`` (nominally in [0, scale], or [-scale,
    scale] when ``signed``; ``scale`` a power of two, :class:`~nircompile.ir.Input`):
    ``q = clip(rint(x / scale * (2**b - 1)), lo, 2**b - 1)``, ``lo`` 0 or ``-(2**b - 1)``
    when signed, round half to even."""
    top = input_levels(bits)
    x = np.asarray(x, dtype=np.float64)
    if scale != 1:
        x = x / float(scale)
    return np.clip(np.rint(x * top), -top if signed else 0, top).astype(dtype)


def theta(vth_mant, k: int = STATE_SHIFT):
    """Firing threshold in state units: ``vth_mant << k``."""
    return np.asarray(vth_mant, np.int64) << k


@dataclass
class LIFStep:
    """One neuron update: new state and the pre-wrap / pre-saturation values (counters)."""

    u: np.ndarray
    v: np.ndarray        # after the reset of this step
    s: np.ndarray        # int64 0/1 spikes
    pre_u: np.ndarray    # u before the wrap
    pre_v: np.ndarray    # v before the saturation
    v_fire: np.ndarray   # v after saturation, before a zero reset (what is compared)


def lif_step(u, v, s_prev, a, *, du, dv, theta, bias, reset: str, bias_to_u: bool = False,
             reset_delay: bool = True, widths: BitWidths = LOIHI2) -> LIFStep:
    """The integer LIF update (module doc) on int64 arrays; ``du``/``dv`` ints or arrays that
    broadcast against the state (per-channel decays); ``theta``/``bias`` likewise (already
    shifted: ``vth_mant << k``, ``bias_mant << bias_exp``).

    ``reset``: ``"subtract"`` (``- theta * r``), ``"zero"`` (``v = 0`` after a spike),
    ``"refractory"`` (``v = 0`` on the step after a spike, input included: snnTorch's zero
    reset of Synaptic/RLeaky neurons, Lava's ``LIFRefractory`` with period 1) or anything else
    for none. ``reset_delay`` (snnTorch's default): ``r = s[t-1]``; otherwise ``r`` is the
    previous state's own spike test and the threshold is also removed right after this step's
    spike (snnTorch ``reset_delay=False``). ``bias_to_u``: the bias enters ``u`` (Synaptic
    neurons, where the float model adds it to the current) instead of ``v``."""
    b = widths.decay_bits
    r = s_prev if reset_delay else (v > theta).astype(np.int64)
    pre_u = decay(u, current_factor(du, b), b) + (a << widths.state_shift)
    if bias_to_u:
        pre_u = pre_u + bias
    u = wrap(pre_u, widths.state_bits)
    pre_v = decay(v, voltage_factor(dv, b), b) + u
    if not bias_to_u:
        pre_v = pre_v + bias
    if reset == "subtract":
        pre_v = pre_v - theta * r
    v_fire = saturate(pre_v, widths.v_max)
    if reset == "refractory":            # the step after a spike keeps v = 0
        v_fire = np.where(s_prev > 0, 0, v_fire)
    s = (v_fire > theta).astype(np.int64)
    v = np.where(s > 0, 0, v_fire) if reset == "zero" else v_fire
    if not reset_delay:                  # immediate reset (snnTorch reset_delay=False)
        v = saturate(v - (s - r) * theta, widths.v_max)
    return LIFStep(u=u, v=v, s=s, pre_u=pre_u, pre_v=pre_v, v_fire=v_fire)
