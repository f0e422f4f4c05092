"""snnTorch models of NeuroBench's examples and snnTorch's own tutorials and examples, in forms
no other test covers: binarized weights computed by an ``autograd.Function`` in the forward,
first states made with the input's sizes passed one by one (``torch.zeros(x.size(0), n)``),
``nn.Sequential(OrderedDict(...))`` halves of one network with per-neuron ``Synaptic``
decays, ``RLeaky(all_to_all=False)`` reading the input directly, ``snn.Lapicque(R=, C=)``,
a neuron on flattened currents (``lif(F.avg_pool2d(conv(x), 2).view(-1, n))``,
``lif(conv(x).flatten(1))``), a non-tiling ``AdaptiveAvgPool2d``, a signal made of a flat
frame (``x.reshape(B, C, 1)``) into ``Conv1d`` / ``MaxPool1d``, lazy layers, and the forms of
these sources with no deployed form (states held in attributes, a softmax summed over the
steps, a max pool of currents, a 3-d pool, a neuron's state read outside its call). Each
accepted model: the float target is the module's own snnTorch forward bit for bit (a loop
model: on the frame, or on the frame repeated along the time axis it loops over), and the
loihi2-sim lowering (fast engine == reference engine) follows the folded float graph; each
refused one is refused in one line naming the problem.
"""

import collections

import numpy as np
import pytest
import snntorch as snn
import torch
import torch.nn.functional as F
from helpers.snn import (deploys_like_snntorch, loop_deploys, loop_traced, refused_at_compile,
                         refused_at_trace, same_as_snntorch)
from snntorch import surrogate, utils
from torch import nn

import nircompile
from nircompile.errors import UserError
from nircompile.ir import Linear
from nircompile.passes.pipelines import compile_graph

T = 5


def _loop_traced(model, shape, layout="loop", gain=3.0):
    return loop_traced(model, shape, T, layout, gain)


def _loop_deploys(model, shape, layout="loop", gain=3.0, min_agreement=0.95):
    return loop_deploys(model, shape, T, layout, gain, min_agreement)


def _refused_at_compile(model, shape, *match, loop=False):
    """Traced (the float target equals snnTorch), refused by the lowering in one line."""
    x, g = _loop_traced(model, shape) if loop else same_as_snntorch(model, shape, T)[1:]
    return refused_at_compile(g, x, T, *match)


# --- snnTorch's binarized SNN tutorial ------------------------------------------------------

class _Binarize(torch.autograd.Function):
    """The tutorial's straight-through sign: forward ``w.sign().clamp(min=-1)``."""

    @staticmethod
    def forward(ctx, w):
        return w.sign().clamp(min=-1)

    @staticmethod
    def backward(ctx, grad):
        return grad.clone()


class _BinaryLinear(nn.Linear):
    def forward(self, x):
        return F.linear(x, _Binarize.apply(self.weight), self.bias)


class _BinaryConv2d(nn.Conv2d):
    def forward(self, x):
        return F.conv2d(x, _Binarize.apply(self.weight), padding="same")


