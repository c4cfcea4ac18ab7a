"""The ``crpi`` command: train a policy from samples, and inspect a policy file.

Errors on bad input print one line, ``error: ...``, on stderr and exit with code 2; give
``--debug`` for the traceback. Learning from CAN logs needs the controller's filter and
tasks: it is ``hil train --from-logs`` and ``hil extract``, and ``crpi train --from-logs`` or
``crpi extract`` is an argparse error (exit 2) that names the hil command.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from crpi.command import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    Parser,
    add_debug,
    add_version,
    error_line,
    run_command,
)
from crpi.train_options import add_train_options, check_out, method_help, train_and_print

__all__ = ["EXIT_BAD_INPUT", "EXIT_OK", "add_train_options", "error_line", "main"]


class _Refer(argparse.Action):
    """An argument that belongs to a ``hil`` command: given, it is an argparse error (exit 2,
    the usage) whose message ``to`` names the command to run."""

    def __init__(self, *args: Any, to: str, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.to = to

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        parser.error(self.to)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="crpi",
        description="Clustering-based representation policy iteration: learn a discrete-action "
        "policy from logged transitions.",
    )
    add_version(parser, "crpi")
    add_debug(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    tr = sub.add_parser(
        "train",
        help="learn a policy from a samples file",
        description="Learn a policy from transitions and write it as a policy .npz. Prints "
        "one JSON line: method, samples, subset_size, features, lspi_iterations, converged, "
        "seconds. To learn from CAN logs, use `hil train --from-logs`.",
        epilog=method_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    tr.add_argument(
        "--samples",
        required=True,
        type=Path,
        metavar="FILE.npz",
        help="transitions: states, actions, rewards, next_states, absorbing [, episode]",
    )
    tr.add_argument(
        "--from-logs",
        nargs="*",
        action=_Refer,
        help=argparse.SUPPRESS,
        to="crpi train learns from a samples file (--samples); to learn from CAN logs or run "
        "folders, run `hil train --from-logs PATH [PATH ...] --out POLICY.npz`",
    )
    add_train_options(tr)

    ex = sub.add_parser("extract", add_help=False)  # not listed in the help
    ex.add_argument(
        "arguments",
        nargs=argparse.REMAINDER,
        action=_Refer,
        help=argparse.SUPPRESS,
        to="crpi has no extract command: turning CAN logs into samples needs the "
        "controller's filter and tasks; run `hil extract --from-logs PATH [PATH ...] "
        "--out SAMPLES.npz`",
    )

    info = sub.add_parser(
        "info", help="describe a policy file", description="Print a policy file's metadata as JSON."
    )
    info.add_argument("policy", type=Path, metavar="POLICY.npz")
    return parser


def _cmd_train(args: argparse.Namespace) -> int:
    from crpi.samples import Samples

    check_out(args.out)
    samples = Samples.load(args.samples, n_actions=args.n_actions)
    return train_and_print(samples, args)


def _cmd_info(args: argparse.Namespace) -> int:
    from crpi.policy import load_policy

    policy = load_policy(args.policy)
    print(json.dumps(policy.metadata(), indent=2, sort_keys=True))
    return EXIT_OK


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "train":
        return _cmd_train(args)
    return _cmd_info(args)


def main(argv: Sequence[str] | None = None) -> int:
    from crpi.errors import CRPIError

    return run_command(build_parser(), argv, _dispatch, known=(CRPIError,))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
