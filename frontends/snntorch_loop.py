"""The time loop snnTorch's tutorials teach, reduced to one timestep.

A forward such as::

    mem1 = self.lif1.init_leaky()
    for step in range(num_steps):
        spk1, mem1 = self.lif1(self.fc1(x), mem1)      # or self.fc1(x[step])
        spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
        spk_rec.append(spk2); mem_rec.append(mem2)
    return torch.stack(spk_rec), torch.stack(mem_rec)

traces (``torch.fx`` unrolls the Python loop) into ``K = num_steps`` copies of one per-step
graph. :func:`one_step` checks that it is exactly that, and returns the graph of step 0
with the state arguments removed (the neuron keeps its state inside, which is what passing
``mem`` back computes):

* every neuron is called ``K`` times, once per step, in the same order;
* step ``k`` repeats step 0 node for node (same module or function, same constants), its
  tensors read step ``k``'s own values, the model's input, or, at a neuron's state
  arguments only, that same neuron's state outputs of step ``k - 1``
  (``mem``; ``syn, mem`` of ``Synaptic``; ``spk, mem`` of ``RLeaky``; ``spk, syn, mem`` of
  ``RSynaptic``);
* step 0's state arguments are zero (``init_leaky()``/``reset_mem()``, or omitted);
* the input is the same frame every step, or ``x[step]`` / ``x[:, step]`` / ``x[:, :, step]``
  / ``x[..., step]`` (time-major, batch-first or time-last data: the graph's input is then
  one step's frame), also where the loop runs over the input's own time axis
  (:class:`SequenceInput`), and after a permutation that moves only the time axis
  (``x = x.permute(1, 0, 2, 3, 4)`` then ``x[step]``: :mod:`.snntorch_permute`);
* the result is ``torch.stack`` (``dim=0``) of one per-step value per step, or a tuple
  (or dict) of such stacks.

Anything else raises :class:`UnsupportedModel` naming the first difference.
"""

from __future__ import annotations

import contextlib
import inspect
import operator

import snntorch as snn
import torch
import torch.fx as fx

from nircompile.errors import UserError


class LoopError(UserError):
    """The traced time loop is not K repeats of one step (the message names the difference)."""


#: per neuron type, the positions of its state arguments and of its outputs they come from
#: (snnTorch's signatures: ``Leaky(input_, mem) -> spk, mem``, ``Synaptic(input_, syn, mem)
#: -> spk, syn, mem``, ``RLeaky(input_, spk, mem) -> spk, mem`` and ``RSynaptic(input_, spk,
#: syn, mem) -> spk, syn, mem``: the recurrent neurons are passed back their spikes too;
#: ``Alpha(input_, syn_exc, syn_inh, mem) -> spk, syn_exc, syn_inh, mem``, so that a loop
#: of it reaches the translator, which refuses the neuron by name)
_STATE = {"Synaptic": ((1, 2), (1, 2)), "RLeaky": ((1, 2), (0, 1)),
          "RSynaptic": ((1, 2, 3), (0, 1, 2)), "Alpha": ((1, 2, 3), (1, 2, 3))}
_DEFAULT_STATE = ((1,), (1,))


def neuron_states(model: torch.nn.Module) -> dict[tuple[str, str], torch.Tensor]:
    """Every neuron's state tensors (``mem``, ``syn``, ``spk``: the buffers left out of
    its state dict and tensor attributes that are not parameters; not ``beta`` or
    ``threshold``), by ``(module path, name)``; held, so a tensor replaced later is told
    apart by identity."""
    states = {}
    for path, m in model.named_modules():
        if isinstance(m, snn.SpikingNeuron):
            kept = set(m._buffers) - set(m._non_persistent_buffers_set)
            for k, v in list(m._buffers.items()) + list(vars(m).items()):
                if isinstance(v, torch.Tensor) and not isinstance(v, torch.nn.Parameter) \
                        and k not in kept:
                    states[(path, k)] = v
    return states


#: torch functions that read only a tensor's size, type or place (``init_leaky()``'s
#: ``torch.zeros_like(self.mem, device=self.mem.device)``), not its values
_SIZE_ONLY = frozenset({torch.zeros_like, torch.empty_like, torch.Tensor.size,
                        torch.Tensor.dim, torch.Tensor.numel, torch.Tensor.__len__,
                        torch.Tensor.new_zeros, torch.Tensor.new_empty})


class _NeuronState(torch.Tensor):
    """A neuron's state tensor while the forward is traced: the neuron modules are leaves
    (not run), so a torch operation on its values comes from the forward reading the state
    outside the neuron's call (``self.lif.mem[:, 0]``), which tracing would take as a
    constant of its present value; each such read is recorded in :data:`_STATE_READS`."""

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        flat = list(args) + list(kwargs.values())
        if any(isinstance(a, fx.Proxy) for a in flat):
            return NotImplemented   # fx records it (a get_attr of the state, named later)
        if func not in _SIZE_ONLY and getattr(func, "__name__", "") != "__get__":
            _STATE_READS.extend(getattr(a, "_state_path", "?") for a in flat
                                if isinstance(a, _NeuronState))
        with torch._C.DisableTorchFunctionSubclass():
            return func(*args, **kwargs)


_STATE_READS: list[str] = []


@contextlib.contextmanager
def watch_state_reads(model: torch.nn.Module):
    """While tracing: each neuron's state tensor (:func:`neuron_states`) stands in as a
    :class:`_NeuronState`; yields the list of ``path.name`` of the states whose values the
    forward read. The tensors are put back after (where the forward did not replace them)."""
    swapped = []
    for (path, k), v in neuron_states(model).items():
        m = model.get_submodule(path)
        w = v.as_subclass(_NeuronState)
        w._state_path = f"{path}.{k}" if path else k
        if k in m._buffers:
            m._buffers[k] = w
        else:
            object.__setattr__(m, k, w)
        swapped.append((m, k, v, w))
    _STATE_READS.clear()
    reads: list[str] = []
    try:
        yield reads
    finally:
        reads.extend(dict.fromkeys(_STATE_READS))
        _STATE_READS.clear()
        for m, k, v, w in swapped:
            if k in m._buffers and m._buffers[k] is w:
                m._buffers[k] = v
            elif vars(m).get(k) is w:
                object.__setattr__(m, k, v)


def state_read_refusal(reads: list[str]) -> str:
    return (f"{reads[0]}: the forward reads the neuron's state outside its call (tracing would "
            "take it as a constant of its present value, while the neuron changes it at every "
            "step); take the membrane from the neuron's call: spk, mem = lif(x) with "
            "output=True, and compute from that")


