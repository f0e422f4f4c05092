"""Node types of the nircompile graph IR, one dataclass per operation (NIR style).

Conventions shared by every node:

* Tensors are per sample: a shape is ``(C, H, W)`` or ``(N,)``; the batch axis ``B`` is
  implicit and always leading when a node is executed.
* Weights are float32 numpy arrays in PyTorch layout.
* Time is discrete: one graph execution is one timestep ``t``. Only :class:`LIF` holds state
  across timesteps; every other node is a pure function of its inputs at step ``t``.
* Synapse nodes (:class:`Conv2d`, :class:`ConvTranspose2d`, :class:`Linear`,
  :class:`SumPool2d`, :class:`AvgPool2d`) may carry an integer form once the quantization pass
  has run: ``weight_mant`` (int8 mantissas) and ``weight_exp`` (power-of-two exponent for the
  whole group). Their integer contribution is ``shift(sum_i weight_mant_i * s_i, weight_exp)``
  (see ``docs/semantics.md``).
* :class:`LIF` may carry a :class:`LIFQuant` with the fixed-point neuron parameters.
* ``delay`` (synapse nodes, timesteps, 0..62) and ``start_offset`` (LIF, timesteps) are set by
  delay balancing for the pipelined schedule; 0 means none.

``output_shape(in_shapes)`` is each node's shape rule; ``check(in_shapes)`` returns a list of
human-readable problems (empty when the node is valid).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

Shape = tuple[int, ...]


def _pair(v) -> tuple[int, int]:
    if isinstance(v, (tuple, list)):
        return (int(v[0]), int(v[1]))
    return (int(v), int(v))


def _conv_out(size: int, k: int, s: int, p: int, d: int) -> int:
    return (size + 2 * p - d * (k - 1) - 1) // s + 1


@dataclass(eq=False)
class Node:
    """Base class. ``arity`` is the number of inputs (``None``: one or more)."""

    arity: ClassVar[int | None] = 1
    is_synapse: ClassVar[bool] = False

    def output_shape(self, in_shapes: list[Shape]) -> Shape:
        return in_shapes[0]

    def check(self, in_shapes: list[Shape]) -> list[str]:
        return []

    @property
    def op(self) -> str:
        return type(self).__name__

    def arrays(self) -> dict[str, np.ndarray]:
        """The node's array-valued fields (weights, per-channel parameters)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if isinstance(getattr(self, f.name), np.ndarray)}


@dataclass(eq=False)
class Input(Node):
    """Graph input: the frame ``x`` presented at every timestep (direct / self coding).

    ``x[t] = frame`` for all ``t``; values are real (the paper's BEV features lie in [0, 1]).
    ``encoding_bits`` is set by quantization: the frame is sent as graded spikes
    ``round(x / scale * (2**bits - 1))`` clipped to ``[0, 2**bits - 1]``. ``scale`` (a power
    of two, default 1) is set by the ``scale-input`` pass for frames beyond 1, whose first
    synapses then carry the factor: the node's value is ``x / scale`` (exact in float).
    ``signed`` (set by the same pass for frames with negative values): the graded spikes are
    clipped to ``[-(2**bits - 1), 2**bits - 1]`` instead, the sign carried by the payload.
    """

    arity: ClassVar[int | None] = 0
    shape: Shape = ()
    encoding_bits: int | None = None
    scale: float = 1.0
    signed: bool = False

    def output_shape(self, in_shapes):
        return tuple(int(s) for s in self.shape)


@dataclass(eq=False)
class Output(Node):
    """Graph output: ``y[t] = x[t]``. One node per model output, in the model's order.

    ``shape``: the per-sample shape the model returns its source's values in, a C-order
    reshape of them (None: the source's own); the lowering's ``outputs-of-populations``
    sets it where the model returns a reshape of a population's values (``spk.flatten(1)``)."""

    shape: tuple | None = None

    def output_shape(self, in_shapes):
        return tuple(in_shapes[0]) if self.shape is None else tuple(int(v) for v in self.shape)

    def check(self, in_shapes):
        if self.shape is not None and int(np.prod(self.shape)) != int(np.prod(in_shapes[0])):
            return [f"shape {tuple(self.shape)} holds another number of values than its "
                    f"input {in_shapes[0]}"]
        return []


