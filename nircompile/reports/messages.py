"""What the command line says at the end of a run: the files written, and the report's
warnings on stderr.

Every warning of the report is printed as one line (``nircompile: warning: ...``), at most
:data:`MAX_WARNINGS` of them, then one line counting the rest (all are in ``report.json``).
Nothing is printed with ``--json`` (the caller passes no console then), so stdout stays JSON.
"""

from __future__ import annotations

import os
import sys

MAX_WARNINGS = 10


def one_line(text) -> str:
    """``text`` with every run of whitespace (newlines included) as one space."""
    return " ".join(str(text).split())


def print_warnings(warnings, file=None, limit: int = MAX_WARNINGS) -> None:
    """One stderr line per warning (at most ``limit``), then ``... and N more``."""
    file = sys.stderr if file is None else file
    warnings = list(warnings or [])
    for w in warnings[:limit]:
        print(f"nircompile: warning: {one_line(w)}", file=file)
    if len(warnings) > limit:
        print(f"nircompile: ... and {len(warnings) - limit} more warnings "
              "(all are in report.json)", file=file)


def written_files(res) -> list:
    """The paths a run wrote, each once (an ``--html`` file inside OUTDIR is one of the
    run's files too)."""
    seen, out = set(), []
    for f in [res.path / f for f in res.files] + ([res.html] if res.html else []):
        key = os.path.realpath(f)
        if key not in seen:
            seen.add(key)
            out.append(f)
    return out


def print_run_end(console, res) -> None:
    """The end of a human-readable run: ``wrote ...`` on the console, warnings on stderr.
    Nothing when ``console`` is None (``--json``)."""
    if console is None:
        return
    console.print(f"wrote {', '.join(str(f) for f in written_files(res))}")
    print_warnings(res.report.get("warnings"))