def reset_in_step(model: torch.nn.Module, before: dict) -> str | None:
    """The refusal of a one-step forward that set neuron state while it was traced
    (``utils.reset(self)``, ``self.lif.reset_mem()``, ``init_leaky()``, an assignment): in
    snnTorch each call, i.e. each timestep, then starts from rest, which no stateful neuron
    of the targets does. None when no state was touched."""
    after = neuron_states(model)
    changed = [f"{p}.{k}" for (p, k), v in before.items() if after.get((p, k)) is not v]
    if not changed:
        return None
    more = f" and {len(changed) - 3} more" if len(changed) > 3 else ""
    return (f"the forward sets neuron state ({', '.join(changed[:3])}{more}) at every call "
            "(utils.reset, reset_mem(), init_leaky() or an assignment) and has no time loop: "
            "in snnTorch every timestep then starts from rest, which the deployed neurons do "
            "not; reset the neurons once per sequence outside the forward, or loop over the "
            "timesteps inside it")


#: what torch.fx says when the forward uses a traced value as a Python value, and the
#: form that traces instead
_FX_HINTS = (
    ("cannot be interpreted as an integer", "a loop over a tensor's size, e.g. "
     "range(x.size(0)) over a time axis: loop over a fixed number of steps, or write the "
     "forward for one timestep"),
    ("does not support item assignment", "writing into a tensor, e.g. rec[t] = spk: append "
     "to a list and return torch.stack(rec)"),
    ("positional argument but", "a tensor made with the input's size, e.g. "
     "torch.zeros(x.shape[0], n): start the state with init_leaky() or leave it out"),
    ("cannot be used as inputs to control flow", "a Python if or while on a traced value, "
     "e.g. `if x.shape[1] == 1: x = x.repeat(1, 3, 1, 1)`: the sizes of one timestep are "
     "fixed, so keep the branch the deployed input takes and remove the test"),
    ("'len' is not supported", "len() of a traced value, e.g. a tensor made of sizes, "
     "torch.tensor([x2.size(2) - x1.size(2)]) as UNet's F.pad amounts: use the Python "
     "numbers themselves, x2.size(2) - x1.size(2)"))


def positional_calls(gm: fx.GraphModule, root) -> None:
    """Rewrite every module call of ``gm`` that passes keyword arguments (``lif(cur,
    mem=mem)``, ``lif(input_=x)``, ``syn, mem`` by name) to the same call with positional
    arguments, in the order of the module's ``forward`` (a parameter left out takes its
    default), and, in a module called once, without trailing arguments that are the
    parameter's default None (``lif(cur, mem=None)`` is ``lif(cur)``: snnTorch then keeps
    the neuron's own state; in a loop, a first step's None is its zero start): one form for
    the loop reduction and the translator, which read a neuron's input and state by
    position. Calls that do not bind, or that need keyword-only or variadic parameters, are
    left as they are."""
    calls: dict[str, int] = {}
    for node in gm.graph.nodes:
        if node.op == "call_module":
            calls[str(node.target)] = calls.get(str(node.target), 0) + 1
    for node in gm.graph.nodes:
        once = node.op == "call_module" and calls[str(node.target)] == 1
        if node.op != "call_module" or not node.kwargs and not (
                once and len(node.args) > 1 and node.args[-1] is None):
            continue
        try:
            sig = inspect.signature(root.get_submodule(str(node.target)).forward)
            bound = sig.bind(*node.args, **node.kwargs)
        except (TypeError, ValueError, AttributeError):
            continue
        params = list(sig.parameters.values())
        last = max(i for i, p in enumerate(params) if p.name in bound.arguments)
        head = params[:last + 1]
        if any(p.kind not in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in head) or \
                any(p.name not in bound.arguments and p.default is p.empty for p in head):
            continue
        args = [bound.arguments[p.name] if p.name in bound.arguments else p.default
                for p in head]
        while once and len(args) > 1 and args[-1] is None and \
                head[len(args) - 1].default is None:
            args.pop()
        node.args, node.kwargs = tuple(args), {}


#: Python's augmented assignments: on a tensor, an update of the tensor itself
_INPLACE = (operator.iadd, operator.isub, operator.imul, operator.itruediv)
#: operations whose result may share the storage of their first argument (a view, or the
#: argument itself): an in-place update through one is seen through the others
_ALIAS_METHODS = {"view", "view_as", "reshape", "reshape_as", "flatten", "unflatten",
                  "permute", "transpose", "swapaxes", "t", "squeeze", "unsqueeze", "expand",
                  "expand_as", "narrow", "chunk", "split", "unbind", "select", "movedim",
                  "moveaxis", "diagonal", "unfold", "contiguous", "detach", "float", "to",
                  "type_as", "as_strided"}
_ALIAS_FUNCTIONS = {operator.getitem, torch.flatten, torch.reshape, torch.permute,
                    torch.transpose, torch.swapaxes, torch.squeeze, torch.unsqueeze,
                    torch.chunk, torch.split, torch.unbind, torch.narrow, torch.select,
                    torch.movedim, torch.moveaxis, torch.detach,
                    torch.nn.functional.dropout, torch.nn.functional.dropout1d,
                    torch.nn.functional.dropout2d}
_ALIAS_MODULES = (torch.nn.Identity, torch.nn.Flatten, torch.nn.Unflatten,
                  torch.nn.Dropout, torch.nn.Dropout1d, torch.nn.Dropout2d)


def _aliases(v: fx.Node, root) -> bool:
    """Whether the result of ``v`` may share its first argument's storage."""
    if v.op == "call_method":
        return v.target in _ALIAS_METHODS
    if v.op == "call_function":
        return v.target in _ALIAS_FUNCTIONS
    if v.op == "call_module":
        return isinstance(root.get_submodule(str(v.target)), _ALIAS_MODULES)
    return False


