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
