"""Graph properties a pass may declare it ``requires`` or ``ensures`` (:mod:`.manager`).

A pass lists property names in ``requires`` (the graph must have them before it runs) and
``ensures`` (the graph has them after it ran). The :class:`~.manager.PassManager` trusts an
``ensures`` of an earlier pass of the same run; a requirement no earlier pass ensured is
checked on the graph with :data:`CHECKS` (a list of problems, empty when the graph has it).

* ``lowered``: the lowered form of :func:`.lower.check_lowered` (populations, synapse
  groups, Flatten, Input/Output);
* ``quantized``: a lowered network with integer fields that
  :func:`nircompile.lowered.build_network` accepts;
* ``delays-balanced``: synapse delays and start offsets of :mod:`.delays` (ensured only).
"""

from __future__ import annotations

from collections.abc import Callable

from nircompile.ir import Graph
from nircompile.lowered import NotLowered, build_network

from .lower import check_lowered


def _quantized(graph: Graph) -> list[str]:
    try:
        build_network(graph)
    except NotLowered as exc:
        return [str(exc)]
    return []


CHECKS: dict[str, Callable[[Graph], list[str]]] = {
    "lowered": check_lowered,
    "quantized": _quantized,
}


def missing(prop: str, graph: Graph) -> list[str]:
    """Why ``graph`` lacks property ``prop`` (empty: it has it). A property without a check
    can only come from an earlier pass's ``ensures``."""
    check = CHECKS.get(prop)
    if check is None:
        return ["no earlier pass of this pipeline ensures it (add the pass that does)"]
    return check(graph)