@dataclass(eq=False)
class Conv2d(Node):
    """2-D cross-correlation, PyTorch ``nn.Conv2d``.

    ``y[co, i, j] = b[co] + sum_{ci, m, n} W[co, ci, m, n] * x[g*Ci/G + ci, s*i + d*m - p,
    s*j + d*n - p]`` with zero padding. ``weight``: ``[C_out, C_in / groups, kh, kw]``.
    """

    is_synapse: ClassVar[bool] = True
    weight: np.ndarray = None
    bias: np.ndarray | None = None
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)
    dilation: tuple[int, int] = (1, 1)
    groups: int = 1
    weight_mant: np.ndarray | None = None
    weight_exp: int | None = None
    delay: int = 0

    def __post_init__(self):
        self.stride, self.padding, self.dilation = (
            _pair(self.stride), _pair(self.padding), _pair(self.dilation))

    def output_shape(self, in_shapes):
        c, h, w = in_shapes[0]
        kh, kw = self.weight.shape[2:]
        return (self.weight.shape[0],
                _conv_out(h, kh, self.stride[0], self.padding[0], self.dilation[0]),
                _conv_out(w, kw, self.stride[1], self.padding[1], self.dilation[1]))

    def check(self, in_shapes):
        if len(in_shapes[0]) != 3:
            return [f"expects a (C, H, W) input, got {in_shapes[0]}"]
        c = in_shapes[0][0]
        if c != self.weight.shape[1] * self.groups:
            return [f"input has {c} channels, weight expects "
                    f"{self.weight.shape[1] * self.groups}"]
        co = self.weight.shape[0]
        if self.groups < 1 or co % self.groups:   # (PyTorch raised at the first run)
            return [f"groups {self.groups} does not divide the {co} output channels of "
                    f"weight {list(self.weight.shape)}"]
        if self.bias is not None and np.size(self.bias) != co:
            return [f"bias holds {np.size(self.bias)} value(s) for {co} output channels "
                    "(one per channel)"]
        if min(self.output_shape(in_shapes)[1:]) < 1:
            return [f"output would be empty for input {in_shapes[0]}"]
        return []


@dataclass(eq=False)
class ConvTranspose2d(Node):
    """Transposed 2-D convolution, PyTorch ``nn.ConvTranspose2d``.

    Each input pixel ``x[ci, i, j]`` adds ``W[ci, co, m, n] * x[ci, i, j]`` to output pixel
    ``(s*i + d*m - p, s*j + d*n - p)``; plus ``b[co]``. ``weight``: ``[C_in, C_out / groups,
    kh, kw]``. Output size ``(H - 1)*s - 2p + d*(k - 1) + output_padding + 1``.
    """

    is_synapse: ClassVar[bool] = True
    weight: np.ndarray = None
    bias: np.ndarray | None = None
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)
    output_padding: tuple[int, int] = (0, 0)
    dilation: tuple[int, int] = (1, 1)
    groups: int = 1
    weight_mant: np.ndarray | None = None
    weight_exp: int | None = None
    delay: int = 0

    def __post_init__(self):
        self.stride, self.padding = _pair(self.stride), _pair(self.padding)
        self.output_padding, self.dilation = _pair(self.output_padding), _pair(self.dilation)

    def output_shape(self, in_shapes):
        c, h, w = in_shapes[0]
        kh, kw = self.weight.shape[2:]
        out = []
        for size, k, a in ((h, kh, 0), (w, kw, 1)):
            out.append((size - 1) * self.stride[a] - 2 * self.padding[a]
                       + self.dilation[a] * (k - 1) + self.output_padding[a] + 1)
        return (self.weight.shape[1] * self.groups, out[0], out[1])

    def check(self, in_shapes):
        if len(in_shapes[0]) != 3:
            return [f"expects a (C, H, W) input, got {in_shapes[0]}"]
        if in_shapes[0][0] != self.weight.shape[0]:
            return [f"input has {in_shapes[0][0]} channels, weight expects {self.weight.shape[0]}"]
        return []


