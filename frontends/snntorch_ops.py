"""snnTorch frontend, the layers beyond the 2-d core of :mod:`.snntorch_fx`.

* 1-d signals: a per-sample ``(C, L)`` tensor is the graph's ``(C, 1, L)`` (an image of
  height 1; C order, so flattening it gives the same ``C * L`` values), and ``nn.Conv1d``,
  ``nn.ConvTranspose1d``, ``nn.AvgPool1d``, ``nn.MaxPool1d``, ``nn.BatchNorm1d`` become
  their 2-d forms with a ``(1, k)`` kernel and ``nn.AdaptiveAvgPool1d(n)`` /
  ``nn.AdaptiveMaxPool1d(n)`` the adaptive 2-d pools to ``(1, n)`` (the same numbers:
  PyTorch computes the 1-d forms through the 2-d kernels; :mod:`.snntorch_signal` maps
  their functional forms by the same functions);
  ``nn.BatchNorm1d`` on a flat ``(N,)`` tensor is a per-feature affine.
* the options of the 2-d and 1-d max / average pools (``ceil_mode``,
  ``count_include_pad``, ``divisor_override``) resolved at the traced input size
  (:func:`resolve_pool`): the plain pool where they change nothing, a sum pool for
  ``divisor_override=1``, a ceil-mode max pool's added window as the max pool of the input
  extended by copies of its last row / column; the rest refused naming the window.
* ``nn.Upsample`` / ``F.interpolate`` with ``mode="nearest"`` and integer factors:
  :class:`~nircompile.ir.Upsample`.
* constant factors: ``x * c`` (a Python number or a constant tensor) and snnTorch's
  ``graded_spikes_factor`` (``spk * c``): :class:`~nircompile.ir.Scale`.
* ``snn.Lapicque``: the LIF it is, ``m = ((I * R) * (1 / (R C))) * dt + (1 - dt / (R C)) m``,
  the three input factors as Scales in snnTorch's order (bit for bit the same float32).
* ``reset_mechanism="none"``: a LIF that never resets (``LIF.reset = "none"``).
* per-sample index maps (:class:`~nircompile.ir.IndexMap`): reshapes other than a flatten,
  ``nn.Unflatten``, ``permute`` / ``transpose`` of non-batch axes, ``x[:, ...]`` slicing
  and integer indexing of non-batch axes. They are computed on the torch shape of the
  tensor; a graph shape ``(C, 1, L)`` is a signal ``(C, L)`` or an image of height 1, and an
  operation whose meaning depends on which (a ``transpose`` of two axes) is refused.

:func:`nonlinear_problem` names the operations that have no linear form (products of
activations, ANN activations, norms with per-sample statistics, max of currents is named by
the lowering): they are listed first in the frontend's message.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np
import snntorch as snn
import torch
import torch.nn.functional as F
from torch import nn

from nircompile.ir import (LIF, AdaptiveAvgPool2d, AvgPool2d, BatchNorm2d, Conv2d,
                           ConvTranspose2d, IndexMap, Linear, LPPool2d, MaxPool2d, Scale,
                           SumPool2d, Upsample)

from .snntorch_spike import computed_reset
from .snntorch_tensor_ops import same_padding

#: marks a module this file does not translate (the core frontend's table takes it)
NOT_MINE = object()
#: message prefix of operations that are not linear (sorted first in the frontend's error)
NONLINEAR = "not linear: "

_ACTIVATIONS = (nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.PReLU, nn.ELU, nn.SELU, nn.CELU, nn.GELU,
                nn.SiLU, nn.Mish, nn.Sigmoid, nn.Tanh, nn.Softmax, nn.LogSoftmax, nn.Softplus,
                nn.Hardtanh, nn.Hardswish, nn.Hardsigmoid, nn.Softsign, nn.Tanhshrink)
_NORMS = (nn.LayerNorm, nn.InstanceNorm1d, nn.InstanceNorm2d, nn.LocalResponseNorm,
          nn.RMSNorm) if hasattr(nn, "RMSNorm") else (nn.LayerNorm, nn.InstanceNorm1d,
                                                       nn.InstanceNorm2d, nn.LocalResponseNorm)
_FN_ACTIVATIONS = {F.relu, torch.relu, F.relu6, F.leaky_relu, F.elu, F.selu, F.gelu, F.silu,
                   F.mish, torch.sigmoid, F.sigmoid, torch.tanh, F.tanh, F.softmax,
                   torch.softmax, F.log_softmax, F.softplus, F.hardtanh, F.hardswish,
                   torch.exp, torch.log, torch.sqrt, torch.abs, torch.max, torch.amax,
                   torch.maximum, torch.min, torch.minimum, torch.clamp}
_FN_NORMS = {F.layer_norm, F.instance_norm, F.normalize}
_PRODUCTS = {operator.mul, torch.mul, operator.matmul, torch.matmul, torch.bmm, torch.mm,
             torch.einsum, operator.truediv, torch.div}
_METHOD_ACTIVATIONS = {"relu", "sigmoid", "tanh", "softmax", "exp", "log", "sqrt", "abs",
                       "clamp", "max", "min", "norm", "pow", "log_softmax"}
_METHOD_PRODUCTS = {"mul", "matmul", "bmm", "__mul__", "__matmul__", "div", "__truediv__"}


def nonlinear_module(m: nn.Module, path: str) -> str | None:
    """The problem line of a module with no linear form, or None."""
    if isinstance(m, _ACTIVATIONS):
        return (f"{NONLINEAR}{path}: nn.{type(m).__name__} (an ANN activation) inside the net "
                "has no spiking form; the neurons are the non-linearity")
    if isinstance(m, _NORMS):
        return (f"{NONLINEAR}{path}: nn.{type(m).__name__} normalizes with each sample's own "
                "statistics (a division by a data-dependent value); use BatchNorm (eval "
                "statistics fold exactly)")
    if isinstance(m, nn.Bilinear):
        return (f"{NONLINEAR}{path}: nn.Bilinear computes x1^T W x2, a product of its two "
                "inputs (not linear, even of one input read twice); use nn.Linear of "
                "torch.cat([x1, x2], 1)")
    if isinstance(m, nn.MultiheadAttention):
        return (f"{NONLINEAR}{path}: nn.MultiheadAttention multiplies activations (q k^T) and "
                "applies a softmax")
    if isinstance(m, snn.Alpha):
        return (f"{path}: snn.Alpha is a neuron with two synaptic currents (excitatory and "
                "inhibitory) whose membrane does not leak on its own; the target's neuron "
                "has one current: use snn.Synaptic")
    for cls, why in _OTHER_NEURONS:
        if cls is not None and type(m) is cls:
            return f"{path}: snn.{cls.__name__} {why}"
    if isinstance(m, _ANN_RECURRENT):
        return (f"{NONLINEAR}{path}: nn.{type(m).__name__} is an ANN recurrent layer "
                "(tanh/ReLU/sigmoid gates over its hidden state) with no spiking form; use "
                "nn.Linear + snn.RLeaky (one timestep per call)")
    return None


_ANN_RECURRENT = (nn.RNNBase, nn.RNNCellBase)
_ONE_STEP = "(one timestep per call, init_hidden=True)"
#: snnTorch neurons with no exact form on the target's neuron: the reason and the fix
_OTHER_NEURONS = (
    (getattr(snn, "SLSTM", None), "is a spiking LSTM: its gates are sigmoid and tanh of the "
     "input and state, which the target's neuron cannot compute; use nn.Linear + snn.RLeaky "
     + _ONE_STEP),
    (getattr(snn, "SConv2dLSTM", None), "is a spiking convolutional LSTM: its gates are "
     "sigmoid and tanh of the input and state, which the target's neuron cannot compute; use "
     "nn.Conv2d + snn.RLeaky(conv2d_channels=..., kernel_size=...) " + _ONE_STEP),
    (getattr(snn, "LeakyParallel", None), "runs a whole [T, B, N] sequence through an nn.RNN "
     "(a ReLU membrane with no reset) in one call; the target runs one timestep at a time: "
     "use nn.Linear + snn.Leaky " + _ONE_STEP),
    (getattr(snn, "LinearLeaky", None), "filters a whole [T, B, N] sequence in one call (an "
     "exp(-t / tau) kernel over time, no reset); the target runs one timestep at a time: use "
     "nn.Linear + snn.Leaky(beta=exp(-1 / tau), reset_mechanism='none') " + _ONE_STEP),
    (getattr(snn, "StateLeaky", None), "filters a whole [T, B, N] sequence in one call (an "
     "exp(-t / tau) kernel over time, no reset); the target runs one timestep at a time: use "
     "snn.Leaky(beta=exp(-1 / tau), reset_mechanism='none') " + _ONE_STEP),
    (getattr(snn, "DeltaLeaky", None), "spikes where the membrane's change |u[t] - u[t-1]| "
     "exceeds delta_threshold, which the target's threshold neuron cannot compute; use "
     "snn.Leaky"),
    (getattr(snn, "AssociativeLeaky", None), "multiplies activations (an associative "
     "memory of key-value products), which is not linear; use nn.Linear + snn.Leaky"),
)


#: functions and methods that draw random numbers (stochastic spike encoders)
RANDOM = {torch.rand, torch.rand_like, torch.randn, torch.randn_like, torch.randint,
           torch.randint_like, torch.bernoulli, torch.poisson, torch.normal,
           torch.multinomial}
RANDOM_METHODS = {"bernoulli", "bernoulli_", "uniform_", "normal_", "random_",
                   "exponential_", "geometric_", "cauchy_", "log_normal_"}


def random_problem(where: str, name: str) -> str:
    return (f"{where}: {name} is a random draw in the forward (a stochastic spike encoder, "
            "noise on a weight); the deployed network is deterministic: encode the data "
            "outside the model and trace the model on one encoded frame, and leave noise out")


def nonlinear_function(fn, name: str, where: str, n_tensor_args: int) -> str | None:
    """The problem line of a function call with no linear form, or None."""
    if fn is F.bilinear:
        return (f"{NONLINEAR}{where}: F.bilinear computes x1^T W x2, a product of its two "
                "inputs (not linear); use F.linear of torch.cat([x1, x2], 1)")
    if fn in RANDOM:
        return random_problem(where, f"torch.{name}")
    if fn in _PRODUCTS and n_tensor_args >= 2:
        return (f"{NONLINEAR}{where}: {name} of two activations (a product, as in attention "
                "q @ k^T) is not linear; only constant factors are")
    if fn in _FN_ACTIVATIONS:
        return f"{NONLINEAR}{where}: {name} inside the net has no spiking form"
    if fn in _FN_NORMS:
        return (f"{NONLINEAR}{where}: {name} normalizes with each sample's own statistics "
                "(not linear)")
    return None


def nonlinear_method(m: str, where: str, n_tensor_args: int) -> str | None:
    if m in RANDOM_METHODS:
        return random_problem(where, f".{m}()")
    if m in _METHOD_PRODUCTS and n_tensor_args >= 2:
        return (f"{NONLINEAR}{where}: .{m}() of two activations (a product, as in attention "
                "q @ k^T) is not linear; only constant factors are")
    if m in _METHOD_ACTIVATIONS:
        return f"{NONLINEAR}{where}: .{m}() inside the net has no spiking form"
    return None


def _np(t) -> np.ndarray | None:
    return None if t is None else t.detach().cpu().numpy().astype(np.float32).copy()


def _one(v) -> int:
    return int(v[0]) if isinstance(v, (tuple, list)) else int(v)


def module_node(m: nn.Module, path: str, problems: list[str]):
    """IR node(s) of a module this file handles, :data:`NOT_MINE` otherwise (a list is a
    chain applied in order)."""
    bad = nonlinear_module(m, path)
    if bad:
        problems.append(bad)
        return None
    if isinstance(m, nn.Conv1d):
        return conv1d(m.weight, m.bias, m.stride, m.padding, m.dilation, m.groups,
                      m.padding_mode, f"{path} (nn.Conv1d)", problems)
    if isinstance(m, nn.ConvTranspose1d):
        return conv_transpose1d(m.weight, m.bias, m.stride, m.padding, m.output_padding,
                                m.groups, m.dilation, m.padding_mode,
                                f"{path} (nn.ConvTranspose1d)", problems)
    if isinstance(m, nn.AvgPool1d):
        return avg_pool1d(m.kernel_size, m.stride, m.padding, m.ceil_mode,
                          m.count_include_pad, f"{path} (nn.AvgPool1d)", problems)
    if isinstance(m, (nn.AdaptiveAvgPool1d, nn.AdaptiveMaxPool1d)):
        return adaptive_pool1d(isinstance(m, nn.AdaptiveMaxPool1d), m.output_size,
                               getattr(m, "return_indices", False),
                               f"{path} (nn.{type(m).__name__})", problems)
    if isinstance(m, nn.MaxPool1d):
        return max_pool1d(m.kernel_size, m.stride, m.padding, m.dilation, m.ceil_mode,
                          m.return_indices, f"{path} (nn.MaxPool1d)", problems)
    if isinstance(m, nn.BatchNorm1d):
        return batchnorm(m, path, problems)
    if isinstance(m, nn.Upsample):
        return upsample(m.mode, m.scale_factor, m.size, getattr(m, "align_corners", None),
                        path, problems, getattr(m, "recompute_scale_factor", None))
    if type(m) is snn.Lapicque:
        return lapicque(m, path, problems)
    return NOT_MINE


def conv1d(weight, bias, stride, padding, dilation, groups, padding_mode, where: str,
           problems: list[str]):
    """``nn.Conv1d`` / ``F.conv1d``: the 2-d convolution of ``(C, 1, L)`` with a ``(1, k)``
    kernel (None after recording a problem); a padding mode that copies input values
    (``reflect``, ``replicate``, ``circular``) as the directive ``("edge_pad_conv", mode,
    pad, conv)``: PyTorch pads, then convolves without padding."""
    k, d = int(weight.shape[-1]), _one(dilation)
    if padding_mode != "zeros" and not isinstance(padding, str) and padding_mode in (
            "reflect", "replicate", "circular"):
        p = _one(padding)
        return ("edge_pad_conv", padding_mode, (0, 0, p, p), Conv2d(
            weight=_np(weight)[:, :, None, :], bias=_np(bias), stride=(1, _one(stride)),
            padding=(0, 0), dilation=(1, d), groups=int(groups)))
    if padding_mode != "zeros":
        problems.append(f"{where}: padding_mode={padding_mode!r} is not supported")
        return None
    if isinstance(padding, str):
        if padding == "valid":
            pad = 0
        elif (d * (k - 1)) % 2 == 0:
            pad = d * (k - 1) // 2
        else:   # one zero more after than before: zero taps of the kernel
            from .snntorch_modules import same_padded   # (it imports this module)
            conv = Conv2d(weight=_np(weight)[:, :, None, :], bias=_np(bias),
                          stride=(1, _one(stride)), padding=(0, 0), dilation=(1, d),
                          groups=int(groups))
            return same_padded(conv, same_padding((1, k), (1, d)), where, problems)
    else:
        pad = _one(padding)
    return Conv2d(weight=_np(weight)[:, :, None, :], bias=_np(bias), stride=(1, _one(stride)),
                  padding=(0, pad), dilation=(1, d), groups=int(groups))


def conv_transpose1d(weight, bias, stride, padding, output_padding, groups, dilation,
                     padding_mode, where: str, problems: list[str]):
    """``nn.ConvTranspose1d`` / ``F.conv_transpose1d``: the 2-d transposed convolution of
    ``(C, 1, L)`` with a ``(1, k)`` kernel (weight ``(C_in, C_out / groups, 1, k)``)."""
    if padding_mode != "zeros":
        problems.append(f"{where}: padding_mode={padding_mode!r} is not supported")
        return None
    return ConvTranspose2d(weight=_np(weight)[:, :, None, :], bias=_np(bias),
                           stride=(1, _one(stride)), padding=(0, _one(padding)),
                           output_padding=(0, _one(output_padding)),
                           dilation=(1, _one(dilation)), groups=int(groups))


def avg_pool1d(kernel_size, stride, padding, ceil_mode, count_include_pad, where: str,
               problems: list[str]):
    """``nn.AvgPool1d`` / ``F.avg_pool1d``: the 2-d average pool of ``(C, 1, L)``."""
    k = _one(kernel_size)
    s = _one(stride) if stride not in (None, (), []) else k
    return pool_2d("avg", (1, k), (1, s), (0, _one(padding)), ceil_mode, count_include_pad,
                   None, where)


def max_pool1d(kernel_size, stride, padding, dilation, ceil_mode, return_indices, where: str,
               problems: list[str]):
    """``nn.MaxPool1d`` / ``F.max_pool1d``: the 2-d max pool of ``(C, 1, L)``."""
    if return_indices or _one(dilation) != 1:
        problems.append(f"{where}: return_indices/dilation is not supported")
        return None
    k = _one(kernel_size)
    s = _one(stride) if stride not in (None, (), []) else k
    return pool_2d("max", (1, k), (1, s), (0, _one(padding)), ceil_mode, True, None, where)


@dataclass(frozen=True)
class PoolSpec:
    """A 2-d pool (``kind`` "max", "avg" or "lp": ``nn.LPPool2d(1)``, a sum pool) with
    PyTorch's options, resolved against its input size by :func:`resolve_pool`."""

    kind: str
    kernel_size: tuple
    stride: tuple
    padding: tuple
    ceil_mode: bool
    count_include_pad: bool
    divisor_override: int | None
    where: str