def _is_size(v, memo: dict) -> bool:
    """Whether the fx value ``v`` is a size (``x.shape``, ``x.size(d)``, an item of one, or
    arithmetic on them): a Python number in the eager forward, so ``n += 1`` rebinds it."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return True
    if not isinstance(v, fx.Node):
        return False
    if v not in memo:
        memo[v] = False
        if v.op == "call_method" and v.target in ("size", "dim", "numel"):
            memo[v] = True
        elif v.op == "call_function" and v.target is getattr and v.args[1] in ("shape",
                                                                                "ndim"):
            memo[v] = True
        elif v.op == "call_function" and v.target is operator.getitem:
            memo[v] = _is_size(v.args[0], memo)
        elif v.op == "call_function" and v.target in (
                operator.add, operator.sub, operator.mul, operator.floordiv, operator.truediv,
                *_INPLACE):
            memo[v] = all(_is_size(a, memo) for a in v.args)
    return memo[v]


def _kept_state(a: fx.Node, root) -> str | None:
    """The neuron whose state tensor the fx value ``a`` is (the target of its call), or
    None: a membrane or current output (``spk, mem = lif(x)``: ``mem``), and any output of
    a recurrent neuron (snnTorch's next step reads its spikes); a plain neuron's spikes are
    a new tensor."""
    call, k = (a, None) if a.op == "call_module" else (
        a.args[0], a.args[1]) if a.op == "call_function" and a.target is operator.getitem \
        and isinstance(a.args[0], fx.Node) and a.args[0].op == "call_module" else (None, None)
    if call is None:
        return None
    mod = root.get_submodule(str(call.target))
    if not isinstance(mod, snn.SpikingNeuron):
        return None
    recurrent = type(mod).__name__ in ("RLeaky", "RSynaptic")
    pair = getattr(mod, "output", False) or not getattr(mod, "init_hidden", False)
    if recurrent or (k is not None and k != 0) or (k is None and pair):
        return str(call.target)
    return None


def inplace_updates(gm: fx.GraphModule, root, path=lambda t: t) -> None:
    """PyTorch's semantics of ``a += b`` (``-=``, ``*=``, ``/=``) on a tensor: the tensor
    ``a`` itself is updated, so every later read of ``a`` under another name (``skip = a``
    before it) reads the update: those reads are rewired to the update's result. Raises
    :class:`LoopError` where the update reaches values the graph cannot follow: a view of
    another tensor or a tensor with a view read after the update (they share storage), the
    model's input (the caller's frame, fed again at the next step), a model tensor, or a
    neuron's output (snnTorch keeps its membrane, and a recurrent neuron's spikes, as its
    state)."""
    order = {v: k for k, v in enumerate(gm.graph.nodes)}
    sizes: dict = {}
    for n in list(gm.graph.nodes):
        if n.op != "call_function" or n.target not in _INPLACE or not n.args or \
                not isinstance(n.args[0], fx.Node) or _is_size(n.args[0], sizes):
            continue   # (a size is a number: n += 1 rebinds it)
        a = n.args[0]
        later = [u for u in a.users if u is not n and order[u] > order[n]]
        what = None
        if a.op == "placeholder":
            what = "the model's input (the caller's frame, fed again at the next step)"
        elif a.op == "get_attr":
            what = f"the model tensor {path(str(a.target))}"
        elif (neuron := _kept_state(a, root)) is not None:
            what = f"an output of neuron {path(neuron)}, which it keeps as its state"
        elif _aliases(a, root):
            what = f"{a.name}, which shares its storage with {a.args[0]}"
        elif any(_aliases(u, root) and order[u] < order[n] and any(
                order[w] > order[n] for w in u.users) for u in a.users):
            what = f"{a.name}, a view of which is read after the update"
        if what is not None:
            raise LoopError(f"{n.name}: an in-place update ({_OP_TEXT[n.target]}) of {what}; "
                            "write it out of place (x = x + y)")
        for u in later:
            u.replace_input_with(a, n)
    for n in gm.graph.nodes:   # then each is its out-of-place operation
        if n.op == "call_function" and n.target in _INPLACE:
            n.target = _OUT_OF_PLACE[n.target]
    gm.recompile()


_OP_TEXT = {operator.iadd: "+=", operator.isub: "-=", operator.imul: "*=",
            operator.itruediv: "/="}
_OUT_OF_PLACE = {operator.iadd: operator.add, operator.isub: operator.sub,
                 operator.imul: operator.mul, operator.itruediv: operator.truediv}


class InplaceProxy(fx.Proxy):
    """A traced value whose augmented assignments are recorded as such (``a += b`` as
    ``operator.iadd``; torch.fx's own Proxy records ``a = a + b``, losing the update of
    ``a`` that :func:`inplace_updates` follows)."""

    def _inplace(self, op, other):
        return self.tracer.create_proxy("call_function", op, (self, other), {})

    def __iadd__(self, other):
        return self._inplace(operator.iadd, other)

    def __isub__(self, other):
        return self._inplace(operator.isub, other)

    def __imul__(self, other):
        return self._inplace(operator.imul, other)

    def __itruediv__(self, other):
        return self._inplace(operator.itruediv, other)


def known_parts(node: fx.Node) -> int | None:
    """The number of parts of ``x.chunk(n, dim)`` / ``x.split([sizes], dim)`` (their
    functions too) as the call says it, or None (``split`` by one size: it depends on the
    traced shape)."""
    if node.op == "call_method" and node.target in ("chunk", "split"):
        name, arg = node.target, (node.args[1] if len(node.args) > 1 else None)
    elif node.op == "call_function" and node.target in (torch.chunk, torch.split):
        name = "chunk" if node.target is torch.chunk else "split"
        arg = node.args[1] if len(node.args) > 1 else None
    else:
        return None
    if arg is None:
        arg = node.kwargs.get("chunks" if name == "chunk" else "split_size_or_sections")
    if name == "chunk" and isinstance(arg, int) and not isinstance(arg, bool):
        return arg
    if name == "split" and isinstance(arg, (list, tuple)):
        return len(arg)
    return None


class PartsProxy(InplaceProxy):
    """The traced parts of a chunk or split whose count the call gives: iterable as that
    many parts (``list(x.chunk(2, 1))``, ``for p in x.split([2, 6], 1)``, as YOLO's C2f
    writes it; torch.fx iterates a value only where it is unpacked, ``a, b = ...``)."""

    def __iter__(self):
        return iter([self[k] for k in range(known_parts(self.node))])

    def __len__(self):
        return known_parts(self.node)


#: the number of values a neuron returns as a tuple (``spk, mem``; ``spk, syn, mem``;
#: snn.Alpha's ``spk, syn_exc, syn_inh, mem``), by class name; others return two
_OUTPUTS = {"Synaptic": 3, "RSynaptic": 3, "SLSTM": 3, "SConv2dLSTM": 3, "Alpha": 4}


def neuron_outputs(mod) -> int | None:
    """How many values a call of snnTorch neuron ``mod`` returns as a tuple: every call
    without ``init_hidden``, and with ``init_hidden=True, output=True``; None where it
    returns its spikes alone (a tensor)."""
    if not isinstance(mod, snn.SpikingNeuron):
        return None
    if getattr(mod, "init_hidden", False) and not getattr(mod, "output", False):
        return None
    return _OUTPUTS.get(type(mod).__name__, 2)


class NeuronProxy(InplaceProxy):
    """The traced result of a neuron call that returns a tuple: iterable as its values, so
    that star-unpacking (``spk, *_ = lif(cur, mem)``, ``spk, *rest = net(x)``) traces as
    indexing does (torch.fx itself iterates a value only where it is unpacked into a fixed
    number of names)."""

    def __iter__(self):
        return iter([self[k] for k in range(len(self))])

    def __len__(self):
        return neuron_outputs(self.tracer.root.get_submodule(str(self.node.target)))


#: steps of a loop over the input's own time axis when it is traced (any two or more show
#: that the steps repeat; the run takes its timesteps from the user)
SIZED_STEPS = 3


class SequenceInput(InplaceProxy):
    """The model's input traced as the whole sequence a forward that loops over the input's
    own time axis reads (``for t in range(x.size(0)): ... x[t]``, ``for x_t in x``; ``for
    step in range(x.shape[1]): ... x[:, step]``; ``if x.dim() != 3: raise``): ``[T, B, *frame]``
    (``time_axis`` 0) or ``[B, T, *frame]`` (1). Its rank and time length are Python
    numbers (:data:`SIZED_STEPS`), the batch and frame sizes the sizes of the traced frame,
    which the input of the one-step graph is (its ``x[t]``). Its pass-throughs (``x.float()``)
    and reorderings of its axes (``x.permute(1, 0, 2, 3, 4)``: the time axis moved, see
    :mod:`.snntorch_permute`) are sequences too, each with its own order of the axes."""

    def _layout(self):
        """``(time axis, rank)`` of this value: the traced layout's, or where the forward
        reordered the input's axes (``x.permute(1, 0, 2)``, ``x.transpose(0, 1)``), that
        reordering's (:meth:`order`)."""
        order, base_time = self.order(), self._base_time()
        return next(k for k, g in enumerate(order) if base_time in g), len(order)

    def _base_time(self):
        time_axis, frame_rank = self.tracer.sequence
        return frame_rank + 1 if time_axis == -1 else time_axis

    def order(self) -> tuple:
        """For each axis of this value, the axes of the traced input it holds: one, none (a
        new axis, ``x.unsqueeze(2)``) or several (merged, ``x.flatten(2)``)."""
        views = self.tracer.sequence_views
        if self.node not in views:
            views[self.node] = tuple((d,) for d in range(self.tracer.sequence[1] + 2))
        return views[self.node]

    def dim(self):
        return self._layout()[1]

    def ndimension(self):
        return self.dim()

    @property
    def ndim(self):
        return self.dim()

    def size(self, dim=None):
        rank = self.dim()
        if dim is None:
            return tuple(self._axis(d) for d in range(rank))
        return self._axis(dim)

    @property
    def shape(self):
        return self.size()

    def __len__(self):
        n = self._axis(0)
        if not isinstance(n, int):
            raise TypeError("len() of the batch axis of the input")
        return n

    def __iter__(self):
        """``for x_t in x`` / ``enumerate(x)`` over a time-major input: its steps."""
        return iter([self[k] for k in range(len(self))])

    @classmethod
    def __torch_function__(cls, orig_method, types, args=None, kwargs=None):
        """``torch.unbind(x, dim=1)`` as ``x.unbind(1)``."""
        args, kwargs = tuple(args or ()), dict(kwargs or {})
        if orig_method is torch.unbind and args and isinstance(args[0], SequenceInput):
            return args[0].unbind(*args[1:], **kwargs)
        return super().__torch_function__(orig_method, types, args, kwargs)

    def unbind(self, dim=0):
        """``for x_t in x.unbind(1)`` over the time axis: its steps, each ``x[:, t]`` (on
        another axis, the traced call)."""
        time_axis, rank = self._layout()
        d = dim + rank if isinstance(dim, int) and -rank <= dim < 0 else dim
        if d != time_axis:
            return self.tracer.create_proxy("call_method", "unbind", (self, dim), {})
        return tuple(self[k if d == 0 else (slice(None),) * d + (k,)]
                     for k in range(SIZED_STEPS))

    def _kept(self, name, *args, **kwargs):
        """A :data:`PASS_THROUGH` method: the same sequence (``x = x.float()``)."""
        node = self.tracer.create_proxy("call_method", name, (self,) + args, kwargs).node
        return SequenceInput(node, self.tracer)

    def float(self, *a, **k):
        return self._kept("float", *a, **k)

    def to(self, *a, **k):
        return self._kept("to", *a, **k)

    def type(self, *a, **k):
        return self._kept("type", *a, **k)

    def contiguous(self, *a, **k):
        return self._kept("contiguous", *a, **k)

    def detach(self, *a, **k):
        return self._kept("detach", *a, **k)

    def cpu(self, *a, **k):
        return self._kept("cpu", *a, **k)

    def cuda(self, *a, **k):
        return self._kept("cuda", *a, **k)

    def clone(self, *a, **k):
        return self._kept("clone", *a, **k)

    def _axis(self, d):
        rank = self._layout()[1]
        if not isinstance(d, int) or not -rank <= d < rank:
            raise IndexError(f"dimension {d} of a {rank}-d input")
        axes = self.order()[d + rank if d < 0 else d]
        base_time = self._base_time()
        if axes == (base_time,):
            return SIZED_STEPS
        if base_time in axes:
            raise TypeError("the time axis merged with others")
        # sizes of the traced frame itself (the graph's input: one step of the input); a new
        # axis is 1, merged axes the product of theirs
        base = SequenceInput(self.tracer.sequence_input, self.tracer)
        sizes = [self.tracer.create_proxy("call_method", "size",
                                          (base, a - 1 if a > base_time else a), {})
                 for a in axes]
        size = sizes[0] if sizes else 1
        for s in sizes[1:]:
            size = size * s
        return size


