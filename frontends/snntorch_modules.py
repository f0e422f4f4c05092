"""snnTorch frontend: one leaf module (a ``torch.nn`` layer or an snnTorch neuron) to its IR node.

:func:`module_node` gives the IR node of a leaf module, ``"identity"`` for a pass-through
(``nn.Identity``, a dropout in eval mode), a directive tuple the tracer resolves once the
input shape is known (``("flatten", ...)``, ``("adaptive_avg", size)``, ...), or None after
recording a problem. The neurons (:data:`NEURONS`) map exactly to :class:`~nircompile.ir.LIF`
(float32 parameters as snnTorch holds them).
"""

from __future__ import annotations

import numpy as np
import snntorch as snn
import torch
from torch import nn

from nircompile.ir import LIF, Conv2d, ConvTranspose2d, GroupNorm, Linear, LPPool2d

from . import snntorch_ops as ops
from . import snntorch_tensor_ops as tensor_ops
from .snntorch_spike import computed_reset, spike_function_problem

_DROPOUTS = (nn.Dropout, nn.Dropout1d, nn.Dropout2d, nn.Dropout3d, nn.AlphaDropout,
             nn.FeatureAlphaDropout)
_PADS = (nn.ZeroPad1d, nn.ZeroPad2d, nn.ConstantPad1d, nn.ConstantPad2d)
#: the padding modules that copy input values, by PyTorch's padding mode
_EDGE_PADS = {nn.ReflectionPad1d: "reflect", nn.ReflectionPad2d: "reflect",
              nn.ReplicationPad1d: "replicate", nn.ReplicationPad2d: "replicate",
              **({nn.CircularPad1d: "circular", nn.CircularPad2d: "circular"}
                 if hasattr(nn, "CircularPad2d") else {})}


def np_array(t) -> np.ndarray | None:
    return None if t is None else t.detach().cpu().numpy().astype(np.float32).copy()


def _param_array(t, n_channels: int | None) -> np.ndarray:
    """snnTorch beta/threshold to an IR array: ``()`` scalar, else its own (broadcast) shape."""
    a = np.asarray(np_array(torch.as_tensor(t)), dtype=np.float32)
    return a.reshape(()) if a.size == 1 else a


NEURONS = (snn.Leaky, snn.Synaptic, snn.RLeaky, snn.RSynaptic)
#: (is Leaky, snnTorch reset_mechanism) -> IR reset: snnTorch's "zero" zeroes the previous
#: membrane in Leaky, but the whole next membrane (input included) in the other neurons
_IR_RESET = {(True, "subtract"): "subtract", (False, "subtract"): "subtract",
             (True, "zero"): "zero", (False, "zero"): "refractory"}


def _lif_from(m, path: str, problems: list[str]) -> LIF:
    """IR LIF of an snnTorch ``Leaky``/``Synaptic``/``RLeaky``/``RSynaptic`` (exact)."""
    kind = type(m).__name__
    reset, mixed = computed_reset(m, path)
    if mixed:
        problems.append(mixed)
    if reset not in ("subtract", "zero", "none"):
        problems.append(f"{path}: snn.{kind} reset_mechanism={reset!r} "
                        "(supported: 'subtract', 'zero', 'none')")
    reset_delay = bool(getattr(m, "reset_delay", True))
    immediate_zero = False
    if not reset_delay and reset == "zero":
        # zeroed right after its spike, the next step's reset test never fires (m = 0 is not
        # above a threshold >= 0): the membrane then evolves as the delayed zero reset of
        # the previous membrane, m = beta * ((1 - r) m) + I, which the IR's "zero" is
        thr = np.asarray(np_array(torch.as_tensor(m.threshold)))
        if kind not in ("Leaky", "Synaptic") or np.any(thr < 0):
            problems.append(f"{path}: snn.{kind} reset_delay=False with reset_mechanism='zero' "
                            "(supported for Leaky and Synaptic with a threshold >= 0)")
        immediate_zero, reset_delay = True, True
    if reset == "none":
        reset_delay = True  # nothing to reset
    if (bad := ops.neuron_flag_problem(m, path)):
        problems.append(bad)
    alpha = _param_array(m.alpha, None) if kind in ("Synaptic", "RSynaptic") else None
    ir_reset = ("zero" if immediate_zero else "none" if reset == "none"
                else _IR_RESET.get((kind == "Leaky", reset), "subtract"))
    lif = LIF(beta=_param_array(m.beta, None), threshold=_param_array(m.threshold, None),
              reset=ir_reset, alpha=alpha, reset_delay=reset_delay)
    lif.__dict__["immediate_zero"] = immediate_zero  # not a field: the frontend's own note
    if kind in ("RLeaky", "RSynaptic"):
        rec = m.recurrent
        if isinstance(rec, nn.Linear):
            lif.recurrent = Linear(weight=np_array(rec.weight), bias=np_array(rec.bias))
        elif isinstance(rec, nn.Conv2d):
            lif.recurrent = Conv2d(weight=np_array(rec.weight), bias=np_array(rec.bias),
                                   stride=rec.stride, padding=rec.padding,
                                   dilation=rec.dilation, groups=rec.groups)
        else:   # RecurrentOneToOne: x * V; resolved to a diagonal synapse once shapes are known
            lif.recurrent = ops.OneToOne(v=np.asarray(np_array(torch.as_tensor(rec.V)),
                                                      np.float32))
    return lif