def pool_2d(kind: str, kernel_size, stride, padding, ceil_mode, count_include_pad,
            divisor_override, where: str):
    """The IR of a 2-d max / average / LP(1) pool: its node where every option is PyTorch's
    default, else the directive ``("pool", PoolSpec)``, whose meaning depends on the input
    size (:func:`resolve_pool`, once the tracer knows it)."""
    k = _pair_int(kernel_size)
    st = _pair_int(stride) if stride not in (None, (), []) else k
    pad = _pair_int(padding)
    if not ceil_mode and (count_include_pad or pad == (0, 0)) and divisor_override is None:
        if kind == "max":
            return MaxPool2d(kernel_size=k, stride=st, padding=pad)
        if kind == "avg":
            return AvgPool2d(kernel_size=k, stride=st, padding=pad)
    return ("pool", PoolSpec(kind, k, st, pad, bool(ceil_mode), bool(count_include_pad),
                             None if divisor_override is None else int(divisor_override),
                             where))


def _pair_int(v) -> tuple[int, int]:
    return (int(v[0]), int(v[-1])) if isinstance(v, (tuple, list)) else (int(v), int(v))


def pool_size(n: int, k: int, s: int, p: int, ceil_mode: bool) -> int:
    """PyTorch's pooled size of an axis of ``n`` (``pooling_output_shape``): with
    ``ceil_mode`` one more window where the last one would start inside the input or its
    left padding."""
    out = (n + 2 * p - k + (s - 1 if ceil_mode else 0)) // s + 1
    if ceil_mode and (out - 1) * s >= n + p:
        out -= 1
    return out


