"""Terminal tables (rich). Reports are data first (``report.json``); these only render."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table


def console_for(args) -> Console | None:
    """Console for human-readable output; None with ``--json`` (stdout is then JSON only)."""
    if getattr(args, "json", False):
        return None
    return Console(highlight=False)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4f}"
    if isinstance(v, int):
        return f"{v:,}"
    return str(v)


def table(title: str, columns: list[str], rows: list[list], console: Console | None = None):
    """Print one table; numbers are right-aligned with thousands separators."""
    console = console or Console(highlight=False)
    t = Table(title=title, title_justify="left")
    for c in columns:
        t.add_column(c, justify="left" if c in ("name", "layer", "block", "op") else "right")
    for r in rows:
        t.add_row(*[_fmt(v) for v in r])
    console.print(t)


def print_static(rep: dict, console: Console | None = None) -> None:
    cols = ["name", "op", "block", "macs_paper", "connections", "neurons", "params"]
    table("Layers", cols, [[r[c] for c in cols] for r in rep["layers"]], console)
    bcols = ["macs_paper", "connections", "neurons", "params"]
    table("Blocks", ["block"] + bcols,
          [[b] + [v[c] for c in bcols] for b, v in rep["blocks"].items()], console)
    t = rep["totals"]
    table("Totals", list(t), [[t[k] for k in t]], console)
