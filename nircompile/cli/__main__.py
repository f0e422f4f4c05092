"""``python -m nircompile.cli``: the ``nircompile`` command."""

from .app import entry

entry()