def encoder_in_forward(exc: BaseException) -> str | None:
    """The refusal of a forward that calls one of ``snntorch.spikegen``'s encoders (``rate``,
    ``latency``, ``delta``, ...: torch.fx cannot trace them), named from the traceback of
    the tracing error, or None."""
    tb = exc.__traceback__
    while tb is not None:
        frame = tb.tb_frame
        if str(frame.f_globals.get("__name__", "")).startswith("snntorch.spikegen"):
            return encoder_problem(frame.f_code.co_name)
        tb = tb.tb_next
    return None


def encoder_problem(name: str) -> str:
    """The refusal of a call of ``snntorch.spikegen.<name>`` in the traced forward."""
    return (f"the forward calls snntorch.spikegen.{name}: encoding the data into spikes is "
            "not part of the deployed network (the chip is fed the encoded frames); encode "
            f"outside the model (spikegen.{name}(data, ...)) and trace the model on one "
            "encoded frame")


def encoder_call(gm: fx.GraphModule) -> str | None:
    """The refusal of the first ``snntorch.spikegen`` function ``gm`` calls, or None."""
    for node in gm.graph.nodes:
        if node.op == "call_function" and str(getattr(node.target, "__module__", "")
                                               ).startswith("snntorch.spikegen"):
            return encoder_problem(node.target.__name__)
    return None


