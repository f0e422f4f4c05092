"""What a target receives: the loaded model, the input, options, the report being built."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .ir import Graph
from .outputs import OutputDir


@dataclass
class RunContext:
    """One compile run.

    ``graph``: the traced IR (untouched; targets copy before transforming).
    ``module``: the source ``torch.nn.Module`` when the model came from PyTorch, else None.
    ``x``: input frames ``[B, *input_shape]`` float32, presented at every timestep.
    ``report``: the JSON report; targets add their sections. ``warnings``: lines for the
    report (never printed loose). ``family``: the model family for ``--fit`` (an object with
    ``graph(width, input_size) -> Graph``, ``name``, ``input_size``), or None.
    ``bundle_writer``: ``(lowered graph, out) -> files`` writing the integer bundle, or None.
    The CLI fills both; backends use them without importing a frontend or another backend.
    """

    args: argparse.Namespace
    graph: Graph
    module: object | None
    x: np.ndarray
    timesteps: int
    out: OutputDir
    report: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    console: object | None = None
    family: object | None = None
    bundle_writer: Callable | None = None

    def warn(self, msg: str) -> None:
        if msg not in self.warnings:
            self.warnings.append(msg)
