"""The per-user cache directory: the one place nircompile writes cached files.

Compiled numba kernels (``backends/loihi2_sim/lif_kernel.py``) are cached here, never inside
the installed package: files left in a package folder outlive ``pip uninstall`` and turn the
folder into a namespace package that shadows a later install.

The directory is ``$XDG_CACHE_HOME/nircompile`` when ``XDG_CACHE_HOME`` is an absolute path,
else ``~/.cache/nircompile``. When it cannot be created or written, there is no cache (None):
callers then compile in memory, once per process.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

APP = "nircompile"


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/nircompile`` (an absolute XDG_CACHE_HOME only, as the XDG base
    directory specification asks), else ``~/.cache/nircompile``; not created here."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
    return base / APP


def user_cache_dir(name: str) -> Path | None:
    """The writable cache folder ``<cache_root>/<name>``, created if missing; None when it
    cannot be created or written (no home directory, a read-only file system, ...)."""
    try:
        path = cache_root() / name
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except (OSError, RuntimeError):   # RuntimeError: Path.home() without a home directory
        return None
    return path
