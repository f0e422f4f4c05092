"""Cross-target agreement, second zoo: forms the float target ran and the integer targets
refused, and forms no other test names. Each accepted model: the float target is snnTorch's
forward bit for bit, loihi2-sim (fast engine == reference engine) follows the folded float
graph, onnxruntime on the ONNX export == loihi2-sim bit for bit, the loihi2 mapping
accounts for every neuron and passes its own ``artifact.verify``, and the NIR file read back
runs like the float target (``test_target_agreement``'s checks); each refused one is
refused in one line naming the layer. Lava is run where Python 3.10 is (else skipped).

* a UNet ``Up`` on an odd map (``F.pad`` of the upsampled map to the skip's size, then
  ``torch.cat``): the padding's identity depthwise conv and the conv after the concatenation
  compose into one conv (its zero padding is that conv's own: ``compose-convs``);
* a neuron reading ``torch.cat`` of two synapses' currents: the sum of the synapses, each
  written into its own channel range (``passes.lower.concat_of_currents_as_sums``);
* bilinear upsampling (``nn.Upsample(mode="bilinear")``, ``F.interpolate``, either
  ``align_corners``): an ``Interpolate`` node the float target runs as PyTorch's own
  ``F.interpolate``, composed with the linear maps around it into one dense group;
* Conv1d / ConvTranspose1d / MaxPool1d / AdaptiveAvgPool1d audio nets, grouped convs whose
  groups do not divide the 64-lane blocks, dilation, stride > kernel, bias-free convs
  followed by BatchNorm, padding modes reflect / replicate / circular;
* ``nircompile inspect``, ``nircompile validate`` and the Python API on one checkpoint.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import snntorch as snn
import torch
import torch.nn.functional as F
from helpers.snn import (assert_sim_follows, refused_at_compile, same_as_snntorch,
                         save_checkpoint)
from test_lava_target import lava_python, lava_vs_sim  # noqa: F401  (fixture)
from test_probe_models9 import UNetUp
from test_target_agreement import (assert_mapping_accounts, assert_nir_round_trip,
                                   assert_onnx_is_sim)
from torch import nn

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import Conv2d, Interpolate
from nircompile.passes.pipelines import compile_graph

T = 4


def lk(beta=0.9, thr=0.5, **kw):
    return snn.Leaky(beta=beta, threshold=thr, init_hidden=True, **kw)


def _every_target(model, shape, tmp_path, timesteps=T, min_agreement=0.95):
    """Float == snnTorch; loihi2-sim follows the folded graph; onnx == loihi2-sim; the
    mapping accounts; the NIR file is the float target. ``(x, traced, compiled)``."""
    torch.manual_seed(0)
    _, x, g = same_as_snntorch(model.eval(), shape, timesteps, any_spikes=True)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=timesteps)
    want = run_float(comp.folded_graph, x, timesteps).spikes
    assert_sim_follows(comp.graph, x, timesteps, want, min_agreement)
    if timesteps == T:
        assert_onnx_is_sim(comp.graph, x)
        assert_nir_round_trip(g, x, tmp_path)
    assert_mapping_accounts(comp.graph)
    return x, g, comp


def _refused(g, x, *match):
    return refused_at_compile(g, x, T, *match)


# --- (a) the UNet Up of an odd map ----------------------------------------------------------

class NearestUp(nn.Module):
    """``Up`` of milesial/Pytorch-UNet (``unet/unet_parts.py``) with a nearest upsampling in
    place of its transposed conv: upsample, ``F.pad`` by the size difference to the skip,
    ``torch.cat([x2, x1], dim=1)``, a conv; spiking, fewer channels; a 9 x 9 input makes the
    difference 1."""

    def __init__(self):
        super().__init__()
        self.e1 = nn.Sequential(nn.Conv2d(2, 4, 3, padding=1), lk())
        self.e2 = nn.Sequential(nn.Conv2d(4, 8, 3, padding=1), lk())
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.conv = nn.Sequential(nn.Conv2d(12, 4, 3, padding=1), lk())

    def forward(self, x):
        x2 = self.e1(x)
        x1 = self.up(self.e2(F.max_pool2d(x2, 2)))
        dy, dx = x2.size()[2] - x1.size()[2], x2.size()[3] - x1.size()[3]
        x1 = F.pad(x1, [dx // 2, dx - dx // 2, dy // 2, dy - dy // 2])
        return self.conv(torch.cat([x2, x1], dim=1))


@pytest.mark.parametrize("model", [UNetUp, NearestUp])
def test_the_unet_up_of_an_odd_map_deploys_on_every_target(model, tmp_path):
    """Before: loihi2-sim (and onnx, loihi2) refused it in one line (``lu -> pad ->
    conv.0[pad] is composed into one dense synapse group, so the population conv.1 becomes
    flat, but conv.1 also reads conv.0[e1.1]``): the padding (an identity depthwise conv
    with zero taps) into the padded 3x3 conv after the concatenation was taken for two
    padded convolutions. The padding conv is zero past its own outputs (no bias, its taps
    within ``[k - 1 - p, p]``), so the outer conv's zero padding is the composite's own:
    one conv (``compose-convs``), no dense group."""
    x, g, comp = _every_target(model(), (2, 9, 9), tmp_path, timesteps=5)
    q = comp.graph
    assert not q.of_type(Conv2d) or all(len(q.infer_shapes()[n]) == 3 for n in q.lif_names())
    passes = {p["name"]: p for p in comp.report["passes"]}
    assert passes["compose-convs"]["changed"] and not passes["compose-dense"]["changed"]
    assert "pad" not in comp.folded_graph and "conv.0[pad]" in comp.folded_graph


class TransposedThenConv(nn.Module):
    """A transposed conv's output read by a conv with no neuron between (a decoder's
    ``ConvTranspose2d`` upsampling straight into its ``DoubleConv``'s first conv)."""

    def __init__(self, pad=1):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, stride=2, padding=1), lk()
        self.ct = nn.ConvTranspose2d(4, 4, 2, stride=2, groups=2, bias=pad == 0)
        self.c2, self.l2 = nn.Conv2d(4, 3, 3, padding=pad), lk(0.8, 0.4)

    def forward(self, x):
        return self.l2(self.c2(self.ct(self.l1(self.c1(x)))))