def resolve_pool(spec: PoolSpec, shape: tuple):
    """``(edge, pool)`` for a :class:`PoolSpec` of a per-sample ``(C, H, W)`` input: the
    pool node (or a chain of nodes) that computes PyTorch's pool bit for bit, read from the
    input extended by ``edge = (rows, cols)`` copies of its last row / column (None: not
    extended); or the problem text. The rules, each the same windows and divisors:

    * ``ceil_mode=True`` where it adds no window (an axis the windows tile, e.g. an even
      size for kernel = stride 2) is the floor-mode pool. Where it adds a last window that
      runs past the input, PyTorch's max pool takes the max of its values inside: a copy of
      the last row (column) is inside every window that reaches past it, so the max pool of
      the input extended by copies of it, the window then fitting, is the same max. An
      average or sum pool divides / sums that window over fewer values: refused.
    * ``count_include_pad=False`` without padding is the plain average; with padding the
      border windows divide by their count of input values: refused.
    * ``divisor_override``: the window size is the plain average; 1 a sum pool; another
      power of two the sum pool times ``1 / d`` (``x / 2**k == x * 2**-k``); others
      refused (a product by ``1 / d`` can differ from PyTorch's quotient in the last bit).
    """
    if len(shape) != 3:
        return f"a 2-d pool needs a (C, H, W) input, got {tuple(shape)}"
    (kh, kw), (sh, sw), (ph, pw) = spec.kernel_size, spec.stride, spec.padding
    n = (int(shape[1]), int(shape[2]))
    floor = [pool_size(n[a], spec.kernel_size[a], spec.stride[a], spec.padding[a], False)
             for a in (0, 1)]
    ceil = [pool_size(n[a], spec.kernel_size[a], spec.stride[a], spec.padding[a],
                      spec.ceil_mode) for a in (0, 1)]
    edge = None
    if ceil != floor:
        if spec.kind != "max":
            axes = "; ".join(f"{'width' if a else 'height'} {n[a]}, kernel "
                             f"{spec.kernel_size[a]}, stride {spec.stride[a]}, padding "
                             f"{spec.padding[a]}" for a in (0, 1) if ceil[a] != floor[a])
            what = "average" if spec.kind == "avg" and spec.divisor_override is None else "sum"
            return (f"ceil_mode=True adds a last window past the input's end ({axes}), "
                    f"whose {what} PyTorch takes over fewer values; supported: ceil_mode "
                    "where the windows tile the input (it adds no window), or "
                    "ceil_mode=False")
        # the input extended so that the last window fits: (ceil - 1) s + k - 2 p values
        edge = tuple(max(0, (ceil[a] - 1) * spec.stride[a] + spec.kernel_size[a]
                         - 2 * spec.padding[a] - n[a]) for a in (0, 1))
    if spec.kind == "max":
        return edge, [MaxPool2d(kernel_size=(kh, kw), stride=(sh, sw), padding=(ph, pw))]
    if spec.kind == "lp":
        if (ph, pw) != (0, 0):
            return "nn.LPPool2d with padding"
        return None, [LPPool2d(kernel_size=(kh, kw), stride=(sh, sw))]
    d = spec.divisor_override
    if d is None:
        if not spec.count_include_pad and (ph, pw) != (0, 0):
            return ("count_include_pad=False with padding divides each border window by its "
                    "count of input values (PyTorch), not by the kernel size; supported: "
                    "count_include_pad=True, or no padding")
        d = kh * kw
    if d == kh * kw:
        return None, [AvgPool2d(kernel_size=(kh, kw), stride=(sh, sw), padding=(ph, pw))]
    pool = SumPool2d(kernel_size=(kh, kw), stride=(sh, sw), padding=(ph, pw))
    if d == 1:
        return None, [pool]
    m, _ = np.frexp(float(d))
    if d < 1 or abs(m) != 0.5:
        return (f"divisor_override={d}: PyTorch divides each window's sum by {d}, which a "
                "product by 1/d can differ from in the last bit; supported: the window size, "
                "1 (a sum pool) or a power of two")
    return None, [pool, Scale(value=np.asarray(1.0 / d, np.float32))]


