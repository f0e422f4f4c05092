"""Generalisation gaps the previous round left open, each closed by the rule it belongs to
and executed before and after:

* a NIR ``CubaLI`` readout with ``v_leak != 0`` (norse's ``LICell``, github:norse/norse
  ``norse/torch/utils/export_nir.py`` ``_map_leaky_integrator``): the importer reads the
  leak's drive as a start current (``syn_init``); the readout lowering
  (``passes.compose_linear.LowerResetNone``) refused any start state. Rule: a readout never
  spikes, so it starts where the reset-free LIF it replaces starts; the integer targets
  carry start states already (``LIFQuant.u_init``). Before: loihi2-sim, onnx and loihi2
  refused ``has no readout form``; after: the simulator's readout follows the folded float
  graph (Lava, which starts every neuron at 0, refuses in one line naming ``CubaLI``);
* ``tau = inf`` (lava-dl's ``lava_to_nir``: a decay of 0): the limit of NIR's Euler step,
  no leak, gain 1 (LIF, CubaLIF, LI, CubaLI); before: refused ``tau inf is below dt``;
  the NIR export writes a decay of 1 so (it refused ``no finite time constant``);
* an Output returning the Input (directly or through Flattens): the float target returns
  it; the integer targets refuse in one line naming the Output, the Input and the fix;
* ``nircompile inspect``: a layer concatenated into one population counts its part (was 0);
* a Linear of the last axis of a multi-axis sample (``nn.Linear`` of ``[B, C, F]``, a NIR
  Affine of a ``(C, L)`` signal): PyTorch's map, lowered to the block-diagonal Linear of
  the flat sample; before: refused at the trace on every target. Neighbours: a row
  recurrence (RLeaky ``linear_features`` of a ``(C, F)`` population) and a BatchNorm1d
  after a row Linear stay refused in one line; a loop reading ``x[:, step]`` traced with
  the time axis in the shape keeps its refusal (``tests/test_probe_models3.py``).
"""

from __future__ import annotations

import nir
import numpy as np
import pytest
from helpers.nir_nodes import leaky_readout_net
from helpers.nir_nodes import normal_weights as _w
from nir_reference import simulate_nir

from nircompile.backends.loihi2_sim import build_network, output_values, simulate
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import nir_to_graph
from nircompile.ir import LeakyReadout
from nircompile.passes.pipelines import compile_graph

T = 16


def _readout_runs(g, x, timesteps):
    """The loihi2-sim lowering of ``g``: both engines agree bit for bit on every membrane;
    ``(compiled, {output: (simulator value, folded float value)})`` of every Output read
    from a membrane."""
    comp = compile_graph(g, calib=None, x_default=x, timesteps=timesteps)
    folded = run_float(comp.folded_graph, x, timesteps).outputs
    net = build_network(comp.graph)
    fast = simulate(net, x, timesteps, record_vmem=True)
    ref = simulate(net, x, timesteps, record_vmem=True, engine="reference")
    assert net.value_outputs()
    vals = {}
    for o, pop in net.value_outputs().items():
        assert np.array_equal(fast.vmem[pop], ref.vmem[pop]), pop
        got = output_values(net, o, fast.vmem[pop])
        vals[o] = (got, folded[o].reshape(got.shape).astype(np.float64))
    return comp, vals


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


# --- CubaLI readout with v_leak ----------------------------------------------------------------

def _cubali_net(v_leak, cuba=True):
    """Affine -> LIF -> Linear -> CubaLI (or LI) readout, ``r = w_in = 1`` (norse's form)."""
    return leaky_readout_net(v_leak, cuba)