@pytest.mark.parametrize("pad", [1, 0])
def test_a_transposed_conv_into_a_conv_is_one_transposed_conv(pad, tmp_path):
    """Before: a dense group (``compose-dense``; the population flat). A stride-1 conv after a
    transposed conv is one transposed conv (kernel the full convolution of the two, padding
    ``p + kc - 1 - pc``) where the transposed conv is zero past its outputs (padding and
    output padding 0, no bias) or the conv has no padding (then a bias folds too)."""
    from nircompile.ir import ConvTranspose2d, Linear
    x, g, comp = _every_target(TransposedThenConv(pad), (2, 8, 8), tmp_path)
    q = comp.graph
    assert isinstance(q.node("c2"), ConvTranspose2d) and not q.of_type(Linear)


def test_the_nir_file_of_the_odd_map_up_compiles_to_the_same_integer_network(tmp_path):
    """The ``nir`` file of :class:`NearestUp` holds the upsampling and the padding as one
    depthwise transposed conv before the conv (NIR has no zero padding node); compiled again
    it made the population flat (a dense group: 0.4 % of the output spikes differed from the
    model compiled from PyTorch). With the transposed conv composed into the conv it is the
    same integer network, spike for spike."""
    from nircompile.backends.loihi2_sim import build_network, simulate
    from nircompile.frontends.nir_import import load as load_nir
    torch.manual_seed(0)
    _, x, g = same_as_snntorch(NearestUp().eval(), (2, 9, 9), T, any_spikes=True)
    back = load_nir(assert_nir_round_trip(g, x, tmp_path)).graph
    na = build_network(compile_graph(g, calib=None, x_default=x, timesteps=T).graph)
    nb = build_network(compile_graph(back, calib=None, x_default=x, timesteps=T).graph)
    a, b = simulate(na, x, T), simulate(nb, x, T)
    assert list(na.pops) == list(nb.pops)
    for p in na.pops:
        np.testing.assert_array_equal(b.spikes[p], a.spikes[p], err_msg=p)