def edge_map(shape: tuple, edge: tuple) -> IndexMap:
    """``(C, H, W)`` extended by ``edge = (rows, cols)`` copies of its last row / column."""
    c, h, w = (int(v) for v in shape)
    rows = np.minimum(np.arange(h + edge[0]), h - 1)
    cols = np.minimum(np.arange(w + edge[1]), w - 1)
    index = (np.arange(c)[:, None, None] * h + rows[None, :, None]) * w + cols[None, None, :]
    return IndexMap(index=index.astype(np.int64))


def adaptive_pool1d(is_max: bool, output_size, return_indices, where: str,
                    problems: list[str]):
    """``nn.AdaptiveAvgPool1d(n)`` / ``nn.AdaptiveMaxPool1d(n)`` (and their functions): the
    adaptive 2-d pool of ``(C, 1, L)`` to ``(1, n)``, resolved at the traced length
    (PyTorch computes the 1-d pools as these 2-d ones)."""
    if return_indices:
        problems.append(f"{where}: return_indices=True is not supported")
        return None
    return ("adaptive_max" if is_max else "adaptive_avg", (1, output_size if output_size
                                                           is None else _one(output_size)))


def batchnorm(m, path: str, problems: list[str]):
    """An eval-mode ``nn.BatchNorm1d`` / ``nn.BatchNorm2d`` as the IR's per-channel
    ``BatchNorm2d`` (a 1-d signal is the graph's ``(C, 1, L)``), or None with the problem."""
    if m.training or m.running_mean is None:
        problems.append(f"{path}: nn.{type(m).__name__} needs eval mode and running statistics")
        return None
    c = m.num_features
    return BatchNorm2d(mean=_np(m.running_mean), var=_np(m.running_var),
                       weight=_np(m.weight) if m.affine else np.ones(c, np.float32),
                       bias=_np(m.bias) if m.affine else np.zeros(c, np.float32),
                       eps=float(m.eps))


