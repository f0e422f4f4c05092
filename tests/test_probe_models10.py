"""Public snnTorch models in the forms their authors wrote, none covered by another test:
loops over the input's own time axis (``for t in range(x.size(0))``, ``range(x.shape[1])``,
``if x.dim() < 5``, ``for x_t in x``, after ``x = x.float()``), star-unpacking of a neuron's
outputs (``spk, *_ = net(x)``), the input concatenated with spikes inside the loop
(``torch.cat([x, spk], 1)``), a first state made with the input's sizes (``torch.zeros((batch,
n), device=x.device)``, ``torch.zeros_like(fc(x))``), values of the last step only, and norms
after a max pool or read through a concatenation beside spikes. Each accepted model: the
float target is the module's own snnTorch forward bit for bit (a forward that reads the input
by the step run on the frame repeated along its time axis), and the loihi2-sim lowering (fast
engine == reference engine) follows the folded float graph; each refused one is refused in
one line naming the problem and the fix.
"""

import numpy as np
import pytest
import snntorch as snn
import torch
from helpers.snn import (assert_sim_follows, deploys_like_snntorch, loop_deploys,
                         refused_at_trace, same_as_snntorch)
from public_zoo.common import reset_neurons, scale_weights
from snntorch import surrogate, utils
from torch import nn

import nircompile
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.passes.pipelines import compile_graph

T = 5


def _deploys(model, shape, layout="loop", gain=3.0, min_agreement=0.95):
    """Float target == snnTorch bit for bit on every output; the simulator follows the
    folded float graph. Returns the traced graph."""
    return loop_deploys(model, shape, T, layout, gain, min_agreement)


def _refused(model, shape, *match):
    return refused_at_trace(model, shape, *match)


# --- loops over the input's own time axis -------------------------------------------------

class EMGTimeMajor(nn.Module):
    """VShreya-git/STMInnovationFair2026 EMG-SNN-Prosthetic/SNN_Training/snn_model.py: a
    two-layer MLP over time-major EMG features, ``for t in range(x.size(0))`` reading
    ``fc1(x[t])``, returning the stacked output spikes (32 hidden, 2 classes; 8 features
    here)."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(8, 32), snn.Leaky(beta=0.95, threshold=0.5)
        self.fc2, self.lif2 = nn.Linear(32, 2), snn.Leaky(beta=0.95, threshold=0.5)

    def forward(self, x):
        mem1, mem2, rec = self.lif1.init_leaky(), self.lif2.init_leaky(), []
        for t in range(x.size(0)):
            spk1, mem1 = self.lif1(self.fc1(x[t]), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return torch.stack(rec)


class SHDSequential(nn.Module):
    """An SHD MLP in ``nn.Sequential`` with ``init_hidden=True`` Leakys (learn_beta, atan
    surrogate, output=True last), reset by ``utils.reset(self.net)``, looping ``for step in
    range(data.size(1))`` over batch-first ``data[:, step, :]`` and returning the stacked
    spikes and membranes (a public snnTorch SHD script, 140 -> 256 -> 256 -> 20; the code
    index that found it names no repository; 20 -> 24 -> 24 -> 6 here)."""

    def __init__(self):
        super().__init__()
        kw = dict(beta=0.9, spike_grad=surrogate.atan(), init_hidden=True, learn_beta=True,
                  threshold=0.5)
        self.net = nn.Sequential(nn.Linear(20, 24), snn.Leaky(**kw), nn.Linear(24, 24),
                                 snn.Leaky(**kw), nn.Linear(24, 6),
                                 snn.Leaky(output=True, **kw))

    def forward(self, data):
        spk_rec, mem_rec = [], []
        utils.reset(self.net)
        for step in range(data.size(1)):
            spk, mem = self.net(data[:, step, :])
            spk_rec.append(spk)
            mem_rec.append(mem)
        return torch.stack(spk_rec), torch.stack(mem_rec)


def _pilot_leaky(width, **kw):
    return snn.Leaky(beta=torch.ones(width) * 0.5, threshold=torch.ones(width) * 0.5,
                     learn_beta=True, learn_threshold=True, init_hidden=True,
                     spike_grad=surrogate.fast_sigmoid(slope=25), **kw)


class SpikingPilotNet(nn.Module):
    """The snnTorch PilotNet of a steering-regression study (``SNNDrivingNet._build_pilotnet``
    of a public pytorch-lightning/optuna script; the code index names no repository): a
    ``1 x 66 x 200`` frame, 5 x 5 stride-2 convolutions, each Leaky with ``beta`` and
    ``threshold`` tensors of the map's width (``torch.ones(98) * beta``, then 47: they
    broadcast over the last axis), a reset-free ``output=True`` Leaky readout; the forward
    adds a time axis where the data has none (``if x.dim() < 5: x = x.unsqueeze(1)``) and
    loops ``for step in range(x.size(1))`` over ``x[:, step, :, :, :]``. The first two of its
    five convolutions (fewer channels) and one Linear to the readout here; ``last``: it
    returns ``mem_out`` of the last step, as the source does."""

    def __init__(self, last=False):
        super().__init__()
        self.last = last
        self.net = nn.Sequential(
            nn.Conv2d(1, 6, 5, stride=2), _pilot_leaky(98), nn.Conv2d(6, 8, 5, stride=2),
            _pilot_leaky(47), nn.Flatten(), nn.Linear(8 * 14 * 47, 1),
            _pilot_leaky(1, reset_mechanism="none", output=True))

    def forward(self, x):
        utils.reset(self.net)
        rec = []
        if x.dim() < 5:
            x = x.unsqueeze(1)
        for step in range(x.size(1)):
            _, mem_out = self.net(x[:, step, :, :, :])
            rec.append(mem_out)
        return mem_out if self.last else torch.stack(rec)


@pytest.mark.parametrize("cls, shape, layout", [
    (EMGTimeMajor, (8,), "x[step]"), (SHDSequential, (20,), "x[:, step]"),
    (SpikingPilotNet, (1, 66, 200), "x[:, step]")])
def test_a_loop_over_the_input_time_axis_deploys(cls, shape, layout):
    """Before: refused ("torch.fx cannot trace the model's step (TypeError: 'InplaceProxy'
    object cannot be interpreted as an integer) ... loop over a fixed number of steps", and
    for PilotNet's rank test "symbolically traced variables cannot be used as inputs to
    control flow"). Now the input is traced as the sequence the forward reads (time-major,
    else batch-first), the loop reduced to its step, the run as long as its timesteps."""
    g = _deploys(cls(), shape, layout, gain=4.0 if cls is SpikingPilotNet else 3.0)
    assert g.meta["time_loop"]["time_index"] == layout
    assert g.meta["time_loop"]["steps"] is None


class EMGIterated(EMGTimeMajor):
    """The same model iterating over the time-major input itself (``for x_t in x``, and
    ``for t, x_t in enumerate(x)``), as sequence code often loops."""

    def __init__(self, enumerated=False):
        super().__init__()
        self.enumerated = enumerated

    def forward(self, x):
        mem1, mem2, rec = self.lif1.init_leaky(), self.lif2.init_leaky(), []
        for x_t in (x_t for _, x_t in enumerate(x)) if self.enumerated else x:
            spk1, mem1 = self.lif1(self.fc1(x_t), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return torch.stack(rec)


@pytest.mark.parametrize("enumerated", [False, True])
def test_a_loop_iterating_over_the_input_deploys(enumerated):
    """Before: refused ("torch.fx cannot trace the model's step (TraceError: Proxy object
    cannot be iterated ...)"); a time-major input iterates over its steps."""
    g = _deploys(EMGIterated(enumerated), (8,), "x[step]")
    assert g.meta["time_loop"]["time_index"] == "x[step]"


