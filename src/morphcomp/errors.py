"""The exception every user-facing error derives from.

The CLI prints a :class:`MorphcompError` as one line on stderr and exits 2; anything else is a bug
and keeps its traceback.
"""


class MorphcompError(Exception):
    """Bad input or a failed precondition; the message names the problem and, where it can, the fix."""


def first_line(err: BaseException) -> str:
    """The first line of an exception's message, or its type's name: for a one-line error."""
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__