def upsample(mode, scale_factor, size, align_corners, where: str, problems: list[str],
             recompute=None):
    """An :class:`Upsample` for ``mode="nearest"`` or ``"nearest-exact"`` with integer
    factors: at an integer factor ``f`` both copy input ``floor(d / f)`` to output ``d``
    (nearest-exact's ``floor((d + 0.5) / f)`` is the same integer) (``size`` is resolved
    against the input shape by the caller: returned as the directive ``("upsample_size",
    size, mode)``); another factor (``0.5``, ``1.5``): the directive ``("nearest_map", mode,
    None, scale_factor, recompute)``, the gather PyTorch's nearest resampling is, read at
    the input's shape (as a size that is not a multiple of the input's); None with the
    problem recorded for another interpolating mode; ``mode="bilinear"`` / ``"linear"``: the
    directive
    ``("interpolate", mode, size, scale_factor, align_corners, recompute)`` (an
    :class:`~nircompile.ir.Interpolate` at the input's shape)."""
    if mode in ("bilinear", "linear"):
        # a fixed weighted sum of neighbours: resolved at the input's shape by the caller
        return ("interpolate", mode, size, scale_factor, bool(align_corners), recompute)
    if mode not in ("nearest", "nearest-exact"):
        problems.append(f"{where}: upsampling mode={mode!r} is not supported (supported: "
                        "'nearest', 'nearest-exact' (a copy of each value), 'bilinear' of an "
                        "image and 'linear' of a 1-d signal)")
        return None
    if size is not None:
        return ("upsample_size", size, mode)
    f = scale_factor if isinstance(scale_factor, (tuple, list)) else (scale_factor,)
    if any(float(v) != int(v) or int(v) < 1 for v in f):
        return ("nearest_map", mode, None, scale_factor, recompute)
    return ("upsample", tuple(int(v) for v in f))


def upsample_node(factors: tuple[int, ...], shape: tuple, signal: bool | None = None
                  ) -> Upsample | None:
    """The Upsample of per-axis integer ``factors`` for a tensor of per-sample ``shape``
    (``(C, H, W)``; a 1-d signal is ``(C, 1, L)`` and takes one factor). ``signal``: whether
    a ``(C, 1, L)`` tensor is a signal (default) or an image of height 1 (the traced step
    tells: its height is upsampled too)."""
    if len(shape) != 3:
        return None
    if signal is None:
        signal = shape[1] == 1
    if len(factors) == 1:
        f = factors[0]
        return Upsample(scale=(1, f) if signal else (f, f))
    if len(factors) == 2:
        return Upsample(scale=factors)
    return None