def test_a_conv_with_bias_or_taps_past_its_padding_stays_two_convs():
    """The rule's other side: an inner conv with a bias, or a 3x3 tap outside ``[k - 1 - p,
    p]`` (padding 1 of a 3x3: only the centre), is not zero past its outputs, so no single
    conv equals the pair; ``_conv_then_conv`` declines (compose-dense takes it)."""
    from nircompile.passes.compose_linear import _conv_then_conv
    rng = np.random.default_rng(0)
    c = Conv2d(weight=rng.standard_normal((2, 3, 3, 3)).astype(np.float32), padding=(1, 1))
    shift = np.zeros((3, 1, 2, 2), np.float32)
    shift[:, 0, 1, 1] = 1
    ok = Conv2d(weight=shift, padding=(1, 1), groups=3)
    assert _conv_then_conv(ok, c) is not None
    biased = Conv2d(weight=shift, bias=np.ones(3, np.float32), padding=(1, 1), groups=3)
    assert _conv_then_conv(biased, c) is None
    full3 = Conv2d(weight=rng.standard_normal((3, 3, 3, 3)).astype(np.float32), padding=(1, 1))
    assert _conv_then_conv(full3, c) is None
    full3.padding = (2, 2)        # a "full" convolution: zero past its outputs
    comp = _conv_then_conv(full3, c)
    xt = torch.as_tensor(rng.standard_normal((1, 3, 6, 6)))
    ref = F.conv2d(F.conv2d(xt, torch.as_tensor(full3.weight, dtype=torch.float64), padding=2),
                   torch.as_tensor(c.weight, dtype=torch.float64), padding=1)
    got = F.conv2d(xt, torch.as_tensor(comp.weight, dtype=torch.float64), padding=comp.padding)
    assert torch.allclose(ref, got, atol=1e-5)


# --- (b) a neuron reading a concatenation of currents ----------------------------------------

class CatCurrents(nn.Module):
    """``lif(torch.cat([a(s), b(x)], 1))``: two synapses' outputs concatenated along the
    channels and read by one neuron layer (``mode="flat"``: two Linear currents; ``"up"``:
    one part a nearest upsampling of a conv's current, one grouped; ``"spikes"``: one part
    the input's graded spikes themselves; ``"nested"``: a concatenation inside it)."""

    def __init__(self, mode="conv"):
        super().__init__()
        self.mode = mode
        self.c0, self.l0 = nn.Conv2d(2, 4, 3, padding=1), lk()
        if mode == "flat":
            self.a, self.b = nn.Linear(4 * 64, 5), nn.Linear(2 * 64, 3)
        elif mode == "up":
            self.c0 = nn.Conv2d(2, 4, 3, stride=2, padding=1)
            self.a, self.b = nn.Conv2d(4, 4, 3, padding=1, groups=2), nn.Conv2d(2, 2, 1)
        else:
            self.a, self.b = nn.Conv2d(4, 3, 3, padding=1), nn.Conv2d(2, 2, 1)
        self.l1 = lk(0.8, 0.4)
        n = {"flat": 8, "up": 6 * 64, "nested": 7 * 64}.get(mode, 5 * 64)
        self.fc, self.l2 = nn.Linear(n, 3), lk()

    def forward(self, x):
        s = self.l0(self.c0(x))
        if self.mode == "flat":
            cur = torch.cat([self.a(s.flatten(1)), self.b(x.flatten(1))], 1)
        elif self.mode == "up":
            cur = torch.cat([F.interpolate(self.a(s), scale_factor=2), self.b(x)], 1)
        elif self.mode == "spikes":
            cur = torch.cat([self.a(s), x], 1)
        elif self.mode == "nested":
            cur = torch.cat([self.a(s), torch.cat([self.b(x), x], 1)], 1)
        else:
            cur = torch.cat([self.a(s), self.b(x)], 1)
        return self.l2(self.fc(self.l1(cur).flatten(1)))


