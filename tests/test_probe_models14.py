"""What the snnTorch fuzzer (``tests/test_torch_fuzz.py``) found, one regression each.

Each accepted model: the float target is the module's own snnTorch forward bit for bit, and
the loihi2-sim lowering (fast engine == reference engine) follows the folded float graph
(``helpers.snn.deploys_like_snntorch`` / ``loop_deploys``); each refused one is refused in
one line naming the problem and the fix. The models are the fuzzer's shapes, cut down to
the form that failed.
"""

import numpy as np
import pytest
import snntorch as snn
import torch
import torch.nn.functional as F
from helpers.snn import (deploys_like_snntorch, loop_deploys, refused_at_compile,
                         refused_at_trace, same_as_snntorch)
from torch import nn

from nircompile.executor import run_float
from nircompile.ir import AdaptiveAvgPool2d, Linear
from nircompile.passes.pipelines import compile_graph

T = 5


def _lk(**kw):
    kw.setdefault("threshold", 0.5)
    return snn.Leaky(beta=kw.pop("beta", 0.9), init_hidden=True, **kw)


# --- an adaptive average pool that does not tile its input, read by a neuron -----------------

class AdaptivePools(nn.Module):
    """``AdaptiveAvgPool2d(3)`` of a 5 x 5 map of spikes (windows of 2 and 3 rows that
    overlap) read by a Leaky, then ``AdaptiveAvgPool2d(2)`` of a convolution's current (with
    or without its bias) read by a Leaky."""

    def __init__(self, bias=True):
        super().__init__()
        self.conv1, self.lif1 = nn.Conv2d(2, 3, 3, padding=1), _lk()
        self.pool, self.lif2 = nn.AdaptiveAvgPool2d(3), _lk()
        self.conv2 = nn.Conv2d(3, 3, 3, padding=1, bias=bias)
        self.ap2, self.lif3 = nn.AdaptiveAvgPool2d(2), _lk()

    def forward(self, x):
        s2 = self.lif2(self.pool(self.lif1(self.conv1(x))))
        return self.lif3(self.ap2(self.conv2(s2)))


def test_non_tiling_adaptive_average_pools_read_by_neurons_deploy():
    """Refused before (``pool (AdaptiveAvgPool2d): not allowed in the lowered graph``, and
    with the conv's bias ``conv2 (Conv2d) with a bias feeds ap2``): a linear map between two
    populations, so one dense synapse group (``compose-dense``), exact."""
    for bias in (True, False):
        _, x, g = deploys_like_snntorch(AdaptivePools(bias), (2, 5, 5), T)
        assert len(g.of_type(AdaptiveAvgPool2d)) == 2


def test_non_tiling_adaptive_average_pools_export_to_nir():
    """The NIR export (no adaptive pool in NIR) writes each as the dense Linear of its chain
    (refused before: ``cannot export pool (AdaptiveAvgPool2d)``); the file reads back
    equal to the folded float graph (``public_zoo.runner``'s nir check)."""
    from public_zoo import ZooCase
    from public_zoo.runner import run_case
    res = run_case(ZooCase("adaptive", AdaptivePools, "fuzz", (2, 5, 5), timesteps=T),
                   targets=("float", "nir"))
    assert res["float"][0] and res["nir"][0], res


# --- constant factors with no synapse on either side ---------------------------------------

class LapicqueAfterMaxPool(nn.Module):
    """``snn.Lapicque(R, C)`` reading ``MaxPool2d(2)`` of spikes: the Lapicque's input
    factors ``R``, ``1 / (R C)``, ``dt`` (three Scales in snnTorch's order) follow the max
    pool, which lowers to a relay population, not a synapse."""

    def __init__(self):
        super().__init__()
        self.conv1, self.lif1 = nn.Conv2d(2, 3, 3, padding=1), _lk()
        self.pool = nn.MaxPool2d(2)
        self.lif2 = snn.Lapicque(R=5.0, C=0.002, time_step=0.01, threshold=0.6,
                                 init_hidden=True)

    def forward(self, x):
        return self.lif2(self.pool(self.lif1(self.conv1(x))))


