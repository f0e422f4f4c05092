"""Geometry and cost of synapse layers, defined once: index rules, fan-in/fan-out, MACs.

Index rule of one spatial axis (:class:`Axis`): output ``o`` reads input ``i`` through kernel
tap ``m`` when ``i = s*o + d*m - p`` (convolution, pooling) or ``o = s*i + d*m - p``
(transposed convolution); a pair whose index falls outside ``[0, n)`` is no synapse (padding,
cropped border). :func:`tap_matrix` tabulates it; every count below derives from it:

* :func:`axis_fanout`: per input index, the (output, tap) pairs that read it (fan-out along
  the axis; the simulator's event counts use it);
* :func:`fan_in`: synapses per target neuron away from the borders (the smallest tile's
  input axons in ``passes/limits``): conv ``C_in/groups * kh * kw``, transposed conv
  ``C_in/groups * ceil(kh/sh) * ceil(kw/sw)`` (dilation 1), linear ``N_in``, pool ``kh * kw``;
* :func:`layer_counts` ``-> (macs_paper, connections)``: ``macs_paper`` is the paper's
  convention ``C_in/groups * kh * kw * C_out * H_out * W_out`` for convolutions *and*
  transposed convolutions (the latter counted at output resolution), ``kh * kw * C *
  H_out * W_out`` for pooling, ``N_in * N_out`` for linear layers; ``connections`` are the
  synapses that exist: (output, tap) pairs inside the input per axis, multiplied over the
  axes, times input channels per group times output channels.

Users: ``reports/static`` (``nircompile inspect``), ``passes/calibrate`` (cost of a
calibration run), ``passes/limits`` (fan-in), ``backends/loihi2_sim/accounting`` and the
mapper (``backends/loihi2_map``: its :class:`Axis` and tile connection counts).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from nircompile.ir import Conv2d, ConvTranspose2d, Linear, SumPool2d
from nircompile.ir.nir_forms import transpose_to_conv_weight  # noqa: F401  (its one definition)


@dataclass(frozen=True)
class Axis:
    """One spatial axis of a synapse group (module doc): ``n_in``/``n_out`` sizes, kernel
    ``k``, stride ``s``, padding ``p``, dilation ``d``; ``transposed`` for a transposed
    convolution."""

    n_in: int
    n_out: int
    k: int = 1
    s: int = 1
    p: int = 0
    d: int = 1
    transposed: bool = False


@lru_cache(maxsize=4096)
def tap_matrix(ax: Axis) -> np.ndarray:
    """``T[o, i]`` = number of kernel taps connecting input ``i`` to output ``o`` (read-only)."""
    T = np.zeros((ax.n_out, ax.n_in), np.int32)
    m = np.arange(ax.k)
    if not ax.transposed:
        o = np.arange(ax.n_out)[:, None]
        i = ax.s * o + ax.d * m[None, :] - ax.p
        oo = np.broadcast_to(o, i.shape)
        ok = (i >= 0) & (i < ax.n_in)
        np.add.at(T, (oo[ok], i[ok]), 1)
    else:
        i = np.arange(ax.n_in)[:, None]
        o = ax.s * i + ax.d * m[None, :] - ax.p
        ii = np.broadcast_to(i, o.shape)
        ok = (o >= 0) & (o < ax.n_out)
        np.add.at(T, (o[ok], ii[ok]), 1)
    T.setflags(write=False)
    return T


def axis_fanout(ax: Axis) -> np.ndarray:
    """Per input index: the (output, tap) pairs that read it (int64, length ``n_in``)."""
    return tap_matrix(ax).sum(axis=0, dtype=np.int64)


def axis_taps(ax: Axis) -> int:
    """(output, tap) pairs of the axis that exist (inside both ranges)."""
    return int(tap_matrix(ax).sum(dtype=np.int64))


def block_taps(ax: Axis, b: int) -> np.ndarray:
    """Per block of ``b`` consecutive outputs (the last may be shorter): its (output, tap)
    pairs inside the input. A tile's connections are the product of its blocks' taps over
    the axes times its output channels times the input channels per group."""
    return np.add.reduceat(tap_matrix(ax), np.arange(0, ax.n_out, int(b)), axis=0).sum(
        axis=1, dtype=np.int64)


def axis_fanout_conv(n_in: int, n_out: int, k: int, s: int, p: int, d: int) -> np.ndarray:
    """:func:`axis_fanout` of a convolution or pooling axis."""
    return axis_fanout(Axis(int(n_in), int(n_out), int(k), int(s), int(p), int(d)))


def axis_fanout_convt(n_in: int, n_out: int, k: int, s: int, p: int, d: int) -> np.ndarray:
    """:func:`axis_fanout` of a transposed-convolution axis: taps landing inside the output."""
    return axis_fanout(Axis(int(n_in), int(n_out), int(k), int(s), int(p), int(d), True))


def spatial_axes(node, in_shape, out_shape) -> tuple[Axis, Axis]:
    """The two spatial axes of a conv, transposed-conv or pool node between the per-sample
    ``(C, H, W)`` shapes ``in_shape`` and ``out_shape``."""
    (_, hi, wi), (_, ho, wo) = tuple(in_shape)[-3:], tuple(out_shape)[-3:]
    if isinstance(node, (Conv2d, ConvTranspose2d)):
        kh, kw = node.weight.shape[2:]
        d, t = node.dilation, isinstance(node, ConvTranspose2d)
    elif isinstance(node, SumPool2d):          # AvgPool2d included
        kh, kw = node.kernel_size
        d, t = (1, 1), False
    else:
        raise TypeError(f"{type(node).__name__} has no spatial axes")
    return (Axis(hi, ho, kh, node.stride[0], node.padding[0], d[0], t),
            Axis(wi, wo, kw, node.stride[1], node.padding[1], d[1], t))


def channels(node, in_shape) -> tuple[int, int, int]:
    """``(c_in, c_out, groups)`` of a synapse node (a pool is depthwise: groups = C)."""
    if isinstance(node, Conv2d):
        co, cig = node.weight.shape[:2]
        return int(cig * node.groups), int(co), int(node.groups)
    if isinstance(node, ConvTranspose2d):
        ci, cog = node.weight.shape[:2]
        return int(ci), int(cog * node.groups), int(node.groups)
    if isinstance(node, SumPool2d):
        c = int(tuple(in_shape)[0])
        return c, c, c
    if isinstance(node, Linear):
        no, ni = node.weight.shape
        return int(ni), int(no), 1
    raise TypeError(f"not a synapse node: {type(node).__name__}")


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def fan_in(node) -> int:
    """Synapses per target neuron of one synapse node, away from the borders (module doc)."""
    if isinstance(node, Conv2d):
        return int(node.weight.shape[1] * node.weight.shape[2] * node.weight.shape[3])
    if isinstance(node, ConvTranspose2d):
        kh, kw = node.weight.shape[2:]
        return int(node.weight.shape[0] // node.groups * _ceil_div(kh, node.stride[0])
                   * _ceil_div(kw, node.stride[1]))
    if isinstance(node, Linear):
        return int(node.weight.shape[1])
    if isinstance(node, SumPool2d):
        return int(node.kernel_size[0] * node.kernel_size[1])
    raise TypeError(type(node).__name__)


def fan_in_text(node) -> str:
    """:func:`fan_in` as its factors (``"C x kh x kw"``) for messages."""
    if isinstance(node, Conv2d):
        c, kh, kw = node.weight.shape[1:]
        return f"{c}x{kh}x{kw}"
    if isinstance(node, ConvTranspose2d):
        kh, kw = node.weight.shape[2:]
        return (f"{node.weight.shape[0] // node.groups}x{_ceil_div(kh, node.stride[0])}x"
                f"{_ceil_div(kw, node.stride[1])}")
    if isinstance(node, Linear):
        return str(node.weight.shape[1])
    return f"{node.kernel_size[0]}x{node.kernel_size[1]}"


def taps_per_pixel(node) -> int:
    """Kernel taps per output pixel (``fan_in`` without the channel factor): the input axons
    of a tile with population axons (one axon per presynaptic pixel)."""
    if isinstance(node, Conv2d):
        return fan_in(node) // int(node.weight.shape[1])
    if isinstance(node, ConvTranspose2d):
        return fan_in(node) // int(node.weight.shape[0] // node.groups)
    return fan_in(node)


def _rows(node, in_shape) -> int:
    """The rows a Linear is applied to: the product of its input's axes but the last, or 1
    where it reads the whole sample as one vector (a lowered network's dense group reads
    its source population flat, whatever that population's shape)."""
    if in_shape is None:
        return 1
    shape = tuple(int(d) for d in in_shape)
    if int(np.prod(shape, dtype=np.int64)) == int(node.weight.shape[1]):
        return 1
    return int(np.prod(shape[:-1], dtype=np.int64))


def macs_paper(node, in_shape, out_shape) -> int:
    """Multiply-accumulates of one step in the paper's convention (module doc)."""
    if isinstance(node, Linear):
        return int(node.weight.size) * _rows(node, in_shape)
    c_in, c_out, groups = channels(node, in_shape)
    ay, ax = spatial_axes(node, in_shape, out_shape)
    return int(c_in // groups * ay.k * ax.k * c_out * ay.n_out * ax.n_out)


def connections(c_out: int, cin_per_group: int, ay: Axis, ax: Axis) -> int:
    """Synapses that exist between a source and ``c_out`` output channels reading
    ``cin_per_group`` input channels each through the axes ``ay``, ``ax``."""
    return int(c_out) * int(cin_per_group) * axis_taps(ay) * axis_taps(ax)


def layer_counts(node, in_shape, out_shape) -> tuple[int, int]:
    """``(macs_paper, connections)`` of one synapse node (module doc)."""
    if isinstance(node, Linear):
        n = int(node.weight.size) * _rows(node, in_shape)
        return n, n
    c_in, c_out, groups = channels(node, in_shape)
    ay, ax = spatial_axes(node, in_shape, out_shape)
    return macs_paper(node, in_shape, out_shape), connections(c_out, c_in // groups, ay, ax)
