"""Property-based fuzzing of the snnTorch / torch frontend (``frontends/snntorch*.py``) and
the lowering behind it.

A hypothesis strategy (``snngen.torch_models``) writes random, valid snnTorch models as
source code, in the forms people write: a time loop inside ``forward`` (``spk_rec``
stacked) or one step per call with ``init_hidden=True``; ``Conv1d`` / ``Conv2d`` /
``Linear``, ``BatchNorm1d`` / ``BatchNorm2d``, average / max / adaptive pools, nearest
upsampling, ``ConvTranspose2d``, flattening in its four spellings, ``Dropout`` /
``Identity``, ``torch.cat`` of two branches or of a skip, residual adds, scalar factors;
``snn.Leaky`` / ``Synaptic`` / ``Lapicque`` / ``Alpha`` / ``RLeaky`` neurons with scalar,
per-channel and per-neuron parameters, learnable or not, every reset mechanism,
``output=True``, and a leaky-integrator readout (``reset_mechanism="none"``, its membrane
returned).

Each model (weights scaled and firing rates tuned as ``helpers.snn.same_as_snntorch``
does) is either

1. traced, its float target equal to the module's own snnTorch forward bit for bit on every
   output (the run's trace check agrees), and its loihi2-sim lowering (fast engine equal to
   the reference engine) following the folded float graph, or refused by the lowering in
   one line (the CLI's loihi2-sim run too: exit 2, one line); or
2. refused in ONE line (an ``UnsupportedModel`` / ``UserError``; through the CLI: exit 2,
   one line, no traceback).

Never accepted-and-wrong, never a traceback.

The fixed profile (derandomized, ``max_examples`` below: about 30 s on 2 cores) keeps the
file fast; set ``TORCH_FUZZ_EXAMPLES`` to hunt with more. What the hunts found is in
``tests/test_probe_models14.py``, one regression each.
"""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, note, settings
from helpers.snn import (assert_random_sim_follows, assert_trace_check_passes,
                         loop_reference, save_checkpoint)
from public_zoo.common import scale_weights, tune_rates
from public_zoo.runner import snntorch_outputs
from snngen import ModelSpec, load, torch_models

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace

EXAMPLES = int(os.environ.get("TORCH_FUZZ_EXAMPLES", "100"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))


def _one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert msg.strip() and "\n" not in msg.strip(), repr(msg)
    assert "Traceback" not in msg
    return msg


def _cli_refuses(path: Path, outdir: Path, target: str = "float") -> str:
    """The CLI on checkpoint ``path``: exit 2, one line on stderr, no traceback."""
    from nircompile.cli import main
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main([str(path), "--target", target, "-o", str(outdir)])
    lines = err.getvalue().strip().splitlines()
    assert code == 2, (code, err.getvalue())
    assert len(lines) == 1 and "Traceback" not in lines[0], lines
    return lines[0]


def built(spec: ModelSpec, folder: Path | None = None, seed: int = 0):
    """``(model, x)``: a new model of ``spec``, its weights scaled (gain 3) and rates tuned
    on a seeded U[0, 1) batch ``x`` of two frames (``same_as_snntorch``'s recipe, with two
    tuning rounds, not four: a layer scaled 256x to make a silent neuron fire has weights
    hundreds of times its threshold that cancel, which no 8-bit weight holds; at most 16x
    keeps the models within what the quantizer can follow)."""
    x = np.random.default_rng(seed).random((2,) + tuple(spec.input_shape)).astype(np.float32)
    twin = spec if spec.layout == "loop" else spec.frame_twin()
    tuned = scale_weights(load(twin, folder), 3.0, seed)
    with torch.no_grad():
        tuned = tune_rates(tuned, x, spec.timesteps, rounds=2)
    if twin is spec:
        return tuned, x
    model = load(spec, folder)
    model.load_state_dict(tuned.state_dict())
    return model.eval(), x


def check_model(spec: ModelSpec, tmp: Path, sim: bool = True, cli: bool = True) -> str:
    """The whole property for one model: ``"refused"`` (at the trace), ``"exact"``
    (traced and bit-exact; the lowering refused in one line) or ``"exact+sim"``."""
    T = spec.timesteps
    model, x = built(spec, tmp)
    try:
        g = trace(model, spec.input_shape)
    except UserError as exc:
        _one_line(exc)
        if cli:
            ck = save_checkpoint(model, tmp / "m.pt", spec.input_shape, T,
                                 arch=f"{spec.name}:Net")
            _cli_refuses(ck, tmp / "cli")
        return "refused"
    ref = (loop_reference(model, x, spec.layout, T) if spec.loop
           else snntorch_outputs(model, x, T))
    got = list(run_float(g, x, T).outputs.values())
    assert len(got) == len(ref), (len(got), len(ref))
    for a, b in zip(got, ref):
        assert a.size == b.size, (a.shape, b.shape)
        np.testing.assert_array_equal(a.reshape(b.shape), b)
    assert_trace_check_passes(model, g, x, spec.input_shape, T)
    if not sim:
        return "exact"
    from nircompile.passes.pipelines import compile_graph
    try:
        comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    except UserError as exc:
        _one_line(exc)
        if cli:
            ck = save_checkpoint(model, tmp / "m.pt", spec.input_shape, T,
                                 arch=f"{spec.name}:Net")
            _cli_refuses(ck, tmp / "cli", "loihi2-sim")
        return "exact"
    want = run_float(comp.folded_graph, x, T).spikes
    assert_random_sim_follows(comp.graph, x, T, want)
    return "exact+sim"


@FUZZ
@given(spec=torch_models())
def test_random_snntorch_models_are_exact_or_refused_in_one_line(spec, tmp_path_factory):
    note(repr(spec))
    check_model(spec, tmp_path_factory.mktemp("fz"))


# --- regressions: what the fuzzer found -----------------------------------------------------


@pytest.fixture
def tmp(tmp_path):
    return tmp_path
