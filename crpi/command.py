"""What the three commands (``crpi``, ``hil``, ``firmware-sim``) share about running: the one
``error: ...`` line, the exit codes, ``--debug``, and Ctrl-C.

It lives in the lowest package, which the other two import, and imports nothing of ours:

    parser = argparse.ArgumentParser(prog="tool")
    add_debug(parser)
    ...
    return run_command(parser, argv, dispatch, known=(MyError,))

Bad input, a missing file or a bus that cannot be opened are *expected* errors: their message
alone is printed. Anything else is a bug or a surprise: its type is printed too, with the hint
to give ``--debug``, which raises it with its traceback instead.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "add_debug",
    "error_line",
    "run_command",
]

EXIT_OK = 0
EXIT_BAD_INPUT = 2  # bad arguments or input: nothing was done
EXIT_INTERRUPTED = 130  # SIGINT (Ctrl-C)


def add_debug(parser: argparse.ArgumentParser) -> None:
    """The ``--debug`` flag every command has."""
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")


def error_line(exc: BaseException, known: tuple[type[BaseException], ...] = ()) -> str:
    """The one line ``error: ...`` for an exception: its message for the expected kinds
    (``ValueError``, ``OSError`` and ``known``), else its type as well; always one line."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, MemoryError):
        text = f"out of memory ({text}); the input asks for more than this machine has"
    elif isinstance(exc, RecursionError):
        text = f"input nested too deep ({text})"
    elif not isinstance(exc, (ValueError, OSError, *known)):
        text = f"{type(exc).__name__}: {text} (give --debug for the traceback)"
    return f"error: {text}"


def run_command(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    dispatch: Callable[[argparse.Namespace], int],
    *,
    known: tuple[type[BaseException], ...] = (),
) -> int:
    """Parse ``argv`` and run ``dispatch(args)``; its return value is the exit code. An
    exception becomes one ``error:`` line and exit code 2 (``--debug``: raised instead);
    Ctrl-C is ``error: interrupted`` and 130. argparse's own errors exit 2 as usual."""
    args = parser.parse_args(argv)
    try:
        return int(dispatch(args))
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        if getattr(args, "debug", False):
            raise
        print(error_line(exc, known), file=sys.stderr)
        return EXIT_BAD_INPUT
