"""Quantization of a lowered graph to the fixed-point neuron model (``docs/quantization.md``).

Integer semantics: :mod:`nircompile.intsem` (decay toward zero with 12-bit factors, 24-bit
``u`` wrap and ``v`` saturation, ``a << 6``, ``theta = vth_mant << 6``, graded input
``q = clip(rint(x * (2**b - 1)), 0, 2**b - 1)`` with ``b = Input.encoding_bits``); the ranges
below are those of the loihi2 profile. :class:`Quantize` takes the bit widths of the chosen
profile (``widths``, :meth:`nircompile.intsem.BitWidths.from_profile`): the mantissa, threshold
and bias ranges, the decay resolution and the state range below (``2**23``, ``2**17``, 127,
4095, 4096, 64) become those of the widths, and the quantized graph records them in
``graph.meta["bit_widths"]`` (read back by :func:`nircompile.lowered.build_network`).

Float -> integer map with the population scale ``S`` (per channel ``c``): ``v_int ~ 64 S m``,
so ``weight_mant * 2**e ~ W * S`` (``W * S / (2**b - 1)`` for graded input),
``vth_mant ~ S * threshold``, ``bias_mant << bias_exp ~ 64 * S * bias``, the start state
``v_init = rint(64 S mem_init)``, ``u_init = rint(64 S syn_init)`` (``LIFQuant``),
``dv = round((1 - beta) * 4096)``, ``du = 4095`` (no current state) or, for a synaptic
current (``LIF.alpha``, snnTorch ``Synaptic``), ``du = round(4095 - alpha * 4096)`` so that
``u`` keeps ``alpha`` per step; such a population's bias goes into ``u``
(``LIFQuant.bias_to_u``), where the float model adds it. A recurrent synapse
(``LIF.recurrent``) is one more group of the population (source: its own spikes of the
previous step), scaled and quantized with the others; its bias joins the LIF bias.

Choice of ``S`` (why): the 8-bit mantissa with one exponent per group gives every weight the
same *relative* precision whatever ``S`` is (``e`` absorbs the magnitude), and the error of a
weight relative to the threshold is ``~2**(e-1) / (S * thr) = max|W| / (254 * thr)``,
independent of ``S``. What ``S`` changes is (1) the resolution of threshold, bias and of the
floor in ``shift`` (one unit of ``a`` against ``theta = 64 S thr``): larger is better; and
(2) the range: ``|v| ~ 64 S |m|`` and ``|u| ~ 64 S |I|`` must stay below ``2**23`` and
``vth_mant = S thr`` below ``2**17``. So ``S`` is as large as the range allows:

    cap[c] = min((2**23 - 1) / (H * 64 * max|m[c]|),  (2**23 - 1) / (H * 64 * max|I[c]|),
                 (2**17 - 1) / thr[c],  4095 * 2**7 / (64 * |bias[c]|))

with ``max|m|``, ``max|I|`` measured by the float executor on the calibration frames
(``max|m|`` at least ``thr``) and ``H`` the headroom factor (default 2).

* ``per-population``: ``S = min_c cap[c]`` (one scale for the population).
* ``per-channel``: each output channel gets its own ``S[c]``, chosen so that every channel
  uses the full 8-bit mantissa range of the group exponent: with ``wn[c]`` the channel's
  largest weight relative to the group's largest (max over the population's groups, at
  least 1/128), ``S[c] = alpha / wn[c]`` with ``alpha = min_c cap[c] wn[c]`` (so
  ``S[c] <= cap[c]``). The channel scale ends up in the per-channel ``vth_mant`` and
  ``bias_mant``. A population with a pooling group uses one scale (its tap weight is a
  single scalar).

Scale search (``scale_search=True``, the default; :mod:`.scale_search`): after the snap
below, each channel's ``S[c]`` (the population's, with a pooling group) is multiplied by the
factor ``f`` in ``(1/2, 1]`` (32 candidates, the group exponents of ``S`` kept) whose rounding
minimises the current error against the threshold, weighted by the input variances measured
on the calibration frames. That estimate is then checked per channel: the graph is
quantized both ways, both are dequantized (:func:`dequantize`) and run by the float executor
on the calibration frames with every population fed the float graph's input spikes
(teacher forcing, :func:`.calibrate.run_teacher_forced`), and a channel keeps its factor only
where its spike agreement with the float graph rises (readouts, which do not spike, keep the
estimate); the candidates are 1, the estimate and the uniform factors ``CHECK_FACTORS``,
and each channel takes the one with the highest agreement (ties: the earlier). Cost: six
float runs of ``min(T, SELECT_STEPS)`` steps on the calibration frames, on a centred crop when
that exceeds ``SELECT_BUDGET_MACS``; skipped (default scales, said in the report) when even the
smallest crop costs twice the budget.
Every range still holds (``S`` only shrinks) and every parameter is still rounded to nearest.
The report's ``scale_search`` gives the method, the channels rescaled, the teacher-forced
agreements and its seconds.

Rounding: round-half-to-even (``numpy.rint``) everywhere; ``weight_exp`` is the smallest
exponent with ``|mant| <= 127``; ``bias_exp`` the smallest in 0..7 with
``-4096 <= bias_mant <= 4095``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from nircompile.errors import UserError
from nircompile.geometry import fan_in
from nircompile.intsem import LOIHI2, BitWidths, encode_input, input_levels
from nircompile.lowered import WIDTHS_META, graph_widths
from nircompile.ir import (LIF, Conv2d, ConvTranspose2d, Graph, Input, LIFQuant, Linear,
                           Readout, Relay, SumPool2d)

from .calibrate import run_with_stats
from .scale_search import CHECK_FACTORS, SEARCH_METHOD, search_scales
from .fidelity import fidelity_report, keypoint_layer
from .lower import check_lowered, group_source

# the loihi2 profile's ranges (the fine-tuning straight-through estimator uses them)
VTH_MAX = LOIHI2.vth_max
BIAS_MANT_MIN, BIAS_MANT_MAX, BIAS_EXP_MAX = (LOIHI2.bias_mant_min, LOIHI2.bias_mant_max,
                                              LOIHI2.bias_exp_max)
W_MANT_MAX = LOIHI2.weight_mant_max
MODES = ("per-channel", "per-population")
#: the teacher-forced check of the scale search: at most this many MAC-steps (a centred crop
#: of the calibration frames when larger, as the calibration does; skipped, with the default
#: scales, when even the smallest crop costs twice this) and this many timesteps
SELECT_BUDGET_MACS = 5.0e9
SELECT_STEPS = 8
SELECT_METHOD = ("; per channel, that factor or 1, whichever gives the higher teacher-forced "
                 "spike agreement (each population fed the float model's input spikes) of the "
                 "dequantized graph with the float graph on the calibration frames")


def mant_dtype(mant_max: int):
    """The smallest signed numpy integer type that holds ``-mant_max - 1 .. mant_max``."""
    for t in (np.int8, np.int16, np.int32):
        if mant_max <= np.iinfo(t).max:
            return t
    return np.int64


def _per_neuron(a, shape) -> np.ndarray:
    """A LIF parameter (scalar, ``(C,1,1)``, ``(N,)`` or per neuron ``(C,H,W)``) as a
    float64 array of rows by channel: ``(C, 1)`` where it is one value per channel (it
    broadcasts along every axis but the first), else ``(C, neurons per channel)``."""
    C = shape[0]
    if a is None:
        return np.zeros((C, 1))
    full = np.broadcast_to(np.asarray(a, np.float64), shape)     # a view: no copy
    if all(st == 0 or d == 1 for st, d in zip(full.strides[1:], shape[1:])):
        return full[(slice(None),) + (0,) * (len(shape) - 1)].reshape(C, 1).copy()
    return full.reshape(C, -1)


def _by_channel(rows: np.ndarray, shape, dtype=np.int64) -> np.ndarray:
    """Integer ``(C, n)`` rows as ``(C,)`` where every channel holds one value, else in the
    population's shape (per neuron: the integer network keeps every value)."""
    if rows.shape[1] <= 1 or np.all(rows == rows[:, :1]):
        return np.ascontiguousarray(rows[:, 0]).astype(dtype)
    return np.ascontiguousarray(rows.reshape(shape)).astype(dtype)


