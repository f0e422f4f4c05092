"""Model families: the same architecture rebuilt at another width and input size.

A model class belongs to a family when its constructor takes the scaling keywords
:data:`SCALING_KEYWORDS` (``width``, a channel multiplier, and ``input_size``, the square
frame side it is built for), as the BEV detector does. :func:`family_of` returns a
:class:`ModelFamily` that traces ``cls(**kwargs, width=w, input_size=s)`` at ``(C, s, s)``;
the ``--fit`` search of the loihi2 target receives it from the CLI and never imports the
frontend or the model's class itself. Only an already imported class is instantiated (the
one the checkpoint named and the loader accepted).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field

from nircompile.ir import Graph

from .snntorch_fx import trace

SCALING_KEYWORDS = ("width", "input_size")


@dataclass(frozen=True)
class ModelFamily:
    """``graph(width, input_size)``: the traced IR of the family member (weights are the
    constructor's; mapping needs shapes, not weights)."""

    cls: type
    kwargs: dict = field(default_factory=dict)
    channels: int = 1

    @property
    def name(self) -> str:
        return f"{self.cls.__module__}:{self.cls.__name__}"

    @property
    def input_size(self) -> int:
        """The input size the given model was built for."""
        return int(self.kwargs.get("input_size", 0)) or 0

    def graph(self, width: float, input_size: int) -> Graph:
        model = self.cls(**dict(self.kwargs, width=width, input_size=input_size)).eval()
        return trace(model, (self.channels, input_size, input_size))


def family_of(module, graph: Graph) -> ModelFamily | None:
    """The family of ``module`` (None when it is not a torch model whose constructor takes
    every scaling keyword, or the graph's input is not a ``(C, H, W)`` frame)."""
    if module is None:
        return None
    try:
        params = inspect.signature(type(module).__init__).parameters
    except (TypeError, ValueError):
        return None
    if not all(k in params for k in SCALING_KEYWORDS):
        return None
    (inp,) = graph.input_names()
    shape = tuple(graph.node(inp).shape)
    if len(shape) != 3:
        return None
    kwargs = dict(((graph.meta.get("source") or {}).get("kwargs")) or {})
    return ModelFamily(type(module), kwargs, int(shape[0]))
