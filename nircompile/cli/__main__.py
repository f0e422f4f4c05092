"""``python -m nircompile.cli``: the ``nircompile`` command."""

import sys

from .app import main

sys.exit(main())