def _out_axis_scale(node, w: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``w`` scaled per output channel by ``s`` ``(C,)``."""
    if isinstance(node, (Conv2d, Linear)):
        return w * s.reshape((-1,) + (1,) * (w.ndim - 1))
    if isinstance(node, ConvTranspose2d):
        G = node.groups
        cin, cog = w.shape[:2]
        ws = w.reshape((G, cin // G, cog) + w.shape[2:]) * s.reshape(G, cog)[:, None, :, None, None]
        return ws.reshape(w.shape)
    raise TypeError(type(node).__name__)


def _out_channel_max(node, w: np.ndarray) -> np.ndarray:
    a = np.abs(w)
    if isinstance(node, (Conv2d, Linear)):
        return a.reshape(a.shape[0], -1).max(axis=1)
    G = node.groups
    cin, cog = w.shape[:2]
    return a.reshape((G, cin // G, cog, -1)).max(axis=(1, 3)).reshape(-1)


def quantize_mantissa(x: np.ndarray, mant_max: int = W_MANT_MAX,
                      exp: int | None = None) -> tuple[np.ndarray, int]:
    """``(mant, e)`` with ``mant * 2**e ~ x`` (round half to even), ``|mant| <= mant_max``,
    smallest such ``e`` (or ``exp`` when given and ``x`` fits it; a larger one when it does
    not); ``mant`` in :func:`mant_dtype` (int8 for the 8-bit mantissa)."""
    dt = mant_dtype(mant_max)
    m = float(np.max(np.abs(x))) if np.size(x) else 0.0
    if m == 0.0:
        return np.zeros(np.shape(x), dt), 0 if exp is None else int(exp)
    e = math.ceil(math.log2(m / mant_max) - 1e-9)  # the loop below fixes an undershoot
    if exp is not None:
        e = max(e, int(exp))
    while True:
        mant = np.rint(np.asarray(x, np.float64) / 2.0 ** e)
        if np.max(np.abs(mant)) <= mant_max:
            return mant.astype(dt), int(e)
        e += 1


def quantize_bias(b: np.ndarray, widths: BitWidths = LOIHI2) -> tuple[np.ndarray, int]:
    """``(bias_mant int64, bias_exp)`` with ``bias_mant << bias_exp ~ b``, smallest exp
    (``bias_mant`` within ``widths.bias_mant_bits`` signed, ``bias_exp <= bias_exp_max``)."""
    lo, hi, e_max = widths.bias_mant_min, widths.bias_mant_max, widths.bias_exp_max
    b = np.asarray(b)
    if b.size == 0:
        return np.rint(b).astype(np.int64), 0
    # rint(v / 2**e) does not decrease with v, so the mantissas' extremes are those of the
    # extremes of b: the exponent search needs only them (NaN stays NaN and fails alike)
    ends = np.array([np.min(b), np.max(b)])
    for e in range(e_max + 1):
        m = np.rint(ends / 2.0 ** e)
        if m[0] >= lo and m[1] <= hi:
            return np.rint(b / 2.0 ** e).astype(np.int64), e
    return np.clip(np.rint(b / 2.0 ** e_max), lo, hi).astype(np.int64), e_max


def quantize_input(x: np.ndarray, bits: int, scale: float = 1.0,
                   signed: bool = False) -> np.ndarray:
    """The frame after graded-spike encoding, in the frame's units (what the Input of a graph
    with that ``scale`` and ``signed`` reads): ``encode_input(x, b, scale=scale,
    signed=signed) / (2**b - 1) * scale``."""
    q = encode_input(x, bits, np.float64, scale, signed) / input_levels(bits)
    return (q * float(scale) if scale != 1 else q).astype(np.float32)


def _channels_rounded_to_zero(node, target: np.ndarray, mant: np.ndarray) -> list[int]:
    """Output channels whose float weights are not all zero but whose mantissas are."""
    if isinstance(node, ConvTranspose2d):
        G = node.groups
        t = target.reshape(G, target.shape[0] // G, target.shape[1], -1).transpose(0, 2, 1, 3)
        m = mant.reshape(G, mant.shape[0] // G, mant.shape[1], -1).transpose(0, 2, 1, 3)
        t, m = t.reshape(G * target.shape[1], -1), m.reshape(G * mant.shape[1], -1)
    else:
        t, m = target.reshape(target.shape[0], -1), mant.reshape(mant.shape[0], -1)
    return [int(c) for c in np.flatnonzero(np.any(t != 0, axis=1) & np.all(m == 0, axis=1))]


def _decay_const(x, shape, to_int):
    """A decay constant per population (int), per channel (``(C,)`` int64 array, when the
    float parameter differs between channels but is constant within each) or per neuron
    (int64 array of the population's shape); the flag (always False) is kept for callers
    that warned about averaging: nothing is averaged."""
    a = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    if a.size <= 1 or np.all(a == a.flat[0]):
        return int(to_int(float(a.flat[0]) if a.size else 0.0)), False
    full = np.broadcast_to(a, shape).reshape(shape[0], -1)
    return _by_channel(np.asarray(to_int(full), np.int64), shape), False


def _dv(beta, shape, one: int) -> tuple[int | np.ndarray, bool]:
    """``dv = round((1 - beta) * one)`` (0..one-1; ``one = 2**decay_bits``), per channel where
    beta is; averaged?"""
    return _decay_const(beta, shape, lambda b: np.clip(np.rint((1.0 - b) * one), 0, one - 1))


def _du(alpha, shape, one: int) -> tuple[int | np.ndarray, bool, bool]:
    """``du`` with ``(one - (du + 1)) / one ~ alpha`` (0..one-1); averaged?; clipped?"""
    top = one - 1
    raw, avg = _decay_const(alpha, shape, lambda a: np.rint(top - a * one))
    return np.clip(raw, 0, top) if isinstance(raw, np.ndarray) else int(np.clip(raw, 0, top)), \
        avg, bool(np.any(np.asarray(raw) < 0))


def _each_neuron(d, shape) -> np.ndarray:
    """A decay constant of :func:`_decay_const` (int, ``(C,)`` per channel or the population's
    shape) as one value per neuron, flat."""
    a = np.asarray(d)
    if a.ndim == 1 and len(shape) > 1:
        a = a.reshape((-1,) + (1,) * (len(shape) - 1))
    return np.broadcast_to(a, tuple(shape)).reshape(-1)


def _decay_processes(dv, du, shape) -> int:
    """How many distinct ``(dv, du)`` pairs the population's neurons have (each is one decay
    process of the chip). Pairs are counted per channel where neither constant is per
    neuron, and per neuron only where one is (one int64 key per neuron: a 2-row
    ``np.unique(axis=1)`` over every neuron of a full-width layer took seconds each)."""
    a, b = np.asarray(dv), np.asarray(du)
    if a.ndim == 0 and b.ndim == 0:
        return 1
    if a.ndim <= 1 and b.ndim <= 1:
        a, b = np.broadcast_arrays(a.reshape(-1), b.reshape(-1))
    else:
        a, b = _each_neuron(a, shape), _each_neuron(b, shape)
    key = (a.astype(np.int64) << 32) | (b.astype(np.int64) & 0xFFFFFFFF)
    return int(len(np.unique(key)))


def _jsonable(d):
    return d.tolist() if isinstance(d, np.ndarray) else d


def _start_state(n: str, lif, unit: float, S: np.ndarray, shape, widths: BitWidths):
    """``(v_init, u_init)`` of population ``n`` in state units (``LIFQuant``): ``rint(unit S
    mem_init)`` and ``rint(unit S syn_init)``, as the threshold ``vth_mant << 6 ~ 64 S thr``
    (None where the float start is 0). A start outside the ``state_bits`` range is refused."""
    out = []
    for name, a in (("mem_init", lif.mem_init), ("syn_init", lif.syn_init)):
        if a is None or not np.any(np.asarray(a)):
            out.append(None)
            continue
        x = np.rint(unit * S[:, None] * _per_neuron(a, shape))
        if np.any(np.abs(x) > widths.v_max):
            raise UserError(
                f"{n}: its start state ({name}, a NIR neuron's v_reset or v_leak) is "
                f"{float(np.max(np.abs(x)) / widths.v_max):.3g} x the {widths.state_bits}-bit "
                "state range at the population's scale: lower |v_reset| against the "
                "threshold, or use --target float")
        out.append(_by_channel(x.astype(np.int64), shape))
    return tuple(out)


class Quantize:
    """Quantize a lowered graph (module docstring).

    ``calib``/``timesteps``: frames for the membrane statistics (unless ``lif_stats`` is
    given: ``{lif: {"max_abs_mem": (C,), "max_abs_in": (C,)}}``). ``heldout`` and
    ``reference`` (spikes of the float graph on ``heldout``; computed when None) drive the
    (``stats_source``: an object, e.g. the :class:`FoldGroupNorm` pass, whose ``lif_stats`` /
    ``heldout_spikes`` are reused when set, saving two runs)
    fidelity report, measured by running :func:`dequantize` of the result through the float
    executor on :func:`quantize_input` frames (an approximation of the integer simulator).
    ``widths``: the target's bit widths (the profile's, default the loihi2 profile).
    """

    name = "quantize"
    requires = ("lowered",)
    ensures = ("quantized",)

    def __init__(self, calib: np.ndarray, timesteps: int, mode: str = "per-channel",
                 input_bits: int = 8, headroom: float = 2.0, lif_stats: dict | None = None,
                 heldout: np.ndarray | None = None, reference: dict | None = None,
                 stats_source=None, widths: BitWidths = LOIHI2, scale_search: bool = True):
        if mode not in MODES:
            raise UserError(f"--quant-mode {mode!r} is unknown; use one of {', '.join(MODES)}")
        if not 1 <= int(input_bits) <= 24:
            raise UserError(f"--input-bits {input_bits} is out of range; use 1..24")
        if headroom < 1:
            raise UserError(f"headroom factor {headroom} must be >= 1")
        self.calib, self.timesteps, self.mode = calib, int(timesteps), mode
        self.bits, self.headroom, self.lif_stats = int(input_bits), float(headroom), lif_stats
        self.heldout, self.reference = heldout, reference
        self.stats_source = stats_source  # e.g. the FoldGroupNorm pass: reuse its runs
        self.widths = widths
        self.scale_search = bool(scale_search)
        self._stats: dict | None = None
        self._factors: dict = {}
        self._per_population: dict = {}
        self.search_seconds = 0.0
        self.unit = 2 ** widths.state_shift   # one unit of ``v`` per unit of ``a``
        self.in_scale = 1.0                   # the Input's scale (set per graph)
        self.in_signed = False                # whether its graded spikes carry a sign
        self.report: dict = {}
        self.warnings: list[str] = []

    def __call__(self, graph: Graph):
        problems = check_lowered(graph)
        if problems:
            raise UserError("quantization needs a lowered graph: " + "; ".join(problems[:3]))
        t0 = time.perf_counter()
        (inp,) = graph.input_names()
        self.in_scale = float(graph.node(inp).scale)
        self.in_signed = bool(graph.node(inp).signed)
        stats = self.lif_stats
        src = self.stats_source
        if stats is None and src is not None and getattr(src, "lif_stats", None) is not None:
            stats = src.lif_stats
            if self.reference is None:
                self.reference = getattr(src, "heldout_spikes", None)
        if stats is None:
            stats = run_with_stats(graph, self.calib, self.timesteps, gn=False, lif=True,
                                   spikes_from=None).lif
        float_graph = graph.copy() if self.heldout is not None else None
        shapes = graph.infer_shapes()
        L = 2 ** self.bits - 1
        self._stats = stats
        if self.scale_search:
            factors, sel = self._select(graph, shapes, stats, L)
            pops = self._quantize_all(graph, shapes, stats, L, "given", factors)
            self.report_search = {"method": SEARCH_METHOD + SELECT_METHOD, **sel,
                                  "seconds": round(self.search_seconds, 3)}
        else:
            pops = self._quantize_all(graph, shapes, stats, L, "off")
        w = self.widths
        self.report = {"mode": self.mode, "input_bits": self.bits,
                       "headroom_factor": self.headroom,
                       "headroom_definition": f"2**{w.state_bits - 1} / ({self.unit} * S * "
                                              "max|m|) on the calibration frames (membrane); "
                                              "same with max|I| (current)",
                       "populations": pops}
        if self.scale_search:
            self.report["scale_search"] = self.report_search
        if w != LOIHI2:
            self.report["bit_widths"] = w.as_dict()
        worst = min(pops, key=lambda k: pops[k]["headroom_v"]) if pops else None
        if worst:
            self.report["min_headroom"] = {"population": worst,
                                           "headroom_v": pops[worst]["headroom_v"]}
        if self.heldout is not None:
            self.report["fidelity"] = self._fidelity(float_graph, graph)
        self.report["warnings"] = self.warnings
        self.report["seconds"] = round(time.perf_counter() - t0, 3)
        return graph, True

    def _relay(self, graph: Graph, n: str) -> dict:
        """Exact OR population, scale ``S = 2``: tap ``mant 2, exp 0``, ``vth_mant = 1``
        (``theta = 64``, float threshold 0.5), ``dv = du = 4095``, zero reset. With ``count``
        spikes in the window ``v = 128 * count`` (a zero ``v`` decays to 0, a spike resets
        it), so ``s = v > 64 = (count >= 1)``, the max of the spikes. (64, 4095: with the
        widths' ``2**state_shift`` and ``2**decay_bits - 1``.)"""
        lif = graph.node(n)
        top = self.widths.decay_one - 1
        for g in graph.inputs(n):
            node = graph.node(g)
            src = graph.node(group_source(graph, g))
            counts = type(node) is Linear and np.array_equal(node.weight, np.rint(np.clip(
                node.weight, 0, None))) and node.bias is None
            if not (type(node) is SumPool2d or counts) or not isinstance(src, LIF):
                raise UserError(f"{n}: a relay population must read sum pools of spikes, "
                                f"{g} is a {node.op} of {type(src).__name__}")
            # a Linear of window counts (a sum pool composed with an index map): 2 per tap
            node.weight_mant = np.asarray(2, np.int64) if type(node) is SumPool2d else (
                2 * node.weight.astype(np.int64))
            node.weight_exp = 0
        lif.quant = LIFQuant(du=top, dv=top, vth_mant=np.ones(1, np.int64),
                             bias_mant=np.zeros(1, np.int64), bias_exp=0,
                             scale=np.full(graph.infer_shapes()[n][0], 2.0))
        return {"mode": "relay (exact OR)", "scale_min": 2.0, "scale_max": 2.0, "dv": top,
                "headroom_v": float(self.widths.v_max / (2 * self.unit)), "headroom_u": None,
                "vth_mant_min": 1,
                "vth_mant_max": 1, "bias_exp": 0,
                "groups": {g: {"weight_exp": 0, "graded_input": False, "max_abs_mant": 2,
                               "max_rel_error": 0.0} for g in graph.inputs(n)}}

    def _population(self, graph: Graph, n: str, shapes, st, L, search: str = "off",
                    factors: np.ndarray | None = None) -> dict:
        """Quantize population ``n``; ``search``: ``"off"`` (the largest scales),
        ``"estimate"`` (:mod:`.scale_search`, factors kept in ``self._factors``) or
        ``"given"`` (the scales times ``factors``, ``(C,)``)."""
        lif = graph.node(n)
        if isinstance(lif, Relay):
            return self._relay(graph, n)
        readout = isinstance(lif, Readout)
        w = self.widths
        unit, v_max, vth_max, w_max = self.unit, w.v_max, w.vth_max, w.weight_mant_max
        shape = shapes[n]
        C = shape[0]
        thr_rows = _per_neuron(lif.threshold, shape)   # (C, neurons per channel)
        if readout:  # never spikes: no threshold to resolve, only range
            thr_rows = np.zeros_like(thr_rows)
        thr_raw = thr_rows.max(axis=1)   # the channel's largest threshold sets its range
        if np.any(thr_rows < 0):
            raise UserError(f"{n}: threshold {float(thr_rows.min()):g} is negative; the target's "
                            "threshold (vth_mant << 6) is unsigned: retrain with thresholds > 0")
        if np.any(thr_rows == 0) and not readout:
            self.warnings.append(f"{n}: threshold 0: the population fires whenever its "
                                 "membrane is positive (vth_mant = 0)")
        beta_raw = np.asarray(lif.beta, np.float64)
        if np.any((beta_raw < 0) | (beta_raw > 1)):
            self.warnings.append(f"{n}: beta {beta_raw.min():g}..{beta_raw.max():g} lies outside "
                                 "[0, 1]; clamped to [0, 1] as snnTorch does")
        thr = np.maximum(thr_raw, 1e-12)
        rec = lif.recurrent
        if rec is not None and rec.bias is not None:
            # a constant every step: the same current as a population bias (exact)
            rb = np.asarray(rec.bias, np.float32).reshape((-1,) + (1,) * (len(shape) - 1))
            lif.bias = rb if lif.bias is None else (lif.bias + rb).astype(np.float32)
            rec.bias = None
        bias_rows = _per_neuron(lif.bias, shape)
        bias = np.abs(bias_rows).max(axis=1)   # the channel's largest |bias| sets its range
        groups = graph.inputs(n)
        nodes = {g: graph.node(g) for g in groups}
        graded_of = {g: isinstance(graph.node(group_source(graph, g)), Input) for g in groups}
        if rec is not None:
            groups = groups + [f"{n}.recurrent"]
            nodes[f"{n}.recurrent"] = rec
            graded_of[f"{n}.recurrent"] = False
        if st is None and readout:  # no threshold to assume a range from
            raise UserError(f"{n}: the readout population has no calibration statistics, and "
                            "its scale comes from its measured range alone; pass calibration "
                            "frames that reach it (--calib FILE.npy)")
        if st is None:
            self.warnings.append(f"{n}: no calibration statistics; headroom assumes |m| <= "
                                 "4 * threshold")
            mmax, imax = 4 * thr, 4 * thr
        else:
            mmax = np.maximum(st["max_abs_mem"], thr)
            imax = st["max_abs_in"]
        if readout:
            mmax = np.maximum(mmax, 1e-12)
        cap = v_max / (self.headroom * unit * mmax)
        with np.errstate(divide="ignore"):
            cap = np.minimum(cap, np.where(imax > 0, v_max / (self.headroom * unit * imax), np.inf))
            if not readout:
                cap = np.minimum(cap, vth_max / thr)
            cap = np.minimum(cap, np.where(bias != 0, w.bias_mant_max * 2 ** w.bias_exp_max /
                                           (unit * np.abs(bias)), np.inf))
            # every group's largest weight of a channel within mant_max << weight_exp_max
            # state units (a weight far above the threshold: the scale gives way, not the
            # exponent field)
            for g in groups:
                node = nodes[g]
                k = 1.0 / L if graded_of[g] else 1.0
                cm = (np.full(C, abs(float(node.tap()))) if isinstance(node, SumPool2d)
                      else _out_channel_max(node, node.weight.astype(np.float64))) * k
                cap = np.minimum(cap, np.where(cm > 0, w_max * 2.0 ** w.weight_exp_max / cm,
                                               np.inf))
        has_pool = any(isinstance(nodes[g], SumPool2d) for g in groups)
        mode = "per-population" if has_pool else self.mode
        self._per_population[n] = mode == "per-population"
        if mode == "per-population":
            S = np.full(C, float(cap.min()))
        else:
            wn = np.zeros(C)
            for g in groups:
                node = nodes[g]
                cm = _out_channel_max(node, node.weight.astype(np.float64))
                if cm.max() > 0:
                    wn = np.maximum(wn, cm / cm.max())
            wn = np.maximum(wn, 1.0 / (w_max + 1))
            alpha = float((cap * wn).min())
            S = alpha / wn
        S = S.astype(np.float64)
        # Snap to the exponent grid of the largest group: scale S down (by at most 2x, which
        # only adds headroom) so that its largest mantissa is exactly 127 (full 8-bit range).
        big = [g for g in groups if not isinstance(nodes[g], SumPool2d)]
        if big:
            g0 = max(big, key=lambda g: fan_in(nodes[g]))
            node = nodes[g0]
            k = 1.0 / L if graded_of[g0] else 1.0
            m = float(np.max(np.abs(_out_axis_scale(node, node.weight.astype(np.float64), S)))) * k
            if m > 0:
                e = math.ceil(math.log2(m / w_max))
                f = w_max * 2.0 ** e / m
                if f > 1 + 1e-9:
                    S = S * (f / 2)
        exps: dict = {}
        if search != "off" and big and (readout or float((S * thr).min()) >= 64):
            S, exps, fac = self._search(graph, n, groups, nodes, graded_of, S, L,
                                        mmax if readout else thr, mode == "per-population",
                                        factors if search == "given" else None)
            self._factors[n] = fac
        grep = {}
        for g in groups:
            node = nodes[g]
            graded = graded_of[g]
            k = 1.0 / L if graded else 1.0
            if isinstance(node, SumPool2d):
                target = np.asarray(node.tap() * S[0] * k)
                mant, e = quantize_mantissa(target, w_max, exps.get(g))
                node.weight_mant, node.weight_exp = np.asarray(mant, np.int64).reshape(()), e
                err = float(abs(mant * 2.0 ** e - target) / max(abs(float(target)), 1e-30))
            else:
                target = _out_axis_scale(node, node.weight.astype(np.float64), S) * k
                mant, e = quantize_mantissa(target, w_max, exps.get(g))
                node.weight_mant, node.weight_exp = mant, e
                lost = _channels_rounded_to_zero(node, target, mant)
                if lost:
                    self.warnings.append(f"{g}: all weights of output channel(s) {lost[:8]} "
                                         f"round to zero at {w.weight_bits}-bit precision")
                m = np.max(np.abs(target))
                err = float(np.max(np.abs(mant * 2.0 ** e - target)) / m) if m else 0.0
            grep[g] = {"weight_exp": int(e), "graded_input": graded,
                       "max_abs_mant": int(np.max(np.abs(node.weight_mant))),
                       "max_rel_error": err}
        vth_float = S[:, None] * thr_rows
        if readout:  # the largest threshold: |v| stays below it by the calibrated headroom
            vth_float = np.full((C, 1), float(vth_max))
        if np.any((thr_rows > 0) & (vth_float < 0.5)):
            ratio = float(np.max(mmax / thr))
            raise UserError(
                f"{n}: the membrane reaches {ratio:.3g} x its threshold on the calibration "
                f"data; a {w.state_bits}-bit membrane with headroom {self.headroom:g} cannot "
                "hold that range and still resolve the threshold (it would overflow or round to "
                "0): rescale the layer's weights, raise its threshold, or check the input scale")
        if np.any((thr_rows > 0) & (vth_float < 16)):
            lo = int(np.rint(vth_float[thr_rows > 0].min()))
            self.warnings.append(f"{n}: threshold resolves to only {lo}"
                                 " threshold steps (membrane range is large against it)")
        vth = _by_channel(np.clip(np.rint(vth_float), 0, vth_max).astype(np.int64), shape)
        if mode == "per-population" and vth.ndim == 1 and np.all(vth == vth[0]):
            vth = vth[:1]
        bmant, bexp = quantize_bias(unit * S[:, None] * bias_rows, w)
        bmant = _by_channel(bmant, shape)
        dv, averaged = _dv(lif.beta, shape, w.decay_one)
        if readout and not getattr(lif, "leaky", False):
            dv, averaged = 0, False  # an integrator: v keeps (4096 - 0) / 4096
        du = w.decay_one - 1
        if lif.alpha is not None:
            du, averaged, clipped = _du(lif.alpha, shape, w.decay_one)
            if clipped:
                self.warnings.append(f"{n}: alpha = 1 (a current that never decays) is not "
                                     "representable; using du = 0 (alpha = 4095/4096)")
        lif.quant = LIFQuant(du=du, dv=dv, vth_mant=vth, bias_mant=bmant, bias_exp=int(bexp),
                             scale=S, bias_to_u=bool(lif.alpha is not None and np.any(bmant)))
        lif.quant.v_init, lif.quant.u_init = _start_state(n, lif, unit, S, shape, w)
        hv = float(v_max / (unit * np.max(S * mmax)))
        hu = float(v_max / (unit * np.max(S * imax))) if np.max(imax) > 0 else float("inf")
        if hv <= 1 or hu <= 1:
            self.warnings.append(f"{n}: headroom {min(hv, hu):.2f} <= 1; |v| may saturate")
        neuron = [k for k, a in (("vth_mant", vth), ("bias_mant", bmant), ("dv", dv),
                                 ("du", du)) if np.ndim(a) > 1]
        return {"mode": mode, "scale_min": float(S.min()), "scale_max": float(S.max()),
                **({"per_neuron": neuron} if neuron else {}),
                "max_abs_mem": float(np.max(mmax)), "max_abs_in": float(np.max(imax)),
                "headroom_v": hv, "headroom_u": hu if math.isfinite(hu) else None,
                "dv": _jsonable(dv) if np.ndim(dv) <= 1 else "per neuron",
                "du": _jsonable(du) if np.ndim(du) <= 1 else "per neuron",
                "decay_processes": _decay_processes(dv, du, shape),
                "vth_mant_min": int(vth.min()), "vth_mant_max": int(vth.max()),
                "bias_exp": int(bexp), "groups": grep}

    def _moments(self, graph: Graph, n: str, g: str, graded: bool):
        """``(mean, var, channels)`` of the input of group ``g`` of population ``n`` on the
        calibration frames (:mod:`.scale_search`), or None when not measured."""
        src = n if g == f"{n}.recurrent" else group_source(graph, g)
        if graded:
            x = quantize_input(np.asarray(self.calib), self.bits, self.in_scale,
                               self.in_signed).astype(np.float64) / self.in_scale
            x = x.reshape(x.shape[0], x.shape[1], -1)
            return x.mean(axis=(0, 2)), x.var(axis=(0, 2)), x.shape[1]
        st = (self._stats or {}).get(src)
        if st is None or "mean_spikes" not in st:
            return None
        m = np.asarray(st["mean_spikes"], np.float64)
        return m, m * (1 - m), m.shape[0]

    def _search(self, graph, n, groups, nodes, graded_of, S, L, norm, per_population,
                factors=None):
        """``(S', exponents, factors)``: the searched scales (or ``S * factors`` when given)
        and the group exponents of ``S`` they keep (:mod:`.scale_search`)."""
        t0 = time.perf_counter()
        w_max = self.widths.weight_mant_max
        ks = {g: 1.0 / L if graded_of[g] else 1.0 for g in groups}
        exps = {}
        for g in groups:
            node = nodes[g]
            t = (np.asarray(node.tap() * S[0] * ks[g]) if isinstance(node, SumPool2d) else
                 _out_axis_scale(node, node.weight.astype(np.float64), S) * ks[g])
            exps[g] = quantize_mantissa(t, w_max)[1]
        if factors is not None:
            return S * factors, exps, factors
        moments = {g: self._moments(graph, n, g, graded_of[g]) for g in groups}
        S2, fac = search_scales(groups, nodes, ks, S, np.maximum(norm, 1e-12), moments,
                                per_population, exps, w_max)
        self.search_seconds += time.perf_counter() - t0
        return S2, exps, fac

    def _quantize_all(self, graph: Graph, shapes, stats, L, search: str,
                      factors: dict | None = None) -> dict:
        pops = {}
        for n in graph.lif_names():
            fac = (factors or {}).get(n)
            pops[n] = self._population(graph, n, shapes, stats.get(n), L,
                                       "off" if search == "given" and fac is None else search,
                                       fac)
        for i in graph.input_names():
            graph.node(i).encoding_bits = self.bits
        graph.meta[WIDTHS_META] = self.widths.as_dict()
        return pops

    def _select(self, graph: Graph, shapes, stats, L) -> tuple[dict, dict]:
        """Per channel, among the factors 1, the estimate's and :data:`CHECK_FACTORS`, the
        one that gives the highest teacher-forced spike agreement with the float graph on the
        calibration frames (the module docstring; ties: the earlier); returns the factors
        and the report entry."""
        from nircompile.executor import run_float

        from .calibrate import (center_crop, choose_crop, run_teacher_forced,
                                synapse_macs_per_step, torch_threads)
        t0 = time.perf_counter()
        calib = np.asarray(self.calib)
        steps = min(self.timesteps, SELECT_STEPS)
        runs = len(CHECK_FACTORS) + 3      # the reference and every candidate
        crop = choose_crop(graph, len(calib), steps, runs, SELECT_BUDGET_MACS)
        if crop is not None:
            calib = center_crop(calib, crop)
        macs = synapse_macs_per_step(graph) * len(calib) * steps * runs
        if crop is not None:
            macs = macs * crop * crop / float(np.prod(self.calib.shape[-2:]))
        if macs > 2 * SELECT_BUDGET_MACS:
            self.search_seconds += time.perf_counter() - t0
            return {}, {"skipped": f"the check would cost ~{macs:.2e} MAC-steps (budget "
                                   f"{SELECT_BUDGET_MACS:.0e}): default scales kept"}
        warnings = list(self.warnings)
        g = graph.copy()
        self._factors = {}
        self._quantize_all(g, shapes, stats, L, "estimate")
        est, est_graph = dict(self._factors), dequantize(g)
        cands = [{n: np.ones_like(f) for n, f in est.items()}, est] + [
            {n: np.full_like(f, c) for n, f in est.items()} for c in CHECK_FACTORS]
        deqs = []
        for i, fac in enumerate(cands):
            if i != 1:   # candidate 1 (the estimate) is quantized already
                g = graph.copy()
                self._quantize_all(g, shapes, stats, L, "given", fac)
            deqs.append(dequantize(g) if i != 1 else est_graph)
        self.warnings = warnings
        with torch_threads():
            ref = run_float(graph, calib, steps).spikes
        xq = quantize_input(calib, self.bits, self.in_scale, self.in_signed)
        agree = []
        for deq in deqs:
            own = run_teacher_forced(deq, xq, steps, ref)
            agree.append({n: (own[n] == ref[n]).reshape(own[n].shape[:2] + (
                own[n].shape[2], -1)).mean(axis=(0, 1, 3)) for n in own})
        chosen, rescaled, a_def, a_best = {}, 0, [], []
        for n, fac in est.items():
            if n not in agree[0]:   # a readout: no spikes to compare, the estimate decides
                chosen[n] = fac
                continue
            A = np.stack([a[n] for a in agree])                  # (candidates, C)
            F = np.stack([c[n] for c in cands])
            if self._per_population.get(n):   # one scale: one choice for the population
                pick = np.full(A.shape[1], int(np.argmax(A.mean(axis=1))))
            else:
                pick = np.argmax(A, axis=0)
            cols = np.arange(A.shape[1])
            chosen[n] = F[pick, cols]
            rescaled += int(np.sum(chosen[n] != 1.0))
            a_def.append(float(A[0].mean()))
            a_best.append(float(A[pick, cols].mean()))
        self.search_seconds += time.perf_counter() - t0
        return chosen, {"candidates": len(cands), "channels_rescaled": rescaled,
                        "frames": int(len(calib)), "steps": int(steps),
                        "crop": crop, "mac_steps": float(macs),
                        "teacher_forced_agreement_default": round(float(np.mean(a_def)), 4)
                        if a_def else None,
                        "teacher_forced_agreement_chosen": round(float(np.mean(a_best)), 4)
                        if a_best else None}

    def _fidelity(self, float_graph: Graph, qgraph: Graph) -> dict:
        from nircompile.executor import run_float

        from .calibrate import torch_threads
        ref = self.reference
        deq = dequantize(qgraph)
        with torch_threads():
            if ref is None:
                ref = run_float(float_graph, self.heldout, self.timesteps).spikes
            test = run_float(deq, quantize_input(self.heldout, self.bits, self.in_scale,
                                                 self.in_signed),
                             self.timesteps).spikes
        outs = [qgraph.inputs(o)[0] for o in qgraph.output_names()]
        rep = fidelity_report(ref, test, outs, keypoint_layer(qgraph))
        rep["method"] = ("dequantized graph (quantized weights/thresholds/biases divided by "
                         "the scales, inputs encoded to graded spikes) run by the float "
                         "executor against the folded float graph on the held-out frames; "
                         "approximates the integer simulator (no 24-bit saturation, no "
                         "floor in shift/decay)")
        return rep


def dequantize(graph: Graph) -> Graph:
    """Float graph carrying the quantized values divided back by the scales.

    Weights ``weight_mant * 2**weight_exp / S[c]`` (times ``2**b - 1`` for groups reading the
    graded input; feed the executor :func:`quantize_input` frames), thresholds
    ``vth_mant / S``, biases ``(bias_mant << bias_exp) / (64 S)``, ``beta = 1 - dv/4096``
    (64 and 4096 from the graph's recorded bit widths).
    Pooling groups become depthwise ``Conv2d`` with the quantized tap weight. The integer
    fields are kept; rounding-toward-zero of ``decay`` and the floor of ``shift`` are not
    modelled.
    """
    g = graph.copy()
    bw = graph_widths(g)
    unit, one = 2 ** bw.state_shift, bw.decay_one
    shapes = g.infer_shapes()
    bits = {i: g.node(i).encoding_bits for i in g.input_names()}
    for n in g.lif_names():
        lif = g.node(n)
        q = lif.quant
        if q is None:
            continue
        shape = shapes[n]
        S = np.asarray(q.scale, np.float64)
        pshape = (-1,) + (1,) * (len(shape) - 1)
        Sp = np.broadcast_to(S, (shape[0],)).reshape(pshape)

        def held(a):   # a quantized field broadcast like the population: (C,1,1) or per neuron
            a = np.asarray(a, np.float64)
            if a.size == int(np.prod(shape)) and a.size != shape[0]:
                return a.reshape(shape)
            return np.broadcast_to(a.reshape(-1), (shape[0],)).reshape(pshape) if a.size \
                else a

        lif.threshold = (held(q.vth_mant) / Sp).astype(np.float32)
        lif.bias = (held(q.bias_mant) * 2.0 ** q.bias_exp / (unit * Sp)).astype(np.float32)
        dv = np.asarray(q.dv, np.float64)
        lif.beta = np.asarray(1.0 - (held(dv) if dv.size > 1 else dv) / one, np.float32)
        if lif.alpha is not None:
            du = np.asarray(q.du, np.float64)
            lif.alpha = np.asarray((one - 1 - (held(du) if du.size > 1 else du)) / one,
                                   np.float32)
        rec = lif.recurrent
        if rec is not None and rec.weight_mant is not None:
            w = rec.weight_mant.astype(np.float64) * 2.0 ** rec.weight_exp
            rec.weight = _out_axis_scale(rec, w, 1.0 / S).astype(np.float32)
        for grp in g.inputs(n):
            node = g.node(grp)
            if node.weight_mant is None:
                continue
            src = group_source(g, grp)
            b = bits.get(src)
            k = float(2 ** b - 1) if b else 1.0
            if isinstance(node, SumPool2d):
                tap = float(node.weight_mant) * 2.0 ** node.weight_exp * k / S[0]
                C = shape[0]
                conv = Conv2d(weight=np.full((C, 1) + node.kernel_size, tap, np.float32),
                              stride=node.stride, padding=node.padding, groups=C,
                              weight_mant=node.weight_mant, weight_exp=node.weight_exp,
                              delay=node.delay)
                g.g.nodes[grp]["node"] = conv
            else:
                w = node.weight_mant.astype(np.float64) * 2.0 ** node.weight_exp * k
                node.weight = _out_axis_scale(node, w, 1.0 / S).astype(np.float32)
    return g
