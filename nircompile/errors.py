"""Exception types that the CLI maps to exit codes.

* :class:`UserError` (exit 2): bad input or usage; its message is one line naming the problem
  and the fix.
* :class:`ParityError` (exit 3): the parity verdict failed ``--parity-threshold``.
Anything else escaping to the CLI is an internal error (exit 1).
"""


class UserError(Exception):
    """Bad input or usage. ``str(err)`` is the one line shown to the user."""


class ParityError(Exception):
    """The simulator's parity against the float model fell below the requested threshold."""


class MissingDependency(UserError):
    """An optional package is not installed; the message names the pip command."""
