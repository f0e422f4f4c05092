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


class OptionError(UserError):
    """An option has a bad value. ``str(err)`` names the API keyword
    (``timesteps=0 is out of range; ...``); :meth:`cli_message` names the CLI flag."""

    def __init__(self, option: str, value, problem: str):
        self.option, self.value, self.problem = option, value, problem
        super().__init__(f"{option} {problem}" if value is None else
                         f"{option}={value!r} {problem}")

    @property
    def flag(self) -> str:
        return "--" + self.option.replace("_", "-")

    def cli_message(self) -> str:
        if self.value is None:   # an option not given ("--timesteps is not given ...")
            return f"{self.flag} {self.problem}"
        return f"{self.flag} {self.value} {self.problem}"


#: ``errno`` values of a write that ran out of room: file-size limit, disk full, quota
STORAGE_ERRNOS = frozenset({27, 28, 122})    # EFBIG, ENOSPC, EDQUOT (Linux numbers)


def storage_errors_as_user_errors(fn):
    """``fn()``, with a write past a file-size limit, onto a full disk or past a quota turned
    into a :class:`UserError` naming the file (bad circumstances, not a program error)."""
    import errno
    codes = STORAGE_ERRNOS | {getattr(errno, n) for n in ("EFBIG", "ENOSPC", "EDQUOT")
                              if hasattr(errno, n)}
    try:
        return fn()
    except OSError as exc:
        if exc.errno not in codes:
            raise
        where = f" writing {exc.filename}" if exc.filename else ""
        raise UserError(f"no room{where}: {exc.strerror or exc} (file-size limit, full disk "
                        "or quota); free space, raise the limit or choose another "
                        "-o/--outdir") from exc