def lapicque(m, path: str, problems: list[str]):
    """``snn.Lapicque`` as the chain ``Scale(R), Scale(1 / (R C)), Scale(dt), LIF``."""
    reset, mixed = computed_reset(m, path)
    if mixed:
        problems.append(mixed)
        return None
    if (bad := neuron_flag_problem(m, path)):
        problems.append(bad)
        return None
    if reset not in ("subtract", "zero", "none"):
        problems.append(f"{path}: snn.Lapicque reset_mechanism={reset!r} is not supported")
        return None
    with torch.no_grad():
        R, C, dt = m.R, m.C, m.time_step
        g1 = torch.as_tensor(R)
        g2 = 1 / (R * C)
        beta = 1 - (dt / (R * C))
    beta_a = np.asarray(_np(torch.as_tensor(beta, dtype=torch.float32)), np.float32)
    if np.any(beta_a < 0) or np.any(beta_a > 1):
        problems.append(f"{path}: snn.Lapicque decay 1 - dt/(R C) = {float(beta_a.min()):g} "
                        "lies outside [0, 1] (an unstable membrane)")
        return None
    thr = np.asarray(_np(torch.as_tensor(m.threshold)), np.float32)
    lif = LIF(beta=beta_a.reshape(()) if beta_a.size == 1 else beta_a,
              threshold=thr.reshape(()) if thr.size == 1 else thr,
              reset={"subtract": "subtract", "zero": "refractory", "none": "none"}[reset])
    chain = []
    for v in (g1, g2, dt):
        a = np.asarray(torch.as_tensor(v).to(torch.float32).numpy(), np.float32)
        chain.append(Scale(value=a.reshape(()) if a.size == 1 else a))
    return chain + [lif]


def neuron_flag_problem(m, path: str) -> str | None:
    """The refusal of an snnTorch neuron option that changes what the neuron computes and
    has no form on the target's neuron (``inhibition``, ``state_quant``), or None."""
    kind = type(m).__name__
    if getattr(m, "inhibition", False):
        return (f"{path}: snn.{kind} inhibition=True (winner-take-all: each step at most the "
                "one neuron of the largest membrane in a sample spikes) has no form on the "
                "target's independent neurons; remove it")
    if getattr(m, "state_quant", False):
        return (f"{path}: snn.{kind} state_quant (the membrane rounded to the quantizer's "
                "levels every step) has no form on the target's neuron; build the neuron "
                "without it (nircompile quantizes the deployed network itself)")
    return None


@dataclass
class OneToOne:
    """snnTorch's one-to-one recurrence ``s * V`` before the population shape is known."""

    v: np.ndarray


def one_to_one_synapse(v: np.ndarray, shape) -> Linear | Conv2d | None:
    """``s * V`` as an exact synapse: ``Linear(diag(V))`` for ``(N,)``, depthwise 1x1
    ``Conv2d`` for ``(C, H, W)`` with ``V`` constant over H, W; None if neither fits."""
    try:
        full = np.broadcast_to(v, shape).astype(np.float32)
    except ValueError:
        return None
    if len(shape) == 1:
        return Linear(weight=np.diag(full).astype(np.float32))
    if len(shape) == 3 and np.array_equal(full, np.broadcast_to(full[:, :1, :1], shape)):
        c = shape[0]
        return Conv2d(weight=np.ascontiguousarray(full[:, 0, 0]).reshape(c, 1, 1, 1),
                      groups=c)
    return None


def as_signal_shape(shape: tuple) -> tuple:
    """Per-sample shape in the graph: a 1-d signal ``(C, L)`` is ``(C, 1, L)``."""
    shape = tuple(int(s) for s in shape)
    return (shape[0], 1, shape[1]) if len(shape) == 2 else shape


def constant_factor(v) -> np.ndarray | None:
    """A constant factor (Python number or a tensor constant) as float32, else None."""
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, float)):
        return np.asarray(float(v), np.float32)
    if isinstance(v, torch.Tensor):
        return np.asarray(_np(v), np.float32)
    return None


def attribute_problem(path: str, of_neuron: bool) -> str:
    """The problem line of a module attribute used as a tensor: a neuron's state (take it
    from the call) or a layer's parameter computed on in the forward."""
    if of_neuron:
        return (f"{path}: a module attribute used as a tensor; take a membrane from the "
                "neuron's call: spk, mem = lif(x) with output=True")
    return (f"{path}: a parameter used as a tensor in the forward (a weight computed on, as "
            "in weight standardisation or a mask); nircompile reads each layer's own "
            "parameters: compute the weight into the layer before saving")