@dataclass(eq=False)
class Linear(Node):
    """Affine map, PyTorch ``nn.Linear``: ``y = W x + b``, ``weight``: ``[N_out, N_in]``, of
    the last axis of its input, as PyTorch: a ``(..., N_in)`` sample gives ``(..., N_out)``
    (the lowering's ``canonicalize`` makes it the block-diagonal Linear of the flat sample;
    a recurrent synapse and the lowered form read a flat ``(N_in,)``).

    ``float_op``: how the source summed the same map in float32, which the float target
    repeats (the map is ``weight`` in every case; float32 sums depend on the memory order
    of the matrix the kernel reads): ``"linear"``: ``F.linear(x, weight, bias)`` of the
    row-major ``(N_out, N_in)`` weight (``nn.Linear``; also ``x @ M`` of a matrix ``M``
    stored as the transpose of a row-major one, ``x @ W.t()``); ``"matmul"``: ``x @ M``
    (``torch.addmm(bias, x, M)`` with a bias) of the row-major ``(N_in, N_out)`` matrix
    ``M = weight.T``; ``"einsum <equation>"``: ``torch.einsum(equation, ...)`` of ``x``
    and the row-major operand (``weight`` or ``weight.T``, as the equation's subscripts
    order it), in the equation's operand order."""

    is_synapse: ClassVar[bool] = True
    weight: np.ndarray = None
    bias: np.ndarray | None = None
    weight_mant: np.ndarray | None = None
    weight_exp: int | None = None
    delay: int = 0
    float_op: str = "linear"

    def output_shape(self, in_shapes):
        return tuple(in_shapes[0][:-1]) + (self.weight.shape[0],)

    def check(self, in_shapes):
        if not in_shapes[0] or in_shapes[0][-1] != self.weight.shape[1]:
            return [f"expects (..., {self.weight.shape[1]}) input, got {in_shapes[0]}"]
        if self.bias is not None and np.size(self.bias) not in (1, self.weight.shape[0]):
            return [f"bias holds {np.size(self.bias)} values for {self.weight.shape[0]} "
                    "outputs (one per output, or one for all)"]
        return []


@dataclass(eq=False)
class Flatten(Node):
    """Reshape ``(C, H, W)`` (per sample) to ``(C*H*W,)``, C-order. Values unchanged."""

    def output_shape(self, in_shapes):
        return (int(np.prod(in_shapes[0])),)


@dataclass(eq=False)
class SumPool2d(Node):
    """Sum pooling: ``y[c, i, j] = sum_{m, n < k} x[c, s*i + m - p, s*j + n - p]`` (zero pad).

    As a synapse group every tap has weight 1 (``weight_mant``/``weight_exp`` after
    quantization hold that scalar tap weight in the population's scale).
    """

    is_synapse: ClassVar[bool] = True
    kernel_size: tuple[int, int] = (2, 2)
    stride: tuple[int, int] = (2, 2)
    padding: tuple[int, int] = (0, 0)
    weight_mant: np.ndarray | None = None
    weight_exp: int | None = None
    delay: int = 0


    def __post_init__(self):
        self.kernel_size, self.stride = _pair(self.kernel_size), _pair(self.stride)
        self.padding = _pair(self.padding)

    def output_shape(self, in_shapes):
        c, h, w = in_shapes[0]
        return (c, _conv_out(h, self.kernel_size[0], self.stride[0], self.padding[0], 1),
                _conv_out(w, self.kernel_size[1], self.stride[1], self.padding[1], 1))

    def check(self, in_shapes):
        if len(in_shapes[0]) != 3:
            return [f"expects a (C, H, W) input, got {in_shapes[0]}"]
        return []

    def tap(self) -> float:
        """Float weight of one pooling tap."""
        return 1.0


