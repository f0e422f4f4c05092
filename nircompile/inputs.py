"""Checks of input files and of values read from them, shared by the commands.

Every file argument must be a regular file (or a symbolic link to one): a FIFO would block
the run until someone writes to it, a device such as ``/dev/zero`` never ends, a directory
is not a file. :func:`regular_file` refuses them before anything is opened.
"""

from __future__ import annotations

import math
import os
import stat
from pathlib import Path

from .errors import UserError

#: a ``--rates-from`` report larger than this is refused unread
MAX_REPORT_BYTES = 256 << 20


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def regular_file(path, what: str) -> Path:
    """``path`` after checking it names an existing regular file (exit 2 otherwise)."""
    from .validate_journal import escaped
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise UserError(f"{what} {escaped(p)} does not exist; check the path") from None
    except OSError as exc:
        raise UserError(f"{what} {escaped(p)} cannot be read ({exc.strerror or exc}); check "
                        "the path") from None
    if not stat.S_ISREG(st.st_mode):
        raise UserError(f"{what} {escaped(p)} is {_kind(st.st_mode)}; pass a regular file")
    return p


def check_rates(rates: dict, populations: dict, sizes: dict, src) -> None:
    """Firing rates read from a report (``rates_from``): every rate finite and within
    [0, 1] spikes per neuron per step, and the report's populations and their sizes equal to
    this model's (``populations``: name -> neurons of this model; ``sizes``: name -> the
    report's neuron counts, or None where the report gives none)."""
    from .errors import OptionError
    from .validate_journal import escaped
    for name, r in rates.items():
        if not (isinstance(r, (int, float)) and math.isfinite(r) and 0.0 <= r <= 1.0):
            raise OptionError("rates_from", str(src), f"gives population {escaped(name)} the "
                              f"firing rate {escaped(r)}, not a finite rate in [0, 1] spikes "
                              "per neuron per step; pass the report of a loihi2-sim run")
    extra = sorted(set(rates) - set(populations))
    missing = sorted(set(populations) - set(rates))
    if extra or missing:
        which = (f"names population {escaped(extra[0])}, which this model lacks" if extra
                 else f"lacks population {escaped(missing[0])} of this model")
        raise OptionError("rates_from", str(src), f"{which}; pass the report of a loihi2-sim "
                          "run of this model")
    for name, n in populations.items():
        got = sizes.get(name)
        if got is not None and got != n:
            raise OptionError("rates_from", str(src), f"gives population {escaped(name)} "
                              f"{escaped(got)} neurons, this model has {n:,}; pass the report "
                              "of a loihi2-sim run of this model")


def checked_report_rates(ctx, src, layers) -> dict:
    """The per-population firing rates of a loihi2-sim report's ``layers`` for the run of
    ``ctx`` (``rates_from``), checked with :func:`check_rates` against the traced graph's
    LIF populations and their neuron counts."""
    import numpy as np
    rates, sizes = {}, {}
    for r in layers:
        if isinstance(r, dict) and isinstance(r.get("name"), str) and "firing_rate" in r:
            rates[r["name"]] = r["firing_rate"]
            n = r.get("neurons")
            sizes[r["name"]] = n if isinstance(n, int) and not isinstance(n, bool) else None
    shapes = ctx.graph.infer_shapes()
    pops = {n: int(np.prod(shapes[n])) for n in ctx.graph.lif_names()}
    check_rates(rates, pops, sizes, src)
    return {k: float(v) for k, v in rates.items()}


def rates_file(src, outdir) -> Path:
    """``rates_from`` as a file: a regular file, outside OUTDIR (the run replaces OUTDIR, so
    a report inside it is about to be overwritten)."""
    from .errors import OptionError
    p = regular_file(src, "--rates-from file")
    if p.stat().st_size > MAX_REPORT_BYTES:
        raise OptionError("rates_from", str(src), f"is over {MAX_REPORT_BYTES >> 20} MiB, "
                          "larger than any report.json; pass the report of a loihi2-sim run")
    if outdir is not None:
        real, out = Path(os.path.realpath(p)), Path(os.path.realpath(outdir))
        if out == real or out in real.parents:
            raise OptionError("rates_from", str(src), "is inside the output directory this "
                              "run replaces; copy the report elsewhere first")
    return p
