"""Failures by kind. Each layer raises the kind it knows; the command line turns a kind into its
exit code and one line on stderr. Anything that is not an ``RpicError`` is a bug and is never
reported as one of these (the command line lets it through with its traceback).

- :class:`BadInput`: the user's input cannot be run (a value, a name, a file); the message says
  what to fix.
- :class:`RunFailed`: an FMU failed during a run (a call returned Discard, Error or Fatal).
- :class:`EnvironmentProblem`: the machine, not the input (no C compiler, an unwritable cache or
  output folder, a Dask scheduler that does not answer); the message says what to do.
"""
from __future__ import annotations

import sys

EXIT_BAD_INPUT = 2
EXIT_RUN_FAILED = 3
EXIT_ENVIRONMENT = 4


class RpicError(Exception):
    """A failure that is not a bug; ``exit_code`` is what the command line exits with."""

    exit_code = 1


class BadInput(RpicError, ValueError):
    """The input cannot be run; the message names the bad value and says what to fix."""

    exit_code = EXIT_BAD_INPUT


class RunFailed(RpicError):
    """An FMU failed during a run (or a run stopped before its end)."""

    exit_code = EXIT_RUN_FAILED


class EnvironmentProblem(RpicError):
    """The environment, not the input, prevents the work; the message says what to do."""

    exit_code = EXIT_ENVIRONMENT


def show_warning_in_one_line(message, category, filename, lineno, file=None, line=None) -> None:
    """A ``warnings.showwarning`` that prints "rpic: warning: ..." as one line on stderr (not
    Python's two: the source location and its line), as the command line reports everything."""
    text = " ".join(str(message).split())
    # one write, newline included: stderr writes through, so print's two writes (text, then
    # "\n") from two worker processes can interleave into one line
    (file if file is not None else sys.stderr).write(f"rpic: warning: {text}\n")


def warnings_in_one_line() -> None:
    """Show every warning of this process in one line (for the command line's worker processes)."""
    import warnings

    warnings.showwarning = show_warning_in_one_line
