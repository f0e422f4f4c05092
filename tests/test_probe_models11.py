"""snnTorch loop models that move the time axis of their input before the loop, as event
(DVS) loaders give ``[B, T, C, H, W]``: ``x = x.permute(1, 0, 2, 3, 4)``,
``torch.transpose(x, 0, 1)``, ``x.movedim(-1, 0)``, then ``x[step]`` / ``for x_t in x``. Where
only the time axis moves, each step is the input's step on its own time axis, and the model
deploys as that loop: the float target is the module's own forward bit for bit (on the frame
repeated along the input's time axis), the trace check passes, and the loihi2-sim lowering
follows the folded float graph. A permutation that also reorders the step's frame is refused
in one line.
"""

import numpy as np
import pytest
import snntorch as snn
import torch
from helpers.snn import assert_sim_follows, assert_trace_check_passes, same_as_snntorch
from public_zoo.common import reset_neurons, scale_weights
from snntorch import surrogate
from torch import nn

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.passes.pipelines import compile_graph

T = 5


def _reference(model, x, axis):
    """The module's own forward on the frame ``x`` repeated ``T`` times along ``axis`` of
    the input it reads; one ``[T, B, ...]`` array per output (its stack)."""
    reset_neurons(model)
    xt = torch.stack([torch.as_tensor(x)] * T, dim=axis)
    with torch.no_grad():
        out = model(xt)
    reset_neurons(model)
    return [o.numpy() for o in (out if isinstance(out, tuple) else (out,))]


def _deploys(model, shape, axis, index, gain=3.0, min_agreement=0.95, **settings):
    model = scale_weights(model, gain, 0).eval()
    x = np.random.default_rng(0).random((2,) + tuple(shape)).astype(np.float32)
    ref = _reference(model, x, axis)
    g = trace(model, shape)
    assert g.meta["time_loop"]["time_index"] == index
    got = list(run_float(g, x, T).outputs.values())
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        assert b.any() and np.array_equal(a.reshape(b.shape), b)
    assert_trace_check_passes(model, g, x, shape, T)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T, **settings)
    want = run_float(comp.folded_graph, x, T).spikes
    assert_sim_follows(comp.graph, x, T, want, min_agreement)
    return g


class NMNISTConvNet(nn.Module):
    """A public snnTorch N-MNIST conv net (``FullModel`` of an evaluation script beside a
    SpiNNaker simulator; the code index that found it names no repository, file id
    79801950769): ``init_hidden`` Leakys reset by ``reset_hidden()`` in the forward (the last
    ``output=True``, ``s5, _ = lif5(...)``), ``x = x.permute(1, 0, 2, 3, 4)`` of the loader's
    ``[B, T, 2, H, W]``, ``for step in range(x.shape[0])`` over ``conv -> pool -> lif`` twice,
    flatten, ``fc -> lif``; the output spikes stacked (it sums them over time, which the
    deployed network leaves to the caller; 2 -> 32 -> 64 channels, 5x5 kernels, 1024 -> 512 ->
    10; 2 -> 6 -> 8 on 16 x 16, one 8 -> 4 layer here)."""

    def __init__(self):
        super().__init__()
        kw = dict(beta=0.9, spike_grad=surrogate.atan(), init_hidden=True, threshold=0.5)
        self.conv1, self.pool1, self.lif1 = nn.Conv2d(2, 6, 5), nn.MaxPool2d(2), snn.Leaky(**kw)
        self.conv2, self.pool2, self.lif2 = nn.Conv2d(6, 8, 5), nn.MaxPool2d(2), snn.Leaky(**kw)
        self.flat = nn.Flatten()
        self.fc3, self.lif5 = nn.Linear(8, 4), snn.Leaky(output=True, **kw)

    def forward(self, x):
        for lif in [self.lif1, self.lif2, self.lif5]:
            lif.reset_hidden()
        x = x.permute(1, 0, 2, 3, 4)
        spk_rec = []
        for step in range(x.shape[0]):
            s1 = self.lif1(self.pool1(self.conv1(x[step])))
            s2 = self.lif2(self.pool2(self.conv2(s1)))
            s5, _ = self.lif5(self.fc3(self.flat(s2)))
            spk_rec.append(s5)
        return torch.stack(spk_rec, dim=0)


