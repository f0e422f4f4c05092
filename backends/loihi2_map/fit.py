"""``--fit SYSTEM``: what fits a system's usable cores (chips x ``usable_cores``).

For a model family (the model's class with ``width`` / ``input_size`` constructor kwargs, as
the seed detector has; found from ``ctx.module`` and ``graph.meta["source"]``): for each width
multiplier of :data:`WIDTHS` the largest input size (a multiple of :data:`SIZE_STEP`) whose
mapping fits, by bisection (core count grows with input size). A width's network is traced
once; other sizes re-infer shapes from the same layers (mapping needs shapes, not weights).
Otherwise (a fixed model): the chips the mapping needs and whether the system holds them.
The fit search maps the traced stages (float graph) with fan-in relays, like the target.
"""

from __future__ import annotations

import inspect
import time

from nircompile.reports.progress import progress_bar

from .network import from_graph
from .partition import NoFit, partition

WIDTHS = (1.0, 0.75, 0.5, 0.375, 0.25, 0.125)
SIZE_STEP = 16


def cores_for(graph, prof, size: int | None = None) -> int | None:
    g = graph
    if size is not None:
        g = graph.copy()
        (inp,) = g.input_names()
        c = g.node(inp).shape[0]
        g.node(inp).shape = (c, size, size)
    try:
        net = from_graph(g)
        t = partition(net, prof)
    except NoFit:
        return None
    return sum(x.n_tiles for x in t.values())


def _family(ctx):
    mod = getattr(ctx, "module", None)
    if mod is None:
        return None
    try:
        params = inspect.signature(type(mod).__init__).parameters
    except (TypeError, ValueError):
        return None
    if "width" not in params or "input_size" not in params:
        return None
    kwargs = dict(((ctx.graph.meta.get("source") or {}).get("kwargs")) or {})
    return type(mod), kwargs


def fit(ctx, graph, prof, system: str, n_cores: int, widths=WIDTHS, max_size: int = 1280,
        time_budget_s: float = 240.0) -> dict:
    cap = prof.systems[system]["chips"] * prof.usable_cores
    chips = -(-n_cores // prof.usable_cores)
    res = {"system": system, "usable_cores": cap, "model_cores": n_cores,
           "model_chips": chips, "model_fits": n_cores <= cap}
    fam = _family(ctx)
    if fam is None:
        res["summary"] = (f"the model needs {n_cores:,} cores = {chips:,} chips; {system} has "
                          f"{cap:,} usable cores: {'fits' if n_cores <= cap else 'does not fit'}")
        return res
    cls, kwargs = fam
    t0 = time.perf_counter()
    rows = []
    C = tuple(ctx.graph.node(ctx.graph.input_names()[0]).shape)[0]
    with progress_bar(getattr(ctx, "console", None), f"fit search ({system}): widths",
                      len(widths)) as advance:
        for w in widths:
            rows.append(_fit_width(cls, kwargs, w, C, prof, cap, max_size, t0, time_budget_s))
            advance()
    res["family"] = f"{cls.__module__}:{cls.__name__}"
    res["search"] = rows
    res["seconds"] = round(time.perf_counter() - t0, 2)
    fits = [r for r in rows if r.get("max_input_size")]
    full = next((r for r in rows if r["width"] == 1.0), None)
    at_size = [r for r in fits if r["max_input_size"] >= int(kwargs.get("input_size", 320))]
    res["summary"] = (
        f"{system} ({cap:,} usable cores): model as given needs {n_cores:,} cores "
        f"({chips:,} chips, {'fits' if n_cores <= cap else 'does not fit'}); "
        f"width 1.0 fits up to {full and full.get('max_input_size')}x"
        f"{full and full.get('max_input_size')}; largest width fitting "
        f"{kwargs.get('input_size', 320)}x{kwargs.get('input_size', 320)}: "
        f"{max((r['width'] for r in at_size), default=None)}")
    return res


def _fit_width(cls, kwargs: dict, w: float, C: int, prof, cap: int, max_size: int, t0: float,
               time_budget_s: float) -> dict:
    """The largest input size (bisection over multiples of :data:`SIZE_STEP`) at width ``w``
    whose mapping fits ``cap`` cores."""
    from nircompile.frontends.snntorch_fx import trace
    if time.perf_counter() - t0 > time_budget_s:
        return {"width": w, "skipped": "time budget"}
    model = cls(**dict(kwargs, width=w, input_size=64)).eval()
    g = trace(model, (C, 64, 64))
    lo, hi = 0, max_size // SIZE_STEP   # sizes k * SIZE_STEP; lo fits (0 = none)
    best_cores = None
    while lo < hi:
        mid = (lo + hi + 1) // 2
        c = cores_for(g, prof, mid * SIZE_STEP)
        if c is not None and c <= cap:
            lo, best_cores = mid, c
        else:
            hi = mid - 1
    return {"width": w, "max_input_size": lo * SIZE_STEP or None, "cores": best_cores}
