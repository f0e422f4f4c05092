"""Progress bars (rich) for steps that take more than a moment.

Bars are drawn only on a terminal console: ``console=None`` (``--json``, the Python API
without ``verbose``) or a console whose output is not a terminal gives a no-op, so a bar
never reaches a pipe, a log file or a JSON stdout. Bars are transient (gone when done).
"""

from __future__ import annotations

from contextlib import contextmanager

from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)


def enabled(console) -> bool:
    return console is not None and bool(getattr(console, "is_terminal", False))


def make_progress(console, rate_unit: str | None = None) -> Progress:
    """A rich Progress: description, bar, done/total, rate (``rate_unit``/s), elapsed, ETA."""
    cols = [SpinnerColumn(), TextColumn("[progress.description]{task.description}"),
            BarColumn(), MofNCompleteColumn()]
    if rate_unit:
        cols.append(TextColumn(f"{{task.fields[rate]}} {rate_unit}/s"))
    cols += [TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn()]
    return Progress(*cols, console=console, transient=True, disable=not enabled(console))


@contextmanager
def progress_bar(console, description: str, total: int | None):
    """Context manager yielding ``advance(steps=1, description=None)``."""
    bar = make_progress(console)
    with bar:
        task = bar.add_task(description, total=total)

        def advance(steps: int = 1, description: str | None = None) -> None:
            if description is None:
                bar.advance(task, steps)
            else:
                bar.update(task, advance=steps, description=description)
        yield advance


@contextmanager
def status(console, text: str):
    """A spinner with ``text`` while a step of unknown length runs (mapping search)."""
    if not enabled(console):
        yield
        return
    with console.status(text):
        yield