@pytest.mark.parametrize("cuba", [True, False], ids=["CubaLI", "LI"])
def test_leaky_readout_with_v_leak_deploys_on_loihi2_sim(cuba):
    ng = _cubali_net([0.2, -0.1, 0.0, 0.5], cuba)
    g = nir_to_graph(ng)
    x = np.random.default_rng(7).random((2, 6)).astype(np.float32)
    spikes, outs = simulate_nir(ng, x, T, dt=1e-3, outputs=True)
    r = run_float(g, x, T)
    (lif,) = [k for k in spikes]
    np.testing.assert_array_equal(r.spikes[lif], spikes[lif])
    assert spikes[lif].any()
    np.testing.assert_allclose(r.outputs["output"], outs["output"], rtol=1e-5, atol=1e-6)
    comp, vals = _readout_runs(g, x, T)
    got, want = vals["output"]
    # against the same net without the leak (the readout is linear in its drive, the hidden
    # spikes are the same): the simulator's response to the drive is the float graph's
    _, vals0 = _readout_runs(nir_to_graph(_cubali_net([0, 0, 0, 0], cuba)), x, T)
    got0, want0 = vals0["output"]
    # (the hidden population's few flipped spikes dominate both: the leak adds no error)
    assert _rel(got, want) < _rel(got0, want0) + 0.01 < 0.15
    assert _rel(got - got0, want - want0) < 1e-3
    np.testing.assert_allclose(want[0, 0] - want0[0, 0],
                               0.25 * np.array([0.2, -0.1, 0.0, 0.5]), atol=1e-6)  # dt/tau
    ro = [n for n in comp.graph.lif_names() if isinstance(comp.graph.node(n), LeakyReadout)]
    assert len(ro) == 1
    q = comp.graph.node(ro[0]).quant
    # the CubaLI's drive is its start current; an LI's v_leak is a plain bias
    assert (q.u_init is not None and np.any(q.u_init)) == cuba


def test_cubali_v_leak_on_lava_is_refused_in_one_line_naming_the_form():
    from nircompile.backends.lava.codegen import refuse_start_states
    g = nir_to_graph(_cubali_net([0.2, -0.1, 0.0, 0.5]))
    x = np.random.default_rng(7).random((2, 6)).astype(np.float32)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    with pytest.raises(UserError) as e:
        refuse_start_states(build_network(comp.graph), "lava")
    assert "\n" not in str(e.value) and "CubaLI" in str(e.value)


# --- lava-dl: tau = inf, no leak -----------------------------------------------------------------

LDT = 1e-4


def _lava_cuba(n, vdecay, idecay, thr):
    """A CubaLIF as lava-dl's ``lava_to_nir`` writes it (github:neuromorphs/NIR
    ``docs/source/examples/lava/lava_to_nir.py`` ``read_cuba_lif``): ``tau = dt / decay``,
    ``inf`` for a decay of 0, ``r = tau_mem/dt``, ``w_in = tau_syn/dt`` (both ``inf`` then),
    dt = 1e-4."""
    tm = LDT / vdecay if vdecay else np.inf
    ts = LDT / idecay if idecay else np.inf
    return nir.CubaLIF(tau_syn=np.full(n, ts), tau_mem=np.full(n, tm), r=np.full(n, tm / LDT),
                       v_leak=np.zeros(n), v_threshold=np.full(n, thr),
                       w_in=np.full(n, ts / LDT), v_reset=np.zeros(n))


def _lava_net(d1, d2, kind="CubaLIF"):
    """Linear -> neuron ``d1 = (vdecay, idecay)`` -> Affine -> neuron ``d2`` (or, ``kind``,
    a NIR ``LIF`` / ``LI`` with ``tau = inf`` and ``r = inf``) -> Output."""
    rng = np.random.default_rng(11)
    nodes = {"input": nir.Input(np.array([6])), "fc1": nir.Linear(_w(rng, 8, 6, scale=0.6)),
             "n1": _lava_cuba(8, *d1, 0.5),
             "fc2": nir.Affine(_w(rng, 4, 8, scale=0.8), _w(rng, 4, scale=0.1))}
    inf = np.full(4, np.inf)
    nodes["n2"] = {"CubaLIF": lambda: _lava_cuba(4, *d2, 0.4),
                   "LIF": lambda: nir.LIF(tau=inf, r=inf, v_leak=np.zeros(4),
                                          v_threshold=np.full(4, 0.4), v_reset=np.zeros(4)),
                   "LI": lambda: nir.LI(tau=inf, r=inf, v_leak=np.zeros(4))}[kind]()
    nodes["output"] = nir.Output(np.array([4]))
    keys = list(nodes)
    return nir.NIRGraph(nodes=nodes, edges=list(zip(keys[:-1], keys[1:])),
                        metadata={"dt": LDT}, type_check=False)


