"""Models in forms other people write, none covered by another test: a neuron's own spike
function (``spike_grad``) whose forward is or is not snnTorch's step, a one-step forward
that resets its neurons at every call, and checkpoints of pruned or weight-normalised
layers (``torch.nn.utils`` hooks that derive the weight from the loaded tensors). Each
accepted model: the float target is the module's own snnTorch forward bit for bit, and the
loihi2-sim lowering (fast engine == reference engine) follows the folded float graph."""

import numpy as np
import pytest
import snntorch as snn
import torch
from helpers.snn import (assert_sim_follows, deploys_like_snntorch, lower_thresholds,
                         save_checkpoint)
from public_zoo.common import scale_weights
from public_zoo.runner import snntorch_outputs
from snntorch import surrogate, utils
from torch import nn

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.frontends.torch_file import load_model
from nircompile.passes.pipelines import compile_graph

T = 5


def _deploys(model, shape, min_agreement=0.97, tune=True):
    """Float target == snnTorch bit for bit; the simulator follows the folded graph."""
    return deploys_like_snntorch(model, shape, T, min_agreement, tune=tune)[:2]


class _Mlp(nn.Module):
    def __init__(self, spike_grad=None, thr=1.0, bias=True, neuron=None):
        super().__init__()
        self.fc1 = nn.Linear(16, 20, bias=bias)
        self.l1 = neuron or snn.Leaky(beta=0.9, threshold=thr, spike_grad=spike_grad,
                                      init_hidden=True)
        self.fc2 = nn.Linear(20, 6, bias=bias)
        self.l2 = snn.Leaky(beta=0.9, threshold=thr, init_hidden=True)

    def forward(self, x):
        return self.l2(self.fc2(self.l1(self.fc1(x))))