def test_permuted_batch_first_events_loop_deploys():
    torch.manual_seed(0)
    # its pools read currents: the chip's rule for them is an option (passes/structure.py)
    _deploys(NMNISTConvNet(), (2, 16, 16), 1, "x[:, step]",
             maxpool_currents="after-neuron")


class DVSTransposeFixed(nn.Module):
    """A DVS encoder's ``torch.transpose(x, 0, 1)`` of ``(b, t, 2, h, w)`` events (a public
    SNN encoder class, ``SnnEncoder.dvs``; the code index names no repository), then a fixed
    ``num_steps`` loop passing ``mem`` back, after ``.float()`` (a pass-through kept above
    the transpose)."""

    def __init__(self):
        super().__init__()
        self.conv, self.lif1 = nn.Conv2d(2, 4, 3), snn.Leaky(beta=0.8, threshold=0.5)
        self.fc, self.lif2 = nn.Linear(4 * 6 * 6, 5), snn.Leaky(beta=0.8, threshold=0.5)

    def forward(self, x):
        x = torch.transpose(x, 0, 1).float()
        mem1, mem2 = self.lif1.init_leaky(), self.lif2.init_leaky()
        spk_rec, mem_rec = [], []
        for step in range(T):
            spk1, mem1 = self.lif1(self.conv(x[step]), mem1)
            spk2, mem2 = self.lif2(self.fc(spk1.flatten(1)), mem2)
            spk_rec.append(spk2)
            mem_rec.append(mem2)
        return torch.stack(spk_rec), torch.stack(mem_rec)


def test_transposed_events_fixed_loop_deploys():
    torch.manual_seed(1)
    _deploys(DVSTransposeFixed(), (2, 8, 8), 1, "x[:, step]")


class SignalMovedim(nn.Module):
    """A ``[B, C, T]`` signal moved time-first (``x.movedim(-1, 0)``), a first membrane of
    the moved tensor's batch size, then ``for x_t in x`` (the tutorials' loop over a
    time-major tensor)."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(6, 12), snn.Leaky(beta=0.9, threshold=0.5)
        self.fc2, self.lif2 = nn.Linear(12, 3), snn.Leaky(beta=0.9, threshold=0.5)

    def forward(self, x):
        x = x.movedim(-1, 0)
        mem1 = torch.zeros((x.size(1), 12), device=x.device)   # [T, B, C]: the batch
        mem2, rec = self.lif2.init_leaky(), []
        for x_t in x:
            spk1, mem1 = self.lif1(self.fc1(x_t), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return torch.stack(rec)


def test_time_last_signal_moved_first_deploys():
    torch.manual_seed(2)
    _deploys(SignalMovedim(), (6,), -1, "x[:, :, step]")


class ReorderingPermute(NMNISTConvNet):
    """As :class:`NMNISTConvNet`, but the permutation also swaps H and W of each step."""

    def forward(self, x):
        for lif in [self.lif1, self.lif2, self.lif5]:
            lif.reset_hidden()
        x = x.permute(1, 0, 2, 4, 3)
        spk_rec = []
        for step in range(x.shape[0] if self.sized else T):
            s1 = self.lif1(self.pool1(self.conv1(x[step])))
            s2 = self.lif2(self.pool2(self.conv2(s1)))
            spk_rec.append(self.lif5(self.fc3(self.flat(s2)))[0])
        return torch.stack(spk_rec, dim=0)


@pytest.mark.parametrize("sized", [True, False])
def test_permute_reordering_the_frame_is_refused(sized):
    model = ReorderingPermute().eval()
    model.sized = sized
    with pytest.raises(UserError) as e:
        trace(model, (2, 16, 16))
    text = str(e.value)
    assert "\n" not in text
    assert "reorders the input's axes to (1, 0, 2, 4, 3)" in text
    assert "only the time axis may move" in text


class PermutedColumns(nn.Module):
    """No time loop: a one-step forward that adds two columns of a permuted frame
    (``y = x.permute(0, 3, 2, 1)``, ``y[:, 0] + y[:, 1]``: also [B, H, C], other axes
    reordered) is no loop over a permuted input: it is deployed as it reads, its float target
    snnTorch's."""

    def __init__(self, negative=False):
        super().__init__()
        self.negative = negative
        self.fc, self.lif = nn.Linear(6, 4), snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        y = x.movedim(-1, 1) if self.negative else x.permute(0, 3, 2, 1)
        return self.lif(self.fc((y[:, 0] + y[:, 1]).flatten(1)))