class BinaryMLP(nn.Module):
    """The layers of snnTorch's BSNN tutorial (``examples/tutorial_BSNN.ipynb``:
    ``BinaryLinear`` whose forward is ``F.linear(input, Binarize.apply(self.weight),
    self.bias)``, Leakys with the tutorial's beta 0.44 and thresholds of a few units, the
    tutorial's ``num_steps`` loop returning stacked spikes and membranes) as a two-layer
    MLP (16 -> 12 -> 4 here)."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = _BinaryLinear(16, 12), snn.Leaky(beta=0.44, threshold=2.0)
        self.fc2, self.lif2 = _BinaryLinear(12, 4), snn.Leaky(beta=0.44, threshold=2.0)

    def forward(self, x):
        mem1, mem2 = self.lif1.init_leaky(), self.lif2.init_leaky()
        spk_rec, mem_rec = [], []
        for _ in range(T):
            spk1, mem1 = self.lif1(self.fc1(x), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            spk_rec.append(spk2)
            mem_rec.append(mem2)
        return torch.stack(spk_rec, dim=0), torch.stack(mem_rec, dim=0)


class BSNN(nn.Module):
    """The tutorial's BSNN as written (``BinaryConv2d(padding="same", bias=False) ->
    BatchNorm2d -> MaxPool2d -> Leaky``, ``Flatten -> BinaryLinear -> Dropout -> Leaky``;
    one convolution of 4 channels on an 8 x 8 frame here): the max pool reads the normed
    synaptic currents."""

    def __init__(self):
        super().__init__()
        self.bin_conv_1 = _BinaryConv2d(1, 4, 3, bias=False)
        self.batch_norm_1, self.max_pool_1 = nn.BatchNorm2d(4), nn.MaxPool2d(2)
        self.lif1 = snn.Leaky(beta=0.44, threshold=2.36)
        self.flatten, self.fc = nn.Flatten(), _BinaryLinear(4 * 4 * 4, 3)
        self.dropout, self.lif3 = nn.Dropout(0.33), snn.Leaky(beta=0.44, threshold=3.85)

    def forward(self, inpt):
        mem1, mem3 = self.lif1.init_leaky(), self.lif3.init_leaky()
        spk_rec, mem_rec = [], []
        for _ in range(T):
            cur1 = self.max_pool_1(self.batch_norm_1(self.bin_conv_1(inpt)))
            spk1, mem1 = self.lif1(cur1, mem1)
            spk3, mem3 = self.lif3(self.dropout(self.fc(self.flatten(spk1))), mem3)
            spk_rec.append(spk3)
            mem_rec.append(mem3)
        return torch.stack(spk_rec, dim=0), torch.stack(mem_rec, dim=0)


def test_binarized_weights_of_an_autograd_function_deploy():
    """``Binarize.apply(self.weight)`` is a weight computed once from the model's own
    tensor: the deployed weights are the signs, bit for bit snnTorch's forward."""
    g = _loop_deploys(BinaryMLP(), (16,), gain=1.0)
    fc = [g.node(n) for n in g.of_type(Linear)]
    assert len(fc) == 2 and all(set(np.unique(f.weight)) <= {-1.0, 1.0} for f in fc)


def test_the_bsnn_max_pool_of_normed_currents_is_refused_in_one_line():
    text = _refused_at_compile(BSNN(), (1, 8, 8), "max_pool_1", "synaptic current", loop=True)
    assert "--maxpool-currents" in text


# --- NeuroBench examples ------------------------------------------------------------------

class NeHARCSNN(nn.Module):
    """NeuroBench's human-activity CSNN (``neurobench/examples/nehar/CSNN.py``): a frame of 6
    features made a signal of length 1 (``input.reshape(input.shape[0], input.shape[1],
    1)``), ``Conv1d(6, 200, 2, padding=4) -> MaxPool1d(2) -> Leaky``, ``Conv1d(k=1) ->
    MaxPool1d(2) -> Leaky``, ``Flatten -> Linear -> Leaky(output=True)`` returning ``spk_out,
    mem_out`` (20 and 24 channels here). ``after``: each max pool moved after its neuron."""

    def __init__(self, after=False):
        super().__init__()
        self.after = after
        self.conv1, self.max1 = nn.Conv1d(6, 20, 2, padding=4), nn.MaxPool1d(2)
        self.leaky1 = snn.Leaky(beta=0.4, init_hidden=True, threshold=0.2)
        self.conv2, self.max2 = nn.Conv1d(20, 24, kernel_size=1), nn.MaxPool1d(2)
        self.leaky2 = snn.Leaky(beta=0.3, init_hidden=True, threshold=0.1)
        self.flatten, self.linear = nn.Flatten(), nn.Linear(48, 7)
        self.leaky3 = snn.Leaky(beta=0.5, output=True, init_hidden=True, threshold=0.1)

    def forward(self, input):
        x = self.conv1(input.reshape(input.shape[0], input.shape[1], 1))
        x = self.max1(self.leaky1(x)) if self.after else self.leaky1(self.max1(x))
        x = self.conv2(x)
        x = self.max2(self.leaky2(x)) if self.after else self.leaky2(self.max2(x))
        spk_out, mem_out = self.leaky3(self.linear(self.flatten(x)))
        return spk_out, mem_out


def test_nehar_csnn_deploys_with_its_pools_after_the_neurons():
    deploys_like_snntorch(NeHARCSNN(after=True), (6,), T)


