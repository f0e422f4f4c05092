"""What a target declares and what the driver hands it (the contract between the core and a
backend; the registry of targets is :mod:`nircompile.targets`).

A backend declares one :class:`Target`: its ``name`` (``--target NAME``), a one-line
``summary`` for ``--help``, what it ``needs`` from the driver (:class:`Needs`), the options
of its own (``options``: :class:`~nircompile.options.Option` objects of
:data:`nircompile.options.OPTIONS`), the passes it adds after quantization (``flow``:
options -> names of :data:`nircompile.passes.pipelines.TARGET_PASSES`), the services it uses
(``services``: names from :data:`SERVICES`) and ``run(ctx, compiled) -> exit code``.
``start(ctx) -> handle``, when given, begins work that needs only the traced graph before
the pipeline runs (loihi2-sim starts its float reference run on a core the calibration
passes leave idle); the driver puts the handle on ``ctx.started`` and calls its ``close()``
when the run ends, normally or not (a handle stops what is still running there). A handle
may also offer what :class:`StartedWork` names, which the driver then uses.
``needs_passes(graph) -> bool``, when given, says whether this graph needs the pipeline at
all (the NIR export folds GroupNorm by calibration only when the graph has one); when it
says no, ``compiled`` is None.

The driver (:func:`nircompile.api.run_target`) runs the pass pipeline once for what the target
needs and calls ``run`` with the :class:`~nircompile.passes.pipelines.CompileResult`
(``compiled.graph``: the quantized, lowered graph for :attr:`Needs.QUANTIZED`, the folded float
graph for :attr:`Needs.FOLDED`; ``compiled.folded_graph``: the float graph after the lowering
passes) or ``None`` for :attr:`Needs.FLOAT` (the traced graph is ``ctx.graph``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol

from .options import PASS_OPTIONS, QUANTIZER_OPTIONS, CompileOptions, Option

#: services a target may ask the driver for (set on the RunContext): ``family`` (the model
#: family of ``--fit``, from the frontend), ``bundle_writer`` (``(graph, out) -> files``, the
#: integer bundle writer), ``lower_member`` (``(traced graph) -> quantized lowered graph`` by
#: the run's pipeline and options, for the family members of ``--fit``)
SERVICES = frozenset({"family", "bundle_writer", "lower_member"})


class StartedWork(Protocol):
    """What a ``start`` hook returns. ``close()`` is required; the rest is optional, and the
    driver asks for it with ``getattr``:

    * ``traced_steps(n) -> FloatRun | None``: the traced graph's float run on this run's
      input for its first ``n`` steps (:func:`nircompile.executor.run_float`'s result:
      every LIF's spikes, every Output's values), when the handle runs that graph anyway
      and kept them (``ctx.check_steps``); the driver's trace check compares them with the
      model's forward instead of running the graph a second time. None: run it yourself.
    """

    def close(self) -> None: ...


class Needs(Enum):
    """What a target needs from the pass pipeline."""

    FLOAT = "float"           #: the traced float graph only; the pipeline does not run
    FOLDED = "folded"         #: the lowering passes (fold, lower), no quantization
    QUANTIZED = "quantized"   #: the lowering passes, quantize, the target's flow, limits

    @property
    def options(self) -> tuple[Option, ...]:
        """The options that come with what is needed (the passes', the quantizer's)."""
        if self is Needs.FLOAT:
            return ()
        return PASS_OPTIONS + (QUANTIZER_OPTIONS if self is Needs.QUANTIZED else ())


def no_flow(options: CompileOptions) -> tuple[str, ...]:
    """The flow of a target that adds no pass after quantization."""
    return ()


@dataclass(frozen=True)
class Target:
    """One target's declaration (see the module docstring)."""

    name: str
    summary: str
    needs: Needs
    run: Callable
    options: tuple[Option, ...] = ()
    flow: Callable[[CompileOptions], tuple[str, ...]] = no_flow
    services: frozenset[str] = field(default_factory=frozenset)
    needs_passes: Callable | None = None
    start: Callable | None = None
    #: the file names the target may write into OUTDIR besides ``report.json`` (an
    #: ``--html`` file inside OUTDIR must not take one of them)
    outputs: tuple[str, ...] = ()

    def __post_init__(self):
        unknown = set(self.services) - SERVICES
        if unknown:
            raise ValueError(f"target {self.name}: unknown services {sorted(unknown)}; "
                             f"known: {sorted(SERVICES)}")
        if self.flow is not no_flow and self.needs is not Needs.QUANTIZED:
            raise ValueError(f"target {self.name}: a flow runs after quantization, so it "
                             "needs Needs.QUANTIZED")

    @property
    def accepts(self) -> tuple[Option, ...]:
        """Every option this target accepts: those of what it needs, then its own."""
        seen = dict.fromkeys(self.needs.options + self.options)
        return tuple(seen)
