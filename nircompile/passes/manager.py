"""Pass infrastructure.

A *pass* is any callable ``apply(graph) -> (graph, changed)`` with a ``name`` attribute (a
class with ``name`` and ``__call__``, or a plain function, whose ``__name__`` is used).  Passes
that need data (calibration frames, a chip profile) receive it at construction.  A pass may
mutate and return the graph it was given; the manager never relies on the input staying intact.
A pass may expose a ``report`` attribute (a JSON-able dict) that the manager collects.

:class:`PassManager` runs an explicit list of passes in order.  After every pass it calls
``graph.verify()``; a non-empty problem list raises :class:`PassError` naming the failing pass
and the passes that ran before it.  ``dump_ir=DIR`` writes ``DIR/NN_passname.json``
(``nircompile.ir.to_json``) after each pass (``00_input.json`` is the graph before the first);
``stop_after=NAME`` stops after the pass of that name.  A pass listed with ``fixed_point=True``
(see :meth:`PassManager.__init__`) is repeated until it reports ``changed=False``.
A pass may declare ``requires`` and ``ensures`` (tuples of property names,
:mod:`.properties`): before the pass runs, each requirement that no earlier pass of the run
ensured is checked on the graph, and a missing one raises :class:`PassError` naming it.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from nircompile.errors import UserError
from nircompile.ir import Graph, to_json

from . import properties


class PassError(RuntimeError):
    """The graph failed ``verify()`` (or the pass raised) after pass ``pass_name``."""

    def __init__(self, pass_name: str, before: list[str], problems: list[str],
                 what: str = "produced an invalid graph"):
        self.pass_name, self.before, self.problems = pass_name, list(before), list(problems)
        ran = ", ".join(before) if before else "none"
        super().__init__(f"pass {pass_name!r} {what} (passes run before it: "
                         f"{ran}): " + "; ".join(problems[:10])
                         + (f" (+{len(problems) - 10} more)" if len(problems) > 10 else ""))


def pass_name(p) -> str:
    return getattr(p, "name", None) or getattr(p, "__name__", None) or type(p).__name__


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


@dataclass
class PassRecord:
    name: str
    changed: bool
    seconds: float
    iterations: int = 1


@dataclass
class PassManager:
    """Run ``passes`` (a list of pass callables) on a graph.

    ``fixed_point``: names of passes repeated until they report no change (at most
    ``max_iterations`` times).  ``dump_ir``: directory for the per-pass IR dumps.
    ``stop_after``: name of the last pass to run (``UserError`` if no pass has that name).
    """

    passes: list
    dump_ir: str | Path | None = None
    stop_after: str | None = None
    fixed_point: tuple[str, ...] = ()
    max_iterations: int = 20
    records: list[PassRecord] = field(default_factory=list)
    reports: dict = field(default_factory=dict)

    def __post_init__(self):
        names = [pass_name(p) for p in self.passes]
        if self.stop_after is not None and self.stop_after not in names:
            raise UserError(f"--stop-after {self.stop_after!r} is not a pass of this pipeline; "
                            f"use one of: {', '.join(names)}")

    @property
    def passes_run(self) -> list[str]:
        return [r.name for r in self.records]

    def _dump(self, k: int, name: str, graph: Graph) -> None:
        if self.dump_ir is None:
            return
        d = Path(self.dump_ir)
        try:
            d.mkdir(parents=True, exist_ok=True)
            (d / f"{k:02d}_{_safe(name)}.json").write_text(to_json(graph))
        except OSError as exc:
            raise UserError(f"cannot write --dump-ir directory {d} ({exc.strerror or exc}); "
                            "choose another directory") from exc

    def run(self, graph: Graph, on_pass: Callable | None = None) -> Graph:
        """Run the pipeline; returns the final graph.  ``on_pass(name, graph)`` is called
        after each pass (the pipeline uses it to keep intermediate graphs)."""
        problems = graph.verify()
        if problems:
            raise PassError("<input>", [], problems)
        self._dump(0, "input", graph)
        ensured: set[str] = set()
        for k, p in enumerate(self.passes, start=1):
            name = pass_name(p)
            for prop in getattr(p, "requires", ()):
                if prop not in ensured:
                    why = properties.missing(prop, graph)
                    if why:
                        raise PassError(name, self.passes_run, why,
                                        what=f"requires a {prop} graph, which this one is not")
                    ensured.add(prop)
            t0 = time.perf_counter()
            changed_any, it = False, 0
            while True:
                it += 1
                try:
                    graph, changed = p(graph)
                except (UserError, PassError):
                    raise
                except Exception as exc:
                    raise PassError(name, self.passes_run,
                                    [f"the pass raised {type(exc).__name__}: {exc}"]) from exc
                problems = graph.verify()
                if problems:
                    raise PassError(name, self.passes_run, problems)
                changed_any |= bool(changed)
                if name not in self.fixed_point or not changed or it >= self.max_iterations:
                    break
            self.records.append(PassRecord(name, changed_any, time.perf_counter() - t0, it))
            ensured.update(getattr(p, "ensures", ()))
            rep = getattr(p, "report", None)
            if rep:
                self.reports[name] = rep
            self._dump(k, name, graph)
            if on_pass is not None:
                on_pass(name, graph)
            if self.stop_after == name:
                break
        return graph