class ScaledInputAndSpikes(nn.Module):
    """``lif1(x * 0.75)`` (a factor of the graded input, no synapse between), a conv, and a
    Lapicque reading the spikes of the Leaky before it directly (its factors on spikes)."""

    def __init__(self):
        super().__init__()
        self.lif1 = _lk()
        self.conv, self.lif2 = nn.Conv2d(2, 3, 3, padding=1), _lk()
        self.lif3 = snn.Lapicque(R=5.0, C=0.002, time_step=0.01, threshold=0.6,
                                 init_hidden=True)

    def forward(self, x):
        return self.lif3(self.lif2(self.conv(self.lif1(x * 0.75))))


def test_lapicque_factors_after_a_max_pool_deploy():
    """Refused before (``lif2.in0 (a constant factor ... on pool) feeds lif2.in1 (Scale);
    it folds only into a Conv2d ...``): a factor of a factor is their product, and a
    scaled tensor a neuron reads with no synapse to fold into is a depthwise 1x1 synapse
    group of its own (as a scaled term of a sum already was)."""
    deploys_like_snntorch(LapicqueAfterMaxPool(), (2, 4, 4), T)


def test_a_neuron_reading_a_scaled_input_or_scaled_spikes_deploys():
    """Refused before (``mul (a constant factor ... on input) feeds lif1 (LIF)``)."""
    _, _, g = deploys_like_snntorch(ScaledInputAndSpikes(), (2, 4, 4), T, tune=False)
    assert not g.of_type(Linear)


# --- refusals that now name the problem ----------------------------------------------------