def module_node(m: nn.Module, path: str, problems: list[str]):
    """IR node for a leaf module, ``"identity"`` for pass-through, or None (unsupported)."""
    if isinstance(m, snn.SpikingNeuron) and (bad := spike_function_problem(m, path)):
        problems.append(bad)
        return None
    ext = ops.module_node(m, path, problems)
    if ext is not ops.NOT_MINE:
        return ext
    if isinstance(m, _PADS):   # folded into the convolution that reads it (the tracer)
        try:
            return ("zero_pad", tensor_ops.zero_padding(
                m.padding, "constant", getattr(m, "value", 0.0), f"{path} (nn.{type(m).__name__})"))
        except ValueError as e:
            problems.append(str(e))
            return None
    if type(m) in _EDGE_PADS:   # a gather of the input's values (the tracer, at its shape)
        try:
            return ("edge_pad", _EDGE_PADS[type(m)], tensor_ops.pad_sides(
                m.padding, f"{path} (nn.{type(m).__name__})"))
        except ValueError as e:
            problems.append(str(e))
            return None
    if isinstance(m, nn.Identity) or (isinstance(m, _DROPOUTS) and not m.training):
        return "identity"  # dropout is the identity in eval mode
    if isinstance(m, nn.Conv2d):
        if m.padding_mode == "zeros" and m.padding == "same" and any(
                (m.dilation[a] * (m.kernel_size[a] - 1)) % 2 for a in (0, 1)):
            return same_padded(Conv2d(weight=np_array(m.weight), bias=np_array(m.bias),
                                      stride=m.stride, padding=(0, 0), dilation=m.dilation,
                                      groups=m.groups),
                               tensor_ops.same_padding(m.kernel_size, m.dilation),
                               f"{path} (nn.Conv2d padding='same')", problems)
        if m.padding_mode in tensor_ops.EDGE_MODES and not isinstance(m.padding, str):
            # PyTorch: F.pad(x, padding, mode) then the convolution without padding
            ph, pw = pair_of(m.padding)
            return ("edge_pad_conv", m.padding_mode, (ph, ph, pw, pw), Conv2d(
                weight=np_array(m.weight), bias=np_array(m.bias), stride=m.stride,
                padding=(0, 0), dilation=m.dilation, groups=m.groups))
        if m.padding_mode != "zeros" or isinstance(m.padding, str):
            if isinstance(m.padding, str) and m.padding == "valid":
                pad = (0, 0)
            elif m.padding_mode == "zeros" and m.padding == "same":
                pad = tuple(m.dilation[a] * (m.kernel_size[a] - 1) // 2 for a in (0, 1))
            else:
                problems.append(f"{path}: nn.Conv2d padding={m.padding!r} "
                                f"padding_mode={m.padding_mode!r} is not supported")
                return None
        else:
            pad = m.padding
        return Conv2d(weight=np_array(m.weight), bias=np_array(m.bias), stride=m.stride,
                      padding=pad, dilation=m.dilation, groups=m.groups)
    if isinstance(m, nn.ConvTranspose2d):
        return ConvTranspose2d(weight=np_array(m.weight), bias=np_array(m.bias), stride=m.stride,
                               padding=m.padding, output_padding=m.output_padding,
                               dilation=m.dilation, groups=m.groups)
    if isinstance(m, nn.Linear):
        return Linear(weight=np_array(m.weight), bias=np_array(m.bias))
    if isinstance(m, nn.Flatten):
        return ("flatten", m.start_dim, m.end_dim)
    if isinstance(m, nn.Unflatten):
        return ("unflatten", m.dim, tuple(m.unflattened_size))
    if isinstance(m, nn.MaxPool2d):
        if m.return_indices or pair_of(m.dilation) != (1, 1):
            problems.append(f"{path}: nn.MaxPool2d with return_indices/dilation is "
                            "not supported")
            return None
        return ops.pool_2d("max", m.kernel_size, m.stride, m.padding, m.ceil_mode, True, None,
                           f"{path} (nn.MaxPool2d)")
    if isinstance(m, (nn.AdaptiveAvgPool2d, nn.AdaptiveMaxPool2d)) and not getattr(
            m, "return_indices", False):
        return ("adaptive_avg" if isinstance(m, nn.AdaptiveAvgPool2d) else "adaptive_max",
                m.output_size)
    if isinstance(m, nn.LPPool2d):
        if float(m.norm_type) != 1.0:
            problems.append(f"{path}: nn.LPPool2d(norm_type={m.norm_type}) is not linear "
                            "(supported: norm_type=1, a sum pool)")
            return None
        k = m.kernel_size
        if not m.ceil_mode:
            return LPPool2d(kernel_size=k, stride=m.stride if m.stride is not None else k)
        return ops.pool_2d("lp", k, m.stride, 0, True, True, None, f"{path} (nn.LPPool2d)")
    if isinstance(m, nn.AvgPool2d):
        return ops.pool_2d("avg", m.kernel_size, m.stride, m.padding, m.ceil_mode,
                           m.count_include_pad, m.divisor_override, f"{path} (nn.AvgPool2d)")
    if isinstance(m, nn.BatchNorm2d):
        return ops.batchnorm(m, path, problems)
    if isinstance(m, nn.GroupNorm):
        c = m.num_channels
        return GroupNorm(num_groups=m.num_groups,
                         weight=np_array(m.weight) if m.affine else np.ones(c, np.float32),
                         bias=np_array(m.bias) if m.affine else np.zeros(c, np.float32),
                         eps=float(m.eps))
    if type(m) in NEURONS:
        return _lif_from(m, path, problems)
    problems.append(f"{path}: {type(m).__module__}.{type(m).__name__} is not supported")
    return None


def same_padded(conv: Conv2d, pad: tuple, where: str, problems: list[str]) -> Conv2d | None:
    """A convolution with PyTorch's ``padding="same"`` of an even receptive field (one zero
    more after than before on an axis): the symmetric padding and zero taps of the kernel
    that shift its window back (:func:`~.snntorch_tensor_ops.pad_into_conv`; None after
    recording the problem where it has no such form). Marked with the float-order note the
    tracer reports: PyTorch pads, then convolves with the kernel as it is."""
    try:
        out = tensor_ops.pad_into_conv(conv, pad, where, where)
    except ValueError as e:
        problems.append(str(e))
        return None
    out.__dict__["float_order"] = (
        f"{where} is computed with symmetric padding and zero taps of the kernel: the same "
        "function, its float32 sums in the kernel's order (PyTorch's pad-then-convolve may "
        "differ in the last bit)")
    return out


def pair_of(v) -> tuple[int, int]:
    return (int(v[0]), int(v[1])) if isinstance(v, (tuple, list)) else (int(v), int(v))