class LayerLists(nn.Module):
    """``LIFNet`` of a public snnTorch event-data benchmark (``nn.ModuleList`` of bias-free
    Linears and of Leakys, ``mems = [lif.init_leaky() for lif in self.lifs]`` updated by
    index, ``for t in range(x.shape[0])``, ``h = x[t]``; the code index names no
    repository). The source sums ``fc_out(h)`` over the steps (refused as an accumulator,
    test_probe_models9); here an output Leaky whose stacked spikes and membranes are
    returned. ``convert``: the input converted first (``x = x.float()`` / ``.to(device)``)."""

    def __init__(self, convert=None, sized=True):
        super().__init__()
        self.convert, self.sized = convert, sized
        self.fcs = nn.ModuleList(nn.Linear(a, b, bias=False) for a, b in ((20, 16), (16, 16)))
        self.lifs = nn.ModuleList(snn.Leaky(beta=0.9, threshold=0.5,
                                            spike_grad=surrogate.fast_sigmoid())
                                  for _ in range(2))
        self.fc_out, self.lif_out = nn.Linear(16, 6, bias=False), snn.Leaky(beta=0.9,
                                                                            threshold=0.5)

    def forward(self, x):
        if self.convert == "float":
            x = x.float()
        elif self.convert == "to":
            x = x.to(self.fc_out.weight.device).contiguous()
        mems = [lif.init_leaky() for lif in self.lifs]
        mem_out, spk_rec, mem_rec = self.lif_out.init_leaky(), [], []
        for t in range(x.shape[0]) if self.sized else range(T):
            h = x[t]
            for i, (fc, lif) in enumerate(zip(self.fcs, self.lifs)):
                h, mems[i] = lif(fc(h), mems[i])
            spk, mem_out = self.lif_out(self.fc_out(h), mem_out)
            spk_rec.append(spk)
            mem_rec.append(mem_out)
        return torch.stack(spk_rec), torch.stack(mem_rec)


@pytest.mark.parametrize("convert, sized", [(None, True), ("float", True), ("to", True),
                                            ("float", False)])
def test_layer_lists_over_a_converted_input_deploy(convert, sized):
    """``x = x.float()`` (or ``.to(device)``, ``.contiguous()``) before the loop reads
    ``x[t]``: before, refused in a fixed loop ("getitem_3 indexes float_1, a value computed
    in the forward, by the step ...") and as untraceable over ``x.shape[0]``; a conversion
    keeps every value where it is, so ``x.float()[t]`` is ``x[t].float()``."""
    _deploys(LayerLists(convert, sized), (20,), "x[step]")


class SpikingAutoencoder(nn.Module):
    """A public snnTorch spiking autoencoder (``MultilayerAE``; the code index names no
    repository): Linear encoder and decoder layers in ``nn.ModuleList``, one Leaky each,
    ``mems = [lif.init_leaky() for lif in self.lif_layers]`` updated by index, looping ``for
    t in range(x.size(2))`` over ``x[:, :, t]`` of ``[B, C, T]`` data and returning
    ``torch.stack(spk_out, dim=2)`` (``dim``; refused below). 16 -> 12 -> 8 -> 12 -> 16 here."""

    def __init__(self, dim=0):
        super().__init__()
        self.dim = dim
        sizes = [(16, 12), (12, 8), (8, 12), (12, 16)]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in sizes)
        self.lif_layers = nn.ModuleList(snn.Leaky(beta=0.9, threshold=0.5,
                                                  spike_grad=surrogate.atan())
                                        for _ in sizes)

    def forward(self, x):
        mems = [lif.init_leaky() for lif in self.lif_layers]
        spk_out = []
        for t in range(x.size(2)):
            out = x[:, :, t]
            for i in range(len(self.layers)):
                out, mems[i] = self.lif_layers[i](self.layers[i](out), mems[i])
            spk_out.append(out)
        return torch.stack(spk_out, dim=self.dim)


