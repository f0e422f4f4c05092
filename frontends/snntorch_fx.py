"""snnTorch frontend: trace one timestep of a model with ``torch.fx`` into the IR.

Timestep convention: a model's ``step(x)`` method, if it has one, else ``forward(x)``, is one
timestep; ``x`` is the frame ``[B, C, H, W]`` presented at that step. Neurons keep their state
inside the module (``init_hidden=True``, or called with the input alone), so one call of
``step`` is one update of every neuron. snnTorch neurons are traced as leaf modules.

Supported: ``nn.Conv2d``, ``nn.ConvTranspose2d``, ``nn.Linear``, ``nn.Flatten(start, end)``
/ ``nn.Unflatten`` / ``.view`` / ``.reshape`` (per sample; the batch size as ``x.size(0)``,
``x.shape[0]`` or ``-1``), ``permute`` / ``transpose`` / ``x[:, ...]`` of non-batch axes
(any reshape but a flatten is an :class:`IndexMap`), ``nn.AvgPool2d``, ``nn.MaxPool2d``,
``nn.AdaptiveAvgPool2d`` / ``nn.AdaptiveMaxPool2d`` (at the traced size), ``nn.LPPool2d(1)``,
``nn.BatchNorm2d``, ``nn.GroupNorm``, ``nn.Identity``, the dropouts (eval), ``nn.Sequential``
(inlined by fx), ``snn.Leaky``, ``snn.Synaptic``, ``snn.RLeaky``, ``snn.RSynaptic``, neurons
with ``output=True`` (``spk, mem = lif(x)``; returning ``mem`` gives a
:class:`MembraneOutput`); ``torch.cat`` (channels, a spatial axis, a flat tensor's
features), ``+`` / ``-`` / ``torch.add`` (of tensors, or of a Python number or a model
constant tensor broadcast per sample: :class:`AddConstant`),
``torch.flatten``, and the functional forms
``F.conv2d``, ``F.linear``, ``F.avg_pool2d``, ``F.max_pool2d``, ``F.adaptive_avg_pool2d``,
``F.dropout`` (and the 1-d / transposed functions of :mod:`.snntorch_signal`); ``x.mean`` /
``x.sum`` over all the spatial axes (global pools) and
``x.sum(1, keepdim=True)`` (a 1x1 convolution),
``nn.ZeroPad2d`` / ``F.pad`` with zeros before a convolution (its padding) and
``unsqueeze`` / ``squeeze`` (:mod:`.snntorch_tensor_ops`); and the layers of
:mod:`.snntorch_ops` (1-d convolutions, pools and BatchNorm1d on ``(C, 1, L)``, nearest
upsampling, constant factors and graded spikes,
``snn.Lapicque``, ``reset_mechanism="none"``). A forward in the tutorials' form, looping
over ``num_steps`` and passing ``mem`` back, is reduced to its repeated step
(:mod:`.snntorch_loop`). Everything else is collected and reported in one
:class:`UnsupportedModel` (at most :data:`MAX_LISTED` problems listed, then a count; the
operations that are not linear first).
"""

from __future__ import annotations

import inspect
import math
import operator
from dataclasses import dataclass

import numpy as np
import snntorch as snn
import torch
from snntorch import spikegen
import torch.fx as fx
import torch.nn.functional as F
from torch import nn

from nircompile.errors import UserError
from nircompile.ir import (LIF, Add, AddConstant, Conv2d, ConvTranspose2d, Graph, Input,
                           Linear, MembraneOutput, Output, Scale)

from . import snntorch_ops as ops
from . import snntorch_tensor_ops as tensor_ops
from .snntorch_loop import (encoder_call, encoder_in_forward, frame_hint, fx_hint,
                            index_name, InplaceProxy, NeuronProxy, PartsProxy,
                            inplace_updates, known_parts, neuron_outputs, neuron_states,
                            one_step, positional_calls, reads_by_step, reset_in_step,
                            SequenceInput, PASS_THROUGH, state_read_refusal,
                            watch_state_reads)
from .snntorch_permute import axis_order, flatten_dims, read_steps_unpermuted, unsqueeze_dim
from .snntorch_modules import module_node, np_array, pair_of, same_padded
from .snntorch_parts import Parts, PartsMixin, assigned_in_step, tensor_attributes
from .snntorch_reshape import (MOVEMENT_FUNCTIONS, MOVEMENT_METHODS, MOVEMENT_MODULES,
                               ReshapeMixin, _dim_arg)
from .snntorch_signal import FUNCTIONS as SIGNAL_FUNCTIONS
from .snntorch_signal import MODULES_1D, POOLS_2D, SignalMixin, traced_size
from .snntorch_signal import SizeRef as _SizeRef

#: at most this many problems are listed in one error message (the rest are counted)
MAX_LISTED = 8
ONE_STEP_HINT = ("nircompile traces one timestep with the neuron state inside the modules: "
                 "build the neurons with init_hidden=True and give the model "
                 "`def step(self, x): return self.lif2(self.fc2(self.lif1(self.fc1(x))))` "
                 "(no time loop, no mem arguments); nircompile runs the steps")


class UnsupportedModel(UserError):
    """The model uses operations the frontend cannot translate (all listed)."""


#: modules traced as one call (refused by name, not by the operations inside them)
_OPAQUE = tuple(c for c in (getattr(snn, "LeakyParallel", None), nn.RNNBase,
                            nn.RNNCellBase) if c is not None)


#: tensor factories a forward calls with its sizes one by one (``torch.zeros(x.size(0), n)``)
_SIZED_FACTORIES = ("zeros", "ones", "empty")


def _sizes_as_one_tuple(factory):
    """``factory`` taking its sizes one by one where one of them is traced: torch's argument
    parser takes no fx Proxy as a size of its own (``TypeError: zeros() takes 1 positional
    argument but 2 were given``), but does inside a tuple, which is the same call
    (``torch.zeros((x.size(0), n))``; fx records it so)."""
    def call(*size, **kwargs):
        if len(size) > 1 and any(isinstance(s, fx.Proxy) for s in size):
            return factory(tuple(size), **kwargs)
        return factory(*size, **kwargs)
    return call


class _LeafTracer(fx.Tracer):
    def trace(self, root, concrete_args=None):
        originals = {n: getattr(torch, n) for n in _SIZED_FACTORIES}
        try:
            for n, f in originals.items():
                setattr(torch, n, _sizes_as_one_tuple(f))
            return super().trace(root, concrete_args)
        finally:
            for n, f in originals.items():
                setattr(torch, n, f)

    def __init__(self, sequence: tuple[int, int] | None = None):
        # snntorch.spikegen's encoders are recorded as one call each (refused by name)
        super().__init__(autowrap_modules=(math, spikegen))
        #: ``(time axis, frame rank)``: trace the input as the whole sequence (SequenceInput)
        self.sequence = sequence
        #: the values that are the traced sequence, its pass-throughs (x.float()) and
        #: reorderings of its axes (x.permute(1, 0, 2)): for each axis, the input's axis
        self.sequence_views: dict[fx.Node, tuple[int, ...]] = {}
        self.sequence_input: fx.Node | None = None

    def is_leaf_module(self, m: nn.Module, qualname: str) -> bool:
        return isinstance(m, (snn.SpikingNeuron, *_OPAQUE)) or super().is_leaf_module(
            m, qualname)

    def proxy(self, node: fx.Node) -> fx.Proxy:
        if self.sequence is not None and (view := self._sequence_view(node)) is not None:
            self.sequence_views[node] = view
            return SequenceInput(node, self)
        if node.op == "call_module" and neuron_outputs(self.root.get_submodule(
                str(node.target))):
            return NeuronProxy(node, self)
        return (PartsProxy if known_parts(node) else InplaceProxy)(node, self)

    def _sequence_view(self, node: fx.Node) -> tuple[int, ...] | None:
        """Where ``node`` is the traced sequence, a pass-through of it (``x.float()``), a
        reordering of its axes (``x.permute(1, 0, 2, 3, 4)``) or a new axis
        (``x.unsqueeze(2)``) or merged ones (``x.flatten(2)``): for each of its axes, the
        input's axes it holds (:class:`SequenceInput`); else None.""" 
        if node.op == "placeholder":
            self.sequence_input = node
            return tuple((d,) for d in range(self.sequence[1] + 2))
        parent = node.args[0] if node.args else None
        if not isinstance(parent, fx.Node) or parent not in self.sequence_views:
            return None
        order = self.sequence_views[parent]
        if node.op == "call_method" and node.target in PASS_THROUGH:
            return order
        if (d := unsqueeze_dim(node, len(order))) is not None:
            return order[:d] + ((),) + order[d:]   # a new axis of size 1
        if (f := flatten_dims(node, len(order))) is not None:   # merged axes
            return order[:f[0]] + (sum(order[f[0]:f[1] + 1], ()),) + order[f[1] + 1:]
        p = axis_order(node, len(order))
        return None if p is None else tuple(order[i] for i in p)

    def create_arg(self, a):
        """numpy scalars (``np.ceil(...).astype(int)`` paddings) as the Python numbers they
        are to torch (fx records no numpy values)."""
        return super().create_arg(a.item() if isinstance(a, np.generic) else a)