def fx_hint(message: str) -> str:
    """`` (the likely form and its fix)`` for a torch.fx tracing error, or ``""``."""
    for key, hint in _FX_HINTS:
        if key in message:
            return f" ({hint})"
    return ""


def _state_spec(mod) -> tuple[tuple[int, ...], tuple[int, ...]]:
    return _STATE.get(type(mod).__name__, _DEFAULT_STATE)


def _neuron_calls(gm: fx.GraphModule, root) -> list[fx.Node]:
    out = []
    for node in gm.graph.nodes:
        if node.op == "call_module" and isinstance(root.get_submodule(str(node.target)),
                                                   snn.SpikingNeuron):
            out.append(node)
    return out


def _is_zero_state(root, a) -> bool:
    if a is None:
        return True
    if isinstance(a, fx.Node) and a.op == "get_attr":
        t = operator.attrgetter(str(a.target))(root)
        return isinstance(t, torch.Tensor) and (t.numel() == 0 or not bool(t.any()))
    if isinstance(a, fx.Node) and a.op == "call_function" and a.target in (
            torch.zeros, torch.zeros_like):
        return True   # mem = torch.zeros(...) before the loop
    if isinstance(a, fx.Node) and a.op == "call_method" and a.target in (
            "new_zeros",):
        return True   # mem = x.new_zeros(...)
    return False


