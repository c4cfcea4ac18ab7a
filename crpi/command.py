"""What the three commands (``crpi``, ``hil``, ``firmware-sim``) share about running: the one
``error: ...`` line, the exit codes, ``--debug``, and Ctrl-C.

It lives in the lowest package, which the other two import, and imports nothing of ours (but
``crpi.__version__`` when the distribution's metadata cannot be read):

    parser = Parser(prog="tool")
    add_version(parser, "tool")
    add_debug(parser)
    ...
    return run_command(parser, argv, dispatch, known=(MyError,))

Bad input, a missing file or a bus that cannot be opened are *expected* errors: their message
alone is printed. Anything else is a bug or a surprise: its type is printed too, with the hint
to give ``--debug``, which raises it with its traceback instead.

:class:`Parser` is the ``argparse.ArgumentParser`` of all three: it takes no abbreviation of a
flag (``--pol`` is not ``--policy``), and an argument it does not know is named by the parser
of the (sub)command it was given to, with that command's usage and the flag it was likely
meant to be, before any "the following arguments are required" is said.
"""

from __future__ import annotations

import argparse
import difflib
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "Parser",
    "add_debug",
    "add_version",
    "error_line",
    "run_command",
]

EXIT_OK = 0
EXIT_BAD_INPUT = 2  # bad arguments or input: nothing was done
EXIT_INTERRUPTED = 130  # SIGINT (Ctrl-C)


class _LenientError(Exception):
    """An error of :class:`Parser`'s lenient parse, left to the real one."""


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with ``allow_abbrev=False``, strict about every argument.

    argparse checks the required arguments before it reports the ones it did not know, and a
    subcommand hands what it did not know up to the top-level parser, which reports it with
    its own usage: plain argparse answers ``hil run --polcy x.npz`` with "the following
    arguments are required: --policy". Here each parser first parses with nothing required;
    any argument left over is an error of *that* parser (its usage, the argument, the flag it
    resembles). Only then is the real parse made. Subparsers made with
    ``add_subparsers().add_parser`` are of this class too (argparse makes them of the
    parent's class).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)
        self._lenient = False

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        arg_list = list(sys.argv[1:] if args is None else args)
        # With -h the help is printed by the real parse, which shows what is required.
        if not {"-h", "--help"} & set(arg_list):
            extras = self._lenient_extras(arg_list)
            if extras:
                self.error(self.unknown_message(extras))
        return super().parse_known_args(arg_list, namespace)

    def _lenient_extras(self, args: list[str]) -> list[str]:
        """What a parse with nothing required leaves over: the arguments unknown here. An
        error of that parse (a bad value) is left to the real parse, which says it with the
        true usage."""
        saved = [(a, a.required) for a in self._actions]
        groups = [(g, g.required) for g in self._mutually_exclusive_groups]
        self._lenient = True
        try:
            for action, _ in saved:
                action.required = False
            for group, _ in groups:
                group.required = False
            return super().parse_known_args(list(args), None)[1]
        except _LenientError:
            return []
        finally:
            self._lenient = False
            for action, required in saved:
                action.required = required
            for group, required in groups:
                group.required = required

    def error(self, message: str) -> NoReturn:
        if self._lenient:
            raise _LenientError(message)
        super().error(message)

    def unknown_message(self, extras: Sequence[str]) -> str:
        """``unrecognized arguments: ...``, with the flag each unknown one resembles."""
        options = sorted({s for a in self._actions for s in a.option_strings if s.startswith("--")})
        hints = []
        for token in extras:
            if not token.startswith("-"):
                continue
            flag = token.split("=", 1)[0]
            near = [o for o in options if o.startswith(flag)] if len(flag) > 2 else []
            near = near or difflib.get_close_matches(flag, options, n=2, cutoff=0.6)
            if near:
                hints.append(f"{flag}: did you mean {' or '.join(near)}?")
        text = f"unrecognized arguments: {' '.join(extras)}"
        if hints:
            text += " (" + "; ".join(hints) + ")"
        return text


def add_version(parser: argparse.ArgumentParser, prog: str) -> None:
    """``--version``: the program and the installed distribution's version."""
    from importlib import metadata

    try:
        version = metadata.version("crpi-hil")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        from crpi._version import __version__ as version
    parser.add_argument("--version", action="version", version=f"{prog} {version}")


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


def subcommands(parser: argparse.ArgumentParser) -> dict[str, str]:
    """The parser's subcommands and the one line of help each has (empty: none)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            # the listed ones: a subcommand made without help (a moved one) is not
            return {a.dest: a.help or "" for a in action._choices_actions}
    return {}


def command_list(parser: argparse.ArgumentParser) -> str:
    """``usage``, then every subcommand with its line of help, then how to get more."""
    commands = subcommands(parser)
    width = max(len(n) for n in [*commands, "help"])
    lines = [parser.format_usage().rstrip(), "", f"{parser.prog} commands:"]
    lines += [f"  {name:{width}s}  {text}" for name, text in commands.items()]
    lines.append(f"  {'help':{width}s}  this list; help COMMAND: that command's options")
    return "\n".join(lines)


def run_command(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    dispatch: Callable[[argparse.Namespace], int],
    *,
    known: tuple[type[BaseException], ...] = (),
) -> int:
    """Parse ``argv`` and run ``dispatch(args)``; its return value is the exit code. An
    exception becomes one ``error:`` line and exit code 2 (``--debug``: raised instead);
    Ctrl-C is ``error: interrupted`` and 130. argparse's own errors exit 2 as usual.

    The command alone lists its subcommands (on stderr, exit 2: a subcommand is missing);
    ``help`` lists them on stdout and ``help COMMAND`` prints that one's ``--help``."""
    arg_list = list(sys.argv[1:] if argv is None else argv)
    commands = subcommands(parser)
    if commands and not arg_list:
        print(command_list(parser), file=sys.stderr)
        return EXIT_BAD_INPUT
    if commands and arg_list[0] == "help":
        if len(arg_list) == 1:
            print(command_list(parser))
            return EXIT_OK
        name = arg_list[1]
        if name not in commands or len(arg_list) > 2:
            near = difflib.get_close_matches(name, list(commands), n=1)
            hint = f" (did you mean {near[0]}?)" if near else ""
            parser.error(f"help takes one command, one of {', '.join(commands)}; got "
                         f"{' '.join(arg_list[1:])}{hint}")  # fmt: skip
        parser.parse_args([name, "--help"])  # prints the command's help and exits 0
    args = parser.parse_args(arg_list)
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