def _lava_dl_reference(ng, x, timesteps):
    """lava-dl's own CUBA update in float64 (its decays, not NIR's Euler; the same here):
    ``i = (1 - idecay) i + W s``, ``v = (1 - vdecay) v + i``, spike ``v > thr``, ``v = 0``;
    an LIF/LI with ``tau = inf``: ``v = v + W s``. Returns spikes and the last node's
    per-step value."""
    def step_fns(node):
        if isinstance(node, nir.CubaLIF):
            dv = np.where(np.isinf(node.tau_mem), 0, LDT / node.tau_mem)
            di = np.where(np.isinf(node.tau_syn), 0, LDT / node.tau_syn)
            return dv, di, node.v_threshold
        return 0.0, None, getattr(node, "v_threshold", None)
    s = x.astype(np.float64)
    spikes, out = {}, None
    pops = [("fc1", "n1"), ("fc2", "n2")]
    state = {n: [0.0, 0.0] for _, n in pops}
    recs = {n: [] for _, n in pops}
    for _ in range(timesteps):
        s = x.astype(np.float64)
        for syn, n in pops:
            w = ng.nodes[syn]
            a = s @ np.asarray(w.weight, np.float64).T + np.asarray(
                getattr(w, "bias", 0.0), np.float64)
            dv, di, thr = step_fns(ng.nodes[n])
            i, v = state[n]
            i = a if di is None else (1 - di) * i + a
            v = (1 - dv) * v + i
            if thr is None:
                recs[n].append(v.copy())
                s = v
            else:
                s = (v > thr).astype(np.float64)
                recs[n].append(s)
                v = np.where(s > 0, 0.0, v)
            state[n] = [i, v]
    for _, n in pops:
        spikes[n] = np.stack(recs[n])
    out = spikes.pop("n2") if getattr(ng.nodes["n2"], "v_threshold", None) is None else None
    return spikes, out


@pytest.mark.parametrize("d1, d2, kind", [
    ((0, 0.5), (0.1, 1.0), "CubaLIF"),     # no voltage leak
    ((0.25, 0), (0, 0), "CubaLIF"),        # a current that never decays; both
    ((0.25, 0.5), None, "LIF"),            # a NIR LIF with tau = r = inf: v += I
    ((0.25, 0.5), None, "LI"),             # an LI readout with tau = r = inf: an integrator
], ids=["vdecay0", "idecay0", "LIF-inf", "LI-inf"])
def test_lava_dl_tau_inf_is_a_neuron_without_leak(d1, d2, kind, tmp_path, capsys):
    """Before: ``tau inf is below dt = 0.0001 (or not finite)`` (refused). Now ``tau = inf``
    is the limit of NIR's Euler step, no leak (decay 1, gain ``r dt/tau = 1`` with
    ``r = tau/dt``): exact against lava-dl's own update, the loihi2-sim lowering follows
    the folded float graph (a current that never decays: ``du = 0``, warned), and the
    command line runs float, loihi2-sim, inspect and the NIR round trip."""
    from test_nir_exporters7 import _cli_targets
    ng = _lava_net(d1, d2, kind)
    x = (np.random.default_rng(12).random((2, 6)) * 1.5).astype(np.float32)
    g = nir_to_graph(ng)
    spikes, out = _lava_dl_reference(ng, x, T)
    r = run_float(g, x, T)
    for k, s in spikes.items():
        np.testing.assert_array_equal(r.spikes[k].reshape(s.shape), s, err_msg=k)
        assert s.any() and not s.all(), k
    if out is not None:
        np.testing.assert_allclose(r.outputs["output"].reshape(out.shape), out, rtol=1e-5,
                                   atol=1e-5)
    assert np.all(np.asarray(g.node("n1").beta) == (1 if d1[0] == 0 else 0.75))
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    want = run_float(comp.folded_graph, x, T).spikes
    from helpers.snn import assert_sim_follows
    assert_sim_follows(comp.graph, x, T, want, 0.9)
    path = tmp_path / "lava.nir"
    nir.write(str(path), ng)
    _cli_targets(path, x, tmp_path, capsys)


