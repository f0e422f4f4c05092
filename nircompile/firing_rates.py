"""``--firing-rates FILE``: the one reader of per-block firing rates, used by every target.

The file is a JSON object ``{block: rate}`` with each rate a number in [0, 1] (spikes per
neuron per timestep); keys starting with ``_`` are comments (the shipped
``backends/loihi2_sim/paper_firing_rates.json`` keeps its source and the printed rates
there) and are skipped. Anything else is a :class:`~nircompile.errors.UserError` naming the
file, the key and the fix.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from nircompile.errors import UserError

MAX_BYTES = 1 << 20


def load_firing_rates(path) -> dict[str, float]:
    """``{block: rate}`` from ``path`` (validated, comment keys dropped)."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"--firing-rates file {p} does not exist; pass a JSON file "
                        "{\"block\": rate, ...}")
    if p.stat().st_size > MAX_BYTES:
        raise UserError(f"--firing-rates file {p} is over {MAX_BYTES:,} bytes; pass a small "
                        "JSON object {\"block\": rate, ...}")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise UserError(f"--firing-rates file {p} is not valid JSON ({exc})") from exc
    except (RecursionError, ValueError) as exc:
        what = "nested too deeply" if isinstance(exc, RecursionError) else type(exc).__name__
        raise UserError(f"--firing-rates file {p} is not valid JSON ({what}); pass "
                        "{\"block\": rate, ...}") from None
    if not isinstance(data, dict):
        raise UserError(f"--firing-rates file {p} must hold a JSON object {{block: rate}}")
    rates = {}
    for k, v in data.items():
        if k.startswith("_"):
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or \
                not math.isfinite(v) or not 0 <= v <= 1:
            shown = k if len(k) <= 40 else k[:37] + "..."
            raise UserError(f"--firing-rates {p}: rate of {shown!r} must be a number in "
                            "[0, 1]; fix that entry")
        rates[k] = float(v)
    return rates
