"""Start a child process as a terminal would, so that the signal tests send what a user sends.

A shell that runs a job in the background (CI runners, ``cmd &`` in a script) starts it with
SIGINT ignored, and Python keeps an ignored SIGINT ignored: Ctrl-C never reaches such a
process, which is the Unix convention and what nircompile respects. A test that sends SIGINT
must therefore start its child with SIGINT's default disposition, as a foreground job in a
terminal has it; otherwise it measures how the test was launched.
"""

from __future__ import annotations

import signal


def as_in_a_terminal() -> None:
    """``preexec_fn`` for :class:`subprocess.Popen`: SIGINT and SIGTERM back to their
    default dispositions in the child (Python then installs its own Ctrl-C handler)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