class AlphaLoop(nn.Module):
    """snnTorch's tutorial loop of an ``snn.Alpha``: ``spk, syn_exc, syn_inh, mem =
    lif(cur, syn_exc, syn_inh, mem)``."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(4, 3), snn.Alpha(alpha=0.9, beta=0.8)

    def forward(self, x):
        se, si, mem = self.lif1.init_alpha()
        rec = []
        for _ in range(T):
            spk, se, si, mem = self.lif1(self.fc1(x), se, si, mem)
            rec.append(spk)
        return torch.stack(rec, dim=0)


def test_an_alpha_neuron_in_a_time_loop_is_refused_by_name():
    """Refused before as ``the forward loops over time but model_lif1_1 of step 1 reads
    getitem_2 where step 0 reads model_lif1_syn_inh: a value carried between steps other
    than neuron state`` (the loop check did not know Alpha's three states)."""
    refused_at_trace(AlphaLoop(), (4,), "lif1: snn.Alpha", "use snn.Synaptic")


class CatOutput(nn.Module):
    """Returns ``torch.cat([spk2, spk1], dim=1)``: the spikes of two populations of one
    size, concatenated."""

    def __init__(self):
        super().__init__()
        self.conv1, self.lif1 = nn.Conv2d(2, 3, 3, padding=1), _lk()
        self.conv2, self.lif2 = nn.Conv2d(3, 2, 3, padding=1), _lk()

    def forward(self, x):
        s1 = self.lif1(self.conv1(x))
        return torch.cat([self.lif2(self.conv2(s1)), s1], dim=1)


def test_a_returned_concatenation_of_populations_is_refused_naming_the_fix():
    """The float target is snnTorch's; the lowering refused with a fix for a synapse
    reading a concatenation (``put one of them after the concat``), not for an output."""
    _, x, g = same_as_snntorch(CatOutput(), (2, 4, 4), T)
    refused_at_compile(g, x, T, "returns the concatenation", "separate outputs",
                       "lif2, lif1")


# --- a nearest upsampling read by a neuron -------------------------------------------------

class Upsampled(nn.Module):
    """``lif2(F.interpolate(conv2(spk1), scale_factor=2))`` with ``conv2`` of stride 2 (no
    transposed-conv form of the pair) or with ``conv2`` over ``torch.cat([spk1, spk0])`` (the
    concatenation is split into one group per source before the upsampling is composed), or
    ``lif2(F.interpolate(spk1, scale_factor=2))``: upsampled spikes with no synapse
    between."""

    def __init__(self, form):
        super().__init__()
        self.form = form
        self.conv0, self.lif0 = nn.Conv2d(1, 2, 3, padding=1), _lk()
        self.conv1, self.lif1 = nn.Conv2d(2, 3, 3, padding=1), _lk()
        cin = 5 if form == "cat" else 3
        stride = 2 if form == "stride" else 1
        self.conv2 = nn.Conv2d(cin, 2, 3, stride=stride, padding=1, bias=False)
        self.lif2 = _lk()

    def forward(self, x):
        s0 = self.lif0(self.conv0(x))
        s1 = self.lif1(self.conv1(s0))
        if self.form == "spikes":
            return self.lif2(F.interpolate(s1, scale_factor=2))
        if self.form == "cat":
            s1 = torch.cat([s1, s0], dim=1)
        return self.lif2(F.interpolate(self.conv2(s1), scale_factor=2))


@pytest.mark.parametrize("form", ["stride", "cat", "spikes"])
def test_a_nearest_upsampling_read_by_a_neuron_deploys(form):
    """Refused before: ``interpolate (nearest upsampling x(2, 2)) feeds lif2 (LIF) with no
    structured composite form`` (stride, spikes), ``conv2 (Conv2d) feeds interpolate
    (Upsample); after a split only a LIF (or an Add feeding one) may read a synapse``
    (cat). The chain from the spike source to the neuron is linear: one dense group where
    no structured form exists, and the upsampling of a sum is the sum of the upsamplings."""
    deploys_like_snntorch(Upsampled(form), (1, 4, 4), T)


# --- a BatchNorm1d of flattened spikes ------------------------------------------------------

class NormOfFlatSpikes(nn.Module):
    """``fc(bn(spk.view(spk.size(0), -1)))``: a ``BatchNorm1d`` of a conv layer's flattened
    spikes (of the flattened input: ``form="input"``; of the flattened concatenation of the
    spikes and the input: ``form="skip"``) read by a Linear."""

    def __init__(self, form="spikes"):
        super().__init__()
        self.form = form
        self.conv1, self.lif1 = nn.Conv2d(2, 3, 3, padding=1), _lk()
        n = {"input": 2, "spikes": 3, "skip": 5}[form] * 16
        self.bn, self.fc, self.lif2 = nn.BatchNorm1d(n), nn.Linear(n, 5), _lk()

    def forward(self, x):
        s = x if self.form == "input" else self.lif1(self.conv1(x))
        if self.form == "skip":     # a skip: the spikes beside the input, then flattened
            s = torch.cat([s, x], dim=1)
        return self.lif2(self.fc(self.bn(s.view(s.size(0), -1))))


@pytest.mark.parametrize("form", ["spikes", "input", "skip"])
def test_a_batchnorm1d_of_flattened_spikes_deploys(form):
    """Refused before: ``bn (BatchNorm2d) follows view (Flatten); only a norm right after a
    Conv2d, ... can be folded``; the flattening of spikes is still spikes, so the norm folds
    into the Linear reading it (``W diag(A)``, bias ``b + W B``), as a norm of a flat
    population already did."""
    deploys_like_snntorch(NormOfFlatSpikes(form), (2, 4, 4), T)


# --- a norm of spikes (or of the input) read by a zero-padded convolution -------------------

class NormThenPaddedConv(nn.Module):
    """``lif2(conv2(bn(spk1)))`` with ``conv2`` zero-padded (a pre-activation block; with
    ``form="input"`` the norm of the input frame, ``conv1(bn(x))``); ``form="lapicque"``:
    the neuron reading ``conv2`` is an ``snn.Lapicque`` (its input factors between)."""

    def __init__(self, form="spikes"):
        super().__init__()
        self.form = form
        self.bn0 = nn.BatchNorm2d(2)
        self.conv1, self.lif1 = nn.Conv2d(2, 3, 3, padding=1), _lk()
        self.bn = nn.BatchNorm2d(3)
        self.conv2 = nn.Conv2d(3, 2, 3, padding=1)
        self.lif2 = (snn.Lapicque(R=2.0, C=0.01, time_step=0.01, threshold=0.6,
                                  init_hidden=True) if form == "lapicque" else _lk())

    def forward(self, x):
        if self.form == "input":
            return self.lif1(self.conv1(self.bn0(x)))
        return self.lif2(self.conv2(self.bn(self.lif1(self.conv1(x)))))


@pytest.mark.parametrize("form", ["spikes", "input", "lapicque"])
def test_a_norm_read_by_a_zero_padded_conv_deploys(form):
    """Refused before: ``bn (BatchNorm2d) after lif1 (LIF) is read by conv2, a convolution
    with zero padding (1, 1): its border taps read zeros where the norm gives its shift ...,
    so no bias reproduces it``. No per-channel bias does, but the shift's contribution
    ``conv2(pad(B))`` is one value per output position: the neurons' per-neuron bias."""
    _, x, g = deploys_like_snntorch(NormThenPaddedConv(form), (2, 5, 5), T)
    folded = compile_graph(g, calib=None, x_default=x, timesteps=T).folded_graph
    lifs = g.lif_names()
    traced, after = run_float(g, x, T, lifs), run_float(folded, x, T, lifs)
    for n in lifs:       # the fold is the same function, up to float rounding
        want = traced.mems[n]
        assert np.array_equal(traced.spikes[n], after.spikes[n].reshape(want.shape)), n
        np.testing.assert_allclose(after.mems[n].reshape(want.shape), want, atol=1e-5)


# --- a nearest upsampling of an image of height 1 ------------------------------------------

class UpsampleHeightOne(nn.Module):
    """A stride-2 conv of a 4 x 6 frame (a ``(4, 1, 2)`` map: an image of height 1) upsampled
    by 2, ``F.interpolate(.., scale_factor=2)``, ``nn.Upsample(scale_factor=2)`` or
    ``F.interpolate(.., size=(2, 4))``, read by a Leaky."""

    def __init__(self, form):
        super().__init__()
        self.form = form
        self.conv1, self.lif1 = nn.Conv2d(3, 4, 3, stride=2), _lk(threshold=0.2)
        self.up = nn.Upsample(scale_factor=2)

    def forward(self, x):
        c = self.conv1(x)
        if self.form == "module":
            return self.lif1(self.up(c))
        if self.form == "size":
            return self.lif1(F.interpolate(c, size=(2, 4)))
        return self.lif1(F.interpolate(c, scale_factor=2))


@pytest.mark.parametrize("form", ["functional", "module", "size"])
def test_a_nearest_upsampling_of_an_image_of_height_one_is_exact(form):
    """Accepted and wrong before: the IR holds a 1-d signal as ``(C, 1, L)``, and a ``(C, 1,
    W)`` map was taken for one whatever its torch rank, so only its width was upsampled
    (the float target returned ``(4, 1, 4)`` spikes where snnTorch returns ``(4, 2, 4)``);
    the traced step's rank (4: an image) now decides, as it did for bilinear resampling."""
    _, _, g = deploys_like_snntorch(UpsampleHeightOne(form), (3, 4, 6), T)
    assert g.infer_shapes()["lif1"] == (4, 2, 4)


# --- a norm of the input in a loop over a batch-first sequence ------------------------------

class NormOfBatchFirstSteps(nn.Module):
    """``lif(fc(bn(x[:, step])))`` (``BatchNorm1d`` of a flat frame) or ``lif(conv(bn(x[:,
    step])))`` (``BatchNorm2d`` of an image), the tutorials' loop over a batch-first
    ``[B, T, ...]`` sequence."""

    def __init__(self, image):
        super().__init__()
        self.image = image
        self.bn = nn.BatchNorm2d(2) if image else nn.BatchNorm1d(5)
        self.syn = nn.Conv2d(2, 3, 3) if image else nn.Linear(5, 3)
        self.lif = snn.Leaky(beta=0.9, threshold=0.5)

    def forward(self, x):
        mem = self.lif.init_leaky()
        spk_rec, mem_rec = [], []
        for step in range(T):
            spk, mem = self.lif(self.syn(self.bn(x[:, step])), mem)
            spk_rec.append(spk)
            mem_rec.append(mem)
        return torch.stack(spk_rec), torch.stack(mem_rec)


@pytest.mark.parametrize("image", [False, True])
def test_a_norm_of_batch_first_steps_is_bit_exact(image):
    """Accepted and a last bit off before: ``x[:, step]`` of a batch of two is a strided
    view, which torch's ``batch_norm`` computes with another kernel than the contiguous
    frame the float target normed (membranes 1 ULP apart); each step now reads its view of
    the repeated frame, the model's own layout (``executor.step_inputs``)."""
    loop_deploys(NormOfBatchFirstSteps(image), (2, 4, 4) if image else (5,), T,
                 layout="x[:, step]")


class TimeMajorMLP(nn.Module):
    """The tutorials' MLP loop over a time-major ``[T, B, 7]`` sequence, ``fc1(x[step])``,
    returning stacked spikes and membranes (the fuzzer's case)."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(7, 6)
        self.lif1 = snn.Leaky(beta=torch.linspace(0.75, 0.9, 6), threshold=0.5)

    def forward(self, x):
        mem = self.lif1.init_leaky()
        spk_rec, mem_rec = [], []
        for step in range(T):
            spk, mem = self.lif1(self.fc1(x[step]), mem)
            spk_rec.append(spk)
            mem_rec.append(mem)
        return torch.stack(spk_rec), torch.stack(mem_rec)


def test_a_linear_of_time_major_steps_is_bit_exact():
    """Accepted and a last bit off before: ``x[step]`` of the repeated frame starts at an
    offset of ``step`` frames, and torch's GEMM takes its path by the view's alignment
    (``fc(buf[1]) != fc(x)`` in the last bit for about a third of random 7 -> 6 layers), so
    the float target's membranes differed from snnTorch's on some steps."""
    gen = torch.Generator().manual_seed(0)
    bad = 0
    for _ in range(20):   # (the layer whose GEMM differs is found by trying; any seed does)
        fc = nn.Linear(7, 6)
        with torch.no_grad():
            fc.weight.copy_(torch.rand(6, 7, generator=gen) * 2 - 1)
        x = torch.rand(2, 7, generator=gen)
        seq = x[None].repeat(T, 1, 1)
        bad += any(bool((fc(seq[k]) != fc(x)).any()) for k in range(T))
    assert bad      # the premise: the layout changes the float32 result
    loop_deploys(TimeMajorMLP(), (7,), T, layout="x[step]")


# --- constant factors of a concatenation ------------------------------------------------------

class LapicqueOfConcats(nn.Module):
    """Two ``snn.Lapicque`` layers reading a concatenation: of two populations' spikes
    (``torch.cat([spk1, spk0], 1)``, a skip) and of two 1x1 convolutions' currents."""

    def __init__(self):
        super().__init__()
        self.conv0, self.lif0 = nn.Conv2d(2, 2, 3, padding=1), _lk()
        self.conv1, self.lif1 = nn.Conv2d(2, 3, 3, padding=1), _lk()
        self.conva, self.convb = nn.Conv2d(2, 2, 1), nn.Conv2d(2, 1, 1)
        self.lif2 = snn.Lapicque(R=2.0, C=0.01, time_step=0.01, threshold=0.6,
                                 init_hidden=True)
        self.lif3 = snn.Lapicque(R=2.0, C=0.01, time_step=0.01, threshold=0.6,
                                 init_hidden=True)

    def forward(self, x):
        s0 = self.lif0(self.conv0(x))
        s1 = self.lif1(self.conv1(s0))
        s2 = self.lif2(torch.cat([s1, s0], dim=1))
        return s2, self.lif3(torch.cat([self.conva(s0), self.convb(s0)], dim=1))


def test_lapicque_factors_of_a_concatenation_deploy():
    """After the diagonal-synapse rule above, refused as ``lif2.in0.diagonal: a grouped
    convolution (groups=5) reads the concatenation cat; not supported`` (spikes) and the
    factor of concatenated currents as a factor feeding a neuron: a factor of a
    concatenation is each part's factor (``c cat(a, b) = cat(c_a a, c_b b)``), folded into
    the synapse computing the part, or a diagonal group of each part."""
    deploys_like_snntorch(LapicqueOfConcats(), (2, 4, 4), T)