class LastAxisLoop(EMGTimeMajor):
    """NeuroBench's snnTorch wrapper loop (NeuroBench neurobench/models/snntorch_models.py
    ``SNNTorchModel.__call__``): ``for step in range(data.shape[-1])`` over
    ``data[..., step]``, the time axis last."""

    def forward(self, data):
        mem1, mem2, rec = self.lif1.init_leaky(), self.lif2.init_leaky(), []
        for step in range(data.shape[-1]):
            spk1, mem1 = self.lif1(self.fc1(data[..., step]), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return torch.stack(rec)


@pytest.mark.parametrize("model, shape, read", [
    (SpikingAutoencoder, (16,), "x[:, :, step]"), (LastAxisLoop, (8,), "x[..., step]")])
def test_a_loop_over_a_last_time_axis_deploys(model, shape, read):
    """Before: refused as untraceable (``range(x.size(2))``) and, in a fixed loop, as
    "getitem of step 1 has argument (slice(None, None, None), slice(None, None, None), 1)
    where step 0 has ... 0". Now ``[B, ..., T]`` data: the traced input is the frame
    without its last axis."""
    m = scale_weights(model(), 3.0, 0).eval()
    x = np.random.default_rng(0).random((2,) + shape).astype(np.float32)
    reset_neurons(m)
    with torch.no_grad():
        ref = m(torch.as_tensor(x)[..., None].repeat(1, 1, T)).numpy()
    g = trace(m, shape)
    assert g.meta["time_loop"]["time_index"] == read
    (got,) = run_float(g, x, T).outputs.values()
    assert ref.any() and np.array_equal(got.reshape(ref.shape), ref)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.95)
    res = nircompile.compile(model(), target="float", input_shape=list(shape), timesteps=T)
    assert any(f"reads {read} (time-last input)" in w for w in res.report["warnings"])


def test_the_autoencoder_stacking_along_its_time_axis_is_refused_in_one_line():
    _refused(SpikingAutoencoder(dim=2), (16,), "a stack along another axis than time; stack "
             "with dim=0")


def test_a_loop_over_the_input_time_axis_runs_the_given_timesteps():
    """Its length comes from the run (the forward's own length is the data's), and the report
    says that every step is fed the same frame."""
    res = nircompile.compile(EMGTimeMajor(), target="float", input_shape=[8], timesteps=7)
    assert res.report["timesteps"] == 7
    assert any("reads x[step] (time-major input)" in w for w in res.report["warnings"])
    assert not any("loops over" in w and "timesteps but the run takes" in w
                   for w in res.report["warnings"])


class LITimeMeanReadout(nn.Module):
    """A public snnTorch classifier ("LIF SNN classifier built on snntorch"; the code index
    names no repository): time-major ``(T, B, F)`` spikes, ``if spikes.dim() != 3: raise``,
    two Leakys and a leaky-integrator readout (``threshold=1e9, reset_mechanism="none"``),
    returning the time mean of the readout membranes."""

    def __init__(self):
        super().__init__()
        sg = surrogate.fast_sigmoid(slope=25)
        self.fc1, self.lif1 = nn.Linear(16, 12), snn.Leaky(beta=0.9, spike_grad=sg)
        self.fc2, self.lif2 = nn.Linear(12, 8), snn.Leaky(beta=0.9, spike_grad=sg)
        self.fc_out = nn.Linear(8, 4)
        self.li = snn.Leaky(beta=0.9, threshold=1e9, spike_grad=sg, reset_mechanism="none")

    def forward(self, spikes):
        if spikes.dim() != 3:
            raise ValueError("spikes must be (T, B, F)")
        m1, m2, mo, rec = self.lif1.init_leaky(), self.lif2.init_leaky(), \
            self.li.init_leaky(), []
        for t in range(spikes.size(0)):
            s1, m1 = self.lif1(self.fc1(spikes[t]), m1)
            s2, m2 = self.lif2(self.fc2(s1), m2)
            _, mo = self.li(self.fc_out(s2), mo)
            rec.append(mo)
        return torch.stack(rec, dim=0).mean(dim=0)