class CatTransposedPool(nn.Module):
    """A grouped transposed conv's current and an average pool of spikes concatenated into
    one population (the parts that become ungrouped convolutions in their channel range)."""

    def __init__(self):
        super().__init__()
        self.c0, self.l0 = nn.Conv2d(2, 4, 3, stride=2, padding=1), lk()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1), lk()
        self.ct, self.l2 = nn.ConvTranspose2d(4, 4, 2, stride=2, groups=2), lk(0.8, 0.3)
        self.fc, self.l3 = nn.Linear(8 * 16, 3), lk()

    def forward(self, x):
        a, b = self.l0(self.c0(x)), self.l1(self.c1(x))
        cur = torch.cat([self.ct(a), F.avg_pool2d(b, 3, 1, 1)], 1)
        return self.l3(self.fc(F.avg_pool2d(self.l2(cur), 2).flatten(1)))


@pytest.mark.parametrize("mode", ["conv", "flat", "up", "spikes", "nested", "transposed"])
def test_a_neuron_reading_concatenated_currents_deploys_on_every_target(mode, tmp_path):
    """Before: refused by every integer target and by nir (``l1 (LIF) reads the
    concatenation cat; only Conv2d, ... can be split``). A concatenation of currents read by
    a population is the sum of its parts, each a synapse group into its own channel range
    (zero weights and bias elsewhere, exact in float32 too); the population reads them as
    its groups."""
    if mode == "transposed":
        model, pop = CatTransposedPool(), "l2"
    else:
        model, pop = CatCurrents(mode), "l1"
    x, g, comp = _every_target(model, (2, 8, 8), tmp_path)
    q = comp.graph
    assert len(q.inputs(pop)) >= 2
    assert tuple(q.infer_shapes()[pop]) == tuple(g.infer_shapes()[pop])


class CatReadout(nn.Module):
    """Two Linear currents concatenated into a leaky-integrator readout returning ``mem``."""

    def __init__(self):
        super().__init__()
        self.c0, self.l0 = nn.Conv2d(2, 4, 3, stride=2, padding=1), lk()
        self.fa, self.fb = nn.Linear(64, 3), nn.Linear(128, 2)
        self.ro = snn.Leaky(beta=0.8, init_hidden=True, reset_mechanism="none", output=True)

    def forward(self, x):
        _, mem = self.ro(torch.cat([self.fa(self.l0(self.c0(x)).flatten(1)),
                                    self.fb(x.flatten(1))], 1))
        return mem


def test_a_readout_of_concatenated_currents_and_the_nir_targets_float_order_note(tmp_path):
    """The membrane readout of concatenated currents: float == snnTorch bit for bit, onnx ==
    loihi2-sim, the mapping accounts. The NIR file holds the sum of widened synapses: read
    back it is that graph bit for bit, the float target's function up to float32 order
    (a wider matmul sums in another order: membranes differed in the last bit), and the
    ``nir`` target's warnings say so."""
    import nircompile
    from nircompile.backends.nir_export import nir_float_graph, write_nir
    from nircompile.frontends.nir_import import load as load_nir
    torch.manual_seed(0)
    model, x, g = same_as_snntorch(CatReadout().eval(), (2, 8, 8), T)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_onnx_is_sim(comp.graph, x)
    assert_mapping_accounts(comp.graph)
    ng = nir_float_graph(g)
    write_nir(ng, tmp_path / "m.nir", T)
    back = load_nir(tmp_path / "m.nir").graph
    (a,), (b,), (c,) = (run_float(h, x, T).outputs.values() for h in (ng, back, g))
    np.testing.assert_array_equal(b, a)
    np.testing.assert_allclose(a.reshape(c.shape), c, rtol=0, atol=1e-5 * float(np.abs(c).max()))
    r = nircompile.compile(model, target="nir", x=x, input_shape=(2, 8, 8), timesteps=T,
                           outdir=str(tmp_path / "o"))
    assert any("concatenated currents" in w and "float32" in w for w in r.report["warnings"])


