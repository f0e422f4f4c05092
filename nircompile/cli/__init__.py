"""The command line layer: ``nircompile MODEL --target T``, ``nircompile inspect MODEL`` and
``nircompile validate MODEL --data FRAMES -o OUTDIR`` (:mod:`.app`, :mod:`.validate`); the
console script's process set-up and exit are in :mod:`.process`.

Nothing in the core imports this package; it is a layer over :mod:`nircompile.api` and the
validate engine :mod:`nircompile.validate`.
"""

from .app import TARGETS, _resolve, build_inspect_parser, build_parser, main  # noqa: F401
from .process import entry, exit_now, keep_freed_memory  # noqa: F401

__all__ = ["main", "build_parser", "build_inspect_parser", "entry"]