@pytest.mark.parametrize("field", ["r", "w_in"])
def test_tau_inf_with_a_finite_gain_is_refused_in_one_line(field):
    """``tau = inf`` with a finite ``r`` (or ``tau_syn = inf``, finite ``w_in``): NIR's
    equations let no input through; refused naming the parameters and lava-dl's writing."""
    from nircompile.frontends.nir_import import UnsupportedNIR
    ng = _lava_net((0, 0), (0.1, 1.0))
    setattr(ng.nodes["n1"], field, np.ones(8))
    with pytest.raises((UserError, UnsupportedNIR)) as e:
        nir_to_graph(ng)
    msg = str(e.value)
    assert "\n" not in msg and "= inf (no leak) with a finite " + field in msg, msg


# --- inspect: the layers of a concatenated population -----------------------------------------

import snntorch as snn  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402


def _lk():
    return snn.Leaky(beta=0.9, threshold=0.5, init_hidden=True)


class CatHead(nn.Module):
    """Two convs of one input concatenated along channels (``torch.cat`` of currents, the
    skip-and-branch form of a UNet decoder or an Inception block) into one Leaky, the second
    with or without a BatchNorm of its own; then Linear -> Leaky. (A BatchNorm of the
    concatenation itself is refused in one line by the fold: ``bn (BatchNorm2d) follows cat
    (Concat)``.)"""

    def __init__(self, bn: bool = False):
        super().__init__()
        self.a = nn.Conv2d(2, 3, 3, padding=1)
        self.b = nn.Conv2d(2, 5, 1)
        self.bn = nn.BatchNorm2d(5) if bn else nn.Identity()
        self.l1 = _lk()
        self.fc = nn.Linear(8 * 6 * 6, 4)
        self.l2 = _lk()

    def forward(self, x):
        s = self.l1(torch.cat([self.a(x), self.bn(self.b(x))], 1))
        return self.l2(self.fc(s.flatten(1)))