def conv_padding(padding, kernel, dilation, where: str):
    """``F.conv2d``'s ``padding`` as the IR's symmetric ``(ph, pw)``: numbers as given,
    ``"valid"`` as 0, ``"same"`` where every axis's ``dilation * (kernel - 1)`` is even
    (PyTorch then pads it equally on both sides); ``"same"`` of an even receptive field as
    PyTorch's ``(top, bottom, left, right)`` zeros (one more after than before: the caller
    folds them into the kernel, :func:`~.snntorch_modules.same_padded`); otherwise the
    problem line."""
    if not isinstance(padding, str):
        return padding
    if padding == "valid":
        return (0, 0)
    dil = (dilation, dilation) if isinstance(dilation, int) else tuple(dilation)
    span = [d * (int(k) - 1) for d, k in zip(dil, kernel)]
    if padding == "same" and all(v % 2 == 0 for v in span):
        return tuple(v // 2 for v in span)
    if padding == "same":
        return same_padding(kernel, dil)
    return f"{where}: F.conv2d padding={padding!r} (supported: a number, 'valid' or 'same')"


def reciprocal_factor(v, where: str) -> np.ndarray | str | None:
    """``1 / c`` for the constant divisor ``c`` of ``x / c``, when it gives PyTorch's
    quotient bit for bit: every element of ``c`` a signed power of two (``x / 2**k`` and
    ``x * 2**-k`` are the same real number, so IEEE rounding gives the same float32, also
    for subnormals). Another constant: the problem line (a float32 product by ``1 / c`` can
    differ from the quotient in the last bit). Not a constant: None."""
    c = constant_factor(v)
    if c is None:
        return None
    m, _ = np.frexp(c.astype(np.float64))
    if c.size == 0 or np.any(np.abs(m) != 0.5):
        return (f"{where}: a division by {c.item() if c.size == 1 else 'a constant tensor'} "
                "(supported: by powers of two, which are exact; PyTorch divides and a "
                "product by 1/c can differ in the last bit): write x * (1 / c) in the model "
                "(a constant factor) or fold 1/c into the previous layer's weights")
    return (1.0 / c.astype(np.float64)).astype(np.float32)


def per_sample_constant(value, shape: tuple) -> np.ndarray | None:
    """A tensor constant that the model broadcasts against ``[B, *torch shape]``, laid out
    against the graph's per-sample ``shape`` (a 1-d signal's ``(C, L)`` constant as
    ``(C, 1, L)``; a leading batch axis of 1 dropped), or None where it does not broadcast
    to ``shape`` (it would change the tensor's shape or vary over the batch)."""
    v = np.asarray(value, np.float32)
    if v.ndim > len(shape) + 1 or (v.ndim == len(shape) + 1 and v.shape[0] != 1):
        return None
    if v.ndim == len(shape) + 1:
        v = v[0]
    if len(shape) == 3 and shape[1] == 1 and v.ndim == 2:
        v = v[:, None, :]
    try:
        if np.broadcast_shapes(v.shape, tuple(shape)) != tuple(shape):
            return None
    except ValueError:
        return None
    return v


def constant_scale(value: np.ndarray, shape: tuple) -> Scale | None:
    """A :class:`Scale` of a constant ``value`` against a tensor of per-sample ``shape``
    (:func:`per_sample_constant`)."""
    v = per_sample_constant(value, shape)
    return None if v is None else Scale(value=v)


def neuron_parameter(value, shape: tuple) -> np.ndarray | None:
    """A neuron's ``beta`` / ``threshold`` / ``alpha`` tensor as the IR holds it for a
    population of per-sample graph ``shape``: snnTorch broadcasts it against the layer's
    ``[B, *torch shape]`` input (:func:`per_sample_constant`), and the IR keeps ``()``,
    per channel ``(C, 1, ...)`` or per neuron (``shape``); None where it does not broadcast.
    A ``(W,)`` or ``(H, W)`` tensor on a ``(C, H, W)`` population is per neuron."""
    v = per_sample_constant(value, shape)
    if v is None or v.ndim == 0 or v.shape == tuple(shape):
        return v
    if v.size == 1:
        return v.reshape(())
    per_channel = (shape[0],) + (1,) * (len(shape) - 1)
    if v.shape == per_channel:
        return v
    full = np.broadcast_to(v, shape)
    if np.array_equal(full, np.broadcast_to(full[(slice(None),) + (slice(0, 1),) *
                                                 (len(shape) - 1)], shape)):
        return np.ascontiguousarray(full[(slice(None),) + (slice(0, 1),) * (len(shape) - 1)])
    return np.ascontiguousarray(full)


def hold_parameters(lif, shape: tuple) -> str | None:
    """Set every neuron parameter of ``lif`` to its held form for the population's ``shape``
    (:func:`neuron_parameter`); the problem text where one does not broadcast, else None."""
    for name in ("beta", "threshold", "alpha"):
        a = getattr(lif, name, None)
        if a is None or np.ndim(a) == 0:
            continue
        held = neuron_parameter(a, shape)
        if held is None:
            return (f"{name} of shape {tuple(np.shape(a))} does not broadcast against the "
                    f"layer's output (per sample {shape}); give it that shape, (C, 1, 1) per "
                    "channel or a scalar")
        setattr(lif, name, held)
    return None


def adaptive_pool(is_max: bool, size, shape: tuple):
    """``nn.AdaptiveAvgPool2d(size)`` / ``nn.AdaptiveMaxPool2d(size)`` of a per-sample
    ``shape`` input: :class:`AdaptiveAvgPool2d` at that size, or for max pooling the
    ``MaxPool2d`` with kernel = stride = input / size it is where the size divides the input
    (PyTorch's windows then tile it); the problem text otherwise."""
    kind = "AdaptiveMaxPool2d" if is_max else "AdaptiveAvgPool2d"
    if len(shape) != 3:
        return f"{kind} needs a (C, H, W) input, got {shape}"
    out = size if isinstance(size, (tuple, list)) else (size, size)
    out = tuple(shape[1 + a] if out[a] is None else int(out[a]) for a in (0, 1))
    if not is_max:
        return AdaptiveAvgPool2d(output_size=out)
    if shape[1] % out[0] or shape[2] % out[1]:
        return (f"{kind} of a {shape} input to {out}: overlapping windows (supported: a size "
                "that divides the input)")
    k = (shape[1] // out[0], shape[2] // out[1])
    return MaxPool2d(kernel_size=k, stride=k, padding=(0, 0))


def graded_factor(m) -> float:
    """snnTorch's ``graded_spikes_factor`` of a neuron (1.0: binary spikes)."""
    return float(torch.as_tensor(getattr(m, "graded_spikes_factor", 1.0)).reshape(-1)[0])


def _torch_shape(graph_shape: tuple, rank: int | None, where: str) -> tuple:
    """The per-sample torch shape of a graph tensor; ``rank`` (with the batch axis) decides
    between a signal ``(C, L)`` and an image ``(C, 1, L)`` where known."""
    g = tuple(int(v) for v in graph_shape)
    if len(g) == 3 and g[1] == 1:
        if rank == 3:
            return (g[0], g[2])
        if rank != 4:
            raise ValueError(f"{where}: a per-sample tensor {g} may be a signal ({g[0]}, "
                             f"{g[2]}) or an image of height 1, and this operation means "
                             "different things on each; name every axis (e.g. permute(0, 2, "
                             "1)) or reshape first")
    return g


def _gather(positions: np.ndarray) -> IndexMap:
    if positions.ndim == 0:
        raise ValueError("the result has no per-sample axis left (x[:, i] of a flat tensor); "
                         "slice instead (x[:, i:i + 1])")
    return IndexMap(index=np.ascontiguousarray(positions.reshape(
        as_signal_shape(positions.shape) if positions.ndim == 2 else positions.shape)))


def reshape_map(old: tuple, new: tuple) -> IndexMap:
    """A per-sample C-order reshape of ``old`` to ``new`` (graph shapes, equal sizes)."""
    return IndexMap(index=np.arange(int(np.prod(old)), dtype=np.int64).reshape(new))


def permute_map(graph_shape: tuple, dims: list[int], where: str) -> IndexMap:
    """``x.permute(*dims)`` (``dims`` with the batch axis, which must stay first)."""
    rank = len(dims)
    dims = [int(d) % rank for d in dims]
    if dims[0] != 0:
        raise ValueError(f"{where}: permute must keep the batch axis first")
    shp = _torch_shape(graph_shape, rank, where)
    if len(shp) + 1 != rank:
        raise ValueError(f"{where}: permute of {rank} axes on a tensor of {len(shp) + 1}")
    pos = np.arange(int(np.prod(shp)), dtype=np.int64).reshape(shp)
    return _gather(pos.transpose([d - 1 for d in dims[1:]]))


def transpose_map(graph_shape: tuple, a: int, b: int, where: str,
                  traced_rank: int | None = None) -> IndexMap:
    """``x.transpose(a, b)`` of two non-batch axes (negative axes count from the end);
    ``traced_rank``: the tensor's torch rank where the traced step tells it."""
    g = tuple(graph_shape)
    ambiguous = len(g) == 3 and g[1] == 1
    rank = (traced_rank or (4 if (a == 3 or b == 3 or min(a, b) == -4) else None)) \
        if ambiguous else len(g) + 1
    shp = _torch_shape(graph_shape, rank, where)
    r = len(shp) + 1
    a, b = a % r, b % r
    if 0 in (a, b):
        raise ValueError(f"{where}: transposing the batch axis is not supported")
    order = list(range(len(shp)))
    order[a - 1], order[b - 1] = order[b - 1], order[a - 1]
    return _gather(np.arange(int(np.prod(shp)), dtype=np.int64).reshape(shp).transpose(order))


def getitem_map(graph_shape: tuple, key, where: str,
                traced_rank: int | None = None) -> IndexMap:
    """``x[key]`` where ``key`` keeps the whole batch axis first (``x[:, ...]``): slices,
    integers, lists of integers and ``...`` on the other axes (``traced_rank``: as for
    :func:`transpose_map`)."""
    key = key if isinstance(key, tuple) else (key,)
    if not key or not (key[0] is Ellipsis or key[0] == slice(None)):
        raise ValueError(f"{where}: indexing must keep the whole batch axis first (x[:, ...])")
    rest = key if key[0] is Ellipsis else key[1:]
    ok = all(k is Ellipsis or isinstance(k, (int, slice)) or (
        isinstance(k, (list, tuple)) and all(isinstance(v, int) for v in k)) for k in rest)
    if not ok:
        raise ValueError(f"{where}: index {key!r} (supported: slices, integers, lists of "
                         "integers and ... on the non-batch axes)")
    if sum(isinstance(k, list) for k in rest) > 1:
        raise ValueError(f"{where}: more than one list index (advanced indexing) is not "
                         "supported")
    g = tuple(graph_shape)
    explicit = sum(k is not Ellipsis for k in rest)
    if len(g) == 3 and g[1] == 1:
        rank = traced_rank or (4 if explicit == 3 and Ellipsis not in rest else None)
    else:
        rank = len(g) + 1
    shp = _torch_shape(g, rank, where)
    if key[0] is Ellipsis and explicit > len(shp):
        raise ValueError(f"{where}: indexing must keep the whole batch axis first (x[:, ...])")
    pos = np.arange(int(np.prod(shp)), dtype=np.int64).reshape(shp)
    try:
        out = pos[tuple(list(k) if isinstance(k, tuple) else k for k in rest)]
    except IndexError as e:
        raise ValueError(f"{where}: index {key!r} on a per-sample tensor {shp}: {e}") from None
    if out.size == 0:
        raise ValueError(f"{where}: the index selects nothing from {shp}")
    return _gather(np.asarray(out))
