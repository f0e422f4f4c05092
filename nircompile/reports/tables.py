"""Terminal tables (rich). Reports are data first (``report.json``); these only render."""

from __future__ import annotations

import textwrap

from rich.console import Console
from rich.table import Table


def console_for(args) -> Console | None:
    """Console for human-readable output; None with ``--json`` (stdout is then JSON only)."""
    if getattr(args, "json", False):
        return None
    return Console(highlight=False)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:,.1f}" if abs(v) >= 1000 else f"{v:.4f}"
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

    No cell is cut or wrapped and no value is left out (every column is at least as wide as
    its widest value; names come whole; headers, ``_`` shown as a space, wrap between words).
    A table wider than the console (80 columns in a narrow terminal or a pipe) is split into
    several tables over the columns, each repeating the first (name) column; when even one
    column does not fit beside the name, or the table has at most :data:`RECORD_ROWS` rows,
    it is printed as ``label: value`` lines instead."""
    console = console or Console(highlight=False)
    cells = [[_fmt(v) for v in r] for r in rows]

    def fits(idx):
        return _fits(_widths(cells, idx), _header_words(columns, idx), console.width)

    numeric = [any(isinstance(r[i], (int, float)) and not isinstance(r[i], bool) for r in rows)
               for i in range(len(columns))]
    everything = list(range(len(columns)))
    if fits(everything):
        _print_table(console, title, columns, cells, everything, numeric)
        return
    parts, cur = [], [0]
    for i in everything[1:]:
        if fits(cur + [i]):
            cur.append(i)
        elif len(cur) > 1:
            parts.append(cur)
            cur = [0, i]
        else:
            cur = None
            break
    if cur is None or len(cells) <= RECORD_ROWS:
        _print_records(console, title, columns, cells)
        return
    parts.append(cur)
    for k, idx in enumerate(parts, 1):
        _print_table(console, f"{title} ({k}/{len(parts)})", columns, cells, idx, numeric)


RECORD_ROWS = 3   # tables of at most this many rows become label: value lines when too wide


def _widths(cells: list[list[str]], idx: list[int]) -> list[int]:
    """The widest value of each column in ``idx``."""
    return [max([len(r[i]) for r in cells] + [1]) for i in idx]


def _header_words(columns: list[str], idx: list[int]) -> list[int]:
    """The longest word of each header in ``idx`` (headers wrap between words)."""
    return [max(len(w) for w in columns[i].replace("_", " ").split()) for i in idx]


def _print_table(console, title, columns, cells, keep, numeric) -> None:
    widths, words = _widths(cells, keep), _header_words(columns, keep)
    full = [len(columns[i]) for i in keep]
    # headers in full when they fit, else every column exactly as wide as it must be
    fixed = None if _fits(widths, full, console.width) else [
        max(w, h) for w, h in zip(widths, words)]
    t = Table(title=title, title_justify="left")
    for j, i in enumerate(keep):
        c = columns[i]
        is_name = c in NAME_COLUMNS or not numeric[i]
        t.add_column(c.replace("_", " "), justify="left" if is_name else "right",
                     min_width=widths[j] if cells else None,
                     width=fixed[j] if fixed else None, overflow="fold")
    for r in cells:
        t.add_row(*[r[i] for i in keep])
    console.print(t)


def _print_records(console, title, columns, cells) -> None:
    """``label: value`` lines: a one-row table as one line per column; otherwise one line
    per row (its first cell, then its other columns) when every row fits on one, else per
    row its first cell and then one line per column."""
    names = [c.replace("_", " ") for c in columns]

    def pairs(r, start):    # (column, value) of a row, empty cells left out
        return [(n, v) for n, v in zip(names[start:], r[start:]) if v != ""]

    def say(text: str, indent: str) -> None:   # wrapped between words, continuation indented
        console.print(textwrap.fill(text, console.width, initial_indent=indent,
                                    subsequent_indent=indent + "      ", break_long_words=False,
                                    break_on_hyphens=False), markup=False)

    console.print(title, markup=False)
    if len(cells) == 1:
        for n, v in pairs(cells[0], 0):
            say(f"{n}: {v}", "  ")
        return
    lines = [f"  {r[0]}: " + ", ".join(f"{n} {v}" for n, v in pairs(r, 1)) for r in cells]
    if all(len(line) <= console.width for line in lines):
        for line in lines:
            console.print(line, markup=False)
        return
    for r in cells:
        say(r[0], "  ")
        for n, v in pairs(r, 1):
            say(f"{n}: {v}", "    ")


def print_static(rep: dict, console: Console | None = None) -> None:
    cols = ["name", "op", "block", "macs_paper", "connections", "neurons", "params"]
    table("Layers", cols, [[r[c] for c in cols] for r in rep["layers"]], console)
    bcols = ["macs_paper", "connections", "neurons", "params"]
    table("Blocks", ["block"] + bcols,
          [[b] + [v[c] for c in bcols] for b, v in rep["blocks"].items()], console)
    t = rep["totals"]
    table("Totals", list(t), [[t[k] for k in t]], console)