def one_step(gm: fx.GraphModule, root, path=lambda t: t) -> tuple[fx.GraphModule, dict] | None:
    """``(graph module of one step, info)`` for a traced time loop, None when ``gm`` calls
    every neuron once without state arguments (already one step). ``info``: ``steps`` (K),
    ``time_major`` (the input is indexed by the step) and then ``time_index`` (how:
    ``"x[step]"`` or ``"x[:, step]"``). Raises :class:`LoopError`."""
    calls = _neuron_calls(gm, root)
    if not calls:
        return None
    stateful = any(len(c.args) > 1 or c.kwargs for c in calls)
    order = [str(c.target) for c in calls]
    names = list(dict.fromkeys(order))
    if len(order) == len(names) and not stateful:
        return None
    n = len(names)
    if len(order) % n or order != names * (len(order) // n):
        counts = {path(t): order.count(t) for t in names}
        raise LoopError("the forward loops over time but its steps differ: the neurons are "
                        f"called {counts} times, not once each per step in one order")
    K = len(order) // n
    step_of: dict[fx.Node, int] = {}
    for j, c in enumerate(calls):
        step_of[c] = j // n
    nodes = list(gm.graph.nodes)
    placeholders = [v for v in nodes if v.op == "placeholder"]
    # nodes with a neuron ancestor: the latest step among their inputs
    epilogue: set[fx.Node] = set()
    for v in nodes:
        if v in step_of or v.op in ("placeholder", "get_attr", "output"):
            continue
        steps = {step_of[a] for a in v.all_input_nodes if a in step_of}
        if any(a in epilogue for a in v.all_input_nodes) or len(steps) > 1:
            epilogue.add(v)
        elif steps:
            step_of[v] = steps.pop()
    start = _start_states(nodes, calls[:n], root, step_of, epilogue)
    # nodes without one (fc1(x), x[step]): the step that reads them, or, when read by
    # several steps (computed once before the loop), step-invariant
    invariant: set[fx.Node] = set()
    for v in reversed(nodes):
        if v in step_of or v in epilogue or v in start or v.op in ("placeholder", "output"):
            continue
        users = {step_of[u] for u in v.users if u in step_of}
        if any(u in invariant for u in v.users):
            users.add(-1)
        if len(users) > 1 or users == {-1}:
            invariant.add(v)
        elif users:
            step_of[v] = users.pop()
        elif any(u in epilogue for u in v.users):
            epilogue.add(v)
    per_step: list[list[fx.Node]] = [[] for _ in range(K)]
    for v in nodes:
        if v in step_of and v.op != "get_attr":
            per_step[step_of[v]].append(v)
    carried = next((v for v in nodes if v in epilogue and v.op in (
        "call_function", "call_method") and v.target not in (torch.stack, "stack") and len(
        {step_of[a] for a in v.all_input_nodes if a in step_of}) > 1), None)
    after = _after_loop(nodes, per_step[-1], calls[-n:]) if K > 1 else []
    time_major = _check_steps(per_step, calls, n, root, placeholders, path, carried, after)
    info = {"steps": K, "time_major": bool(time_major)}
    if time_major:
        info["time_index"] = time_major
    return _build(gm, root, per_step, calls[:n], epilogue, nodes, K, bool(time_major),
                  placeholders, invariant), info


def _after_loop(nodes, last, last_calls) -> list[fx.Node]:
    """What the result computes from the last step other than through a ``torch.stack`` of
    per-step values, in graph order: the operations after that step's neurons
    (``torch.sigmoid(mem - 0.5)``), or the value itself (``return mem``); [] if none."""
    (out,) = [v for v in nodes if v.op == "output"]
    seen: set[fx.Node] = set()
    pending = list(out.all_input_nodes)
    while pending:
        v = pending.pop()
        if v in seen or (v.op == "call_function" and v.target is torch.stack):
            continue
        seen.add(v)
        pending.extend(v.all_input_nodes)
    read = [v for v in nodes if v in seen and v in set(last)]
    if not read:
        return []
    feeds: set[fx.Node] = set()     # what the step's neurons read: the step itself
    pending = list(last_calls)
    while pending:
        v = pending.pop()
        if v not in feeds:
            feeds.add(v)
            pending.extend(v.all_input_nodes)
    ops = [v for v in read if v not in feeds and not (
        v.target is operator.getitem and v.args[0] in last_calls)]
    return ops or read[-1:]


def _op_name(v: fx.Node) -> str:
    t = v.target
    what = t if isinstance(t, str) else getattr(t, "__name__", str(t))
    return f"{v.name} ({what})" if what != v.name else v.name


def _start_states(nodes, first_calls, root, step_of, epilogue) -> set[fx.Node]:
    """The nodes that compute only the states the first step's neurons start from
    (``mem = torch.zeros_like(fc(x))``, ``torch.zeros((x.shape[0], n), device=x.device)``):
    no part of any step, and checked to be zero by :func:`_is_zero_state`."""
    state_args: dict[fx.Node, set[int]] = {}
    for c in first_calls:
        for pos in _state_spec(root.get_submodule(str(c.target)))[0]:
            if pos < len(c.args) and isinstance(c.args[pos], fx.Node):
                state_args.setdefault(c.args[pos], set()).add(id(c))
    first = {id(c): c for c in first_calls}
    start: set[fx.Node] = set()
    for v in reversed(nodes):
        if v in step_of or v in epilogue or v.op in ("placeholder", "get_attr", "output"):
            continue
        if not v.users:
            continue
        ok = True
        for u in v.users:
            if u in start:
                continue
            if id(u) in state_args.get(v, ()) and v not in u.args[:1] and u in first.values():
                continue
            ok = False
            break
        if ok:
            start.add(v)
    return start


def _last_step_only(after) -> LoopError:
    names = ", ".join(_op_name(v) for v in after[:3]) + (
        f" and {len(after) - 3} more" if len(after) > 3 else "")
    return LoopError("the forward loops over time but returns a value of its last step only "
                     f"({names}, after the loop); return torch.stack of that value at every "
                     "step (dim=0: the outputs are [T, B, ...]) and take the last step, or "
                     "compute from it, after the run")


def _check_steps(per_step, calls, n, root, placeholders, path, carried=None,
                 after=()) -> str | bool:
    """Step k repeats step 0 (module docstring); returns how the input is indexed by the
    step (``"x[step]"``, ``"x[:, step]"``) or False. ``carried``: an operation outside the
    steps that combines values of two steps (``acc = acc + mem``), named where the steps
    differ."""
    first = per_step[0]
    time_major = False
    for k in range(1, len(per_step)):
        cur = per_step[k]
        if len(cur) != len(first) and carried is not None:
            raise LoopError(f"the forward loops over time but {carried.name} combines values "
                            "of different steps (an accumulator such as acc = acc + mem): "
                            "return torch.stack of the per-step values and sum them over "
                            "the time axis after the run")
        if len(cur) > len(first) and k == len(per_step) - 1 and after and not _shared(
                calls, n):
            raise _last_step_only(after)
        if len(cur) != len(first):
            raise LoopError(f"the forward loops over time but step {k} has {len(cur)} "
                            f"operations and step 0 has {len(first)}: the steps differ"
                            f"{_SHARED_HINT if _shared(calls, n) else ''}")
        corr = dict(zip(first, cur))
        for a0, ak in zip(first, cur):
            if (a0.op, a0.target) != (ak.op, ak.target):
                by_step = a0.op == ak.op == "call_module" and \
                    str(a0.target).rpartition(".")[0] == str(ak.target).rpartition(".")[0]
                raise LoopError(f"the forward loops over time but step {k} differs from step "
                                f"0 at {ak.name} ({ak.target} instead of {a0.target})"
                                f"{_BY_STEP_HINT if by_step else ''}")
            is_neuron = a0.op == "call_module" and a0 in calls
            state_pos = _state_spec(root.get_submodule(str(a0.target)))[0] if is_neuron else ()
            args0 = list(a0.args) + [a0.kwargs[key] for key in sorted(a0.kwargs)]
            argsk = list(ak.args) + [ak.kwargs[key] for key in sorted(ak.kwargs)]
            if len(args0) != len(argsk) or sorted(a0.kwargs) != sorted(ak.kwargs):
                raise LoopError(f"the forward loops over time but {ak.name} of step {k} is "
                                "called with other arguments than in step 0")
            for pos, (x0, xk) in enumerate(zip(args0, argsk)):
                if is_neuron and pos in state_pos:
                    _check_state(ak, xk, calls, n, k, pos, root, path)
                    continue
                if (a0.op == "call_function" and a0.target is operator.getitem and pos == 1
                        and _of_input(a0.args[0], placeholders) and _time_index(x0, 0)
                        and _time_index(xk, k) and _plain(x0) == _plain(_with_step(xk, 0))):
                    time_major = index_name(_time_axis(x0)[0])
                    continue
                if isinstance(x0, fx.Node):
                    if (x0.op == "get_attr" and isinstance(xk, fx.Node) and xk.op == "get_attr"
                            and x0.target == xk.target):
                        continue  # the same parameter, read again in each step
                    if corr.get(x0, x0) is not xk:
                        raise LoopError(f"the forward loops over time but {ak.name} of step "
                                        f"{k} reads {xk} where step 0 reads {x0}: a value "
                                        "carried between steps other than neuron state")
                elif ((a0.op, a0.target) in (("call_function", operator.setitem),
                                             ("call_method", "__setitem__")) and pos == 1
                      and _time_index(x0, 0) and _time_index(xk, k)):
                    raise LoopError("the forward loops over time but writes each step into "
                                    "a tensor made before the loop (rec[step] = spk); append "
                                    "the steps' values to a list and return torch.stack of "
                                    "it (dim=0)")
                elif (a0.op == "call_function" and a0.target is operator.getitem and pos == 1
                      and _time_index(x0, 0) and _time_index(xk, k)):
                    raise LoopError(f"the forward loops over time but {ak.name} indexes "
                                    f"{a0.args[0]}, a value computed in the forward, by the "
                                    "step; only the model's input may be (x[step] or x[:, "
                                    "step]): compute each step's value from x[step] inside "
                                    "the loop")
                elif not _same_argument(x0, xk, corr):
                    raise LoopError(f"the forward loops over time but {ak.name} of step {k} "
                                    f"has argument {xk!r} where step 0 has {x0!r}")
    for c in calls[:n]:
        for pos in _state_spec(root.get_submodule(str(c.target)))[0]:
            a = c.args[pos] if pos < len(c.args) else None
            if not _is_zero_state(root, a):
                raise LoopError(f"neuron {path(str(c.target))} starts from a state other than "
                                "zero (pass init_leaky()/reset_mem(), or nothing)")
    return time_major


#: appended where the steps call different modules of one container (``self.bn[step]``)
_BY_STEP_HINT = ("; a layer chosen by the step (as snn.BatchNormTT1d/2d's per-step norms) "
                 "has no deployed form: the network runs the same layers at every step "
                 "(use one nn.BatchNorm for all steps)")

#: appended where a neuron module called twice per step may be what made the steps differ
_SHARED_HINT = ("; if one neuron module serves two layers (called twice in a step), give each "
                "layer its own neuron: snnTorch keeps one state per module")


def _shared(calls, n) -> bool:
    """Whether a neuron module's next call reads its previous call's output through its input
    current (argument 0): one module in series with itself, a loop of one neuron per step
    being the other reading."""
    for j in range(len(calls) - n):
        seen, pending = set(), [calls[j + n].args[0]] if calls[j + n].args else []
        while pending:
            v = pending.pop()
            if not isinstance(v, fx.Node) or v in seen:
                continue
            if v is calls[j]:
                return True
            seen.add(v)
            pending.extend(v.all_input_nodes)
    return False


def _stack_hint(it) -> str:
    """What to change where the returned value is a stack along another axis, or a function
    of a stack (a mean or sum over time)."""
    if not isinstance(it, fx.Node):
        return ""
    if it.op == "get_attr":
        return (": a constant, computed from tensor attributes alone (e.g. a stack of "
                "self.lif.mem, a neuron's state read from outside, which tracing reads as its "
                "value at reset); record what the neuron returns instead (an init_hidden "
                "neuron with output=True returns spk, mem)")
    if it.target in (torch.zeros, torch.zeros_like, torch.ones, torch.empty) or (
            it.op == "call_method" and it.target == "new_zeros"):
        return (": a tensor made before the loop and updated at every step (an accumulator "
                "such as out = torch.zeros(...); out += softmax(mem)); return torch.stack of "
                "the per-step values (dim=0) and sum them over the time axis after the run")
    if it.target is torch.stack:
        return (": a stack along another axis than time; stack with dim=0 (the outputs are "
                "[T, B, ...]) and move the axis after the run")
    if it.target is torch.cat:
        return (": torch.cat joins the steps along an axis they have (dim 0 of [B, ...] is "
                "the batch); return torch.stack(rec) (dim=0), or torch.cat of each step's "
                "value.unsqueeze(0)")
    if any(isinstance(a, fx.Node) and a.target is torch.stack for a in it.all_input_nodes):
        return (f": computed from the stacked steps; return the stack itself and apply "
                f"{it.target if isinstance(it.target, str) else it.name} to the result")
    return ""


def frame_hint(info: dict | None) -> str:
    """Appended to a refusal of a loop that reads the input by step: what the traced input
    is (one step's frame), since a shape given with the time axis fails inside the step."""
    if not info or not info.get("time_major"):
        return ""
    return (f" (the forward's loop reads {info.get('time_index') or 'x[step]'}: the traced "
            "input is one step's frame; give the input shape without the time axis)")


#: tensor methods that keep every value where it is (a conversion or a copy): the step of
#: ``x.float()`` is ``x[step].float()``
PASS_THROUGH = frozenset({"float", "to", "type", "contiguous", "detach", "cpu", "cuda",
                          "clone", "requires_grad_"})


def _of_input(v, placeholders) -> bool:
    """Whether ``v`` is the model's input or a :data:`PASS_THROUGH` method of it
    (``x = x.float()`` before the loop reads ``x[step]``)."""
    while isinstance(v, fx.Node) and v.op == "call_method" and v.target in PASS_THROUGH:
        v = v.args[0]
    return v in placeholders


def _time_axis(idx) -> tuple[int, int] | None:
    """``(axis, step)`` where ``x[idx]`` takes one step of a time axis: ``idx`` an integer
    (axis 0), or a tuple of one integer after only full slices ``:`` (``x[step, :, :]``:
    axis 0; ``x[:, step]``, ``x[:, step, ...]``: axis 1; ``x[:, :, step]``: axis 2, as
    ``[B, C, T]`` signals come), or ``x[..., step]`` (the last axis, -1); None otherwise."""
    def is_int(v):
        return isinstance(v, int) and not isinstance(v, bool)
    if is_int(idx):
        return 0, idx
    if not isinstance(idx, tuple):
        return None
    ints = [j for j, v in enumerate(idx) if is_int(v)]
    if len(ints) != 1:
        return None
    j = ints[0]
    if len(idx) == 2 and j == 1 and idx[0] is Ellipsis:
        return -1, idx[1]
    if any(v != slice(None) for v in idx[:j]) or any(
            v != slice(None) and v is not Ellipsis for v in idx[j + 1:]):
        return None
    return j, idx[j]


def reads_by_step(graph: fx.Graph, names) -> bool:
    """Whether ``graph`` reads its input (or a :data:`PASS_THROUGH` of it) by the step, at
    steps 0 and 1 at least, in one of the ways ``names`` (:func:`index_name`) says."""
    placeholders = [v for v in graph.nodes if v.op == "placeholder"]
    steps = set()
    for v in graph.nodes:
        if (v.op == "call_function" and v.target is operator.getitem
                and _of_input(v.args[0], placeholders)):
            t = _time_axis(v.args[1])
            if t is not None and index_name(t[0]) in names:
                steps.add(t[1])
    return {0, 1} <= steps


def index_name(axis: int) -> str:
    """How a loop reads the step on ``axis`` (:func:`_time_axis`): ``"x[step]"``,
    ``"x[:, step]"``, ``"x[:, :, step]"``, ``"x[..., step]"``."""
    return "x[..., step]" if axis == -1 else f"x[{':, ' * axis}step]"


def _time_index(idx, k: int) -> bool:
    """Whether ``x[idx]`` reads step ``k`` of the input's time axis: ``x[k]`` / ``x[k, :]``
    (time-major) or ``x[:, k]`` (batch-first, as SHD loaders give ``[B, T, ...]``)."""
    t = _time_axis(idx)
    return t is not None and t[1] == k


def _with_step(idx, k: int):
    if not isinstance(idx, tuple):
        return k
    return tuple(k if isinstance(v, int) and not isinstance(v, bool) else v for v in idx)


def _same_argument(x0, xk, corr) -> bool:
    """Whether argument ``xk`` of step k is step 0's ``x0``: equal constants, and in a list,
    tuple, slice or dict (``torch.cat([x, spk], 1)``, ``x[:, a:b]``) each traced value step
    k's copy of step 0's (``corr``), or the same value where both read one computed before the
    loop or the same parameter."""
    if isinstance(x0, fx.Node) or isinstance(xk, fx.Node):
        if not (isinstance(x0, fx.Node) and isinstance(xk, fx.Node)):
            return False
        if x0.op == xk.op == "get_attr":
            return x0.target == xk.target
        return corr.get(x0, x0) is xk
    if isinstance(x0, (list, tuple)) or isinstance(xk, (list, tuple)):
        return (type(x0) is type(xk) and len(x0) == len(xk)
                and all(_same_argument(a, b, corr) for a, b in zip(x0, xk)))
    if isinstance(x0, slice) or isinstance(xk, slice):
        return isinstance(x0, slice) and isinstance(xk, slice) and all(
            _same_argument(getattr(x0, f), getattr(xk, f), corr)
            for f in ("start", "stop", "step"))
    if isinstance(x0, dict) or isinstance(xk, dict):
        return (isinstance(x0, dict) and isinstance(xk, dict) and sorted(x0) == sorted(xk)
                and all(_same_argument(x0[key], xk[key], corr) for key in x0))
    return _plain(x0) == _plain(xk)


def _plain(v):
    if isinstance(v, (list, tuple)):
        return type(v)(_plain(x) for x in v)
    if isinstance(v, fx.Node):
        return ("node", v.name)
    return v


def _check_state(ak, xk, calls, n, k, pos, root, path):
    prev = calls[(k - 1) * n + calls[(k * n):(k * n + n)].index(ak)]
    outs = _state_spec(root.get_submodule(str(ak.target)))[1]
    want = outs[_state_spec(root.get_submodule(str(ak.target)))[0].index(pos)]
    ok = (isinstance(xk, fx.Node) and xk.op == "call_function" and xk.target is operator.getitem
          and xk.args[0] is prev and xk.args[1] == want)
    if not ok:
        raise LoopError(f"the forward loops over time but neuron {path(str(ak.target))} at "
                        f"step {k} is not passed its own state of step {k - 1} (argument "
                        f"{pos}); pass back what it returned")


def _build(gm, root, per_step, neurons, epilogue, nodes, K, time_major, placeholders,
           invariant):
    step0 = per_step[0]
    g = fx.Graph()
    env: dict[fx.Node, fx.Node] = {}
    for p in placeholders:
        env[p] = g.node_copy(p, lambda a: env[a])
    for v in nodes:
        if v.op == "get_attr" and any((u in step0 or u in invariant) and u not in neurons
                                      for u in v.users):
            env[v] = g.node_copy(v, lambda a: env[a])
        elif v in invariant:
            env[v] = g.node_copy(v, lambda a: env[a])
    (out,) = [v for v in nodes if v.op == "output"]
    # the steps' v.unsqueeze(0) that torch.cat joins into the stack of the v: not the step's
    wrappers = {u for it in out.all_input_nodes if it.target is torch.cat
                and _steps_joined(it) is not None
                for u in it.all_input_nodes if len(u.users) == 1}
    for v in step0:
        if v in wrappers:
            continue
        if v in neurons:
            env[v] = g.call_module(v.target, (env[v.args[0]],))
        elif (time_major and v.op == "call_function" and v.target is operator.getitem
              and _of_input(v.args[0], placeholders) and _time_index(v.args[1], 0)):
            env[v] = env[v.args[0]]
        else:
            env[v] = g.node_copy(v, lambda a: env[a])
    per_step_index = {v: i for i, v in enumerate(step0)}
    result = out.args[0]
    items = (list(result.values()) if isinstance(result, dict) else list(result)
             if isinstance(result, (tuple, list)) else [result])
    if K > 1 and len(items) == K and all(isinstance(it, fx.Node) and it in per_step[k]
                                         for k, it in enumerate(items)):
        raise LoopError(f"the forward loops over time but returns the {K} per-step values "
                        f"themselves (a {'tuple' if isinstance(result, tuple) else 'list'}, "
                        "e.g. spk_rec); return "
                        "torch.stack(spk_rec) (dim=0: the outputs are [T, B, ...])")
    new = []
    for it in items:
        seq = _steps_joined(it) if isinstance(it, fx.Node) and it in epilogue else None
        if seq is None:
            if K > 1 and isinstance(it, fx.Node) and it in per_step[-1]:
                raise _last_step_only([it])
            if K == 1 and not (isinstance(it, fx.Node) and it.target is torch.stack):
                raise LoopError(
                    "the forward passes state arguments (mem = lif.init_leaky()) to one call "
                    "of each neuron and has no time loop, so in snnTorch every call starts "
                    "from rest; build the neurons with init_hidden=True (nircompile runs the "
                    "steps) or loop over num_steps and return torch.stack of the steps")
            raise LoopError("the forward loops over time but does not return torch.stack(..., "
                            "dim=0) of one value per step (supported: a stack, or a tuple or dict "
                            f"of stacks, of per-step values); found {getattr(it, 'name', it)!r}"
                            f"{_stack_hint(it)}")
        if len(seq) != K or seq[0] not in per_step_index:
            raise LoopError(f"the forward loops over time ({K} steps) but stacks {len(seq)} "
                            "values that are not one per step")
        new.append(env[seq[0]])
        _same_slot(seq, per_step)
    g.output(dict(zip(result, new)) if isinstance(result, dict) else tuple(new)
             if isinstance(result, (tuple, list)) else new[0])
    return fx.GraphModule(root, g)


def _dim_of(node: fx.Node, default=0):
    return node.args[1] if len(node.args) > 1 else node.kwargs.get("dim", default)


def _steps_joined(it: fx.Node) -> list | None:
    """The per-step values ``it`` joins along a new first axis, or None: ``torch.stack(rec)``
    (``dim=0``), or ``torch.cat(rec, 0)`` of values each ``v.unsqueeze(0)`` (the stack of
    the ``v``)."""
    if it.op != "call_function" or it.target not in (torch.stack, torch.cat):
        return None
    seq = list(it.args[0] if it.args else it.kwargs.get("tensors", ()))
    if _dim_of(it) != 0:
        return None
    if it.target is torch.stack:
        return seq
    inner = []
    for v in seq:
        if not (isinstance(v, fx.Node) and _dim_of(v, None) == 0 and (
                (v.op == "call_method" and v.target == "unsqueeze")
                or (v.op == "call_function" and v.target is torch.unsqueeze))):
            return None
        inner.append(v.args[0])
    return inner


def _same_slot(seq, per_step):
    """The k-th stacked value is step k's copy of the first one (same position in its step)."""
    idx0 = per_step[0].index(seq[0])
    for k, v in enumerate(seq):
        if per_step[k][idx0] is not v:
            raise LoopError("the forward loops over time but the stacked values are not the "
                            f"same value of every step (step {k} differs)")