@pytest.mark.parametrize("bn", [False, True], ids=["cat", "cat-bn"])
def test_inspect_counts_the_part_of_a_concatenated_population(bn, tmp_path, capsys):
    """Before: ``a`` and ``b`` had 0 neurons (the walk from a layer to its population stopped
    at the Concat); now each drives its own part, 3 x 6 x 6 and 5 x 6 x 6 of the 8 x 6 x 6
    population, the parts summing to it. The model runs as snnTorch (float, bit for bit) and
    the loihi2-sim lowering follows the folded graph: the report describes what runs."""
    import json

    from helpers.snn import deploys_like_snntorch, save_checkpoint

    from nircompile.cli import main
    from nircompile.reports.static import static_report
    torch.manual_seed(0)
    model = CatHead(bn).eval()
    _, _, g = deploys_like_snntorch(model, (2, 6, 6), 4, min_agreement=0.9)
    rows = {r["name"]: r for r in static_report(g)["layers"]}
    assert (rows["a"]["neurons"], rows["b"]["neurons"]) == (3 * 36, 5 * 36)
    assert rows["a"]["neurons"] + rows["b"]["neurons"] == 8 * 36 and rows["fc"]["neurons"] == 4
    ck = save_checkpoint(model, tmp_path / "m.pt", (2, 6, 6), 4,
                         arch="test_known_gaps12:CatHead", kwargs={"bn": bn})
    assert main(["inspect", str(ck), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert [r["neurons"] for r in rep["layers"]] == [108, 180, 4]
    assert sum(b["neurons"] for b in rep["blocks"].values()) == rep["totals"]["neurons"]


# --- an Output that returns the Input -----------------------------------------------------------

def _returns_input(kind):
    """NIR graphs whose Output reads the Input: alone (``identity``), beside a spiking path
    (``beside``), through a Flatten (``flatten``)."""
    rng = np.random.default_rng(13)
    from helpers.nir_nodes import nir_lif
    inp = nir.Input(np.array([6]))
    if kind == "identity":
        nodes, edges = {"input": inp, "output": nir.Output(np.array([6]))}, [("input", "output")]
    elif kind == "beside":
        nodes = {"input": inp, "fc": nir.Affine(_w(rng, 4, 6, scale=2.0), _w(rng, 4)),
                 "lif": nir_lif((4,), 0.3, 5e-4, LDT), "output": nir.Output(np.array([4])),
                 "raw": nir.Output(np.array([6]))}
        edges = [("input", "fc"), ("fc", "lif"), ("lif", "output"), ("input", "raw")]
    else:
        nodes = {"input": nir.Input(np.array([2, 3, 3])),
                 "f": nir.Flatten(input_type={"input": np.array([2, 3, 3])}, start_dim=0,
                                  end_dim=-1),
                 "output": nir.Output(np.array([18]))}
        edges = [("input", "f"), ("f", "output")]
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata={"dt": LDT}, type_check=False)


class InputBeside(nn.Module):
    """snnTorch: ``return spk, x.flatten(1)`` (the input returned for plotting)."""

    def __init__(self):
        super().__init__()
        self.fc = nn.Linear(18, 4)
        self.lif = _lk()

    def forward(self, x):
        f = x.flatten(1)
        return self.lif(self.fc(f)), f


@pytest.mark.parametrize("kind", ["identity", "beside", "flatten", "snntorch"])
def test_an_output_returning_the_input_runs_on_float_and_is_refused_in_one_line(
        kind, tmp_path, capsys):
    """The float target returns the input itself (bit for bit, every step); the integer
    targets (loihi2-sim, loihi2, lava, onnx) refuse in one line naming the Output, the
    Input and the fix. Before: ``output (Output): reads ['Input'], not a LIF`` (through a
    Flatten also ``f (Flatten): allowed only between a LIF/Input and a Linear``)."""
    from helpers.snn import save_checkpoint

    from nircompile.cli import main
    if kind == "snntorch":
        torch.manual_seed(0)
        model = InputBeside().eval()
        path = save_checkpoint(model, tmp_path / "m.pt", (2, 3, 3), 4,
                               arch="test_known_gaps12:InputBeside")
        from nircompile.frontends.snntorch_fx import trace
        g, shape, out = trace(model, (2, 3, 3)), (2, 3, 3), "output.1"
    else:
        ng = _returns_input(kind)
        path = tmp_path / "m.nir"
        nir.write(str(path), ng)
        g = nir_to_graph(ng)
        shape = (2, 3, 3) if kind == "flatten" else (6,)
        out = "raw" if kind == "beside" else "output"
    x = (np.random.default_rng(14).random((2,) + shape) > 0.5).astype(np.float32)
    r = run_float(g, x, 4)
    got = r.outputs[out].reshape(4, 2, -1)
    assert np.array_equal(got, np.broadcast_to(x.reshape(1, 2, -1), got.shape))
    np.save(tmp_path / "x.npy", x[:1])
    for target in ("loihi2-sim", "loihi2", "lava", "onnx"):
        code = main([str(path), "--target", target, "-o", str(tmp_path / target), "--input",
                     str(tmp_path / "x.npy"), "--timesteps", "4"])
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if "error" in ln]
        assert code == 2 and len(lines) == 1, (target, err)
        assert f"{out} (Output): returns the Input 'input' unchanged" in lines[0], lines[0]
        assert "drop this output" in lines[0] and "Flatten)" not in lines[0]
        assert "Traceback" not in err
    code = main([str(path), "--target", "float", "-o", str(tmp_path / "f"), "--input",
                 str(tmp_path / "x.npy"), "--timesteps", "4"])
    assert code == 0, capsys.readouterr().err