def test_concatenated_currents_returned_without_a_neuron_deploy_as_one_readout(tmp_path):
    """``return torch.cat([fc_a(s), fc_b(x)], 1)`` (the last layer without a neuron, two
    heads' currents side by side): before, refused by the integer targets (``output.0
    (Output) reads the concatenation cat``); now one readout population (``insert-readout``)
    whose groups are the two Linears in their channel ranges. loihi2-sim follows the folded
    graph, onnx == loihi2-sim (the readout's values too), the mapping accounts; the NIR export
    (no concatenation in NIR, no population to sum into) refuses in one line."""
    import nircompile

    class Plain(CatReadout):
        def forward(self, x):
            return torch.cat([self.fa(self.l0(self.c0(x)).flatten(1)), self.fb(x.flatten(1))],
                             1)
    torch.manual_seed(0)
    model, x, g = same_as_snntorch(Plain().eval(), (2, 8, 8), T)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.95)
    assert_onnx_is_sim(comp.graph, x)
    assert_mapping_accounts(comp.graph)
    with pytest.raises(UserError) as e:
        nircompile.compile(model, target="nir", x=x, input_shape=(2, 8, 8), timesteps=T,
                           outdir=str(tmp_path / "o"))
    assert "\n" not in str(e.value) and "cat" in str(e.value)


# --- (c) bilinear upsampling -----------------------------------------------------------------

class _Interp(nn.Module):
    def __init__(self, **kw):
        super().__init__()
        self.kw = kw

    def forward(self, x):
        return F.interpolate(x, **self.kw)


class Bilinear(nn.Module):
    """Bilinear upsampling of spikes before a conv (a UNet decoder with ``bilinear=True``,
    milesial/Pytorch-UNet ``unet/unet_parts.py`` ``Up``: ``nn.Upsample(scale_factor=2,
    mode='bilinear', align_corners=True)``), or of a conv's current read by a neuron (an
    FPN/segmentation head's ``F.interpolate(..., mode="bilinear", align_corners=False)``,
    torchvision ``models/segmentation/fcn.py`` ``FCN.forward``)."""

    def __init__(self, up, spikes=True):
        super().__init__()
        self.spikes = spikes
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, stride=2, padding=1), lk()
        self.up = up
        self.c2, self.l2 = nn.Conv2d(4, 3, 3, padding=1), lk(0.8, 0.4)

    def forward(self, x):
        s = self.l1(self.c1(x))
        if self.spikes:
            return self.l2(self.c2(self.up(s)))
        return self.l2(self.up(self.c2(s)))


BILINEAR = {
    "Upsample-align_corners=True": (nn.Upsample(scale_factor=2, mode="bilinear",
                                                align_corners=True), True),
    "Upsample-align_corners=False": (nn.Upsample(scale_factor=2, mode="bilinear"), True),
    "interpolate-size-current": (_Interp(size=(7, 9), mode="bilinear"), False),
    "interpolate-3x-current": (_Interp(scale_factor=3, mode="bilinear",
                                       align_corners=False), False),
}


@pytest.mark.parametrize("name", sorted(BILINEAR))
def test_bilinear_upsampling_deploys_on_every_target(name, tmp_path):
    """Before: refused at the trace (``upsampling mode='bilinear' interpolates between
    neighbours; only mode='nearest' ...``). After: an ``Interpolate`` node, which the float
    target runs as ``F.interpolate`` with the model's own arguments (bit for bit snnTorch);
    it has no synapse form (its border clamps positions: a replicate padding, an index
    map; with ``align_corners=True`` its weights are not even periodic), so compose-dense
    makes it and the conv next to it one dense group, exact up to float32 rounding of the
    composite weights (the folded graph sums in another order: the simulator follows it)."""
    up, spikes = BILINEAR[name]
    x, g, comp = _every_target(Bilinear(up, spikes), (2, 8, 8), tmp_path)
    assert g.of_type(Interpolate) and not comp.graph.of_type(Interpolate)
    assert {p["name"]: p for p in comp.report["passes"]}["compose-dense"]["changed"]


class BiUNet(UNetUp):
    """milesial/Pytorch-UNet's ``Up`` with ``bilinear=True`` (``unet/unet_parts.py``:
    ``nn.Upsample(scale_factor=2, mode='bilinear', align_corners=True)``, then the skip
    concatenated, then a conv), spiking, a 1x1 conv after the upsampling."""

    def __init__(self):
        super().__init__()
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True)
        self.lu = nn.Conv2d(8, 4, 1)


