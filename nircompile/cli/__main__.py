"""``python -m nircompile.cli``: the ``nircompile`` command."""

from .process import entry

entry()
