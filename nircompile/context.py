"""What a target receives: the loaded model, the input, options, the report being built."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .ir import Graph
from .options import CompileOptions
from .outputs import OutputDir
from .timing import PhaseTimer


@dataclass
class RunContext:
    """One compile run.

    ``options``: the typed options (:class:`~nircompile.options.CompileOptions`).
    ``graph``: the traced IR (untouched; targets copy before transforming).
    ``module``: the source ``torch.nn.Module`` when the model came from PyTorch, else None.
    ``x``: input frames ``[B, *input_shape]`` float32, presented at every timestep.
    ``calib``: calibration frames ``[N, *input_shape]`` float32, or None (the documented
    default in :mod:`nircompile.passes.pipelines`).
    ``measured_rates``: population name -> firing rate (spikes / neuron / step) measured by a
    loihi2-sim run, with ``rates_source`` naming where they came from (``--rates-from``).
    ``report``: the JSON report; targets add their sections. ``warnings``: lines for the
    report (never printed loose). ``family``: the model family for ``--fit`` (an object with
    ``graph(width, input_size) -> Graph``, ``name``, ``input_size``), or None.
    ``bundle_writer``: ``(lowered graph, out) -> files`` writing the integer bundle, or None.
    ``lower_member``: ``(traced graph) -> quantized lowered graph`` by this run's pipeline.
    The driver fills these services for a target that declares them
    (:data:`nircompile.target_contract.SERVICES`); backends use them without importing a
    frontend, another backend or the pipeline.
    ``compiled``: the pass pipeline's results of this run, keyed by ``(quantize, flow)`` (a
    second target in the same run reuses them). ``timer``: seconds per phase
    (:class:`~nircompile.timing.PhaseTimer`), the report's ``timing``. ``started``: what
    the target's ``start`` hook began before the pass pipeline (e.g. a float reference run
    on a thread of its own), or None; the driver closes it when the run ends.
    ``check_steps``: the steps of the traced graph's float run that the driver's trace check
    compares with the model's own forward (0: no check); a ``started`` handle that runs the
    traced graph on this input may keep them for the check
    (:class:`nircompile.target_contract.StartedWork`). ``pending_check``: that check, its
    model forward run, until the driver finishes it (:func:`nircompile.api.finish_trace_check`).
    """

    options: CompileOptions
    graph: Graph
    module: object | None
    x: np.ndarray
    timesteps: int
    out: OutputDir
    calib: np.ndarray | None = None
    measured_rates: dict[str, float] | None = None
    rates_source: str | None = None
    report: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    console: object | None = None
    family: object | None = None
    bundle_writer: Callable | None = None
    lower_member: Callable | None = None
    compiled: dict = field(default_factory=dict)
    timer: PhaseTimer = field(default_factory=PhaseTimer)
    started: object | None = None
    check_steps: int = 0
    pending_check: object | None = None

    @property
    def args(self) -> CompileOptions:
        """The options under their former name (targets written against argparse)."""
        return self.options

    def warn(self, msg: str) -> None:
        if msg not in self.warnings:
            self.warnings.append(msg)