class FPNBilinear(nn.Module):
    """An FPN top-down merge with a bilinear upsampling (torchvision
    ``ops/feature_pyramid_network.py`` sums ``F.interpolate(inner, size=...)`` and the next
    lateral 1x1 conv; here ``mode="bilinear"``), read by a neuron."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, stride=2, padding=1), lk()
        self.c2, self.l2 = nn.Conv2d(4, 4, 3, stride=2, padding=1), lk()
        self.lat1, self.lat2 = nn.Conv2d(4, 3, 1), nn.Conv2d(4, 3, 1)
        self.l3 = lk(0.8, 0.4)

    def forward(self, x):
        a = self.l1(self.c1(x))
        b = self.l2(self.c2(a))
        return self.l3(self.lat1(a) + F.interpolate(self.lat2(b), scale_factor=2,
                                                    mode="bilinear"))


class ReflectCat(nn.Module):
    """A ``padding_mode="reflect"`` conv's current concatenated with another current, read by
    one neuron layer."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1), lk()
        self.c2 = nn.Conv2d(4, 3, 3, padding=1, padding_mode="reflect")
        self.c3, self.l2 = nn.Conv2d(2, 2, 1), lk(0.8, 0.4)

    def forward(self, x):
        return self.l2(torch.cat([self.c2(self.l1(self.c1(x))), self.c3(x)], 1))


@pytest.mark.parametrize("model,shape", [(BiUNet, (2, 8, 8)), (FPNBilinear, (2, 16, 16)),
                                         (ReflectCat, (2, 8, 8))])
def test_a_population_a_dense_group_makes_flat_reads_its_other_groups_densely(model, shape,
                                                                             tmp_path):
    """A dense chain (a bilinear upsampling, a reflect padding) read by a population that
    also reads another group: before, refused by every integer target (``... is composed
    into one dense synapse group, so the population conv.1 becomes flat, but conv.1 also
    reads conv.0[e1.1]``; the FPN sum: ``add: adds ['Conv2d', 'Interpolate'] outputs``), and
    the NIR export crashed with a ``GraphError`` traceback (the dense chain's flat output read
    by the concatenation: ``inputs disagree on spatial shape: [(), (8, 8)]``). Now the
    population's other groups become dense groups too (each composed and size-checked),
    and the NIR export splits the concatenation or sum into the population's edges first."""
    _, g, comp = _every_target(model(), shape, tmp_path)
    flat = {p["name"]: p for p in comp.report["passes"]}["compose-dense"]
    assert flat["changed"]


def test_a_dense_group_into_a_recurrent_conv_population_is_refused_in_one_line():
    class Rec(nn.Module):
        def __init__(self):
            super().__init__()
            self.c1, self.l1 = nn.Conv2d(2, 4, 3, stride=2, padding=1), lk()
            self.up = nn.Upsample(scale_factor=2, mode="bilinear")
            self.r = snn.RLeaky(beta=0.8, threshold=0.4, conv2d_channels=4, kernel_size=3,
                                init_hidden=True)

        def forward(self, x):
            return self.r(self.up(self.l1(self.c1(x))))
    torch.manual_seed(0)
    _, x, g = same_as_snntorch(Rec().eval(), (2, 8, 8), T)
    _refused(g, x, "recurrent conv", "give the chain its own neuron layer")


class Linear1d(nn.Module):
    """``nn.Upsample(mode="linear")`` of a Conv1d net's spikes (an audio decoder's
    upsampling, e.g. a 1-d U-Net)."""

    def __init__(self, **kw):
        super().__init__()
        self.c0, self.l0 = nn.Conv1d(2, 4, 3, padding=1), lk()
        self.up = nn.Upsample(**kw)
        self.c1, self.l1 = nn.Conv1d(4, 3, 3, padding=1), lk()

    def forward(self, x):
        return self.l1(self.c1(self.up(self.l0(self.c0(x)))))