@dataclass(eq=False)
class AvgPool2d(SumPool2d):
    """Average pooling, PyTorch ``nn.AvgPool2d`` with ``count_include_pad=True``:
    ``y = SumPool2d(x) / (kh * kw)``; every tap has weight ``1 / (kh * kw)``."""

    def tap(self) -> float:
        return 1.0 / (self.kernel_size[0] * self.kernel_size[1])


@dataclass(eq=False)
class BatchNorm2d(Node):
    """Batch normalization with frozen (eval) statistics, per channel ``c``:
    ``y = (x - mean[c]) / sqrt(var[c] + eps) * weight[c] + bias[c]``."""

    mean: np.ndarray = None
    var: np.ndarray = None
    weight: np.ndarray = None
    bias: np.ndarray = None
    eps: float = 1e-5

    def check(self, in_shapes):
        if in_shapes[0][0] != self.mean.shape[0]:
            return [f"input has {in_shapes[0][0]} channels, statistics have {self.mean.shape[0]}"]
        return []


@dataclass(eq=False)
class GroupNorm(Node):
    """Group normalization (statistics of each sample, PyTorch ``nn.GroupNorm``).

    Channels are split into ``num_groups`` groups; for each sample and group ``g``,
    ``mu_g, var_g`` are the mean and biased variance over the group's channels and all
    pixels: ``y[c] = (x[c] - mu_g) / sqrt(var_g + eps) * weight[c] + bias[c]``.
    No exact fold into a synapse exists; see ``passes/fold_groupnorm.py``.
    """

    num_groups: int = 1
    weight: np.ndarray = None
    bias: np.ndarray = None
    eps: float = 1e-5

    def check(self, in_shapes):
        c = in_shapes[0][0]
        if c % self.num_groups:
            return [f"{c} channels are not divisible into {self.num_groups} groups"]
        return []


@dataclass(eq=False)
class Concat(Node):
    """Channel concatenation: ``y = [x_0 ; x_1 ; ...]`` along axis 0 (per sample)."""

    arity: ClassVar[int | None] = None

    def output_shape(self, in_shapes):
        return (sum(s[0] for s in in_shapes),) + tuple(in_shapes[0][1:])

    def check(self, in_shapes):
        rest = {tuple(s[1:]) for s in in_shapes}
        if len(rest) > 1:
            return [f"inputs disagree on spatial shape: {sorted(rest)}"]
        return []


@dataclass(eq=False)
class Add(Node):
    """Elementwise sum of two or more equally shaped inputs: ``y = sum_k x_k``."""

    arity: ClassVar[int | None] = None

    def check(self, in_shapes):
        if len(set(in_shapes)) > 1:
            return [f"inputs disagree on shape: {in_shapes}"]
        return []


@dataclass(eq=False)
class LIFQuant:
    """Fixed-point parameters of a LIF population (``docs/semantics.md``).

    ``du`` (0..4095, 12 bit) and ``dv`` (0..4095) are decay constants: the current keeps
    ``(4096 - (du + 1)) / 4096`` and the voltage ``(4096 - dv) / 4096`` per step; an int, or
    a ``(C,)`` int64 array when the float decay differs per channel (bit for bit the same
    as one Lava LIF process per distinct ``(du, dv)``, sharing the synapse mantissas).
    ``vth_mant`` (0..2**17 - 1, per channel, shape ``(C,)`` or ``(1,)``): threshold
    ``theta = vth_mant << 6``. ``bias_mant`` (-4096..4095, shape ``(C,)`` or ``(1,)``),
    ``bias_exp`` (0..7): bias ``b = bias_mant << bias_exp`` added to ``v`` each step.
    ``scale`` (float, per channel): the population scale ``S`` with ``v_int ~ 64 * S * v``.
    ``bias_to_u``: the bias is added to the current ``u`` instead of ``v`` (populations with
    a synaptic current, ``du < 4095``, whose float bias sits inside the current).
    ``v_init`` / ``u_init`` (int64 state units, shape ``(C,)``, ``(1,)`` or per neuron; None
    = 0): the start state ``v[-1] = rint(64 S mem_init)``, ``u[-1] = rint(64 S syn_init)``
    (the state units of ``theta = vth_mant << 6``), within the ``state_bits`` range; the
    reset of the first step tests ``v[-1] > theta`` (``lowered.Population.start_state``).
    """

    du: int
    dv: int
    vth_mant: np.ndarray
    bias_mant: np.ndarray
    bias_exp: int
    scale: np.ndarray
    bias_to_u: bool = False
    v_init: np.ndarray | None = None
    u_init: np.ndarray | None = None