def test_nehar_csnn_as_written_is_refused_naming_its_max_pool_of_currents():
    _refused_at_compile(NeHARCSNN(), (6,), "max1", "synaptic current")


class DVSGestureConvSNN(nn.Module):
    """NeuroBench's DVS Gesture ``Conv_SNN`` (``neurobench/examples/dvs_gesture/CSNN.py``):
    ``nn.AvgPool3d(kernel_size=(1, 4, 4))`` applied to the 4-d frame (PyTorch pools it as an
    unbatched volume), convolutions, ``AvgPool2d`` and ``Synaptic`` neurons, ``x.view(
    x.shape[0], -1)``; ``attributes``: its states held in attributes (``x, self.mem1,
    self.cur1 = self.syn1(x, self.mem1, self.cur1)``) and ``spks.reshape(-1, 11).detach()``
    returned, as written; else init_hidden neurons after the reduction."""

    def __init__(self, attributes):
        super().__init__()
        self.attributes = attributes
        self.reduce = nn.AvgPool3d(kernel_size=(1, 4, 4), stride=(1, 4, 4))
        self.conv1, self.pool1 = nn.Conv2d(3, 6, 3), nn.AvgPool2d(2, stride=2)
        self.syn1 = snn.Synaptic(alpha=0.95, beta=0.9, init_hidden=not attributes)
        self.lin1 = nn.Linear(6 * 3 * 3, 11)
        self.syn4 = snn.Synaptic(alpha=0.95, beta=0.9, init_hidden=not attributes,
                                 output=not attributes)
        if attributes:
            self.mem1, self.cur1 = self.syn1.init_synaptic()
            self.mem4, self.cur4 = self.syn4.init_synaptic()

    def forward(self, frame):
        if self.attributes:
            x = self.pool1(self.conv1(frame))
            x, self.mem1, self.cur1 = self.syn1(x, self.mem1, self.cur1)
            x = self.lin1(x.view(x.shape[0], -1))
            spks, self.mem4, self.cur4 = self.syn4(x, self.mem4, self.cur4)
            return spks.reshape(-1, 11).detach(), self.mem4
        x = self.reduce(frame).to(dtype=torch.float32)
        x = self.syn1(self.pool1(self.conv1(x)))
        spks, _, mem = self.syn4(self.lin1(x.view(x.shape[0], -1)))
        return spks, mem


def test_dvs_gesture_conv_snn_forms_are_refused_in_one_line():
    """A 3-d pool has no form here (named by its layer); states held in attributes are
    named with the fix."""
    refused_at_trace(DVSGestureConvSNN(False), (3, 32, 32), "reduce", "AvgPool3d")
    refused_at_trace(DVSGestureConvSNN(True), (3, 8, 8), "mem1, cur1", "snnTorch neuron")


class MSWCSNN(nn.Module):
    """NeuroBench's MSWC keyword SNN (``neurobench/examples/model_data/MSWC_SNN.py``): one
    ``nn.Sequential`` of ``Linear -> Synaptic(beta=torch.full((n,), beta),
    learn_beta=True)`` split by its named children into ``lat_features`` and
    ``end_features`` (``nn.Sequential(collections.OrderedDict(...))``), an output
    ``Synaptic(output=True)`` read as ``spk_out, _, out``, ``utils.reset`` of each part, a
    ``softmax_output = torch.zeros(x.size(0), n)`` summing ``self.softmax(out)`` after the
    warm-up steps, over ``for step in range(x.shape[1])`` of ``x[:, step]`` (20 -> 16 -> 16 ->
    10 here). ``softmax``: it returns that sum, as written; else the stacked ``out`` (the
    softmax sum still computed, not returned)."""

    def __init__(self, softmax):
        super().__init__()
        self.softmax_out = softmax
        net = nn.Sequential(
            nn.Linear(20, 16), snn.Synaptic(alpha=0.95, beta=torch.full((16,), 0.9),
                                            learn_beta=True, init_hidden=True),
            nn.Linear(16, 16), snn.Synaptic(alpha=0.95, beta=torch.full((16,), 0.9),
                                            learn_beta=True, init_hidden=True))
        layers = list(net.named_children())
        self.lat_features = nn.Sequential(collections.OrderedDict(layers[:3]))
        self.end_features = nn.Sequential(collections.OrderedDict(layers[3:]))
        self.output, self.softmax = nn.Linear(16, 10, bias=False), nn.Softmax(dim=1)
        self.output_neurons = snn.Synaptic(alpha=0.95, beta=torch.full((10,), 0.9),
                                           learn_beta=True, init_hidden=True, output=True)

    def forward(self, x):
        utils.reset(self.lat_features)
        utils.reset(self.end_features)
        utils.reset(self.output_neurons)
        softmax_output = torch.zeros(x.size(0), 10)
        out_rec = []
        for step in range(x.shape[1]):
            logits = self.end_features(self.lat_features(x[:, step]))
            spk_out, _, out = self.output_neurons(self.output(logits))
            out_rec.append(out)
            if step > 2:
                softmax_output += self.softmax(out)
        return softmax_output if self.softmax_out else torch.stack(out_rec)


