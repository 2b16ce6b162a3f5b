"""rpic: FMUs, runs, the paper's figures, SSP export and step-size studies from the command line.

Every failure that is not a bug ends with one line on stderr that says what to fix and an exit
code by its kind (orchestrator.errors): 2 bad input, 3 a run that failed or stopped early,
4 an environment problem. A bug is not disguised as any of these: its traceback is shown.
Ctrl-C or SIGTERM stops a command where it is: one line says what it kept, and the exit code is
128 + the signal's number (orchestrator.interrupt).
"""
from __future__ import annotations

import sys
import warnings
from typing import TYPE_CHECKING, Optional, Sequence

from orchestrator.errors import RpicError, show_warning_in_one_line
from orchestrator.interrupt import STOP, Interrupted, ignore_late_signals, interrupted, stopping_on_signals

if TYPE_CHECKING:
    from orchestrator.cli.shared import OneLineParser


def build_parser() -> "OneLineParser":
    from orchestrator.cli import runs, ssp, sweep
    from orchestrator.cli.shared import OneLineParser

    p = OneLineParser(prog="rpic", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=OneLineParser)
    runs.register(sub)  # build-fmus, run (also --ssp), reproduce
    ssp.register(sub)  # export-ssp
    sweep.register(sub)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """The command of ``argv`` (the process's own command line when None: then a signal after
    the command has ended is ignored, and the process exits with its code: ``ignore_late_signals``)."""
    code: Optional[int] = None
    try:
        # The handlers go in before the commands are imported (0.2 s): a SIGTERM there would end
        # the process without a line, and a Ctrl-C with a traceback.
        with warnings.catch_warnings(), stopping_on_signals(restore=argv is not None):
            warnings.showwarning = show_warning_in_one_line
            try:
                args = build_parser().parse_args(argv)
                code = args.func(args)
            except RpicError as e:
                print(f"rpic: error: {e}", file=sys.stderr)
                code = e.exit_code
            except KeyboardInterrupt as e:  # the command said what it kept, or it had nothing to keep
                code = _stopped(e)
            STOP.ended = True  # from here a signal finds the exit code decided
    except KeyboardInterrupt as e:  # the signal came as the command returned: it undoes nothing
        code = _stopped(e) if code is None else code
    except SystemExit as e:  # argparse's --help or usage error
        code = e.code if isinstance(e.code, int) else int(e.code is not None)
        raise
    finally:
        if argv is None and code is not None:
            ignore_late_signals()
    return code


def _stopped(e: KeyboardInterrupt) -> int:
    """The one line of an interruption, and its exit code."""
    stop = e if isinstance(e, Interrupted) else interrupted()
    print(f"rpic: {stop.line()}", file=sys.stderr)
    return stop.exit_code


if __name__ == "__main__":
    sys.exit(main())
