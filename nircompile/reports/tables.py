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


NAME_COLUMNS = ("name", "layer", "block", "op", "population", "reference", "bound", "model",
                "metric", "source")


def _fits(widths: list[int], header_words: list[int], total: int) -> bool:
    # rich's heavy-head box: one space padding each side of a cell, one rule between cells
    return sum(max(w, h) for w, h in zip(widths, header_words)) + 3 * len(widths) + 1 <= total


def table(title: str, columns: list[str], rows: list[list], console: Console | None = None):
    """Print one table; numbers right-aligned with thousands separators.

    No cell is cut or wrapped (every column is at least as wide as its widest value; names
    come whole): headers (``_`` shown as a space) wrap between words, and when the table is
    still wider than the console (80 columns in a narrow terminal or a pipe) columns are
    dropped from the right, with a note naming them (every value is in ``report.json``)."""
    console = console or Console(highlight=False)
    cells = [[_fmt(v) for v in r] for r in rows]
    keep = list(range(len(columns)))

    def widths(idx):
        return [max([len(r[i]) for r in cells] + [1]) for i in idx]

    def header_words(idx):
        return [max(len(w) for w in columns[i].replace("_", " ").split()) for i in idx]

    while len(keep) > 1 and not _fits(widths(keep), header_words(keep), console.width):
        keep.pop()
    dropped = [columns[i] for i in range(len(columns)) if i not in keep]
    full = [len(columns[i]) for i in keep]
    # headers in full when they fit, else every column exactly as wide as it must be
    fixed = None if _fits(widths(keep), full, console.width) else [
        max(w, h) for w, h in zip(widths(keep), header_words(keep))]
    t = Table(title=title, title_justify="left")
    for j, i in enumerate(keep):
        c = columns[i]
        is_name = c in NAME_COLUMNS or j == 0
        t.add_column(c.replace("_", " "), justify="left" if is_name else "right",
                     min_width=max(len(r[i]) for r in cells) if cells else None,
                     width=fixed[j] if fixed else None, overflow="fold")
    for r in cells:
        t.add_row(*[r[i] for i in keep])
    console.print(t)
    if dropped:
        console.print(f"  (columns not shown at {console.width} characters: "
                      f"{', '.join(dropped)}; all values are in report.json)")


def print_static(rep: dict, console: Console | None = None) -> None:
    cols = ["name", "op", "block", "macs_paper", "connections", "neurons", "params"]
    table("Layers", cols, [[r[c] for c in cols] for r in rep["layers"]], console)
    bcols = ["macs_paper", "connections", "neurons", "params"]
    table("Blocks", ["block"] + bcols,
          [[b] + [v[c] for c in bcols] for b, v in rep["blocks"].items()], console)
    t = rep["totals"]
    table("Totals", list(t), [[t[k] for k in t]], console)