def test_mswc_snn_returning_its_stacked_readout_deploys():
    """Before: refused ("torch.fx cannot trace the model's step (TypeError: zeros() takes 1
    positional argument but 2 were given)"): torch.fx's Proxy is no size to torch's
    argument parser in ``torch.zeros(x.size(0), 10)``. Now the sizes are traced as the one
    tuple they are (``torch.zeros((x.size(0), 10))``, which deployed before)."""
    g = _loop_deploys(MSWCSNN(False), (20,), "x[:, step]")
    assert g.meta["time_loop"]["time_index"] == "x[:, step]"


def test_mswc_snn_summing_a_softmax_over_the_steps_is_refused_naming_the_accumulator():
    """Before the fix above: the zeros() TypeError; with it, only "found 'zeros'". Now the
    refusal says what the value is and what to return."""
    refused_at_trace(MSWCSNN(True), (20,), "found 'zeros'", "accumulator", "torch.stack")


class SizedFirstState(nn.Module):
    """The first states of NeuroBench's RSNN (``neurobench/examples/model_data/RSNN.py``:
    ``spk1 = torch.zeros(x.size(0), self.hidden_size)``) for an ``RLeaky(linear_features=n)``
    in snnTorch's explicit-state loop (``spk1, mem1 = self.lif1(cur, spk1, mem1)``), the sizes
    passed one by one as ``form`` says; ``sequence``: the loop runs over the input's time
    axis (``for t in range(x.size(0))``, the state sized by ``x.size(1)``), else over a fixed
    ``T`` on the frame."""

    def __init__(self, form, sequence):
        super().__init__()
        self.form, self.sequence = form, sequence
        self.fc1, self.lif1 = nn.Linear(10, 8), snn.RLeaky(beta=0.9, linear_features=8)
        self.fc2, self.lif2 = nn.Linear(8, 3), snn.Leaky(beta=0.9)

    def forward(self, x):
        b = x.size(1) if self.sequence else x.size(0)
        if self.form == "size":
            spk1, mem1 = torch.zeros(b, 8), torch.zeros(b, 8)
        elif self.form == "shape":
            n = x.shape[1] if self.sequence else x.shape[0]
            spk1, mem1 = torch.zeros(n, 8), torch.zeros(n, 8)
        else:
            spk1, mem1 = torch.zeros(b, 8, device=x.device), torch.zeros(b, 8, device=x.device)
        mem2, rec = self.lif2.init_leaky(), []
        for t in range(x.size(0) if self.sequence else T):
            spk1, mem1 = self.lif1(self.fc1(x[t] if self.sequence else x), spk1, mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return torch.stack(rec)


@pytest.mark.parametrize("form", ["size", "shape", "device"])
@pytest.mark.parametrize("sequence", [False, True])
def test_a_first_state_sized_one_size_at_a_time_deploys(form, sequence):
    """Before: every form refused with the zeros() TypeError."""
    _loop_deploys(SizedFirstState(form, sequence), (10,), "x[step]" if sequence else "loop",
                  gain=5.0)


class RSNNManualRecurrence(nn.Module):
    """NeuroBench's RSNN as written (``neurobench/examples/model_data/RSNN.py``): the input
    layer applied to the whole sequence before the loop (``Wx1 = self.forward1(x)``), a
    recurrence written by hand (``torch.matmul(spk1, self.rec1.weight.clone()
    .fill_diagonal_(0))``) on the spikes carried from the last step (20 -> 16 here)."""

    def __init__(self):
        super().__init__()
        self.forward1 = nn.Linear(20, 16)
        self.rec1 = nn.Linear(16, 16, bias=False)
        self.neuron1 = snn.Synaptic(alpha=0.95, beta=torch.full((16,), 0.9), learn_beta=True,
                                    init_hidden=True)
        self.output = nn.Linear(16, 10, bias=False)
        self.output_neurons = snn.Synaptic(alpha=0.95, beta=0.9, init_hidden=True,
                                           output=True)

    def forward(self, x):
        utils.reset(self.neuron1)
        utils.reset(self.output_neurons)
        spk1, rec = torch.zeros(x.size(0), 16), []
        wx1 = self.forward1(x)
        for step in range(x.shape[1]):
            vrec1 = self.rec1.weight.clone().fill_diagonal_(0)
            spk1 = self.neuron1(wx1[:, step] + torch.matmul(spk1, vrec1))
            _, _, out = self.output_neurons(self.output(spk1))
            rec.append(out)
        return torch.stack(rec)


class PrimateReachingSNN2(nn.Module):
    """NeuroBench's primate-reaching ``SNN2`` (``neurobench/examples/primate_reaching/
    SNN2.py``): bias-free Linears, ``Leaky(reset_mechanism='zero')`` and a
    ``reset_mechanism='none'`` readout whose states live in ``self.mem1`` / ``self.mem2``,
    ``x.squeeze()`` of each ``(1, n)`` sample, ``forward`` looping over ``x.shape[0]`` and
    returning the stacked ``self.mem2.clone()`` (96 -> 50 -> 2 there, 12 -> 10 -> 2 here)."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(12, 10, bias=False)
        self.fc_out = nn.Linear(10, 2, bias=False)
        self.lif1 = snn.Leaky(beta=0.96, threshold=1, reset_mechanism="zero")
        self.lif_out = snn.Leaky(beta=0.96, threshold=1, reset_mechanism="none")
        self.dropout = nn.Dropout(0.3)
        self.mem1, self.mem2 = None, None

    def reset(self):
        self.mem1, self.mem2 = self.lif1.init_leaky(), self.lif_out.init_leaky()

    def single_forward(self, x):
        spk1, self.mem1 = self.lif1(self.dropout(self.fc1(x.squeeze())), self.mem1)
        _, self.mem2 = self.lif_out(self.fc_out(spk1), self.mem2)
        return self.mem2.clone()

    def forward(self, x):
        self.reset()
        return torch.stack([self.single_forward(x[t, ...]) for t in range(x.shape[0])])


class PrimateReachingStep(nn.Module):
    """The step of NeuroBench's ``SNNModel3`` (``neurobench/examples/primate_reaching/
    SNN_3.py``, ``single_forward``): ``LayerNorm`` of the input, learnable-threshold
    init_hidden Leakys, the prediction read as ``self.lif3.mem`` after the call, scaled by
    two learnable scalars and joined by ``torch.stack((U_x, U_y), 0).permute(1, 0)``;
    ``norm``: with the LayerNorm, as written."""

    def __init__(self, norm):
        super().__init__()
        self.norm = norm
        self.fc1, self.fc2, self.fc3 = nn.Linear(12, 8), nn.Linear(8, 6), nn.Linear(6, 2)
        self.dropout, self.layerNorm = nn.Dropout(0.5), nn.LayerNorm([12])
        kw = dict(beta=0.5, threshold=0.5, learn_beta=True, learn_threshold=True,
                  init_hidden=True, spike_grad=surrogate.atan(alpha=2))
        self.lif1, self.lif2, self.lif3 = snn.Leaky(**kw), snn.Leaky(**kw), snn.Leaky(**kw)
        self.v_x = nn.Parameter(torch.tensor([0.7]))
        self.v_y = nn.Parameter(torch.tensor([1.3]))

    def forward(self, x):
        if self.norm:
            x = self.layerNorm(x)
        spk2 = self.lif2(self.fc2(self.lif1(self.dropout(self.fc1(x)))))
        self.lif3(self.fc3(spk2))
        pred = self.lif3.mem
        return torch.stack((self.v_x * pred[:, 0], self.v_y * pred[:, 1]), 0).permute(1, 0)


def test_neurobench_forms_with_no_deployed_form_are_refused_in_one_line():
    refused_at_trace(RSNNManualRecurrence(), (20,))
    refused_at_trace(PrimateReachingSNN2(), (1, 12), "lif_out")
    refused_at_trace(PrimateReachingStep(True), (12,))


class MembraneSkip(nn.Module):
    """SNN_3's read of ``self.lif.mem`` after the neuron's call, fed into the next layer's
    current (``self.lif2(self.fc2(spk1) + 0.5 * self.lif1.mem)``)."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(10, 6), snn.Leaky(beta=0.9, init_hidden=True)
        self.fc2, self.lif2 = nn.Linear(6, 6), snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        spk1 = self.lif1(self.fc1(x))
        return self.lif2(self.fc2(spk1) + 0.5 * self.lif1.mem)