RESETS = ("subtract", "zero", "refractory", "none")


@dataclass(eq=False)
class LIF(Node):
    """Leaky integrate-and-fire population: exactly snnTorch ``Leaky``, ``Synaptic``,
    ``RLeaky`` and ``RSynaptic`` (float32, operation for operation).

    With ``I[t]`` the sum of all inputs (several inputs are summed: they are the synapse
    groups of one population), ``bias`` a per-channel current added to ``I`` each step
    (``0`` unless a pass folded one in), ``beta = clamp(beta, 0, 1)``,
    ``r[t] = m[t-1] > threshold`` and ``R[t] = recurrent(s[t-1])`` (``0`` without
    ``recurrent``):

    * no current state (``alpha is None``, ``Leaky``/``RLeaky``):
      ``m[t] = ((beta * m[t-1] + I[t]) + R[t]) - r[t] * threshold`` (subtract);
      zero reset: ``m[t] = (beta * ((1 - r[t]) * m[t-1]) + I[t]) + R[t]``.
    * synaptic current (``alpha`` set, ``Synaptic``/``RSynaptic``),
      ``alpha = clamp(alpha, 0, 1)``: ``c[t] = (alpha * c[t-1] + I[t]) + R[t]``,
      ``m[t] = (beta * m[t-1] + c[t]) - r[t] * threshold`` (subtract);
      zero reset: ``m[t] = beta * ((1 - r[t]) * m[t-1]) + c[t]`` (NIR's ``CubaLIF`` and
      Lava: the current is not reset; snnTorch's own zero reset of ``Synaptic``/``RLeaky``
      differs and the frontend refuses it).
    * refractory reset (snnTorch's ``reset_mechanism="zero"`` of ``Synaptic``, ``RLeaky``,
      ``RSynaptic``): the subtract-free update, then ``m[t] = 0`` where ``r[t]`` (the step
      after a spike discards its input; the current ``c`` is not reset). Lava's
      ``LIFRefractory`` with ``refractory_period=1`` spikes the same.
    * ``s[t] = m[t] > threshold`` (strict), ``s[-1] = 0``; the start state is
      ``m[-1] = mem_init`` and ``c[-1] = syn_init`` (``0`` when None, as snnTorch's
      ``init_leaky``). A start other than 0 is NIR's neuron resting at ``v_reset != 0``
      read as ``m = (v - v_reset) / g`` (``frontends/nir_neurons.py``); so ``r[0] =
      mem_init > threshold``. The float executor, the NIR export and the integer targets
      but Lava (``LIFQuant.v_init`` / ``u_init``) take it; Lava refuses it by name.
    * ``reset_delay=False`` (subtract only): after the spike test
      ``m[t] = m[t] - (s[t] - r[t]) * threshold`` (snnTorch's immediate reset).

    ``recurrent`` is the synapse group from the population's own spikes of the previous step
    to its input: a :class:`Linear` (``(N,)`` populations; all-to-all, or diagonal for
    snnTorch's one-to-one ``V``) or a :class:`Conv2d` (``(C, H, W)`` populations, same
    shape in and out; one-to-one ``V`` is a depthwise 1x1). It is held by the node, not as a
    graph edge, so the graph stays a DAG; every consumer reads it from here.

    Output is ``s[t]`` in {0, 1} (dimensionless). ``beta``/``alpha``/``threshold``/``bias``
    are arrays broadcastable to the neuron shape: ``()`` scalar or ``(C, 1, 1)`` per channel.
    """

    arity: ClassVar[int | None] = None
    #: whether ``mem_init`` / ``syn_init`` may be set (a LIF, a LeakyReadout; a Relay or an
    #: integrating Readout starts at 0)
    takes_start_state: ClassVar[bool] = True
    beta: np.ndarray = None
    threshold: np.ndarray = None
    reset: str = "subtract"
    bias: np.ndarray | None = None
    quant: LIFQuant | None = None
    start_offset: int = 0
    alpha: np.ndarray | None = None
    recurrent: Node | None = None
    reset_delay: bool = True
    mem_init: np.ndarray | None = None
    syn_init: np.ndarray | None = None

    def output_shape(self, in_shapes):
        return in_shapes[0]

    @property
    def starts_at_rest(self) -> bool:
        """Whether the start state is all zeros (no ``mem_init`` / ``syn_init`` other than
        0)."""
        return not any(a is not None and np.any(np.asarray(a))
                       for a in (self.mem_init, self.syn_init))

    @property
    def kind(self) -> str:
        """The snnTorch neuron this node is: Leaky, Synaptic, RLeaky or RSynaptic."""
        return ("R" if self.recurrent is not None else "") + (
            "Synaptic" if self.alpha is not None else "Leaky")

    def check(self, in_shapes):
        problems = []
        if len(set(in_shapes)) > 1:
            problems.append(f"inputs disagree on shape: {in_shapes}")
        if self.reset not in RESETS:
            problems.append(f"reset must be one of {', '.join(RESETS)}, got {self.reset!r}")
        if self.reset != "subtract" and not self.reset_delay:
            problems.append(f"reset {self.reset!r} is supported with reset_delay=True only")
        for name in ("beta", "threshold", "bias", "alpha", "mem_init", "syn_init"):
            a = getattr(self, name)
            if a is None:
                continue
            try:
                np.broadcast_shapes(a.shape, in_shapes[0])
            except ValueError:
                problems.append(f"{name} of shape {a.shape} does not broadcast to {in_shapes[0]}")
        if self.syn_init is not None and self.alpha is None:
            problems.append("syn_init needs a synaptic current (alpha)")
        if not self.takes_start_state and not self.starts_at_rest:
            problems.append(f"a {self.op} starts at 0: mem_init / syn_init are for LIF and "
                            "LeakyReadout only")
        rec = self.recurrent
        # (a frontend may hold a placeholder that is not a Node until shapes are known)
        if isinstance(rec, Node) and in_shapes:
            if not isinstance(rec, (Linear, Conv2d)):
                problems.append(f"recurrent synapse must be Linear or Conv2d, got {rec.op}")
            elif isinstance(rec, Linear) and len(in_shapes[0]) != 1:
                problems.append(f"a recurrent Linear needs a flat population, not "
                                f"{in_shapes[0]}")
            else:
                msgs = rec.check([in_shapes[0]])
                if msgs:
                    problems += [f"recurrent: {m}" for m in msgs]
                elif tuple(rec.output_shape([in_shapes[0]])) != tuple(in_shapes[0]):
                    problems.append(f"recurrent synapse maps {in_shapes[0]} to "
                                    f"{rec.output_shape([in_shapes[0]])}, not to itself")
        return problems


@dataclass(eq=False)
class Delay(Node):
    """A delay of ``steps`` timesteps (NIR ``Delay``): ``y[t] = x[t - steps]``, ``0`` for
    ``t < steps``. The float executor runs it; the integer targets refuse it by name (their
    synaptic delays are spent on the pipelined schedule's balancing)."""

    steps: int = 1


NODE_TYPES: dict[str, type[Node]] = {
    cls.__name__: cls
    for cls in (Input, Output, Conv2d, ConvTranspose2d, Linear, Flatten, SumPool2d, AvgPool2d,
                BatchNorm2d, GroupNorm, Concat, Add, LIF, Delay)
}
#: The synapse node classes (``is_synapse``): the one answer to "is this a synapse?" is
#: ``node.is_synapse``, the same as ``isinstance(node, SYNAPSE_TYPES)`` (subclasses such as
#: ``LPPool2d``, a ``SumPool2d``, are synapses too).
SYNAPSE_TYPES = tuple(c for c in NODE_TYPES.values() if c.is_synapse)