class WrongAxis(EMGTimeMajor):
    """A loop over ``x.size(0)`` that indexes ``x[:, t]``: no layout reads it consistently."""

    def forward(self, x):
        mem1, mem2, rec = self.lif1.init_leaky(), self.lif2.init_leaky(), []
        for t in range(x.size(0)):
            spk1, mem1 = self.lif1(self.fc1(x[:, t]), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return torch.stack(rec)


def test_loops_over_the_input_time_axis_with_no_deployed_form_are_refused_in_one_line():
    """A time mean of the readout is refused by what the loop returns (before: refused as
    untraceable control flow); PilotNet's last-step ``mem_out`` names that value (before:
    the same control-flow refusal); a loop that indexes another axis than it counts keeps
    the plain trace's refusal."""
    _refused(LITimeMeanReadout(), (16,), "found 'mean': computed from the stacked steps; "
             "return the stack itself")
    _refused(SpikingPilotNet(last=True), (1, 66, 200),
             "returns a value of its last step only", "return torch.stack of that value")
    _refused(WrongAxis(), (8,), "loop over a tensor's size")


# --- star-unpacking of a neuron's outputs --------------------------------------------------

class NMNISTStar(nn.Module):
    """An event-camera CSNN (a public snnTorch framework comparison, ``SNN_TORCH`` in
    ``learning/frameworks``; the code index names no repository): 2 x 34 x 34 N-MNIST
    frames, ``Conv2d(2, 12, 5) -> Leaky -> MaxPool2d(2) -> Conv2d(12, 32, 5) -> Leaky ->
    MaxPool2d(2) -> Flatten -> Linear(800, 10) -> Leaky(output=True)`` in ``nn.Sequential``
    (the source's commented-out Leaky form; its ``snn.Alpha`` is refused by name),
    ``utils.reset(self.net)``, then ``for step in range(data.size(0)): spk_out, *_ =
    self.net(data[step])``."""

    def __init__(self, neuron=snn.Leaky, sized=True):
        super().__init__()
        self.sized = sized
        kw = dict(alpha=0.95, beta=0.85) if neuron is snn.Alpha else dict(beta=0.85)

        def lif(**more):
            return neuron(spike_grad=surrogate.atan(), init_hidden=True, **kw, **more)
        self.net = nn.Sequential(nn.Conv2d(2, 12, 5), lif(), nn.MaxPool2d(2),
                                 nn.Conv2d(12, 32, 5), lif(), nn.MaxPool2d(2), nn.Flatten(),
                                 nn.Linear(32 * 5 * 5, 10), lif(output=True))

    def forward(self, data):
        rec = []
        utils.reset(self.net)
        for step in range(data.size(0)) if self.sized else range(T):
            spk_out, *_ = self.net(data[step])
            rec.append(spk_out)
        return torch.stack(rec)


class SynapticStar(nn.Module):
    """``spk1, *state = lif1(cur, syn1, mem1); syn1, mem1 = state`` (snn.Synaptic's three
    outputs star-unpacked), then the plain three-name form."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(16, 12), snn.Synaptic(alpha=0.8, beta=0.9)
        self.fc2, self.lif2 = nn.Linear(12, 4), snn.Synaptic(alpha=0.7, beta=0.9)

    def forward(self, x):
        syn1, mem1 = self.lif1.init_synaptic()
        syn2, mem2 = self.lif2.init_synaptic()
        rec = []
        for _ in range(T):
            spk1, *state = self.lif1(self.fc1(x), syn1, mem1)
            syn1, mem1 = state
            spk2, syn2, mem2 = self.lif2(self.fc2(spk1), syn2, mem2)
            rec.append(spk2)
        return torch.stack(rec)


@pytest.mark.parametrize("model, shape, layout", [
    (lambda: NMNISTStar(sized=False), (2, 34, 34), "x[step]"),
    (NMNISTStar, (2, 34, 34), "x[step]"), (SynapticStar, (16,), "loop")])
def test_star_unpacking_of_a_neuron_output_deploys(model, shape, layout):
    """Before: refused ("torch.fx cannot trace the model's step (TraceError: Proxy object
    cannot be iterated ...)"): torch.fx iterates a value only where it is unpacked into a
    fixed number of names; a neuron call returns as many values as its class says."""
    _deploys(model(), shape, layout)


def test_star_unpacking_reaches_the_refusal_of_the_neuron():
    """snn.Alpha (the source's own neuron) is now refused by name, not as untraceable."""
    _refused(NMNISTStar(snn.Alpha), (2, 34, 34), "snn.Alpha is a neuron with two synaptic "
             "currents", "use snn.Synaptic")


# --- the input beside spikes in the loop ---------------------------------------------------

class ECGSkip(nn.Module):
    """A public snnTorch ECG heartbeat classifier (``SkipLargeSNN`` in
    ``experiments/gen2_combined.py``; the code index names no repository): 17 features,
    ``fc1`` computed once before the loop (with dropout), two ``RLeaky(learn_beta=True,
    learn_threshold=True)`` layers of 48 and 24 neurons, each next layer reading the raw
    features beside the spikes (``fc2(torch.cat([x, s1], 1))``), 5 classes, returning three
    stacks. ``norm``: the source's ``nn.BatchNorm1d`` of the input features first."""

    def __init__(self, norm=False):
        super().__init__()
        self.bn = nn.BatchNorm1d(17) if norm else nn.Identity()
        self.fc1, self.drop1 = nn.Linear(17, 48), nn.Dropout(0.1)
        self.rlif1 = snn.RLeaky(beta=0.9, linear_features=48, learn_beta=True,
                                learn_threshold=True)
        self.fc2, self.drop2 = nn.Linear(17 + 48, 24), nn.Dropout(0.1)
        self.rlif2 = snn.RLeaky(beta=0.9, linear_features=24, learn_beta=True,
                                learn_threshold=True)
        self.fc3 = nn.Linear(17 + 24, 5)
        self.lif_out = snn.Leaky(beta=0.9, learn_beta=True, learn_threshold=True)

    def forward(self, x, num_steps=T):
        s1, m1 = self.rlif1.init_rleaky()
        s2, m2 = self.rlif2.init_rleaky()
        mo = self.lif_out.init_leaky()
        out_rec, mem_rec, s1_rec = [], [], []
        x = self.bn(x)
        cur1 = self.drop1(self.fc1(x))
        for _ in range(num_steps):
            s1, m1 = self.rlif1(cur1, s1, m1)
            s1_rec.append(s1)
            s2, m2 = self.rlif2(self.drop2(self.fc2(torch.cat([x, s1], 1))), s2, m2)
            so, mo = self.lif_out(self.fc3(torch.cat([x, s2], 1)), mo)
            out_rec.append(so)
            mem_rec.append(mo)
        return torch.stack(out_rec), torch.stack(mem_rec), torch.stack(s1_rec)


def test_a_loop_concatenating_the_input_with_spikes_deploys():
    """Before: refused, falsely ("the forward loops over time but cat_2 of step 1 has
    argument [model_bn, getitem_6] where step 0 has [model_bn, getitem]"): the loop check
    compared the traced values inside a list by name, not as each step's copy."""
    _deploys(ECGSkip(), (17,))


def _trained(norm, seed=3):
    """Running statistics and affine parameters away from the identity."""
    gen = torch.Generator().manual_seed(seed)
    n = norm.num_features
    norm.running_mean.copy_(torch.rand(n, generator=gen) * 0.2)
    norm.running_var.copy_(torch.rand(n, generator=gen) + 0.5)
    norm.weight.data.copy_(torch.rand(n, generator=gen) + 0.5)
    norm.bias.data.copy_(torch.rand(n, generator=gen) * 0.2 - 0.1)
    return norm


class ECGSkipSteps(ECGSkip):
    """The source's own signature: ``forward(self, x, num_steps)`` (no default)."""

    def forward(self, x, num_steps):
        return super().forward(x, num_steps)


def test_a_forward_requiring_a_number_of_steps_is_refused_naming_the_argument():
    """Before: "torch.fx cannot trace the model's step (TypeError: ... missing 1 required
    positional argument: 'num_steps'); one timestep must be free of data-dependent Python
    control flow" (not the problem). With a default it deploys (above)."""
    _refused(ECGSkipSteps(), (17,), "the model's forward takes num_steps besides the input",
             "give it a default (e.g. num_steps=25) or add a step(self, x) method")


def test_the_input_norm_read_beside_spikes_folds():
    """The source's input BatchNorm1d, read by ``fc1`` directly and by ``fc2`` / ``fc3``
    through ``torch.cat([x, s], 1)``. Before: refused ("bn (BatchNorm2d) follows input
    (Input), not a synapse, and is read by cat (Concat) ..."); now folded into the columns of
    the concatenation that carry it (the others kept), the folded graph spiking as the traced
    one, and deployed."""
    model = ECGSkip(norm=True)
    _trained(model.bn)
    g = _deploys(model, (17,))
    x = np.random.default_rng(0).random((2, 17)).astype(np.float32)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert not comp.folded_graph.of_type(type(g.node("bn")))
    a, b = run_float(g, x, T).spikes, run_float(comp.folded_graph, x, T).spikes
    for n in ("rlif1", "rlif2", "lif_out"):
        assert a[n].any() and (a[n] == b[n].reshape(a[n].shape)).mean() > 0.995, n


class NormBesideSpikes(nn.Module):
    """A normed input map concatenated with a conv layer's spikes, read by a padded conv."""

    def __init__(self):
        super().__init__()
        self.bn = _trained(nn.BatchNorm2d(2))
        self.conv1, self.lif1 = nn.Conv2d(2, 4, 3, padding=1), _conv_leaky()
        self.conv2, self.lif2 = nn.Conv2d(6, 4, 3, padding=1), _conv_leaky()

    def forward(self, x):
        return self.lif2(self.conv2(torch.cat([self.bn(x), self.lif1(self.conv1(x))], 1)))


def test_an_input_norm_through_a_concat_into_a_padded_conv_deploys():
    """Refused before (``bn (BatchNorm2d) after input (Input) is read by conv2 through cat
    (Concat), a convolution with zero padding``): the norm's shift through the padded conv
    is one value per output position, the per-neuron bias of ``lif2`` (found by
    ``tests/test_torch_fuzz.py``, ``tests/test_probe_models14.py``); the folded graph is
    the traced one up to float rounding."""
    model = NormBesideSpikes().eval()
    x, g = _loop_traced_frame(model)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    lifs = g.lif_names()
    traced, folded = run_float(g, x, T, lifs), run_float(comp.folded_graph, x, T, lifs)
    for n in lifs:
        want = traced.mems[n]
        assert np.array_equal(traced.spikes[n], folded.spikes[n].reshape(want.shape)), n
        np.testing.assert_allclose(folded.mems[n].reshape(want.shape), want, atol=1e-5)
    assert_sim_follows(comp.graph, x, T, folded.spikes, 0.95)


def _loop_traced_frame(model):
    """``(x, graph)``: ``model`` (its weights scaled up so that both layers fire) traced,
    its float target equal to snnTorch's forward bit for bit on a seeded U[0, 1) batch."""
    from public_zoo.runner import snntorch_outputs
    model = scale_weights(model, 6.0, 0)
    x = np.random.default_rng(0).random((2, 2, 8, 8)).astype(np.float32)
    g = trace(model, (2, 8, 8))
    ref = snntorch_outputs(model, x, T)
    got = list(run_float(g, x, T).outputs.values())
    assert all(np.array_equal(a.reshape(b.shape), b) for a, b in zip(got, ref))
    return x, g


# --- a first state made with the input's sizes --------------------------------------------

class RecurrentPolicy(nn.Module):
    """A recurrent spiking policy (``RecurrentSpikingPolicy``, a public snnTorch agent; the
    code index names no repository): ``batch, seq, _ = x.shape``, the RLeaky's first spikes
    and membrane ``torch.zeros((batch, n), device=x.device)``, ``for t in range(seq)`` over
    ``x[:, t, :]``. The source applies ``torch.relu`` to the current and stacks with
    ``dim=1`` (both refused below); here the deployable form."""

    def __init__(self, relu=False, dim=0):
        super().__init__()
        self.relu, self.dim = relu, dim
        self.enc = nn.Linear(12, 16)
        self.lif = snn.RLeaky(beta=0.95, linear_features=16, threshold=0.5)

    def forward(self, x):
        batch, seq, _ = x.shape
        spk = torch.zeros((batch, self.enc.out_features), device=x.device)
        mem = torch.zeros((batch, self.enc.out_features), device=x.device)
        rec = []
        for t in range(seq):
            cur = self.enc(x[:, t, :])
            spk, mem = self.lif(torch.relu(cur) if self.relu else cur, spk, mem)
            rec.append(spk)
        return torch.stack(rec, dim=self.dim)


class ZerosLike(nn.Module):
    """``mem = torch.zeros_like(self.fc(x))`` before a fixed loop."""

    def __init__(self):
        super().__init__()
        self.fc, self.lif = nn.Linear(12, 16), snn.Leaky(beta=0.9, threshold=0.5)

    def forward(self, x):
        mem, rec = torch.zeros_like(self.fc(x)), []
        for _ in range(T):
            spk, mem = self.lif(self.fc(x), mem)
            rec.append(spk)
        return torch.stack(rec)


@pytest.mark.parametrize("model, shape, layout", [
    (RecurrentPolicy, (12,), "x[:, step]"), (ZerosLike, (12,), "loop")])
def test_a_zero_first_state_made_with_the_input_sizes_deploys(model, shape, layout):
    """Before: refused ("step 1 has 6 operations and step 0 has 11: the steps differ"): what
    computes the first step's zero state (its sizes, the zeros) was counted as part of step
    0; it is the start, checked to be zero."""
    _deploys(model(), shape, layout)


def test_the_policy_forms_with_no_deployed_form_are_refused_in_one_line():
    _refused(RecurrentPolicy(dim=1), (12,), "a stack along another axis than time")
    _refused(RecurrentPolicy(relu=True), (12,), "relu")


# --- values of the last step only ----------------------------------------------------------

def _conv_leaky(**kw):
    return snn.Leaky(beta=0.8, spike_grad=surrogate.atan(), init_hidden=True,
                     learn_beta=True, learn_threshold=True, **kw)


class SigmoidOfLastMembrane(nn.Module):
    """A public snnTorch binary classifier (``BaseFunction`` / ``Conv3Full2BatchNorm``; the
    code index names no repository): a list of ``nn.Sequential`` stages, each reset by
    ``utils.reset`` before a loop over ``data[step]``, the last stage a reset-free
    ``output=True`` Leaky, returning ``torch.cat([1 - p, p], 1)`` with ``p =
    torch.sigmoid(mem - 0.5)`` of the last step's membrane. (Its convolutional stages are
    ``conv -> MaxPool2d -> BatchNorm2d -> Leaky``; a Linear stage here.)"""

    def __init__(self):
        super().__init__()
        self.stage1 = nn.Sequential(nn.Linear(16, 12), nn.BatchNorm1d(12), _conv_leaky(),
                                    nn.Dropout(0.4))
        self.output = nn.Sequential(nn.Linear(12, 1),
                                    _conv_leaky(output=True, reset_mechanism="none"))
        self.network_lst = [self.stage1, self.output]

    def forward(self, data):
        for net in self.network_lst:
            utils.reset(net)
        for step in range(T):
            d = self.stage1(data[step])
            d, mem = self.output(d)
        p = torch.sigmoid(mem - 0.5)
        return torch.cat([1 - p, p], dim=1)


class ListOfSteps(EMGTimeMajor):
    """A fixed loop returning the Python list of per-step spikes (no ``torch.stack``)."""

    def forward(self, x):
        mem1, mem2, rec = self.lif1.init_leaky(), self.lif2.init_leaky(), []
        for _ in range(T):
            spk1, mem1 = self.lif1(self.fc1(x), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return rec


def test_the_list_of_per_step_values_is_refused_naming_the_stack():
    """Before: refused as "does not return torch.stack(..., dim=0) ...; found 'getitem_2'"
    (the first item read as one output of K)."""
    _refused(ListOfSteps(), (8,), "returns the 5 per-step values themselves (a list",
             "return torch.stack(spk_rec)")


class JoinedSteps(EMGTimeMajor):
    """The per-step output spikes joined after a fixed loop: ``torch.cat`` of each step's
    ``spk.unsqueeze(0)`` (a stack along a new first axis), or ``how``: ``torch.cat(rec)``
    (the batch axis), or written into ``rec = torch.zeros(T, 2, 2)`` by ``rec[t] = spk``."""

    def __init__(self, how="unsqueeze"):
        super().__init__()
        self.how = how

    def forward(self, x):
        mem1, mem2, rec = self.lif1.init_leaky(), self.lif2.init_leaky(), []
        if self.how == "preallocated":
            rec = torch.zeros(T, 2, 2)
        for t in range(T):
            spk1, mem1 = self.lif1(self.fc1(x), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            if self.how == "preallocated":
                rec[t] = spk2
            else:
                rec.append(spk2.unsqueeze(0) if self.how == "unsqueeze" else spk2)
        return rec if self.how == "preallocated" else torch.cat(rec, 0)


def test_steps_joined_by_cat_along_a_new_axis_deploy():
    """Before: refused ("does not return torch.stack(..., dim=0) ...; found 'cat'"):
    ``torch.cat([s.unsqueeze(0) for s in rec])`` is ``torch.stack(rec)``."""
    _deploys(JoinedSteps(), (8,))


def test_steps_joined_along_the_batch_or_written_into_a_tensor_are_refused_in_one_line():
    """``torch.cat(rec)`` now names what it joins; ``rec[t] = spk`` into a tensor made
    before the loop was refused as "setitem_1 of step 1 has argument 1 where step 0 has
    0"."""
    _refused(JoinedSteps("batch"), (8,), "torch.cat joins the steps along an axis they have",
             "return torch.stack(rec)")
    _refused(JoinedSteps("preallocated"), (8,), "writes each step into a tensor made before "
             "the loop (rec[step] = spk); append the steps' values to a list")


class DictOfStacks(RecurrentPolicy):
    """The policy's dict result (``{"action_logits": ..., "size_logits": ...}``) as a loop
    gives it: a dict of stacked per-step values."""

    def __init__(self):
        super().__init__()
        self.head = nn.Linear(16, 4)
        self.out = snn.Leaky(beta=0.9, threshold=0.5)

    def forward(self, x):
        batch, seq, _ = x.shape
        spk = torch.zeros((batch, 16), device=x.device)
        mem = torch.zeros((batch, 16), device=x.device)
        mem_out, spk_rec, mem_rec = self.out.init_leaky(), [], []
        for t in range(seq):
            spk, mem = self.lif(self.enc(x[:, t, :]), spk, mem)
            so, mem_out = self.out(self.head(spk), mem_out)
            spk_rec.append(so)
            mem_rec.append(mem_out)
        return {"spikes": torch.stack(spk_rec), "membranes": torch.stack(mem_rec)}


def test_a_loop_returning_a_dict_of_stacks_deploys():
    """Before: refused ("does not return torch.stack(..., dim=0) ...; found {'spikes':
    stack, ...}") where a one-step forward's dict was taken."""
    model = scale_weights(DictOfStacks(), 3.0, 0).eval()
    x = np.random.default_rng(0).random((2, 12)).astype(np.float32)
    reset_neurons(model)
    with torch.no_grad():
        ref = model(torch.as_tensor(x)[:, None].repeat(1, T, 1))
    g = trace(model, (12,))
    assert g.output_names() == ["output.spikes", "output.membranes"]
    got = run_float(g, x, T).outputs
    for name, key in zip(g.output_names(), ref):
        want = ref[key].numpy()
        assert want.any() and np.array_equal(got[name].reshape(want.shape), want)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.95)


def test_a_value_computed_from_the_last_step_is_refused_naming_it():
    """Before: refused as "step 4 has 30 operations and step 0 has 26: the steps differ"
    (the operations after the loop counted in the last step)."""
    _refused(SigmoidOfLastMembrane(), (16,), "returns a value of its last step only (sub, "
             "sigmoid", "return torch.stack of that value at every step")


# --- forms that already deploy (coverage of their sources) ---------------------------------

class RecurrentClassifier(nn.Module):
    """A public snnTorch recurrent classifier head (``RecurrentClassifier``; the code index
    names no repository): ``Linear -> RLeaky -> Linear -> RLeaky(V=1)``, both passed back
    their spikes and membranes, returning the stacked spikes and membranes."""

    def __init__(self):
        super().__init__()
        self.fc1, self.rlif1 = nn.Linear(32, 24), snn.RLeaky(beta=0.9, linear_features=24)
        self.fc2, self.rlif2 = nn.Linear(24, 6), snn.RLeaky(beta=0.9, linear_features=6, V=1)

    def forward(self, x):
        spk1, mem1 = self.rlif1.init_rleaky()
        spk2, mem2 = self.rlif2.init_rleaky()
        spk_rec, mem_rec = [], []
        for _ in range(T):
            spk1, mem1 = self.rlif1(self.fc1(x), spk1, mem1)
            spk2, mem2 = self.rlif2(self.fc2(spk1), spk2, mem2)
            spk_rec.append(spk2)
            mem_rec.append(mem2)
        return torch.stack(spk_rec, dim=0), torch.stack(mem_rec, dim=0)


class SynapticReadout(nn.Module):
    """A Synaptic network with a reset-free ``Synaptic(learn_alpha=True, learn_beta=True,
    reset_mechanism="none")`` readout (a public snnTorch script; the code index names no
    repository), recording the hidden spikes and the readout membrane."""

    def __init__(self):
        super().__init__()
        self.i2r = nn.Linear(16, 12)
        self.r = snn.Synaptic(alpha=0.8, beta=0.9, learn_alpha=True, learn_beta=True)
        self.r2o = nn.Linear(12, 3)
        self.o = snn.Synaptic(alpha=0.8, beta=0.9, learn_alpha=True, learn_beta=True,
                              reset_mechanism="none")

    def forward(self, x):
        syn1, mem1 = self.r.init_synaptic()
        syn2, mem2 = self.o.init_synaptic()
        spk_rec, mem_rec = [], []
        for _ in range(T):
            spk1, syn1, mem1 = self.r(self.i2r(x), syn1, mem1)
            _, syn2, mem2 = self.o(self.r2o(spk1), syn2, mem2)
            spk_rec.append(spk1)
            mem_rec.append(mem2)
        return torch.stack(spk_rec, dim=0), torch.stack(mem_rec, dim=0)


@pytest.mark.parametrize("cls, shape", [(RecurrentClassifier, (32,)),
                                        (SynapticReadout, (16,))])
def test_recurrent_and_synaptic_readout_heads_deploy(cls, shape):
    _deploys(cls(), shape)


class MiniNet(nn.Module):
    """The same study's ``mininet`` (``_build_mininet``): strided convolutions, each Leaky
    then ``MaxPool2d(2)`` of its spikes, ``AdaptiveAvgPool2d((1, 1))``, a reset-free
    ``output=True`` Leaky readout; its step returns the readout's membrane."""

    def __init__(self):
        super().__init__()

        def lif(**kw):
            return snn.Leaky(beta=0.5, threshold=0.5, learn_beta=True, init_hidden=True,
                             spike_grad=surrogate.fast_sigmoid(slope=25), **kw)
        self.net = nn.Sequential(
            nn.Conv2d(1, 8, 5, stride=2), lif(), nn.MaxPool2d(2),
            nn.Conv2d(8, 16, 3, stride=2), lif(), nn.MaxPool2d(2),
            nn.Conv2d(16, 16, 3, stride=2), lif(), nn.AdaptiveAvgPool2d((1, 1)), nn.Flatten(),
            nn.Linear(16, 8), lif(), nn.Linear(8, 1), lif(output=True, reset_mechanism="none"))

    def forward(self, x):
        return self.net(x)[1]


def test_a_strided_cnn_with_a_reset_free_readout_deploys():
    deploys_like_snntorch(MiniNet(), (1, 66, 200), T, 0.95)


def test_a_reset_free_neuron_whose_spikes_are_read_is_refused_in_one_line():
    """MiniNet's step returning the readout's ``(spk, mem)`` pair as the Sequential gives it:
    the spikes of a reset-free neuron have no deployed form (named with the fix)."""

    class Both(MiniNet):
        def forward(self, x):
            return self.net(x)

    g = trace(Both().eval(), (1, 66, 200))
    x = np.random.default_rng(0).random((2, 1, 66, 200)).astype(np.float32)
    with pytest.raises(UserError, match=r"reset_mechanism='none' and its spikes are read") as e:
        compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert "\n" not in str(e.value)


# --- a norm after a max pool ----------------------------------------------------------------

class PoolThenNorm(nn.Module):
    """The convolutional stages of the same classifier (``Conv3Full2BatchNorm``):
    ``Conv2d(5, padding=2) -> MaxPool2d(2) -> BatchNorm2d -> Leaky -> Dropout2d``, the last
    stage ending in ``AdaptiveMaxPool2d((1, 1))``, then ``Flatten -> Linear -> BatchNorm1d ->
    Leaky`` and a Linear readout Leaky (2 x 32 x 32 frames, 8 and 16 channels here), with
    trained-looking norms (positive scales unless ``negative``)."""

    def __init__(self, negative=False):
        super().__init__()
        self.s1 = nn.Sequential(nn.Conv2d(2, 8, 5, padding=2), nn.MaxPool2d(2),
                                nn.BatchNorm2d(8), _conv_leaky(), nn.Dropout2d(0.4))
        self.s2 = nn.Sequential(nn.Conv2d(8, 16, 5, padding=2), nn.MaxPool2d(2),
                                nn.BatchNorm2d(16), _conv_leaky(), nn.AdaptiveMaxPool2d((1, 1)))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(16, 12), nn.BatchNorm1d(12),
                                  _conv_leaky(), nn.Linear(12, 3), _conv_leaky())
        for k, m in enumerate(m for m in self.modules()
                              if isinstance(m, (nn.BatchNorm2d, nn.BatchNorm1d))):
            _trained(m, seed=3 + k)
        if negative:
            self.s1[2].weight.data[1] = -0.5

    def forward(self, x):
        return self.head(self.s2(self.s1(x)))


def test_a_norm_after_a_max_pool_folds_where_its_scale_is_positive():
    """Before: refused ("s1.2 (BatchNorm2d) follows s1.1 (MaxPool2d); only a norm right after
    a Conv2d ..."). A per-channel ``A z + B`` with ``A >= 0`` commutes with the max (float
    rounding is monotone), so the norm folds into the conv before the pool; the graph then
    meets the rule for a max of currents (named, with its option), and with
    ``--maxpool-currents after-neuron`` it deploys (the simulator follows the folded graph)."""
    from nircompile.passes.fold import FoldBatchNorm
    model, x, g = same_as_snntorch(
        PoolThenNorm(), (2, 32, 32), T, any_spikes=True)
    folded, _ = FoldBatchNorm()(g.copy())
    assert not folded.of_type(type(g.node("s1.2")))
    a, b = run_float(g, x, T).spikes, run_float(folded, x, T).spikes
    for n in a:
        assert a[n].any() and (a[n] == b[n].reshape(a[n].shape)).mean() > 0.995, n
    with pytest.raises(UserError, match=r"s1.1 \(MaxPool2d\) reads s1.0, a synaptic current.*"
                                        r"--maxpool-currents after-neuron"):
        compile_graph(g, calib=None, x_default=x, timesteps=T)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T,
                         maxpool_currents="after-neuron")
    want = run_float(comp.folded_graph, x, T).spikes
    assert_sim_follows(comp.graph, x, T, want, 0.95)


def test_a_norm_after_a_max_pool_with_a_negative_scale_is_refused_in_one_line():
    model = PoolThenNorm(negative=True).eval()
    g = trace(model, (2, 32, 32))
    x = np.random.default_rng(0).random((2, 2, 32, 32)).astype(np.float32)
    with pytest.raises(UserError, match=r"s1.2 \(BatchNorm2d\) follows s1.1 \(MaxPool2d\) "
                                        r"with a negative scale .* channel\(s\) 1: .* move the "
                                        r"norm before the pool") as e:
        compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert "\n" not in str(e.value)