@pytest.mark.parametrize("cls", [MembraneSkip, lambda: PrimateReachingStep(False)])
@pytest.mark.parametrize("used", [False, True])
def test_a_neurons_state_read_outside_its_call_is_refused_naming_it(cls, used):
    """The neurons are not run while the forward is traced, so ``self.lif1.mem`` there is the
    tensor the module holds, and torch computed with it eagerly. Before: a fresh model failed
    torch.fx ("IndexError: too many indices ...; one timestep must be free of data-dependent
    Python control flow") or a constant of the wrong shape was named; a model run on one
    sample before (the state of shape (1, n)) was traced with that state as a constant
    current, which only the run's trace check caught ("please report it"), and SNN_3's
    stack was named "permute: a parameter used as a tensor". Now the read is named, with the
    fix, from trace() and from nircompile.compile."""
    model = cls()
    if used:
        with torch.no_grad():
            model(torch.rand(1, model.fc1.in_features) * 4)
    text = refused_at_trace(model, (model.fc1.in_features,), "lif", ".mem: the forward reads "
                            "the neuron's state outside its call", "spk, mem = lif(x)")
    assert "permute" not in text
    with pytest.raises(UserError) as e:
        nircompile.compile(model, "float", input_shape=(model.fc1.in_features,), timesteps=2)
    assert str(e.value) == text


