"""The exception every user-facing error derives from.

The CLI prints a :class:`MorphcompError` as one line on stderr and exits 2; anything else is a bug
and keeps its traceback.
"""

import signal


class MorphcompError(Exception):
    """Bad input or a failed precondition; the message names the problem and, where it can, the fix."""


def first_line(err: BaseException) -> str:
    """The first line of an exception's message, or its type's name: for a one-line error."""
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


def describe_exit(exitcode: int | None) -> str:
    """A worker's exit status in words, e.g. 'worker died from signal SIGSEGV'."""
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = str(-exitcode)
        return f"worker died from signal {name}"
    return f"worker exited with status {exitcode} without a result"