class BilinearOfCat(nn.Module):
    """Two branches' spikes concatenated, then bilinear-upsampled before a conv (a decoder
    that upsamples merged features, ``F.interpolate(torch.cat(...), mode="bilinear")``)."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 3, 3, padding=1, stride=2), lk()
        self.c2, self.l2 = nn.Conv2d(2, 2, 1, stride=2), lk(0.8, 0.4)
        self.c3, self.l3 = nn.Conv2d(5, 4, 3, padding=1), lk()

    def forward(self, x):
        s = torch.cat([self.l1(self.c1(x)), self.l2(self.c2(x))], 1)
        return self.l3(self.c3(F.interpolate(s, scale_factor=2, mode="bilinear",
                                             align_corners=True)))


@pytest.mark.parametrize("name", ["linear-1d", "linear-1d-size", "of-a-concatenation"])
def test_linear_resampling_of_a_signal_and_of_a_concatenation_deploy(name, tmp_path):
    """Before: ``mode='linear'`` of a Conv1d net refused at the trace; the bilinear
    resampling of a concatenation refused by every target but float (``interpolate
    (Interpolate) reads the concatenation cat``). A signal's linear resampling is the
    ``Interpolate`` of its ``(C, 1, L)`` form (PyTorch's call on ``[B, C, L]``); a
    resampling is per channel, so it moves before the concatenation like a pool."""
    model, shape = {"linear-1d": (Linear1d(scale_factor=2, mode="linear",
                                           align_corners=True), (2, 12)),
                    "linear-1d-size": (Linear1d(size=17, mode="linear"), (2, 12)),
                    "of-a-concatenation": (BilinearOfCat(), (2, 8, 8))}[name]
    _every_target(model, shape, tmp_path)


def test_other_interpolating_modes_are_refused_in_one_line():
    for kw in ({"mode": "bicubic"}, {"mode": "bilinear", "antialias": True}):
        m = Bilinear(_Interp(scale_factor=2, **kw)).eval()
        with pytest.raises(UserError) as e:
            trace(m, (2, 8, 8))
        assert "\n" not in str(e.value)
        assert ("bicubic" in str(e.value)) or ("antialias" in str(e.value))


# --- further forms ----------------------------------------------------------------------------

class Audio1dT(nn.Module):
    """Conv1d (reflect padding) -> ConvTranspose1d -> MaxPool1d of spikes -> a Conv1d of
    stride 3 -> AdaptiveAvgPool1d(1) -> Linear."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv1d(2, 4, 3, padding=1, padding_mode="reflect"), lk()
        self.ct, self.l2 = nn.ConvTranspose1d(4, 4, 4, stride=2, padding=1), lk(0.8, 0.4)
        self.mp = nn.MaxPool1d(2)
        self.c3, self.l3 = nn.Conv1d(4, 4, 3, stride=3), lk()
        self.gap = nn.AdaptiveAvgPool1d(1)
        self.fc, self.l4 = nn.Linear(4, 3), lk()

    def forward(self, x):
        s = self.l3(self.c3(self.mp(self.l2(self.ct(self.l1(self.c1(x)))))))
        return self.l4(self.fc(self.gap(s).flatten(1)))


class GroupedBN(nn.Module):
    """70 channels (not a multiple of the 64-lane blocks): a dilated depthwise conv and a
    grouped conv of stride 3 > kernel 2, both ``bias=False`` followed by ``BatchNorm2d``,
    then AdaptiveAvgPool2d(1) into a Linear."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 70, 3, padding=1), lk()
        self.c2 = nn.Conv2d(70, 70, 3, padding=2, dilation=2, groups=70, bias=False)
        self.bn2, self.l2 = nn.BatchNorm2d(70), lk()
        self.c3 = nn.Conv2d(70, 10, 2, stride=3, groups=5, bias=False)
        self.bn3, self.l3 = nn.BatchNorm2d(10), lk()
        self.gap, self.fc, self.l4 = nn.AdaptiveAvgPool2d(1), nn.Linear(10, 3), lk()
        g = torch.Generator().manual_seed(1)
        for bn in (self.bn2, self.bn3):
            bn.running_mean.copy_(torch.rand(bn.num_features, generator=g) * 0.4 - 0.2)
            bn.running_var.copy_(torch.rand(bn.num_features, generator=g) + 0.5)

    def forward(self, x):
        s = self.l3(self.bn3(self.c3(self.l2(self.bn2(self.c2(self.l1(self.c1(x))))))))
        return self.l4(self.fc(self.gap(s).flatten(1)))


class Padded(nn.Module):
    def __init__(self, mode):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1, padding_mode=mode), lk()
        self.c2, self.l2 = nn.Conv2d(4, 3, 3, stride=2), lk()

    def forward(self, x):
        return self.l2(self.c2(self.l1(self.c1(x))))


FURTHER = {
    "Audio1dT": (Audio1dT, (2, 16)),
    "GroupedBN": (GroupedBN, (2, 8, 8)),
    "reflect": (lambda: Padded("reflect"), (2, 8, 8)),
    "replicate": (lambda: Padded("replicate"), (2, 8, 8)),
    "circular": (lambda: Padded("circular"), (2, 8, 8)),
}


@pytest.mark.parametrize("name", sorted(FURTHER))
def test_further_forms_agree_on_every_target(name, tmp_path):
    make, shape = FURTHER[name]
    _every_target(make(), shape, tmp_path)


def test_a_linear_of_a_two_axis_sample_deploys():
    """``nn.Linear`` on the last axis of a ``(4, 6)`` sample (refused at the trace until the
    IR's Linear applied to the last axis, as PyTorch's: tests/test_known_gaps12.py): the
    float target is snnTorch bit for bit and the simulator follows the folded graph."""
    class LinT(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc, self.l1 = nn.Linear(6, 5), lk()

        def forward(self, x):
            return self.l1(self.fc(x))
    torch.manual_seed(0)
    _, x, g = same_as_snntorch(LinT().eval(), (4, 6), T)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.95)


@pytest.mark.parametrize("model", [CatCurrents, BiUNet])
def test_lava_agrees_with_loihi2_sim(model, lava_python, tmp_path):
    """The written ``lava_net.py`` in lava-nc 0.10 == ``loihi2-sim --schedule pipelined``
    (spikes and membranes) on the new forms: currents concatenated into a population, a
    bilinear ``Up``'s dense groups."""
    torch.manual_seed(0)
    _, x, g = same_as_snntorch(model().eval(), (2, 8, 8), T, any_spikes=True)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    lava_vs_sim(lava_python, comp.graph, x, tmp_path, T)


# --- the commands agree ----------------------------------------------------------------------

@pytest.mark.parametrize("arch", ["CatCurrents", "Bilinear2"])
def test_inspect_validate_and_the_api_agree(arch, tmp_path, capsys):
    """``nircompile inspect --json`` and the API's float target see the same layers;
    ``nircompile validate`` on the frames of ``--input`` gives the parity the API's
    loihi2-sim run reports for them, frame by frame."""
    import nircompile
    from nircompile.cli import main
    torch.manual_seed(0)
    model = globals()[arch]()
    model, x, _ = same_as_snntorch(model.eval(), (2, 8, 8), T, any_spikes=True)
    ck = save_checkpoint(model, tmp_path / "m.pt", (2, 8, 8), T,
                         arch=f"test_target_agreement2:{arch}")
    np.save(tmp_path / "x.npy", x)
    capsys.readouterr()
    assert main(["inspect", str(ck), "--json"]) == 0
    totals = json.loads(capsys.readouterr().out)["totals"]
    fl = nircompile.compile(str(ck), target="float", x=x, save_spikes=True)
    res = nircompile.compile(str(ck), target="loihi2-sim", x=x, save_spikes=True)
    assert set(fl.spikes) == set(res.spikes) and totals["lif_layers"] == len(fl.spikes)
    assert totals["neurons"] == sum(int(np.prod(v.shape[2:])) for v in res.spikes.values())
    for p in fl.spikes:
        assert (fl.spikes[p] == res.spikes[p].reshape(fl.spikes[p].shape)).mean() > 0.9, p
    assert main(["validate", str(ck), "--data", str(tmp_path / "x.npy"), "-o",
                 str(tmp_path / "val"), "--calib", str(tmp_path / "x.npy")]) == 0
    val = json.loads((tmp_path / "val" / "validation.json").read_text())
    assert len(val["frames"]) == 2
    for k in range(2):
        one = nircompile.compile(str(ck), target="loihi2-sim", x=x[k:k + 1], calib=x)
        assert val["frames"][k]["agreement"] == pytest.approx(one.report["parity"]["agreement"])


class Bilinear2(Bilinear):
    def __init__(self):
        super().__init__(nn.Upsample(scale_factor=2, mode="bilinear"), True)