# --- a Linear of the last axis of a multi-axis sample -------------------------------------------

class RowsLinear(nn.Module):
    """``nn.Linear`` of ``[B, T', F]`` / ``[B, C, F]`` (or ``[B, C, H, W]``): PyTorch applies
    it to the last axis, the same map on every row. ``form``: ``flatten`` (then a Linear of
    the flat spikes), ``twice`` (a second row Linear), ``readout`` (the row Linear's output
    returned, no neuron), ``sum`` (two row Linears summed into one Leaky), ``conv`` (a conv's
    ``(C, H, W)`` spikes, the Linear over W)."""

    def __init__(self, form: str = "flatten"):
        super().__init__()
        self.form = form
        f_in = 6
        if form == "conv":
            self.c = nn.Conv2d(2, 3, 3, padding=1)
            self.l0 = _lk()
        self.fc = nn.Linear(f_in, 5)
        self.fcb = nn.Linear(f_in, 5) if form == "sum" else None
        self.l1 = _lk()
        self.fc2 = nn.Linear(15, 4) if form == "flatten" else nn.Linear(5, 4)
        self.l2 = _lk()

    def forward(self, x):
        if self.form == "conv":
            x = self.l0(self.c(x))
        cur = self.fc(x) if self.fcb is None else self.fc(x) + self.fcb(x)
        s = self.l1(cur)
        if self.form in ("sum", "conv"):
            return s
        if self.form == "flatten":
            return self.l2(self.fc2(s.flatten(1)))
        if self.form == "readout":
            return self.fc2(s)
        return self.l2(self.fc2(s))


ROWS_SHAPES = {"flatten": (3, 6), "twice": (3, 6), "readout": (3, 6), "sum": (3, 6),
               "conv": (2, 5, 6)}


@pytest.mark.parametrize("form", list(ROWS_SHAPES))
def test_linear_of_the_last_axis_deploys(form, tmp_path, capsys):
    """Before: every target refused at the trace, ``nn.Linear reads only the last axis of
    its per-sample (3, 1, 6) input``. Now the IR's Linear is PyTorch's (the last axis): the
    float target is snnTorch bit for bit; the lowering makes it the block-diagonal Linear of
    the flat sample (``canonicalize``), and loihi2-sim follows the folded float graph (a
    returned row Linear: its readout within quantisation); the command line runs float,
    loihi2-sim, onnx and loihi2, ``inspect`` counts one copy of the weights per row, and the
    NIR export writes the block-diagonal Affine (NIR's Affine reads one vector), read back
    to the float target's outputs bit for bit."""
    from helpers.snn import deploys_like_snntorch, save_checkpoint

    from nircompile.cli import main
    from nircompile.reports.static import static_report
    shape = ROWS_SHAPES[form]
    torch.manual_seed(0)
    model = RowsLinear(form).eval()
    _, x, g = deploys_like_snntorch(model, shape, 4, min_agreement=0.9)
    assert g.infer_shapes()["fc"][-1] == 5 and len(g.infer_shapes()["fc"]) == 3
    if form == "readout":
        _, vals = _readout_runs(g, x, 4)
        (got, want), = vals.values()
        assert _rel(got, want) < 0.1
    rows = {r["name"]: r for r in static_report(g)["layers"]}
    n_rows = int(np.prod(shape[:-1])) if form != "conv" else 3 * 5
    assert rows["fc"]["macs_paper"] == n_rows * 5 * 6
    ck = save_checkpoint(model, tmp_path / "m.pt", shape, 4, arch="test_known_gaps12:RowsLinear",
                         kwargs={"form": form})
    np.save(tmp_path / "x.npy", x[:1])
    for target in ("float", "loihi2-sim", "onnx", "loihi2"):
        code = main([str(ck), "--target", target, "-o", str(tmp_path / target), "--input",
                     str(tmp_path / "x.npy"), "--timesteps", "4"])
        err = capsys.readouterr().err
        assert code == 0 and "error" not in err, (target, err)
    assert main([str(ck), "--target", "nir", "-o", str(tmp_path / "nir")]) == 0
    assert "error" not in capsys.readouterr().err
    from nircompile.frontends.nir_import import load
    a = run_float(g, x, 4).outputs
    b = run_float(load(tmp_path / "nir" / "model.nir").graph, x, 4).outputs
    for o in a:
        np.testing.assert_array_equal(a[o].reshape(-1), b[o].reshape(-1))