# --- snnTorch tutorials and examples -------------------------------------------------------

class RLeakyOnInput(nn.Module):
    """snnTorch's regression tutorial part II (``docs/tutorials/tutorial_regression_2.rst``):
    ``rlif = snn.RLeaky(beta=0.9, all_to_all=False)`` (``learn_recurrent=False`` in its
    second form) called on the input itself, ``spk, mem = rlif(x, spk, mem)`` from
    ``rlif.init_rleaky()``, recording spikes and membranes."""

    def __init__(self, learn_recurrent=True):
        super().__init__()
        self.rlif = snn.RLeaky(beta=0.9, all_to_all=False, learn_recurrent=learn_recurrent)

    def forward(self, x):
        spk, mem = self.rlif.init_rleaky()
        spk_recording, mem_recording = [], []
        for _ in range(T):
            spk, mem = self.rlif(x, spk, mem)
            spk_recording.append(spk)
            mem_recording.append(mem)
        return torch.stack(spk_recording), torch.stack(mem_recording)


@pytest.mark.parametrize("learn_recurrent", [True, False])
def test_a_one_to_one_recurrent_neuron_reading_the_input_deploys(learn_recurrent):
    _loop_deploys(RLeakyOnInput(learn_recurrent), (6,))


class LapicqueRC(nn.Module):
    """snnTorch's Lapicque example (``docs/examples/example_snn/example_snn_lapicque1.rst``):
    ``snn.Lapicque(beta=beta)`` and ``snn.Lapicque(R=R, C=C)`` (the decay ``1 -
    time_step / (R C)``; R = 5.1, C = 5e-3, ``time_step`` 1e-3 here) in the num_steps loop
    returning stacked spikes and membranes (10 -> 8 -> 3 here)."""

    def __init__(self, time_step=1e-3):
        super().__init__()
        self.fc1 = nn.Linear(10, 8)
        self.lif1 = snn.Lapicque(beta=0.8)
        self.fc2 = nn.Linear(8, 3)
        self.lif2 = snn.Lapicque(R=5.1, C=5e-3, time_step=time_step, threshold=0.5)

    def forward(self, x):
        mem1, mem2 = self.lif1.init_lapicque(), self.lif2.init_lapicque()
        spk2_rec, mem2_rec = [], []
        for _ in range(T):
            spk1, mem1 = self.lif1(self.fc1(x), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            spk2_rec.append(spk2)
            mem2_rec.append(mem2)
        return torch.stack(spk2_rec, dim=0), torch.stack(mem2_rec, dim=0)


def test_lapicque_given_its_rc_circuit_deploys():
    _loop_deploys(LapicqueRC(), (10,), gain=50.0)   # Lapicque scales its input by dt / C


def test_lapicque_whose_rc_gives_an_unstable_decay_is_refused_naming_it():
    refused_at_trace(LapicqueRC(time_step=1.0), (10,), "lif2", "lies outside [0, 1]")


class NetWithAvgPool(nn.Module):
    """snnTorch's NIR tutorial (``examples/tutorial_snntorch_to_nir.ipynb``,
    ``NetWithAvgPool``): ``F.avg_pool2d(self.conv1(x), kernel_size=2, stride=2)`` of a padded
    convolution's currents, ``x.view(-1, 28*28*16 // 4)`` (the batch inferred), a Leaky on
    the flat currents, ``Linear -> Leaky(output=True)`` returned whole (16 x 8 x 8 here)."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 16, kernel_size=3, stride=1, padding=1)
        self.lif1 = snn.Leaky(beta=0.9, init_hidden=True)
        self.fc1 = nn.Linear(8 * 8 * 16 // 4, 10)
        self.lif2 = snn.Leaky(beta=0.9, init_hidden=True, output=True)

    def forward(self, x):
        x = F.avg_pool2d(self.conv1(x), kernel_size=2, stride=2)
        x = x.view(-1, 8 * 8 * 16 // 4)
        return self.lif2(self.fc1(self.lif1(x)))


def test_the_nir_tutorials_pooled_net_deploys():
    deploys_like_snntorch(NetWithAvgPool(), (1, 8, 8), T)


_EXO_BATCH = 2


class ExoplanetHunter(nn.Module):
    """snnTorch's exoplanet tutorial (``docs/tutorials/tutorial_exoplanet_hunter.rst``):
    ``mem = lif.init_leaky()`` inside a one-step forward, ``F.max_pool1d(self.fc1(x), 2)`` of
    a Linear's currents before each Leaky, ``self.fc3(spk2.view(batch_size, -1))`` with the
    loader's batch size a global (3197 -> 128 there, 40 -> 16 here)."""

    def __init__(self):
        super().__init__()
        grad = surrogate.fast_sigmoid(slope=25)
        self.fc1, self.lif1 = nn.Linear(40, 16), snn.Leaky(beta=0.5, spike_grad=grad)
        self.fc2, self.lif2 = nn.Linear(8, 8), snn.Leaky(beta=0.5, spike_grad=grad)
        self.fc3 = nn.Linear(4, 2)

    def forward(self, x):
        mem1, mem2 = self.lif1.init_leaky(), self.lif2.init_leaky()
        spk1, mem1 = self.lif1(F.max_pool1d(self.fc1(x), 2), mem1)
        spk2, mem2 = self.lif2(F.max_pool1d(self.fc2(spk1), 2), mem2)
        return self.fc3(spk2.view(_EXO_BATCH, -1))


def test_the_exoplanet_tutorials_one_call_forward_is_refused_in_one_line():
    refused_at_trace(ExoplanetHunter(), (40,), "init_leaky()", "every call starts from rest")


# --- heads and lazy layers ----------------------------------------------------------------

class AlexNetPoolHead(nn.Module):
    """A spiking feature map into torchvision's AlexNet head pool (``torchvision/models/
    alexnet.py``: ``nn.AdaptiveAvgPool2d((6, 6))`` of a 13 x 13 map, windows of uneven
    placement that overlap) then ``torch.flatten(x, 1) -> Linear`` (3 x 3 of a 7 x 7 map
    here); ``pool``: ``"max"`` the adaptive max pool of the same size."""

    def __init__(self, pool="avg"):
        super().__init__()
        self.conv = nn.Conv2d(1, 4, 3)
        self.lif1 = snn.Leaky(beta=0.9, init_hidden=True)
        self.avgpool = (nn.AdaptiveAvgPool2d if pool == "avg" else nn.AdaptiveMaxPool2d)((3, 3))
        self.fc = nn.Linear(4 * 3 * 3, 3)
        self.lif2 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc(torch.flatten(self.avgpool(self.lif1(self.conv(x))), 1)))


