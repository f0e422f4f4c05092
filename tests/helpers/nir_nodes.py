"""Small NIR nodes the NIR-import tests build their files from."""

from __future__ import annotations

import nir
import numpy as np


def normal_weights(rng, *shape, scale=1.0) -> np.ndarray:
    """float32 weights of ``shape`` drawn N(0, scale) from ``rng``."""
    return rng.normal(0, scale, shape).astype(np.float32)


def nir_lif(shape, thr: float, tau: float, dt: float) -> nir.LIF:
    """A NIR LIF of ``shape`` with time constant ``tau`` (s), ``r = tau / dt`` (unit gain
    per step), no leak potential, threshold ``thr`` and reset to 0."""
    t = np.full(shape, tau, np.float32)
    return nir.LIF(tau=t, r=t / dt, v_leak=np.zeros(shape, np.float32),
                   v_threshold=np.full(shape, thr, np.float32),
                   v_reset=np.zeros(shape, np.float32))


def leaky_readout_net(v_leak, cuba: bool = True) -> nir.NIRGraph:
    """Affine (6 -> 8) -> LIF -> Linear (8 -> 4) -> a CubaLI (or LI) readout with ``v_leak``
    and ``r = w_in = 1`` (norse's ``LICell`` form), ``dt = 1 ms``; seeded weights."""
    rng = np.random.default_rng(6)
    n = 4
    v_leak = np.asarray(v_leak, np.float32)
    if cuba:
        li = nir.CubaLI(tau_mem=np.full(n, 4e-3, np.float32),
                        tau_syn=np.full(n, 2e-3, np.float32), r=np.ones(n, np.float32),
                        v_leak=v_leak, w_in=np.ones(n, np.float32))
    else:
        li = nir.LI(tau=np.full(n, 4e-3, np.float32), r=np.ones(n, np.float32), v_leak=v_leak)
    tau = np.full(8, 5e-3, np.float32)
    ng = nir.NIRGraph.from_list(
        nir.Input(np.array([6])),
        nir.Affine(normal_weights(rng, 8, 6, scale=2.0), normal_weights(rng, 8, scale=0.1)),
        nir.LIF(tau=tau, r=tau / 1e-3, v_leak=np.zeros(8, np.float32),
                v_threshold=np.full(8, 0.5, np.float32), v_reset=np.zeros(8, np.float32)),
        nir.Linear(normal_weights(rng, n, 8, scale=3.0)), li, nir.Output(np.array([n])),
        type_check=False)
    ng.metadata = {"dt": 1e-3}
    return ng


def assert_follows_nir(g, ng, x, timesteps: int, dt: float, sim: bool = True):
    """The imported graph ``g`` == NIR's equations on ``ng`` (tests/nir_reference.py): every
    neuron's spikes bit for bit (each fires), every Output within float32 rounding; with
    ``sim``, the loihi2-sim lowering follows the folded float graph. Returns the float run."""
    from nir_reference import simulate_nir

    from nircompile.executor import run_float
    from nircompile.passes.pipelines import compile_graph

    from .snn import assert_sim_follows
    spikes, outs = simulate_nir(ng, x, timesteps, dt=dt, outputs=True)
    r = run_float(g, x, timesteps)
    for k, s in spikes.items():
        np.testing.assert_array_equal(r.spikes[k].reshape(s.shape), s, err_msg=k)
        assert s.any(), k
    for k, ref in outs.items():
        np.testing.assert_allclose(r.outputs[k].reshape(ref.shape), ref, atol=1e-5, err_msg=k)
    if sim:
        comp = compile_graph(g, calib=None, x_default=x, timesteps=timesteps)
        assert_sim_follows(comp.graph, x, timesteps, run_float(comp.folded_graph, x,
                                                               timesteps).spikes, 0.9)
    return r


def cli(args, capsys):
    """``nircompile ARGS`` in-process: ``(exit code, stderr)``."""
    from nircompile.cli import main
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def cli_refuses(path, capsys, out, timesteps: int, *match, target: str = "loihi2-sim") -> str:
    """``nircompile PATH --target TARGET`` refuses with exit 2 and ONE error line (no
    traceback, no internal error) holding every ``match``; returns that line."""
    code, err = cli([path, "--target", target, "-o", out, "--timesteps", timesteps], capsys)
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert code == 2 and len(lines) == 1, (code, err)
    assert "Traceback" not in err and "internal error" not in err, err
    for m in match:
        assert m in lines[0], (m, lines[0])
    return lines[0]


def deploys_via_cli(ng, x, tmp_path, capsys, timesteps: int, dt: float, ref=None):
    """``ng`` written with ``nir.write`` imports to NIR's equations on ``ref`` (default
    ``ng``; its spikes bit for bit, loihi2-sim follows the folded float graph); the float,
    loihi2-sim and nir targets run from the CLI; the nir target's file reads back to the same
    outputs. Returns the imported graph."""
    from nircompile.executor import run_float
    from nircompile.frontends.nir_import import load
    path = tmp_path / "m.nir"
    nir.write(str(path), ng)
    g = load(path).graph
    r = assert_follows_nir(g, ng if ref is None else ref, x, timesteps, dt)
    np.save(tmp_path / "x.npy", x[:1])
    for target in ("float", "loihi2-sim", "nir"):
        code, err = cli([path, "--target", target, "-o", tmp_path / f"o-{target}", "--input",
                         tmp_path / "x.npy", "--timesteps", timesteps], capsys)
        assert code == 0 and "error" not in err, (target, err)
    b = run_float(load(tmp_path / "o-nir" / "model.nir").graph, x, timesteps)
    assert set(b.outputs) == set(r.outputs)
    for o in r.outputs:
        np.testing.assert_array_equal(b.outputs[o].reshape(r.outputs[o].shape), r.outputs[o])
    return g
