"""Wall time per phase of a run, for ``report.json`` ``timing``.

The driver records its phases (load, passes, the target, report writing); a backend adds its
own (simulator build, simulation, float reference runs, parity) through the
:class:`PhaseTimer` on ``ctx.timer``. Seconds are wall-clock (``time.perf_counter``), rounded
to milliseconds; a phase timed twice adds up.
"""

from __future__ import annotations

import contextlib
import time


class PhaseTimer:
    """Seconds by phase name, in the order the phases first ran."""

    def __init__(self):
        self.t0 = time.perf_counter()
        self.phases: dict[str, float] = {}
        self.background: dict[str, float] = {}

    def add(self, name: str, seconds: float) -> None:
        self.phases[name] = self.phases.get(name, 0.0) + float(seconds)

    def add_background(self, name: str, seconds: float) -> None:
        """Seconds of work that ran on another thread beside the phases (not part of their
        sum: the phases that waited for it include the wait)."""
        self.background[name] = self.background.get(name, 0.0) + float(seconds)

    @contextlib.contextmanager
    def phase(self, name: str):
        """Time the ``with`` block as phase ``name``."""
        t = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t)

    def report(self, passes: list[dict] | None = None) -> dict:
        """The ``timing`` section: ``total_s`` (since the timer was made), ``phases``
        (name -> s), ``background`` (work on other threads beside the phases, name -> s)
        and ``passes`` (pass name -> s, from the pass manager's records)."""
        out = {"total_s": round(time.perf_counter() - self.t0, 3),
               "phases": {k: round(v, 3) for k, v in self.phases.items()}}
        if self.background:
            out["background"] = {k: round(v, 3) for k, v in self.background.items()}
        if passes:
            per = {}
            for r in passes:
                per[r["name"]] = round(per.get(r["name"], 0.0) + r["seconds"], 3)
            out["passes"] = per
        return out


def timing_line(timing: dict, most: int = 5) -> str:
    """One short line for the console, the longest phases first:
    ``time 9.1 s: simulation 4.0, passes 3.4, load and trace 1.2, other 0.5``."""
    phases = sorted((timing.get("phases") or {}).items(), key=lambda kv: -kv[1])
    parts = [f"{k} {v:.1f}" for k, v in phases[:most] if v >= 0.05]
    rest = sum(v for _, v in phases[most:])
    if rest >= 0.05:
        parts.append(f"other {rest:.1f}")
    return f"time {timing.get('total_s', 0):.1f} s" + (": " + ", ".join(parts) if parts else "")