def test_a_non_tiling_adaptive_average_pool_deploys_and_the_max_pool_is_refused():
    deploys_like_snntorch(AlexNetPoolHead(), (1, 9, 9), T)
    refused_at_trace(AlexNetPoolHead("max"), (1, 9, 9), "AdaptiveMaxPool2d", "overlapping")


class LazyHead(nn.Module):
    """``nn.Flatten() -> nn.LazyLinear(n)`` as CNN authors size a head from the first batch
    (``torch/nn/modules/linear.py``, ``LazyLinear``: parameters uninitialised until the first
    forward), before a Leaky."""

    def __init__(self):
        super().__init__()
        self.conv, self.lif1 = nn.Conv2d(1, 4, 3), snn.Leaky(beta=0.9, init_hidden=True)
        self.flat, self.fc = nn.Flatten(), nn.LazyLinear(5)
        self.lif2 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc(self.flat(self.lif1(self.conv(x)))))


def test_an_uninitialised_lazy_layer_is_refused_in_one_line_and_deploys_once_initialised():
    """Before: a traceback (ValueError: Attempted to use an uninitialized parameter ...) from
    both the trace and ``nircompile.compile``. Now one line naming the layer and the fix;
    after one forward (or a loaded state dict) the model deploys."""
    refused_at_trace(LazyHead(), (1, 8, 8), "fc (LazyLinear) is not initialised",
                     "load the trained state dict")
    with pytest.raises(UserError) as e:
        nircompile.compile(LazyHead(), "float", input_shape=(1, 8, 8), timesteps=2)
    assert "\n" not in str(e.value) and "fc (LazyLinear)" in str(e.value)
    model = LazyHead()
    with torch.no_grad():
        model(torch.zeros(1, 1, 8, 8))
    utils.reset(model)
    deploys_like_snntorch(model, (1, 8, 8), T)