class _Step(nn.Module):
    """Makes ``model.step`` traceable as a ``forward``; paths keep the model's names."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x):
        fn = getattr(self.model, "step", None)
        return fn(x) if callable(fn) else self.model(x)


class _Translator(ReshapeMixin, PartsMixin, SignalMixin):
    """Walks the fx graph; ``env`` maps fx nodes to IR node names (or tuples of names)."""

    def __init__(self, root: _Step, gm: fx.GraphModule, input_shape):
        self.root, self.gm, self.input_shape = root, gm, tuple(input_shape)
        self.graph = Graph()
        self.env: dict[fx.Node, object] = {}
        self.problems: list[str] = []
        self.counts: dict[str, int] = {}
        self.states = set(neuron_states(root.model))
        self._traced = None   # torch_values of the step, computed where a form needs it
        self._pads: dict[int, str] = {}   # zero paddings made into convolutions (_padded)

    @staticmethod
    def _path(target: str) -> str:
        return target[len("model."):] if target.startswith("model.") else target

    def _name(self, base: str) -> str:
        return self.graph.unique_name(base)

    def _ir(self, a):
        """IR name of an fx argument, or None (after recording a problem)."""
        if isinstance(a, fx.Node):
            v = self.env.get(a)
            if isinstance(v, str):
                return v
            if isinstance(v, _NeuronOut):  # a neuron's (spk, mem) used whole: the spikes
                return v.spk
            if isinstance(v, Parts):
                self.problems.append(f"{a.name}: the parts of a chunk/split used as one value "
                                     "(supported: take them apart, a, b = x.chunk(2, 1))")
                return None
            if isinstance(v, tuple) and v[:1] == ("attr",):
                self.problems.append(self._attribute_problem(self._attr_origin(a)))
            elif isinstance(v, tuple) and v and isinstance(v[0], str):
                return v[0]
            if isinstance(v, _ZeroPad):
                return self._padded(v)
            if isinstance(v, _SynRef):
                self.problems.append(f"{v.lif}: its synaptic current syn is used by {a.name} "
                                     "(only spikes may flow between layers)")
            if isinstance(v, _MemRef):
                self.problems.append(
                    f"{v.lif}: its membrane potential is used by {a.name} (only spikes may "
                    "flow between layers; read membranes after the run instead)")
        return None

    def _padded(self, v: "_ZeroPad") -> str | None:
        """A zero padding read by an operation other than a convolution (``torch.cat`` of a
        padded skip, as UNet's decoders pad an odd map): the identity depthwise 1x1
        convolution with that padding (its kernel's zero taps shift an uneven one:
        :func:`~.snntorch_tensor_ops.pad_into_conv`), each value ``1 * x`` or a zero, as
        PyTorch's padding; made once per padding."""
        done = self._pads.get(id(v))
        if done is not None:
            return done
        shp = self._shape(v.src)
        if len(shp) != 3:
            self.problems.append(f"{v.where}: a zero padding of a {shp} tensor (supported: "
                                 "(C, H, W) images and (C, L) signals)")
            return None
        c = int(shp[0])
        ident = Conv2d(weight=np.ones((c, 1, 1, 1), np.float32), bias=None, stride=(1, 1),
                       padding=(0, 0), dilation=(1, 1), groups=c)
        try:
            conv = tensor_ops.pad_into_conv(ident, v.pad, v.where, "its reader")
        except ValueError as e:
            self.problems.append(str(e))
            return None
        name = self.graph.add(self._name(v.where), conv, [v.src])
        self._pads[id(v)] = name
        return name

    def _attr_origin(self, a: fx.Node) -> str:
        """The module attribute a value computed from model tensors reads (``lif3.mem`` of
        ``self.v * self.lif3.mem[:, 0]``): a neuron's state where one is read (it is no
        constant: the neuron changes it at every step), else the first one; the value's own
        target where it reads none."""
        seen, pending, found = set(), [a], []
        while pending:
            v = pending.pop()
            if v in seen:
                continue
            seen.add(v)
            if v.op == "get_attr":
                found.append(str(v.target))
            pending.extend(v.all_input_nodes)
        state = [t for t in found
                 if tuple(self._path(t).rpartition(".")[::2]) in self.states]
        return (state or sorted(found) or [str(a.target)])[0]

    def _attribute_problem(self, target: str) -> str:
        if target.startswith("_tensor_constant"):   # fx's name of a tensor computed eagerly
            return (f"{target}: a tensor computed while tracing from module attributes that "
                    "are no parameters or buffers of a layer (such as a neuron's state "
                    "self.lif.mem read outside its call, taken at its traced value); take a "
                    "membrane from the neuron's call: spk, mem = lif(x) with output=True")
        owner = target.rpartition(".")[0]
        return ops.attribute_problem(self._path(target), isinstance(
            operator.attrgetter(owner)(self.root) if owner else self.root, snn.SpikingNeuron))

    def _shape(self, name: str) -> tuple:
        return self.graph.infer_shapes()[name]

    def _view(self, node: fx.Node, sizes) -> str:
        """``x.view(*sizes)`` / ``x.reshape(*sizes)`` with the batch size as ``x.size(0)``,
        ``x.shape[0]`` or a leading ``-1``."""
        (src,) = self._args(node, 0)
        if len(sizes) == 1 and isinstance(sizes[0], (tuple, list, torch.Size)):
            sizes = list(sizes[0])
        shp = self._shape(src)
        n = int(np.prod(shp))
        sizes = list(sizes)
        if not sizes:
            self._fail(f"{node.name}: reshape to a scalar is not supported")
        first = self.env.get(sizes[0]) if isinstance(sizes[0], fx.Node) else sizes[0]
        rest = [self.env.get(v) if isinstance(v, fx.Node) else v for v in sizes[1:]]
        rest = [traced_size(self.traced, v.of, v.dim) or v if isinstance(v, _SizeRef) and
                v.dim not in (None, 0) else v for v in rest]
        if any(not isinstance(v, int) for v in rest):
            self._fail(f"{node.name}: reshape sizes must be constants after the batch size")
        if isinstance(first, _SizeRef) and first.dim == 0:
            if -1 in rest:
                k = rest.index(-1)
                known = int(np.prod([v for v in rest if v != -1]))
                rest[k] = n // max(known, 1)
        elif first == -1 and -1 not in rest and int(np.prod(rest)) == n:
            pass
        else:
            self._fail(f"{node.name}: reshape must keep the batch axis first (x.size(0), "
                       "x.shape[0] or -1)")
        return self._reshape(src, tuple(rest), node.name)

    def _fn_name(self, node: fx.Node) -> str:
        t = node.target
        return getattr(t, "__name__", str(t))

    def run(self) -> Graph:
        self._check_one_step()
        for node in self.gm.graph.nodes:
            try:
                self._visit(node)
            except _Skip:
                pass
        self._resolve_one_to_one()
        self._drop_unused()
        if self.problems:
            uniq = list(dict.fromkeys(self.problems))
            uniq = ([p for p in uniq if p.startswith(ops.NONLINEAR)]
                    + [p for p in uniq if not p.startswith(ops.NONLINEAR)])
            listed = "; ".join(uniq[:MAX_LISTED])
            more = f" (+{len(uniq) - MAX_LISTED} more)" if len(uniq) > MAX_LISTED else ""
            raise UnsupportedModel(
                f"{len(uniq)} unsupported operation(s): {listed}{more}. Rewrite them with "
                "supported layers (README: 'Supported models').")
        return self.graph

    def _check_one_step(self) -> None:
        """Refuse, with one message, a forward that loops over time or passes neuron state."""
        calls: dict[str, int] = {}
        stateful = None
        for node in self.gm.graph.nodes:
            if node.op != "call_module":
                continue
            mod = self.root.get_submodule(str(node.target))
            if not isinstance(mod, snn.SpikingNeuron):
                continue
            path = self._path(str(node.target))
            calls[path] = calls.get(path, 0) + 1
            if (len(node.args) > 1 or node.kwargs) and stateful is None:
                stateful = path
        looped = [p for p, k in calls.items() if k > 1]
        if looped or stateful:
            what = (f"neuron {looped[0]} is called {calls[looped[0]]} times (a loop over "
                    "time)" if looped else f"neuron {stateful} is called with its state")
            raise UnsupportedModel(f"the model's forward runs several timesteps or passes "
                                   f"neuron state: {what}; {ONE_STEP_HINT}")

    def _resolve_one_to_one(self):
        if self.problems:
            return
        g = self.graph
        pending = {n: g.node(n).recurrent for n in g.lif_names()
                   if isinstance(g.node(n).recurrent, ops.OneToOne)}
        for n in pending:
            g.node(n).recurrent = None
        shapes = g.infer_shapes()
        for n, one in pending.items():
            syn = ops.one_to_one_synapse(one.v, shapes[n])
            if syn is None:
                self.problems.append(f"{n}: one-to-one recurrent V of shape {one.v.shape} "
                                     f"does not fit {shapes[n]} (supported: scalar, per "
                                     "neuron of a flat population, or per channel)")
            g.node(n).recurrent = syn

    def _fail(self, msg: str):
        self.problems.append(msg)
        raise _Skip

    def _args(self, node: fx.Node, *idx) -> list[str]:
        out = []
        for i in idx:
            name = self._ir(node.args[i]) if i < len(node.args) else None
            if name is None:
                raise _Skip  # its producer already failed, or it is not a tensor we track
            out.append(name)
        return out

    def _visit(self, node: fx.Node):
        g = self.graph
        if node.op == "placeholder":
            if self.env:
                self._fail(f"{node.name}: step() takes more than one argument "
                           "(one timestep must be a function of the frame alone)")
            self.env[node] = g.add("input", Input(shape=ops.as_signal_shape(self.input_shape)))
        elif node.op == "call_module":
            path = self._path(str(node.target))
            mod = self.root.get_submodule(str(node.target))
            if self._identity_on_spikes(node, mod):
                return
            if isinstance(mod, MOVEMENT_MODULES):   # nn.PixelShuffle, ...: data movement
                self._movement(node, mod)
                return
            ir = module_node(mod, path, self.problems)
            if ir is None:
                raise _Skip
            if isinstance(ir, tuple) and ir[0] == "edge_pad_conv":
                (src,) = self._args(node, 0)
                if isinstance(mod, MODULES_1D):
                    self._signal_only(src, path)
                padded = self._edge_pad(src, ir[1], ir[2], f"{path}.pad")
                self.env[node] = g.add(self._name(path), ir[3], [padded])
                return
            if isinstance(mod, POOLS_2D):
                self.env[node] = self._pool2d(node, ir, path)
                return
            extra = len(node.args) > 1 or node.kwargs
            if extra and isinstance(mod, (nn.ConvTranspose1d, nn.ConvTranspose2d)) and \
                    isinstance(ir, ConvTranspose2d):
                ir, extra = self._output_size(node, mod, ir, path), False
            src, ir = self._conv_input(node, ir, path)
            if isinstance(mod, MODULES_1D):
                self._signal_only(src, path)
            if extra:
                self._fail(f"{path}: called with extra arguments (neuron state must live in "
                           "the module: use init_hidden=True or call it with the input only)")
            if ir == "identity":
                self.env[node] = src
                return
            if isinstance(ir, tuple) and ir[0] == "zero_pad":
                self.env[node] = _ZeroPad(src, ir[1], path)
                return
            if isinstance(ir, tuple):
                self.env[node] = self._directive(path, ir, src, self._rank(
                    node.args[0] if node.args else None))
                return
            chain = ir if isinstance(ir, list) else [ir]
            for k, item in enumerate(chain[:-1]):
                src = g.add(self._name(f"{path}.in{k}"), item, [src])
            ir = chain[-1]
            if isinstance(ir, LIF) and (bad := ops.hold_parameters(ir, self._shape(src))):
                self._fail(f"{path}: {bad}")
            if isinstance(ir, LIF) and isinstance(ir.recurrent, Linear) and \
                    len(self._shape(src)) > 1:
                self._fail(f"{path}: a linear recurrence (RLeaky/RSynaptic linear_features) of "
                           f"a per-sample {self._shape(src)} population applies its Linear to "
                           "each row; the chip's recurrence reads the whole population: "
                           "flatten before the layer that feeds it, or use a conv recurrence")
            name = self._name(path)
            spk = self._linear(src, ir, name, path) if isinstance(ir, Linear) else \
                g.add(name, ir, [src])
            if isinstance(ir, LIF):
                factor = np.asarray(np_array(torch.as_tensor(getattr(mod, "graded_spikes_factor",
                                                                1.0))), np.float32)
                if np.any(factor != 1) and ir.recurrent is not None:
                    self._fail(f"{path}: graded_spikes_factor != 1 on a recurrent neuron (its "
                               "recurrence reads the graded spikes; the chip's reads binary "
                               "ones)")
                if np.any(factor != 1):
                    spk = g.add(self._name(f"{path}.graded"), Scale(
                        value=factor.reshape(()) if factor.size == 1 else factor), [name])
            returns_pair = getattr(mod, "output", False) or not getattr(mod, "init_hidden", False)
            if isinstance(ir, LIF) and returns_pair:
                self.env[node] = _NeuronOut(spk, name, ir.alpha is not None)
            else:
                self.env[node] = spk
        elif node.op in ("call_function", "call_method") and (
                self._constant(node) or self._size_arithmetic(node)):
            return
        elif node.op == "call_function":
            self._function(node)
        elif node.op == "call_method":
            self._method(node)
        elif node.op == "get_attr":
            self.env[node] = ("attr", operator.attrgetter(str(node.target))(self.root))
        elif node.op == "output":
            self._outputs(node.args[0])

    def _attr(self, a):
        if a is None:
            return None
        v = self.env.get(a) if isinstance(a, fx.Node) else None
        if isinstance(v, tuple) and len(v) == 2 and v[0] == "attr":
            return v[1]
        raise _Skip

    def _function(self, node: fx.Node):
        g, fn, t = self.graph, self._fn_name(node), node.target
        base = self._name(node.name)
        if t is getattr and node.args[1] == "shape":
            self.env[node] = _SizeRef(None)
            return
        if t is getattr and node.args[1] in ("device", "dtype"):
            self.env[node] = _TensorMeta(node.args[1])
            return
        if t is operator.getitem and isinstance(self.env.get(node.args[0]), _SizeRef):
            self.env[node] = self._size_item(node)
            return
        if t in (F.dropout, F.dropout2d, F.dropout1d, F.alpha_dropout) and not (
                _dim_arg(node, 2, "training", False)):
            self.env[node] = self._args(node, 0)[0]
            return
        if t is operator.getitem:
            src = self.env.get(node.args[0])
            if isinstance(src, _NeuronOut):
                k = node.args[1]
                if k == 0:
                    self.env[node] = src.spk
                elif src.synaptic and k == 1:
                    self.env[node] = _SynRef(src.lif)
                else:
                    self.env[node] = _MemRef(src.lif)
                return
            if isinstance(src, Parts) and isinstance(node.args[1], int):
                k = node.args[1] % len(src.keys) if -len(src.keys) <= node.args[1] < len(
                    src.keys) else self._fail(f"{node.name}: part {node.args[1]} of "
                                              f"{len(src.keys)}")
                self.env[node] = self._part(src, k)
                return
            if isinstance(src, tuple):
                self.env[node] = src[node.args[1]]
                return
            return self._index_map(node, ops.getitem_map, node.args[1],
                                   traced_rank=self._rank(node.args[0]))
        if t in (torch.permute, torch.transpose, torch.swapaxes):
            return self._method(node, "transpose" if t is not torch.permute else "permute")
        if self._linear_extra(node, t, fn, base):
            return
        if t is torch.where and len(node.args) == 3 and not node.kwargs:
            return self._where(node, base)
        if t in (torch.chunk, torch.split):
            return self._split(node, "chunk" if t is torch.chunk else "split")
        if t in (torch.cat, torch.concat, torch.concatenate):
            seq = node.args[0] if node.args else node.kwargs.get("tensors")
            if isinstance(seq, fx.Node):   # torch.cat(x.chunk(2, 1)): the parts in order
                seq = self._all_parts(seq, node)
            names = [self._ir(a) if isinstance(a, fx.Node) else a for a in seq]
            if any(n is None for n in names):
                raise _Skip
            self.env[node] = self._concat(node, names, _dim_arg(node, 1, "dim", 0))
        elif t in (operator.add, torch.add, operator.iadd):
            if node.kwargs.get("alpha", 1) != 1:
                self._fail(f"{node.name}: torch.add with alpha != 1")
            a, b = node.args[:2]
            if self._add_constant(node, base, a, b):
                return
            names = [self._ir(v) for v in (a, b)]
            if any(n is None for n in names):
                self._fail(f"{node.name}: adding this value to a tensor is not supported "
                           "(supported: tensors of the model, or a Python number)")
            self.env[node] = g.add(base, Add(), names)
        elif t in (operator.sub, torch.sub, operator.isub, operator.neg, torch.neg):
            self._subtract(node, base)
        elif t is F.pad and _dim_arg(node, 2, "mode", "constant") in tensor_ops.EDGE_MODES:
            (src,) = self._args(node, 0)
            try:
                pad = tensor_ops.pad_sides(self._size_arg(_dim_arg(node, 1, "pad", None),
                                                          node.name), node.name)
            except ValueError as e:
                self._fail(str(e))
            self.env[node] = self._edge_pad(src, _dim_arg(node, 2, "mode", None), pad, base)
        elif t is F.pad:
            (src,) = self._args(node, 0)
            try:
                pad = tensor_ops.zero_padding(
                    self._size_arg(_dim_arg(node, 1, "pad", None), node.name),
                    _dim_arg(node, 2, "mode", "constant"), _dim_arg(node, 3, "value", None),
                    node.name)
            except ValueError as e:
                self._fail(str(e))
            # a padding of nothing (UNet's F.pad by the size difference of equal maps) is
            # the identity
            self.env[node] = src if not any(pad) else _ZeroPad(src, pad, node.name)
        elif t in (torch.mean, torch.sum):
            self._global_pool(node, fn)
        elif t in (torch.unsqueeze, torch.squeeze):
            self._resize(node, fn)
        elif t is torch.flatten:
            (src,) = self._args(node, 0)
            self.env[node] = self._directive(node.name, ("flatten", _dim_arg(
                node, 1, "start_dim", 0), _dim_arg(node, 2, "end_dim", -1)), src,
                self._rank(node.args[0]))
        elif t is F.max_pool2d:
            k = _dim_arg(node, 1, "kernel_size", None)
            if _dim_arg(node, 6, "return_indices", False) or \
                    pair_of(_dim_arg(node, 4, "dilation", 1)) != (1, 1):
                self._fail(f"{node.name}: F.max_pool2d with return_indices/dilation")
            pool = ops.pool_2d("max", k, _dim_arg(node, 2, "stride", None) or k,
                               _dim_arg(node, 3, "padding", 0),
                               _dim_arg(node, 5, "ceil_mode", False), True, None, node.name)
            self.env[node] = self._pool2d(node, pool, node.name, base)
        elif t is F.adaptive_avg_pool2d:
            self.env[node] = self._pool2d(node, ("adaptive_avg", _dim_arg(
                node, 1, "output_size", None)), node.name)
        elif t is F.conv2d:
            w = np_array(self._attr(node.args[1]))
            b = np_array(self._attr(_dim_arg(node, 2, "bias", None)))
            pad = ops.conv_padding(_dim_arg(node, 4, "padding", 0), w.shape[2:],
                                   _dim_arg(node, 5, "dilation", 1), node.name)
            if isinstance(pad, str):
                self._fail(pad)
            conv = Conv2d(weight=w, bias=b, stride=_dim_arg(node, 3, "stride", 1),
                          padding=(0, 0) if isinstance(pad, tuple) and len(pad) == 4 else pad,
                          dilation=_dim_arg(node, 5, "dilation", 1),
                          groups=_dim_arg(node, 6, "groups", 1))
            if isinstance(pad, tuple) and len(pad) == 4:   # "same" of an even kernel
                conv = self._same_padded(conv, pad, f"{node.name} (F.conv2d padding='same')")
            src, conv = self._conv_input(node, conv, node.name)
            self.env[node] = g.add(base, conv, [src])
        elif t is F.linear:
            w = np_array(self._attr(node.args[1]))
            b = np_array(self._attr(_dim_arg(node, 2, "bias", None)))
            self.env[node] = self._linear(self._args(node, 0)[0], Linear(weight=w, bias=b),
                                          base, node.name)
        elif t is F.avg_pool2d:
            k = _dim_arg(node, 1, "kernel_size", None)
            pool = ops.pool_2d("avg", k, _dim_arg(node, 2, "stride", None) or k,
                               _dim_arg(node, 3, "padding", 0),
                               _dim_arg(node, 4, "ceil_mode", False),
                               _dim_arg(node, 5, "count_include_pad", True),
                               _dim_arg(node, 6, "divisor_override", None),
                               f"{node.name} (F.avg_pool2d)")
            self.env[node] = self._pool2d(node, pool, node.name, base)
        elif t in (F.dropout, F.dropout2d, F.dropout1d, F.alpha_dropout):
            self._fail(f"{node.name}: {fn} with training=True (F.dropout's default) zeroes "
                       "values at random at every call, in eval mode too: pass "
                       "training=self.training")
        elif t in SIGNAL_FUNCTIONS:
            self.env[node] = self._signal_function(node, base)
        elif t in MOVEMENT_FUNCTIONS:
            self._movement(node, MOVEMENT_FUNCTIONS[t])
        else:
            self._fail(f"{node.name}: function {fn} is not supported")

    def _edge_pad(self, src: str, mode: str, pad: tuple, name: str) -> str:
        """``src`` padded by copies of its own values (``reflect`` / ``replicate`` /
        ``circular``): the index map that gathers them (data movement, bit for bit)."""
        try:
            index = tensor_ops.edge_padding_map(self._shape(src), pad, mode, name)
        except ValueError as e:
            self._fail(str(e))
        return self.graph.add(self._name(name), index, [src])

    def _same_padded(self, conv: Conv2d, pad: tuple, where: str) -> Conv2d:
        problems: list[str] = []
        out = same_padded(conv, pad, where, problems)
        if out is None:
            self._fail(problems[0])
        return out

    def _conv_input(self, node: fx.Node, ir, where: str):
        """The IR input of a module or convolution call and its node: a zero padding read
        by a convolution folds into the convolution's padding."""
        if isinstance(ir, Conv2d) and (note := ir.__dict__.pop("float_order", None)):
            self._float_order(note)
        v = self.env.get(node.args[0]) if node.args and isinstance(node.args[0], fx.Node) \
            else None
        if not isinstance(v, _ZeroPad) or not isinstance(ir, Conv2d):
            return self._args(node, 0)[0], ir
        try:
            folded = tensor_ops.fold_padding(ir, v.pad, self._shape(v.src), v.where, where)
        except ValueError as e:
            self._fail(str(e))
        self._float_order(f"{v.where} (a zero padding) is computed as {where}'s own padding: "
                          "the same function, its float32 sums in the convolution kernel's "
                          "order (PyTorch's pad-then-convolve may differ in the last bit)")
        return v.src, folded

    def _tensor_args(self, node: fx.Node) -> int:
        return sum(1 for a in list(node.args) + list(node.kwargs.values())
                   if isinstance(a, fx.Node) and not (isinstance(self.env.get(a), tuple)
                                                      and self.env.get(a)[:1] == ("attr",)))

    def _scale_by(self, node: fx.Node, base: str) -> bool:
        """``x * c`` / ``c * x`` with ``c`` constant: a Scale (True when handled)."""
        a, b = node.args[:2]
        for x, c in ((a, b), (b, a)):
            if not isinstance(x, fx.Node) or isinstance(self.env.get(x), tuple) and \
                    self.env.get(x)[:1] == ("attr",):
                continue
            cv = c if not isinstance(c, fx.Node) else self._attr_or_none(c)
            value = ops.constant_factor(cv)
            if value is None:
                continue
            (src,) = [self._ir(x)] if self._ir(x) is not None else [None]
            if src is None:
                raise _Skip
            return self._add_scale(node, base, src, value, "factor")
        return False

    def _add_scale(self, node: fx.Node, base: str, src: str, value, what: str) -> bool:
        """``src`` times the constant ``value`` as a Scale node (True), refused where it does
        not broadcast to the per-sample shape."""
        sc = ops.constant_scale(value, self._shape(src))
        if sc is None:
            self._fail(f"{node.name}: a constant {what} of shape {value.shape} does not "
                       f"broadcast to {self._shape(src)} per sample")
        self.env[node] = self.graph.add(base, sc, [src])
        return True

    def _divide_by(self, node: fx.Node, base: str) -> bool:
        """``x / c`` with ``c`` a constant: ``x * (1 / c)`` where that is the quotient bit for
        bit (:func:`ops.reciprocal_factor`), else refused naming the divisor (True when
        handled)."""
        x, c = node.args[:2] if len(node.args) >= 2 else (node.args[0], node.kwargs.get("other"))
        if not isinstance(x, fx.Node) or node.kwargs.get("rounding_mode") is not None:
            return False
        cv = c if not isinstance(c, fx.Node) else self._attr_or_none(c)
        inv = ops.reciprocal_factor(cv, node.name)
        if inv is None:
            return False
        if isinstance(inv, str):
            self.problems.append(inv)
            raise _Skip
        src = self._ir(x)
        if src is None:
            raise _Skip
        return self._add_scale(node, base, src, inv, "divisor")

    def _same_type(self, node: fx.Node, m: str) -> None:
        """``x.to(...)`` / ``x.type(...)`` to a device, to float32 or to another tensor's
        device or type: the identity (every traced tensor is float32 on one device);
        another dtype (a cast that rounds) is a problem."""
        for a in list(node.args[1:]) + list(node.kwargs.values()):
            v = self.env.get(a) if isinstance(a, fx.Node) else a
            if isinstance(v, (torch.device, bool, _TensorMeta)) or v is None or (
                    isinstance(v, str) and v.split(":")[0] in ("cpu", "cuda", "mps",
                                                               "torch.FloatTensor")):
                continue
            if v is torch.float32 or v is torch.FloatTensor or isinstance(a, fx.Node) and (
                    not isinstance(v, tuple)):
                continue   # float32, or another traced tensor's (float32) type and device
            self._fail(f"{node.name}: .{m}({v!r}) changes the tensor type; the targets "
                       "compute float32 (remove the cast)")
        self.env[node] = self._args(node, 0)[0]

    def _subtract(self, node: fx.Node, base: str):
        """``a - b`` as ``a + (-1) * b`` and ``-x`` as ``(-1) * x`` (a sign flip and IEEE
        ``a + (-b) == a - b``: bit for bit); a Python number ``c`` as ``AddConstant``."""
        g, minus = self.graph, Scale(value=np.asarray(-1, np.float32))
        if node.kwargs.get("alpha", 1) != 1:
            self._fail(f"{node.name}: torch.sub with alpha != 1")
        if len(node.args) == 1:   # -x
            self.env[node] = g.add(base, minus, self._args(node, 0))
            return
        a, b = node.args[:2]
        c = self._addend(b)
        if c is not None and self._addend(a) is None:   # x - c: x + (-c)
            if self._add_constant(node, base, a, np.asarray(-c, np.float32)):
                return
        c = self._addend(a)
        names = [None if c is not None else self._ir(a), self._ir(b)]
        if names[1] is None or (c is None and names[0] is None):
            self._fail(f"{node.name}: subtracting this value from a tensor is not supported "
                       "(supported: tensors of the model, a constant tensor or a Python "
                       "number)")
        neg = g.add(self._name(f"{node.name}.neg"), minus, [names[1]])
        if c is not None:   # c - x: (-x) + c
            self._constant_node(node, base, neg, c)
        else:
            self.env[node] = g.add(base, Add(), [names[0], neg])

    def _addend(self, a) -> np.ndarray | None:
        """The constant ``c`` of ``x + c`` / ``x - c``: a Python number, or a model tensor
        (a parameter, a buffer, a tensor attribute, a constant expression of them; not a
        neuron's state), as float32; None for a traced value."""
        if isinstance(a, bool):
            return None
        if isinstance(a, (int, float)):
            return np.asarray(float(a), np.float32)
        v = self.env.get(a) if isinstance(a, fx.Node) else None
        if not (isinstance(v, tuple) and len(v) == 2 and v[0] == "attr"
                and isinstance(v[1], torch.Tensor)):
            return None
        if a.op == "get_attr" and tuple(self._path(str(a.target)).rpartition(".")[::2]) \
                in self.states:
            return None   # a neuron's mem/syn/spk: changes at every step
        t = v[1]
        if t.dim() > 0 and t.is_floating_point() and t.dtype != torch.float32:
            self._fail(f"{a.name}: a {t.dtype} constant added to a float32 tensor makes the "
                       f"sum {t.dtype} in PyTorch; the targets compute float32 (store it as "
                       "float32)")
        if t.is_complex() or t.dtype == torch.bool:
            return None
        return np.asarray(np_array(t), np.float32)

    def _add_constant(self, node: fx.Node, base: str, a, b) -> bool:
        """``x + c`` / ``c + x`` with one constant operand (:meth:`_addend`, or an array
        already computed): an :class:`AddConstant` (True when handled). The same float32
        sum: the targets add ``c`` as PyTorch broadcasts it over the batch."""
        ca, cb = (v if isinstance(v, np.ndarray) else self._addend(v) for v in (a, b))
        if (ca is None) == (cb is None):
            return False
        x, c = (b, ca) if ca is not None else (a, cb)
        src = self._ir(x)
        if src is None:
            raise _Skip
        self._constant_node(node, base, src, c)
        return True

    def _constant_node(self, node: fx.Node, base: str, src: str, c: np.ndarray) -> None:
        value = ops.per_sample_constant(c, self._shape(src))
        if value is None:
            self._fail(f"{node.name}: a constant of shape {tuple(c.shape)} does not broadcast "
                       f"to {self._shape(src)} per sample (PyTorch would change the tensor's "
                       "shape or vary it over the batch)")
        self.env[node] = self.graph.add(base, AddConstant(value=value), [src])

    def _size_item(self, node: fx.Node):
        """``x.shape[k]`` / ``x.size()[k]``: the size of axis ``k``; ``x.shape[2:]`` (a slice,
        as in ``F.interpolate(y, size=x.shape[2:])``): the tuple of those axes' sizes, each a
        non-batch axis's traced number (a constant of the step), the batch axis's a
        :class:`SizeRef` of axis 0."""
        of, key = node.args[0].args[0], node.args[1]
        if isinstance(key, int) and not isinstance(key, bool):
            return _SizeRef(int(key), of)
        if not isinstance(key, slice) or not isinstance(of, fx.Node) or any(
                v is not None and not isinstance(v, int) for v in (key.start, key.stop,
                                                                   key.step)):
            self._fail(f"{node.name}: the size index {key!r} (supported: an integer or a "
                       "slice of integers)")
        rank = len(self.traced.get(of.name) or ())
        if not rank:
            self._fail(f"{node.name}: the sizes of {of.name} are not known in the traced step")
        out = []
        for d in range(rank)[key]:
            out.append(_SizeRef(0, of) if d == 0 else traced_size(self.traced, of, d))
        return tuple(out)

    def _output_size(self, node: fx.Node, mod, ir: ConvTranspose2d, path: str):
        """``up(x, output_size=skip.size())`` of an ``nn.ConvTranspose2d`` / ``1d`` (UNet
        decoders size the upsampling to the skip so): the transposed convolution with the
        ``output_padding`` PyTorch's own ``_output_padding`` computes at the traced sizes."""
        names = set(node.kwargs) - {"output_size"}
        if len(node.args) > 2 or names:
            self._fail(f"{path}: called with extra arguments {sorted(names)} (supported: the "
                       "input and output_size)")
        arg = node.args[1] if len(node.args) > 1 else node.kwargs.get("output_size")
        k = 1 if isinstance(mod, nn.ConvTranspose1d) else 2
        size = self._size_arg(arg, path, batch=True)
        size = [size] if isinstance(size, int) else list(size or ())
        if size and size[0] is None:
            size = size[1:]
        size = size[-k:]
        if any(not isinstance(v, int) for v in size):
            self._fail(f"{path}: output_size {arg} (supported: sizes of the step)")
        (src,) = self._args(node, 0)
        try:
            tshape = ops._torch_shape(self._shape(src), 3 if k == 1 else 4, path)
        except ValueError as e:
            self._fail(str(e))
        try:
            pad = mod._output_padding(torch.zeros((1,) + tuple(tshape)), size, mod.stride,
                                      mod.padding, mod.kernel_size, k, mod.dilation)
        except Exception as e:  # noqa: BLE001 - PyTorch refuses this size itself
            self._fail(f"{path}: output_size {size}: {str(e).splitlines()[0] if str(e) else e}")
        ir.output_padding = (0, int(pad[0])) if k == 1 else tuple(int(v) for v in pad)
        return ir

    def _size_arg(self, a, where: str, batch: bool = False):
        """A size argument (``F.interpolate``'s ``size``, ``F.pad``'s ``pad``) with the
        traced sizes of non-batch axes (``x.shape[2:]``, ``(x.shape[2], x.size(3))``,
        ``x.shape[-1] * 2``, ``(x2.size(2) - x1.size(2)) // 2``) resolved to their numbers
        (constants of the step); a value computed from tensor data is refused by name."""
        if isinstance(a, (tuple, list)):
            return type(a)(self._size_arg(v, where) for v in a)
        if not isinstance(a, fx.Node):
            return a
        v = self.env.get(a)
        if isinstance(v, _SizeRef) and v.dim not in (None, 0):
            v = traced_size(self.traced, v.of, v.dim)
        elif isinstance(v, _SizeRef) and v.dim is None and isinstance(
                of := (v.of if v.of is not None else a.args[0]), fx.Node):   # x.size()
            shape = self.traced.get(of.name)
            v = (_SizeRef(0),) + tuple(int(d) for d in shape[1:]) if shape else v
        if isinstance(v, tuple):
            return tuple(self._size_arg(e, where) if not isinstance(e, _SizeRef) else
                         None if batch else
                         self._fail(f"{where}: a size that includes the batch axis")
                         for e in v)
        if isinstance(v, int) and not isinstance(v, bool):
            return v
        self._fail(f"{where}: the size {a.name} is not a constant of the step (supported: "
                   "numbers and the sizes of the non-batch axes, e.g. x.shape[2:])")

    def _attr_or_none(self, a):
        v = self.env.get(a)
        return v[1] if isinstance(v, tuple) and len(v) == 2 and v[0] == "attr" else None

    def _linear_extra(self, node: fx.Node, t, fn: str, base: str) -> bool:
        """Nearest upsampling, constant factors and the refusals of non-linear functions."""
        if t is F.interpolate:
            mode = _dim_arg(node, 3, "mode", "nearest")
            if _dim_arg(node, 6, "antialias", False):
                self._fail(f"{node.name}: F.interpolate(antialias=True) is not supported "
                           "(write antialias=False)")
            ir = ops.upsample(mode, _dim_arg(node, 2, "scale_factor", None),
                              self._size_arg(_dim_arg(node, 1, "size", None), node.name),
                              _dim_arg(node, 4, "align_corners", None),
                              node.name, self.problems,
                              _dim_arg(node, 5, "recompute_scale_factor", None))
            if ir is None:
                raise _Skip
            (src,) = self._args(node, 0)
            self.env[node] = self._directive(node.name, ir, src, self._rank(node.args[0]))
            return True
        if t in (operator.mul, torch.mul, operator.imul) and self._scale_by(node, base):
            return True
        if t in (operator.truediv, torch.div, torch.true_divide, operator.itruediv) and \
                self._divide_by(node, base):
            return True
        if self._identity_on_spikes(node, t):
            return True
        bad = ops.nonlinear_function(t, fn, node.name, self._tensor_args(node))
        if bad:
            self.problems.append(bad)
            raise _Skip
        return False

    def _method(self, node: fx.Node, m: str | None = None):
        m = m or node.target
        if m in ("mul", "__mul__") and self._scale_by(node, self._name(node.name)):
            return
        if m in ("div", "__truediv__", "true_divide") and self._divide_by(
                node, self._name(node.name)):
            return
        if self._identity_on_spikes(node, m):
            return
        bad = ops.nonlinear_method(m, node.name, self._tensor_args(node))
        if bad:
            self.problems.append(bad)
            raise _Skip
        if m == "size":
            dim = _dim_arg(node, 1, "dim", None)
            self.env[node] = _SizeRef(dim, node.args[0])
        elif m == "flatten":
            (src,) = self._args(node, 0)
            self.env[node] = self._directive(node.name, ("flatten", _dim_arg(
                node, 1, "start_dim", 0), _dim_arg(node, 2, "end_dim", -1)), src,
                self._rank(node.args[0]))
        elif m in ("view", "reshape"):
            self.env[node] = self._view(node, node.args[1:])
        elif m == "permute":
            dims = node.args[1:] if len(node.args) > 2 or not isinstance(
                node.args[1], (tuple, list)) else node.args[1]
            self._index_map(node, ops.permute_map, list(dims or node.kwargs["dims"]))
        elif m in ("transpose", "swapaxes"):
            self._index_map(node, ops.transpose_map, int(node.args[1]), int(node.args[2]),
                            traced_rank=self._rank(node.args[0]))
        elif m in ("mean", "sum"):
            self._global_pool(node, m)
        elif m in ("unsqueeze", "squeeze"):
            self._resize(node, m)
        elif m in ("chunk", "split"):
            self._split(node, m)
        elif m in ("contiguous", "clone", "detach", "float", "cpu", "cuda"):
            self.env[node] = self._args(node, 0)[0]   # every tensor is float32, one place
        elif m in ("to", "type"):
            self._same_type(node, m)
        elif m in ("add", "__add__"):
            if node.kwargs.get("alpha", 1) != 1:
                self._fail(f"{node.name}: .add() with alpha != 1")
            if not self._add_constant(node, self._name(node.name), *node.args[:2]):
                self.env[node] = self.graph.add(self._name(node.name), Add(),
                                                self._args(node, 0, 1))
        elif m in ("sub", "__sub__", "neg", "__neg__"):
            self._subtract(node, self._name(node.name))
        elif m in MOVEMENT_METHODS:
            self._movement(node, m)
        else:
            self._fail(f"{node.name}: tensor method .{m}() is not supported")

    def _outputs(self, out):
        items = out if isinstance(out, (tuple, list)) else (
            list(out.values()) if isinstance(out, dict) else [out])
        keys = list(out.keys()) if isinstance(out, dict) else None
        flat = []
        for k, a in enumerate(items):
            v = self.env.get(a) if isinstance(a, fx.Node) else None
            key = keys[k] if keys else k
            if isinstance(v, _NeuronOut):  # `return lif(x)` of a neuron returning (spk, mem)
                flat.append((f"{key}.0", v.spk))
                if v.synaptic:
                    flat.append((f"{key}.1", _SynRef(v.lif)))
                flat.append((f"{key}.{2 if v.synaptic else 1}", _MemRef(v.lif)))
            else:
                flat.append((key, a))
        for key, a in flat:
            mem = self.env.get(a) if isinstance(a, fx.Node) else a
            label = f"output.{key}"
            if isinstance(mem, _SynRef):
                self._fail(f"{mem.lif}: its synaptic current syn is returned; the chip returns "
                           "spikes and membranes only (return spk and mem)")
            if isinstance(mem, _MemRef):  # the membrane-potential variant of an output
                if self.graph.node(mem.lif).__dict__.get("immediate_zero"):
                    self._fail(f"{mem.lif}: returns its membrane after an immediate zero reset "
                               "(reset_delay=False), which the chip does not keep; return the "
                               "spikes, or use reset_delay=True")
                self.graph.add(self._name(label), MembraneOutput(), [mem.lif])
                continue
            if isinstance(a, str):
                self.graph.add(self._name(label), Output(), [a])
                continue
            name = self._ir(a)
            if name is None:
                if self.problems:
                    raise _Skip  # follows from a problem already listed
                self._fail(f"output {key}: is not a tensor produced by supported layers")
            self.graph.add(self._name(label), Output(), [name])


@dataclass(frozen=True)
class _NeuronOut:
    """What a neuron call returns as a tuple: its spikes (a Scale of them for graded
    spikes), the LIF node and whether it also returns a synaptic current (``spk, syn, mem``)."""

    spk: str
    lif: str
    synaptic: bool


@dataclass(frozen=True)
class _SynRef:
    """The synaptic current output of a ``Synaptic`` LIF (not an output the chip has)."""

    lif: str


@dataclass(frozen=True)
class _MemRef:
    """The membrane output of LIF ``lif`` (allowed to exist, not to be consumed)."""

    lif: str


@dataclass(frozen=True)
class _ZeroPad:
    """``src`` zero-padded by ``pad`` = (top, bottom, left, right), waiting for the
    convolution that folds it into its padding (``where``: the padding's name)."""

    src: str
    pad: tuple
    where: str


@dataclass(frozen=True)
class _TensorMeta:
    """``t.device`` / ``t.dtype`` of a traced tensor (an argument of ``.to()``)."""

    what: str


class _Skip(Exception):
    """Internal: stop translating one fx node (its problem is already recorded)."""


def _uncompiled(model: nn.Module) -> nn.Module:
    """The module a ``torch.compile`` wrapper (``OptimizedModule``) runs: fx cannot trace
    the wrapper, and the eager module is the function it compiles."""
    orig = getattr(model, "_orig_mod", None)
    if isinstance(orig, nn.Module) and type(model).__name__ == "OptimizedModule":
        return _uncompiled(orig)
    return model


#: PyTorch's other names of the same functions and methods (``torch.multiply`` is
#: ``torch.mul``, ...): one name for the loop reduction and the translator
_FUNCTION_ALIASES = {torch.multiply: torch.mul, torch.subtract: torch.sub,
                     torch.divide: torch.div, torch.negative: torch.neg,
                     torch.absolute: torch.abs, torch.clip: torch.clamp}
_METHOD_ALIASES = {"multiply": "mul", "subtract": "sub", "divide": "div", "negative": "neg",
                   "absolute": "abs", "clip": "clamp"}
#: the binary functions whose operands may be passed by name (``torch.mul(input=x,
#: other=w)``): rewritten to positions, as the translator reads them
_BINARY = (torch.mul, torch.sub, torch.div, torch.add, torch.true_divide)


def _random_call(gm: fx.GraphModule) -> str | None:
    """The refusal of the first call of ``gm`` that draws random numbers, or None (named
    before the time loop is reduced: it is what makes the steps differ)."""
    for node in gm.graph.nodes:
        if node.op == "call_function" and node.target in ops.RANDOM:
            return ops.random_problem(node.name, f"torch.{node.target.__name__}")
        if node.op == "call_method" and node.target in ops.RANDOM_METHODS:
            return ops.random_problem(node.name, f".{node.target}()")
    return None


def canonical_aliases(gm: fx.GraphModule) -> None:
    """Rewrite the calls of ``gm`` by an alias of a function or method to the function's
    own name, and ``input`` / ``other`` passed by keyword to a binary function to its
    positions (the other keywords, e.g. ``alpha``, stay)."""
    for node in gm.graph.nodes:
        if node.op == "call_function" and node.target in _FUNCTION_ALIASES:
            node.target = _FUNCTION_ALIASES[node.target]
        elif node.op == "call_method" and node.target in _METHOD_ALIASES:
            node.target = _METHOD_ALIASES[node.target]
        if node.op == "call_function" and node.target in _BINARY and (
                "input" in node.kwargs or "other" in node.kwargs):
            kw = dict(node.kwargs)
            args = list(node.args)
            for k, name in enumerate(("input", "other")):
                if len(args) == k and name in kw:
                    args.append(kw.pop(name))
            if len(args) == 2:
                node.args, node.kwargs = tuple(args), kw


def _required_extra_arguments(model: nn.Module):
    """``(what, names)`` of the parameters after the input that ``model.step`` (or its
    forward) requires (``forward(self, x, num_steps)``), or None."""
    fn = getattr(model, "step", None)
    what = "step" if callable(fn) else "forward"
    try:
        params = list(inspect.signature(fn if callable(fn) else model.forward).parameters
                      .values())
    except (TypeError, ValueError):
        return None
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if not positional or positional[0].default is not inspect.Parameter.empty:
        return None
    names = [p.name for p in params[1:] if p.default is inspect.Parameter.empty
             and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    return (what, names) if names else None


#: how a loop over the input's time axis reads its steps, by the traced layout (the
#: time axis first, second, or last: ``[B, C, T]`` signals, ``x[..., t]``; there also the
#: last axis by position, ``x[:, :, t]``)
_TIME_INDEX = {0: ("x[step]",), 1: ("x[:, step]",), -1: ("x[..., step]",)}


def _trace_sequence(root: nn.Module, frame_rank: int, refusal: UnsupportedModel):
    """``(fx graph, (time axis, refusal), reads)`` of a forward that torch.fx could not
    trace with the input's sizes unknown (a loop over the input's time axis,
    ``range(x.size(0))``, or a test of its rank), traced with the input as the whole
    sequence (:class:`SequenceInput`): time-major ``[T, B, ...]`` first, then batch-first
    ``[B, T, ...]``, then time-last ``[B, ..., T]``. A layout is taken only where the forward
    then reads the input by the step on its time axis (``reads``: how, :func:`index_name`;
    the caller checks that its loop is that one). ``refusal`` (raised where no layout does)
    is the refusal of the plain trace."""
    reordered = None   # the refusal of a loop over a permutation that reorders the frame
    for time_axis in (0, 1, -1):
        reads = _TIME_INDEX[time_axis] + ((index_name(frame_rank + 1),) if time_axis == -1
                                          else ())
        try:
            graph = _LeafTracer((time_axis, frame_rank)).trace(root)
        except Exception:
            continue
        reordered = reordered or read_steps_unpermuted(graph, frame_rank + 2)
        if reads_by_step(graph, reads):   # else the sizes were not those of a sequence
            return graph, (time_axis, refusal), reads
    if reordered:
        raise UnsupportedModel(reordered) from None
    raise refusal


def _rows_of_a_timed_frame(graph, loop: dict, input_shape) -> str | None:
    """A Linear applied to the rows of a frame whose first axis is as long as the loop that
    reads the input by step (``x[:, step]`` of a shape given with its time axis): the name
    of the first such Linear, or None. A frame's own row Linear (PyTorch's ``nn.Linear`` of
    ``[B, C, F]``) is the IR's; here the first axis is far likelier the time axis again."""
    shape = tuple(input_shape)
    if not loop.get("time_major") or not shape or loop.get("steps") != shape[0]:
        return None
    shapes = graph.infer_shapes()
    return next((n for n in graph.of_type(Linear)
                 if len(shapes[graph.inputs(n)[0]]) > 1), None)


def _calls_a_neuron_twice(graph: fx.Graph, root: nn.Module) -> bool:
    """Whether ``graph`` calls one snnTorch neuron module more than once (a time loop)."""
    seen = set()
    for v in graph.nodes:
        if v.op == "call_module" and isinstance(root.get_submodule(str(v.target)),
                                                snn.SpikingNeuron):
            if v.target in seen:
                return True
            seen.add(v.target)
    return False


def _traced_step(root: nn.Module, input_shape):
    """``(fx graph, sequence, reads)`` of the model's step (:func:`_trace_sequence` where
    the plain trace fails); the refusal in place of the graph where neither traces (raised
    by the caller after it looked at what the forward did while it was traced)."""
    try:
        return _LeafTracer().trace(root), None, None
    except Exception as exc:  # fx raises many types for data-dependent control flow
        if (encoder := encoder_in_forward(exc)):
            return UnsupportedModel(encoder), None, None
        refusal = UnsupportedModel(
            f"torch.fx cannot trace the model's step ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''}); one timestep must be free "
            f"of data-dependent Python control flow{fx_hint(str(exc))}")
        refusal.__cause__ = exc
        try:
            return _trace_sequence(root, len(tuple(input_shape)), refusal)
        except UserError as e:
            return e, None, None


def uninitialised(model: nn.Module) -> str | None:
    """The refusal of a model holding a parameter or buffer that is not initialised yet
    (``nn.LazyLinear`` / ``LazyConv2d`` / ``LazyBatchNorm2d`` before their first forward:
    torch raises at any use of it), naming the first such module; else None."""
    for path, m in model.named_modules():
        held = list(m.parameters(recurse=False)) + list(m.buffers(recurse=False))
        if any(nn.parameter.is_lazy(t) for t in held):
            return (f"{path or type(model).__name__} ({type(m).__name__}) is not initialised "
                    "yet: a lazy layer gets its parameters at its first forward "
                    "(torch.nn.UninitializedParameter until then); load the trained state "
                    "dict into the model, or call it once on an input, before compiling")
    return None


def trace(model: nn.Module, input_shape) -> Graph:
    """Trace one timestep of ``model`` (see module docstring) into an IR graph.

    ``input_shape`` is the per-sample frame shape ``(C, H, W)`` or ``(N,)``.
    Raises :class:`UnsupportedModel` listing every unsupported operation with its path.
    """
    model = _uncompiled(model).eval()
    if (lazy := uninitialised(model)):
        raise UnsupportedModel(lazy)
    if (extra := _required_extra_arguments(model)):
        steps = next((n for n in extra[1] if "step" in n.lower() or n in ("T", "t", "time")),
                     None)
        raise UnsupportedModel(
            f"the model's {extra[0]} takes {', '.join(extra[1])} besides the input; "
            "nircompile calls it with the input frame alone: give "
            f"{'them defaults' if len(extra[1]) > 1 else 'it a default'}"
            f"{f' (e.g. {steps}=25)' if steps else ''}"
            " or add a step(self, x) method that calls it")
    root = _Step(model)
    before = neuron_states(model)
    held = tensor_attributes(model)
    sequence = None   # the time axis where the forward reads the sizes of a sequence
    try:
        with watch_state_reads(model) as state_reads:
            fx_graph, sequence, reads = _traced_step(root, input_shape)
    finally:
        assigned = assigned_in_step(model, held)
    if state_reads:
        raise UnsupportedModel(state_read_refusal(state_reads))
    if isinstance(fx_graph, Exception):
        raise fx_graph
    if assigned:
        raise UnsupportedModel(assigned)
    # a loop's input is [T, B, *frame] (or another order of those axes); a graph without a
    # time loop is left as it is (its input is [B, *frame], no step of it is read)
    if sequence is None and _calls_a_neuron_twice(fx_graph, root) and (
            reordered := read_steps_unpermuted(fx_graph, len(tuple(input_shape)) + 2)):
        raise UnsupportedModel(reordered)
    gm = fx.GraphModule(root, fx_graph)
    if (encoder := encoder_call(gm) or _random_call(gm)):
        raise UnsupportedModel(encoder)
    canonical_aliases(gm)
    try:
        inplace_updates(gm, root, _Translator._path)
    except UserError as exc:
        raise UnsupportedModel(str(exc)) from None
    positional_calls(gm, root)
    try:
        step = one_step(gm, root, _Translator._path)
    except UserError as exc:
        raise UnsupportedModel(str(exc)) from None
    if sequence is not None:
        if step is None or step[1].get("time_index") not in reads:
            raise sequence[1]
        step[1]["steps"] = None       # the input's time axis: as long as the run's timesteps
        step[1]["steps_from_input"] = True
    if step is not None:
        gm, loop = step
    elif (reset := reset_in_step(model, before)):
        raise UnsupportedModel(reset)
    try:
        graph = _Translator(root, gm, input_shape).run()
    except UnsupportedModel as exc:
        raise UnsupportedModel(f"{exc}{frame_hint(loop if step else None)}") from None
    if step is not None and (rows := _rows_of_a_timed_frame(graph, loop, input_shape)):
        raise UnsupportedModel(f"{rows}: nn.Linear of each row of the per-sample "
                               f"{tuple(input_shape)} frame{frame_hint(loop)}")
    if step is not None:
        graph.meta["time_loop"] = loop
    graph.check()
    roles = getattr(model, "output_roles", None) or ()
    graph.meta["output_roles"] = {o: str(r) for o, r in zip(graph.output_names(), roles) if r}
    return graph