class _SigmoidSpike(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return torch.sigmoid(4 * x)

    @staticmethod
    def backward(ctx, g):
        return g


class _AtOrAbove(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return (x >= 0).float()

    @staticmethod
    def backward(ctx, g):
        return g


class _BoxcarHeaviside(torch.autograd.Function):
    """snnTorch's step forward with a rectangular surrogate gradient (a user's own)."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return (x > 0).float()

    @staticmethod
    def backward(ctx, g):
        x, = ctx.saved_tensors
        return g * (x.abs() < 0.5).float()


@pytest.mark.parametrize("spike_grad", [
    _BoxcarHeaviside.apply, lambda x: torch.where(x > 0, 1.0, 0.0),
    lambda x: torch.heaviside(x, torch.tensor(0.0)), surrogate.sigmoid(),
    surrogate.spike_rate_escape(), surrogate.SSO(), surrogate.heaviside(),
    surrogate.triangular(), surrogate.SFS(), surrogate.straight_through_estimator(),
    surrogate.custom_surrogate(lambda inp, out, grad: grad)],
    ids=["autograd-step", "where", "heaviside", "sigmoid", "escape", "sso", "heaviside-sg",
         "triangular", "sfs", "ste", "custom"])
def test_a_spike_function_that_is_the_step_deploys(spike_grad):
    _deploys(_Mlp(spike_grad), (16,))


@pytest.mark.parametrize("make, what", [
    (lambda: _Mlp(_SigmoidSpike.apply), "gives 0.5 at mem - threshold = 0"),
    (lambda: _Mlp(lambda x: torch.sigmoid(10 * x)), "gives 0.5 at mem - threshold = 0"),
    (lambda: _Mlp(_AtOrAbove.apply, thr=0.0, bias=False), "gives 1 at mem - threshold = 0"),
    (lambda: _Mlp(lambda x: (x > 0.2).float()), "not the step"),
    (lambda: _Mlp(lambda x: (torch.rand_like(x) < torch.sigmoid(x)).float()), "random"),
    (lambda: _Mlp(neuron=snn.Synaptic(alpha=0.8, beta=0.9, init_hidden=True,
                                      spike_grad=_SigmoidSpike.apply)), "snn.Synaptic"),
    (lambda: _Mlp(neuron=snn.Lapicque(R=5.1, C=5e-3, time_step=1e-3, init_hidden=True,
                                      spike_grad=_SigmoidSpike.apply)), "snn.Lapicque"),
    (lambda: _Mlp(neuron=snn.RLeaky(beta=0.9, linear_features=20, init_hidden=True,
                                    spike_grad=_AtOrAbove.apply)), "snn.RLeaky")],
    ids=["autograd-sigmoid", "lambda-sigmoid", "at-or-above", "shifted", "stochastic",
         "synaptic", "lapicque", "rleaky"])
def test_a_spike_function_that_is_not_the_step_is_refused(make, what):
    model = make()
    with pytest.raises(UserError) as err:
        trace(model, (16,))
    msg = str(err.value)
    assert "l1: snn." in msg and "spike function" in msg and what in msg
    assert "(x > 0).float()" in msg and len(msg.splitlines()) == 1


def test_what_a_non_step_spike_function_computes_in_snntorch():
    """Why the refusal: snnTorch's own forward with a sigmoid spike function emits graded,
    non-binary values, and ``>=`` fires where the membrane equals a zero threshold (a
    bias-free layer fed nothing), neither of which the targets' neuron computes."""
    lif = snn.Leaky(beta=0.9, spike_grad=_SigmoidSpike.apply, init_hidden=True)
    with torch.no_grad():
        sig = lif(torch.tensor([0.3, 0.9, 1.5]))
    assert torch.all((sig > 0) & (sig < 1))   # graded values, not spikes
    for fn, want in ((_AtOrAbove.apply, 1.0), (surrogate.atan(), 0.0)):
        lif = snn.Leaky(beta=0.9, threshold=0.0, spike_grad=fn, init_hidden=True)
        with torch.no_grad():   # no input: mem stays 0, at the zero threshold
            assert torch.all(lif(torch.zeros(3)) == want)


class _ResetEachCall(nn.Module):
    def __init__(self, how):
        super().__init__()
        self.how = how
        self.fc1 = nn.Linear(16, 12)
        self.l1 = snn.Leaky(beta=0.9, init_hidden=True)
        self.fc2 = nn.Linear(12, 4)
        self.l2 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        if self.how == "utils.reset":
            utils.reset(self)
        elif self.how == "reset_mem":
            self.l1.reset_mem()
            self.l2.init_leaky()
        else:
            self.l1.mem = torch.zeros_like(self.l1.mem)
        return self.l2(self.fc2(self.l1(self.fc1(x))))


@pytest.mark.parametrize("how", ["utils.reset", "reset_mem", "assignment"])
def test_a_one_step_forward_that_resets_its_neurons_is_refused(how):
    """In snnTorch every call (every timestep) of such a forward starts from rest: the
    first step repeated. Traced as a stateful step it was accepted and computed another
    network (its float target differed from snnTorch)."""
    model = scale_weights(_ResetEachCall(how), 3.0, 0)
    x = np.random.default_rng(0).random((2, 16)).astype(np.float32)
    ref = snntorch_outputs(model, x, T)[0]
    assert all(np.array_equal(ref[0], ref[t]) for t in range(T)) or how == "assignment"
    with pytest.raises(UserError, match=r"sets neuron state \(l1\.mem.*no time loop.*"
                                        "outside the forward") as err:
        trace(model, (16,))
    assert len(str(err.value).splitlines()) == 1


class _ThresholdSetInForward(_ResetEachCall):
    def forward(self, x):
        self.l1.threshold = torch.tensor(0.5)   # a parameter, not state: the same each call
        return self.l2(self.fc2(self.l1(self.fc1(x))))


def test_a_parameter_set_in_a_one_step_forward_is_not_a_reset():
    _deploys(_ThresholdSetInForward("none"), (16,))


class _LoopWithReset(nn.Module):
    """snnTorch tutorial 7's ``forward_pass`` inside the forward: reset once, then loop."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(16, 12), snn.Leaky(beta=0.9, init_hidden=True),
                                 nn.Linear(12, 4), snn.Leaky(beta=0.9, init_hidden=True))

    def forward(self, x):
        utils.reset(self.net)
        return torch.stack([self.net(x) for _ in range(T)])


def test_a_reset_before_a_time_loop_still_deploys():
    model = scale_weights(_LoopWithReset(), 3.0, 0)
    x = np.random.default_rng(0).random((2, 16)).astype(np.float32)
    ref = snntorch_outputs(model, x, T, loop=True)
    g = trace(model, (16,))
    got = list(run_float(g, x, T).outputs.values())
    assert np.array_equal(got[0].reshape(ref[0].shape), ref[0])


class Pruned(nn.Module):
    """``torch.nn.utils.prune`` (unstructured, an input channel, a bias) and legacy weight norm:
    the stored weights are ``weight_orig``/``weight_mask`` and ``weight_g``/``weight_v``;
    the forward pre-hook derives ``weight`` from them."""

    def __init__(self):
        super().__init__()
        import torch.nn.utils.prune as prune
        self.c1 = nn.Conv2d(2, 4, 3, padding=1)
        self.l1 = snn.Leaky(beta=0.9, init_hidden=True)
        self.c2 = nn.Conv2d(4, 4, 3, stride=2)
        self.l2 = snn.Leaky(beta=0.9, init_hidden=True)
        self.fc = nn.utils.weight_norm(nn.Linear(36, 5))
        self.l3 = snn.Leaky(beta=0.9, init_hidden=True)
        prune.l1_unstructured(self.c1, "weight", 0.4)
        prune.ln_structured(self.c2, "weight", amount=1, n=2, dim=1)
        prune.l1_unstructured(self.c2, "bias", 0.5)

    def forward(self, x):
        h = self.l2(self.c2(self.l1(self.c1(x))))
        return self.l3(self.fc(h.flatten(1)))


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_pruned_and_weight_normalised_checkpoints_deploy(tmp_path):
    """The checkpoint of a pruned / weight-normalised model is built and its state dict
    loaded, so the layers' ``weight`` attribute is still the freshly built one until a
    forward runs the hook. The loader runs the hook (was: refused as an unknown hook)."""
    torch.manual_seed(0)
    model = lower_thresholds(scale_weights(Pruned(), 3.0, 0), 0.3)   # rates 18-36 %
    x = np.random.default_rng(0).random((2, 2, 8, 8)).astype(np.float32)
    ref = snntorch_outputs(model, x, T)
    path = save_checkpoint(model, tmp_path / "m.pt", (2, 8, 8), T,
                           arch="test_probe_models5:Pruned")
    torch.manual_seed(1)   # the rebuilt model's own initial weights differ
    g = load_model(path).graph
    got = list(run_float(g, x, T).outputs.values())
    assert np.array_equal(got[0].reshape(ref[0].shape), ref[0])
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.97)


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_a_hook_that_is_not_a_weight_derivation_is_still_refused(tmp_path):
    model = Pruned()
    model.c1.register_forward_pre_hook(lambda mod, inp: (inp[0] * 2,))
    import nircompile
    with pytest.raises(UserError, match="forward hooks .*c1:<lambda>"):
        nircompile.compile(model, target="float", input_shape=(2, 8, 8),
                           x=np.zeros((1, 2, 8, 8), np.float32), timesteps=2)


class _Float64Beta(nn.Module):
    """A per-neuron beta made from a numpy array (float64): snnTorch keeps the buffer in
    float64 and computes the layer's membrane in float64."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(16, 12)
        self.l1 = snn.Leaky(beta=torch.tensor(np.linspace(0.5, 0.95, 12)), init_hidden=True)
        self.fc2 = nn.Linear(12, 4)
        self.l2 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        return self.l2(self.fc2(self.l1(self.fc1(x))))


def test_parameters_not_in_float32_are_named_in_the_report():
    import nircompile
    x = np.random.default_rng(0).random((2, 16)).astype(np.float32)
    model = _Float64Beta()
    with torch.no_grad():
        model.l1(torch.zeros(1, 12))
    assert model.l1.mem.dtype == torch.float64   # what snnTorch computes in
    res = nircompile.compile(model, target="float", input_shape=(16,), x=x, timesteps=T)
    named = [w for w in res.report["warnings"] if "l1.beta (float64" in w]
    assert len(named) == 1 and "model.float()" in named[0]
    plain = _Mlp()   # a float16 neuron parameter: torch computes the membrane in float32
    plain.l1.beta = torch.full((20,), 0.9, dtype=torch.float16)
    res = nircompile.compile(plain, target="float", input_shape=(16,), x=x, timesteps=T)
    assert not [w for w in res.report["warnings"] if "not float32" in w]


class _ScaledInputCat(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(4, 4, 3, padding=1)
        self.l1 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        return self.l1(self.c1(torch.cat([x, x * 0.5], 1)))


def test_a_factor_beside_other_inputs_of_a_concat_is_named_as_such():
    g = trace(_ScaledInputCat(), (2, 6, 6))
    x = np.random.default_rng(0).random((1, 2, 6, 6)).astype(np.float32)
    with pytest.raises(UserError, match=r"mul \(a constant factor on input\) feeds cat "
                                        r"\(Concat\) beside other inputs") as err:
        compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert "twice" not in str(err.value)


class _SizedLoop(nn.Module):
    """``(T, B, C)`` input and ``for t in range(x.size(0))``."""

    def __init__(self):
        super().__init__()
        self.fc = nn.Linear(16, 4)
        self.lif = snn.Leaky(beta=0.9)

    def forward(self, x):
        mem, rec = self.lif.init_leaky(), []
        for t in range(x.size(0)):
            spk, mem = self.lif(self.fc(x[t]), mem)
            rec.append(spk)
        return torch.stack(rec)


def test_a_loop_over_the_input_size_is_its_step():
    """Was refused ('range(x.size(0)) ... loop over a fixed number of steps'); now traced
    with the input as the sequence it is (test_probe_models10), the loop as long as the
    run's timesteps."""
    g = trace(_SizedLoop(), (16,))
    assert g.meta["time_loop"]["time_index"] == "x[step]"
    assert g.meta["time_loop"]["steps"] is None


class _OnDevice(nn.Module):
    """``x.to(weight.device)``, ``.to(torch.float32)``, ``.type(torch.float32)``, ``.cpu()``."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(16, 20)
        self.l1 = snn.Leaky(beta=0.9, init_hidden=True)
        self.fc2 = nn.Linear(20, 6)
        self.l2 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        x = x.to(self.fc1.weight.device).to(torch.float32).type(torch.float32)
        h = self.l1(self.fc1(x)).to(x.dtype).cpu().to("cpu", non_blocking=True)
        return self.l2(self.fc2(h))


def test_device_and_float32_casts_are_the_identity():
    _deploys(_OnDevice(), (16,))


class _HalfCast(_OnDevice):
    def forward(self, x):
        return self.l2(self.fc2(self.l1(self.fc1(x)).to(torch.float16).float()))


def test_a_cast_to_another_dtype_is_refused():
    with pytest.raises(UserError, match=r"\.to\(torch\.float16\) changes the tensor type"):
        trace(_HalfCast(), (16,))


class _Loop(nn.Module):
    def __init__(self, steps):
        super().__init__()
        self.steps = steps
        self.fc = nn.Linear(16, 4)
        self.lif = snn.Leaky(beta=0.9)

    def forward(self, x):
        mem, rec = self.lif.init_leaky(), []
        for _ in range(self.steps):
            spk, mem = self.lif(self.fc(x), mem)
            rec.append(spk)
        return torch.stack(rec)


def test_a_time_loop_gives_the_default_timesteps(tmp_path):
    """A tutorial-loop model whose file says no timesteps runs its loop's length (was
    refused: 'timesteps is not given'); a different length given is warned."""
    import nircompile
    x = np.random.default_rng(0).random((2, 16)).astype(np.float32)
    res = nircompile.compile(_Loop(7), target="float", input_shape=(16,), x=x)
    assert res.report["timesteps"] == 7
    assert not [w for w in res.report["warnings"] if "loops over" in w]
    other = nircompile.compile(_Loop(7), target="float", input_shape=(16,), x=x, timesteps=4)
    assert [w for w in other.report["warnings"] if "loops over 7 timesteps but the run "
            "takes 4" in w]


@pytest.mark.parametrize("built, set_to", [("subtract", "zero"), ("zero", "subtract"),
                                           ("subtract", "none")])
def test_a_reset_mechanism_set_after_the_neuron_is_built_follows_what_snntorch_computes(
        built, set_to):
    """snnTorch picks its membrane update when the neuron is built; the setter renames the
    reset but keeps that update (was: the renamed reset was deployed, another network)."""
    model = _Mlp(thr=0.7)
    model.l1 = snn.Leaky(beta=0.9, threshold=0.7, reset_mechanism=built, init_hidden=True)
    model.l1.reset_mechanism = set_to
    _deploys(model, (16,))


def test_a_reset_delay_false_neuron_whose_two_resets_differ_is_refused():
    model = _Mlp()
    model.l1 = snn.Leaky(beta=0.9, reset_mechanism="subtract", reset_delay=False,
                         init_hidden=True)
    model.l1.reset_mechanism = "zero"
    with pytest.raises(UserError, match=r"l1: snn.Leaky updates its membrane with the "
                                        r"'subtract' reset .* uses 'zero'"):
        trace(model, (16,))