class FlatCurrents(nn.Module):
    """The NIR tutorial's neuron on flattened currents in its other spellings: a convolution's
    own currents ``self.conv(x).flatten(1)`` into a Leaky with per-neuron ``(N,)``
    thresholds (``learn_threshold=True``); ``returned``: that Leaky's spikes returned beside
    the head's (a reader other than a ``Linear``)."""

    def __init__(self, returned=False):
        super().__init__()
        self.returned = returned
        self.conv = nn.Conv2d(2, 3, 3)
        self.lif1 = snn.Leaky(beta=0.9, threshold=torch.linspace(0.5, 1.5, 3 * 6 * 6),
                              learn_threshold=True, init_hidden=True)
        self.fc = nn.Linear(3 * 6 * 6, 4)
        self.lif2 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        s = self.lif1(self.conv(x).flatten(1))
        out = self.lif2(self.fc(s))
        return (s, out) if self.returned else out


def test_a_neuron_on_flattened_currents_takes_the_synapse_shape():
    """Before: 'conv (Conv2d) with a bias feeds flatten (Flatten); the bias can only be
    absorbed by a LIF' (also for NetWithAvgPool above), or without a bias 'the model cannot
    be lowered ...: feeds ['Flatten'], not only LIFs'. Now ``neuron-before-flatten`` moves the
    Flatten after the neuron, whose per-neuron thresholds take the (C, H, W) shape; where the
    spikes are also returned (flat) the Output returns the population's spikes flat
    (``tests/test_known_gaps14.py``; it had been refused in one line)."""
    _, x, g = deploys_like_snntorch(FlatCurrents(), (2, 8, 8), T)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    lif1 = comp.folded_graph.node("lif1")
    assert comp.folded_graph.infer_shapes()["lif1"] == (3, 6, 6)
    assert lif1.threshold.shape == (3, 6, 6)
    assert np.array_equal(lif1.threshold.reshape(-1), torch.linspace(0.5, 1.5, 108).numpy())
    deploys_like_snntorch(FlatCurrents(returned=True), (2, 8, 8), T)