def test_nir_affine_of_the_last_axis_of_a_signal():
    """A NIR ``Conv1d -> LIF -> Affine -> LIF`` whose Affine reads the ``(C, L)`` signal's
    last axis (nirtorch's reading: NIR's Affine is ``torch.nn.Linear``). Before: ``fc
    (Linear): expects (8,) input, got (4, 1, 8)`` (refused); now exact against NIR's
    equations (``tests/nir_reference.py``: ``x @ W.T`` of the signal), and the loihi2-sim
    lowering follows the folded float graph."""
    from helpers.nir_nodes import assert_follows_nir, nir_lif
    rng = np.random.default_rng(15)
    nodes = {"input": nir.Input(np.array([2, 8])),
             "c": nir.Conv1d(input_shape=8, weight=_w(rng, 4, 2, 3), stride=1, padding=1,
                             dilation=1, groups=1, bias=_w(rng, 4, scale=0.1)),
             "l1": nir_lif((4, 8), 0.3, 5e-4, LDT),
             "fc": nir.Affine(_w(rng, 5, 8), _w(rng, 5, scale=0.1)),
             "lif": nir_lif((4, 5), 0.3, 5e-4, LDT), "output": nir.Output(np.array([4, 5]))}
    keys = list(nodes)
    ng = nir.NIRGraph(nodes=nodes, edges=list(zip(keys[:-1], keys[1:])),
                      metadata={"dt": LDT}, type_check=False)
    g = nir_to_graph(ng)
    assert g.infer_shapes()["fc"] == (4, 1, 5)
    x = (np.random.default_rng(16).random((2, 2, 8)) * 2).astype(np.float32)
    assert_follows_nir(g, ng, x, T, LDT)


class RowsNeighbours(nn.Module):
    """``bn``: a BatchNorm1d of the channels after a row Linear (``C == F_out``: folding it
    as a norm of the Linear's outputs would be silently wrong); ``rec``: an RLeaky with a
    linear recurrence of a ``(C, F)`` population (snnTorch applies it to each row)."""

    def __init__(self, form: str):
        super().__init__()
        self.form = form
        self.fc = nn.Linear(6, 3)
        if form == "bn":
            self.bn = nn.BatchNorm1d(3)
            with torch.no_grad():
                self.bn.running_mean.uniform_(-0.3, 0.3)
                self.bn.running_var.uniform_(0.5, 2.0)
                self.bn.weight.uniform_(0.5, 2.0)
            self.lif = _lk()
        else:
            self.lif = snn.RLeaky(beta=0.9, linear_features=3, init_hidden=True)

    def forward(self, x):
        if self.form == "bn":
            return self.lif(self.bn(self.fc(x)))
        return self.lif(self.fc(x))[0]


def test_neighbours_of_the_row_linear_are_exact_or_refused_in_one_line():
    """The norm: the float target is snnTorch bit for bit, and the lowering folds it into the
    block-diagonal Linear's rows, one factor per row of the sample (it had refused naming
    the internal ``fc.rows``; ``tests/test_known_gaps14.py``); the row recurrence: refused
    at the trace in one line naming the layer (before both were refused at the trace by the
    row Linear)."""
    from helpers.snn import deploys_like_snntorch, refused_at_trace
    torch.manual_seed(0)
    deploys_like_snntorch(RowsNeighbours("bn").eval(), (3, 6), 4, min_agreement=0.9)
    refused_at_trace(RowsNeighbours("rec"), (3, 6), "lif: a linear recurrence",
                     "applies its Linear to each row")
