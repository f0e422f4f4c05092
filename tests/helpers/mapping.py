"""Lowered networks for the mapper tests, built as ``--target loihi2`` builds them.

:func:`lower` runs the shared pipeline (:func:`nircompile.passes.pipelines.compile_graph`, the
function the CLI's ``compile_from_ctx`` calls) on a traced float graph and builds the one
lowered network (:func:`nircompile.lowered.build_network`) that the mapper takes. The
calibration is one pseudo-random frame (numpy ``seed``) centre-cropped to ``crop`` (the
smallest the graph accepts by default): the mapping reads geometry and delays only.
"""

from __future__ import annotations

import numpy as np

from nircompile.lowered import Network, build_network
from nircompile.passes.pipelines import compile_graph


def lower(graph, timesteps: int = 4, profile: str = "loihi2", seed: int = 0,
          crop: int | str | None = "smallest") -> Network:
    (inp,) = graph.input_names()
    x = np.random.default_rng(seed).random((1, *graph.node(inp).shape), dtype=np.float32)
    kw = ({"calib_crop": "auto", "calib_budget_macs": 1.0} if crop == "smallest"
          else {"calib_crop": crop})
    res = compile_graph(graph, calib=None, x_default=x, timesteps=timesteps, profile=profile,
                        **kw)
    return build_network(res.graph)