@pytest.mark.parametrize("negative", [False, True])
def test_a_permuted_frame_without_a_loop_is_not_a_loop_refusal(negative):
    """Also with axes from the end (``x.movedim(-1, 1)``), which are not those of a
    loop's ``[T, B, ...]`` input: left as the one-step forward reads them (read as a loop's,
    its reads became 5-d indexes of the 4-d input, refused)."""
    same_as_snntorch(PermutedColumns(negative), (2, 3, 4), T, tune=False)


class UnbindBatchFirst(nn.Module):
    """``for index, x_step in enumerate(x.unbind(1))`` over batch-first ``[B, T, N]`` data (a
    public spiking memory-task model, norse's ``LICell`` readout, file id 2916724322 of the
    code index, which names no repository), with snnTorch neurons here; the steps of an
    ``unbind`` of the time axis are its ``x[:, t]``; ``function``: ``torch.unbind(x,
    dim=1)``. 8 -> 10 -> 3."""

    def __init__(self, function=False):
        super().__init__()
        self.function = function
        self.fc1, self.lif1 = nn.Linear(8, 10), snn.Leaky(beta=0.9, threshold=0.5)
        self.fc2, self.lif2 = nn.Linear(10, 3), snn.Leaky(beta=0.9, threshold=0.5)

    def forward(self, x):
        mem1, mem2, spk_rec, mem_rec = None, None, [], []
        steps = torch.unbind(x, dim=1) if self.function else x.unbind(1)
        for index, x_step in enumerate(steps):
            spk1, mem1 = self.lif1(self.fc1(x_step), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            spk_rec.append(spk2)
            mem_rec.append(mem2)
        return torch.stack(spk_rec), torch.stack(mem_rec)


@pytest.mark.parametrize("function", [False, True])
def test_unbind_of_the_time_axis_loop_deploys(function):
    torch.manual_seed(3)
    _deploys(UnbindBatchFirst(function), (8,), 1, "x[:, step]")


class EventFramesUnsqueezed(nn.Module):
    """A public snnTorch event-camera net (``SNNTorchConv``, file id 38480989754 of the code
    index, which names no repository): ``[B, T, W, H]`` frames given a channel axis before
    the loop (``x = x.unsqueeze(2)``), then ``conv(x[:, step])`` over ``nb_steps`` steps, conv
    ("same") -> max pool -> ``Synaptic`` twice, flatten, fc -> ``Synaptic``, ``syn, mem =
    init_synaptic()``; the membranes and spikes stacked (on dim 1 there; ``dim0`` False keeps
    that, refused in one line: the outputs are [T, B, ...]). 1 -> 4 -> 4 channels on 240 x 180;
    12 x 12 here, 3 classes. ``sized``: the loop runs over ``range(x.size(1))``."""

    def __init__(self, dim0=True, sized=False):
        super().__init__()
        self.dim0, self.sized = dim0, sized
        kw = dict(alpha=float(np.exp(-1e-2 / 5e-2)), beta=float(np.exp(-1e-2 / 10e-2)),
                  threshold=0.5)
        self.conv1, self.mp1, self.lif1 = (nn.Conv2d(1, 4, 5, padding="same"),
                                           nn.MaxPool2d(2), snn.Synaptic(**kw))
        self.conv2, self.mp2, self.lif2 = (nn.Conv2d(4, 4, 5, padding="same"),
                                           nn.MaxPool2d(2), snn.Synaptic(**kw))
        self.fc, self.lif3 = nn.Linear(4 * 3 * 3, 3), snn.Synaptic(**kw)

    def forward(self, x):
        syn1, mem1 = self.lif1.init_synaptic()
        syn2, mem2 = self.lif2.init_synaptic()
        syn3, mem3 = self.lif3.init_synaptic()
        spk3_rec, mem3_rec = [], []
        x = x.unsqueeze(2)
        for step in range(x.size(1) if self.sized else T):
            cur1 = self.conv1(x[:, step])
            spk1, syn1, mem1 = self.lif1(self.mp1(cur1), syn1, mem1)
            spk2, syn2, mem2 = self.lif2(self.mp2(self.conv2(spk1)), syn2, mem2)
            spk3, syn3, mem3 = self.lif3(self.fc(spk2.flatten(1)), syn3, mem3)
            spk3_rec.append(spk3)
            mem3_rec.append(mem3)
        d = 0 if self.dim0 else 1
        return torch.stack(mem3_rec, dim=d), torch.stack(spk3_rec, dim=d)


@pytest.mark.parametrize("sized", [False, True])
def test_a_channel_axis_added_before_the_loop_deploys(sized):
    torch.manual_seed(4)
    # the pools read currents: the chip's rule for them is an option (passes/structure.py)
    _deploys(EventFramesUnsqueezed(sized=sized), (12, 12), 1, "x[:, step]",
             maxpool_currents="after-neuron")


def test_a_channel_axis_added_before_the_loop_stacked_on_dim_1_is_refused():
    with pytest.raises(UserError) as e:
        trace(EventFramesUnsqueezed(dim0=False).eval(), (12, 12))
    assert "\n" not in str(e.value) and "stack with dim=0" in str(e.value), str(e.value)


@pytest.mark.parametrize("model, shape", [(DVSTransposeFixed, (2, 8, 8)),
                                          (UnbindBatchFirst, (8,)),
                                          (EventFramesUnsqueezed, (12, 12))])
def test_the_trace_check_compares_a_loop_models_outputs(model, shape):
    """The trace check compares a loop forward's stacked outputs, not only its neurons'
    spikes (its comparison read the outputs after they were made arrays, as no tensor, and
    compared none: a membrane output read wrongly went unseen)."""
    torch.manual_seed(5)
    m = scale_weights(model(), 3.0, 0).eval()
    g = trace(m, shape)
    x = np.random.default_rng(0).random((2,) + tuple(shape)).astype(np.float32)
    section = assert_trace_check_passes(m, g, x, shape, T)
    assert section["outputs"] == len(g.output_names()) == 2, section


class FlattenedEvents(nn.Module):
    """``[B, T, 2, H, W]`` events flattened per step before the loop (``x = x.flatten(2)``,
    then ``fc(x[:, step])``; ``swap``: time-major first, ``x.transpose(0, 1).flatten(2)`` and
    ``x[step]``): the step is ``x[:, step].flatten(1)``; ``sized``: over ``range(x.size(1))``
    of the merged tensor (``x.size(0)`` swapped). 2 x 4 x 4 -> 10 -> 3."""

    def __init__(self, swap=False, sized=False):
        super().__init__()
        self.swap, self.sized = swap, sized
        self.fc1, self.lif1 = nn.Linear(32, 10), snn.Leaky(beta=0.9, threshold=0.5)
        self.fc2, self.lif2 = nn.Linear(10, 3), snn.Leaky(beta=0.9, threshold=0.5)

    def forward(self, x):
        x = x.transpose(0, 1).flatten(2) if self.swap else x.flatten(2)
        mem1, mem2, rec = self.lif1.init_leaky(), self.lif2.init_leaky(), []
        for step in range(x.size(0 if self.swap else 1) if self.sized else T):
            spk1, mem1 = self.lif1(self.fc1(x[step] if self.swap else x[:, step]), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return torch.stack(rec)


@pytest.mark.parametrize("swap, sized", [(False, False), (True, False), (False, True),
                                         (True, True)])
def test_frame_axes_merged_before_the_loop_deploys(swap, sized):
    torch.manual_seed(6)
    _deploys(FlattenedEvents(swap, sized), (2, 4, 4), 1, "x[:, step]")


class RecordsNeuronAttribute(nn.Module):
    """An ``init_hidden`` loop that records ``self.lif2.mem`` (the neuron's state read from
    outside) beside the spikes: tracing reads the attribute as its value at reset, a
    constant; refused in one line naming the form and the fix."""

    def __init__(self):
        super().__init__()
        kw = dict(beta=0.9, threshold=0.5, init_hidden=True)
        self.fc1, self.lif1 = nn.Linear(8, 10), snn.Leaky(**kw)
        self.fc2, self.lif2 = nn.Linear(10, 3), snn.Leaky(**kw)

    def forward(self, x):
        spk_rec, mem_rec = [], []
        for step in range(T):
            spk_rec.append(self.lif2(self.fc2(self.lif1(self.fc1(x)))))
            mem_rec.append(self.lif2.mem)
        return torch.stack(spk_rec), torch.stack(mem_rec)


def test_recording_a_neurons_state_attribute_is_refused_in_one_line():
    with pytest.raises(UserError) as e:
        trace(RecordsNeuronAttribute().eval(), (8,))
    text = str(e.value)
    assert "\n" not in text and "self.lif.mem" in text and "output=True" in text, text
