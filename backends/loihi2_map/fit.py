"""``--fit SYSTEM``: what fits a system's usable cores (chips x ``usable_cores``).

For a model family (``ctx.family``, handed over by the CLI: an object whose
``graph(width, input_size)`` gives the traced graph of a family member, see
``frontends/family.py``): for each width multiplier of :data:`WIDTHS` the largest input size
(a multiple of :data:`SIZE_STEP`) whose mapping fits, by bisection (core count grows with
input size). Each width's member is lowered once at :data:`BUILD_SIZE` by the driver
(``ctx.lower_member``: the run's pipeline and options, see
:func:`nircompile.passes.pipelines.lower_for_mapping`); other sizes are the same lowered network at
another frame size (:func:`nircompile.lowered.at_input_shape`: mapping needs shapes, not
weights). Otherwise (a fixed model): the chips the mapping needs and whether the system holds
them. The fit search maps with the profile's partitioner, like the target: ``lava`` (the
default ``loihi2``: what Lava's compiler is predicted to use) or ``search`` (this project's
partitioner with fan-in relays at the hardware limits).
"""

from __future__ import annotations

import time

from nircompile.lowered import Network as Lowered, at_input_shape, build_network
from nircompile.reports.progress import progress_bar

from . import lava
from .network import from_lowered
from .partition import NoFit, partition

WIDTHS = (1.0, 0.75, 0.5, 0.375, 0.25, 0.125)
SIZE_STEP = 16
BUILD_SIZE = 64   #: input size each family member is built and lowered at


def cores_for(net: Lowered, prof, size: int | None = None) -> int | None:
    """Cores the profile's partitioner gives the lowered network ``net`` (at frames of
    ``size x size`` when given); None when a population cannot be tiled."""
    if size is not None:
        net = at_input_shape(net, (net.input_shape[0], size, size))
    view = from_lowered(net)
    try:
        if getattr(prof, "partitioner", "search") == "lava":
            t, _ = lava.partition(view, prof)
        else:
            t = partition(view, prof)
    except NoFit:
        return None
    return sum(x.n_tiles for x in t.values())


def fit(ctx, prof, system: str, n_cores: int, widths=WIDTHS, max_size: int = 1280,
        time_budget_s: float = 240.0) -> dict:
    cap = prof.systems[system]["chips"] * prof.usable_cores
    chips = -(-n_cores // prof.usable_cores)
    res = {"system": system, "basis": getattr(prof, "partitioner", "search"),
           "usable_cores": cap, "model_cores": n_cores,
           "model_chips": chips, "model_fits": n_cores <= cap}
    fam = getattr(ctx, "family", None)
    if fam is None:
        res["summary"] = (f"the model needs {n_cores:,} cores = {chips:,} chips; {system} has "
                          f"{cap:,} usable cores: {'fits' if n_cores <= cap else 'does not fit'}")
        return res
    size = fam.input_size or 320
    t0 = time.perf_counter()
    rows = []
    with progress_bar(getattr(ctx, "console", None), f"fit search ({system}): widths",
                      len(widths)) as advance:
        for w in widths:
            rows.append(_fit_width(ctx, w, prof, cap, max_size, t0, time_budget_s))
            advance()
    res["family"] = fam.name
    res["search"] = rows
    res["seconds"] = round(time.perf_counter() - t0, 2)
    fits = [r for r in rows if r.get("max_input_size")]
    full = next((r for r in rows if r["width"] == 1.0), None)
    at_size = [r for r in fits if r["max_input_size"] >= size]
    res["summary"] = (
        f"{system} ({cap:,} usable cores): model as given needs {n_cores:,} cores "
        f"({chips:,} chips, {'fits' if n_cores <= cap else 'does not fit'}); "
        f"{_full_width_text(full)}; "
        + (f"largest width fitting {size}x{size}: {max(r['width'] for r in at_size)}"
           if at_size else f"no width fits {size}x{size}"))
    return res


def _full_width_text(row: dict | None) -> str:
    """What the search found for width 1.0, in words (never ``None``)."""
    if row is None:
        return "width 1.0 was not searched"
    if row.get("skipped"):
        return f"width 1.0 not searched ({row['skipped']} spent)"
    n = row.get("max_input_size")
    return f"width 1.0 fits up to {n}x{n}" if n else "width 1.0 fits at no input size"


def _fit_width(ctx, w: float, prof, cap: int, max_size: int, t0: float,
               time_budget_s: float) -> dict:
    """The largest input size (bisection over multiples of :data:`SIZE_STEP`) at width ``w``
    of the model family ``ctx.family`` whose mapping fits ``cap`` cores."""
    if time.perf_counter() - t0 > time_budget_s:
        return {"width": w, "skipped": "time budget"}
    net = build_network(ctx.lower_member(ctx.family.graph(w, BUILD_SIZE)))
    lo, hi = 0, max_size // SIZE_STEP   # sizes k * SIZE_STEP; lo fits (0 = none)
    best_cores = None
    while lo < hi:
        mid = (lo + hi + 1) // 2
        c = cores_for(net, prof, mid * SIZE_STEP)
        if c is not None and c <= cap:
            lo, best_cores = mid, c
        else:
            hi = mid - 1
    return {"width": w, "max_input_size": lo * SIZE_STEP or None, "cores": best_cores}
