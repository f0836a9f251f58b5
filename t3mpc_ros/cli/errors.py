"""
One way to fail: the exit codes of every executable and the error of bad user input.

An :class:`InputError` carries one line saying what is wrong, with which value and what is
allowed; an executable prints it (``prog: message``) and exits with :data:`EXIT_BAD_INPUT`
before anything runs (docs/errors.md).
"""

from typing import Optional

#: Exit codes shared by the executables (docs/errors.md).
EXIT_OK = 0


EXIT_FAILED = 1          # a node died (bringup), or an internal error


EXIT_BAD_INPUT = 2       # bad argument, file, key or value: nothing was run


EXIT_DIVERGED = 3        # a run stopped because it diverged (simulate, bringup)


EXIT_FALLBACKS = 4       # a run completed but too many QP steps fell back (simulate, bringup)


class InputError(Exception):
    """Bad command-line input or input file; the message says what and where (one line)."""


def one_line(err: BaseException, prefix: Optional[str] = None) -> str:
    """Return an error message on one line (newlines and runs of spaces collapsed)."""
    text = ' '.join(str(err).split()) or type(err).__name__
    return '{}: {}'.format(prefix, text) if prefix else text
