"""The ``crpi`` command: train a policy from samples, and inspect a policy file.

Errors on bad input print one line, ``error: ...``, on stderr and exit with code 2; give
``--debug`` for the traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from crpi.command import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    Parser,
    add_debug,
    add_version,
    error_line,
    run_command,
)
from crpi.train_options import (
    EXTRACT_DESCRIPTION,
    METHOD_HELP,
    add_extract_options,
    add_train_options,
    check_out,
    train_and_print,
)

_METHOD_HELP = METHOD_HELP  # the old name
_check_out = check_out

__all__ = ["EXIT_BAD_INPUT", "EXIT_OK", "add_train_options", "error_line", "main"]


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
        help="learn a policy from a samples file or CAN logs",
        description="Learn a policy from transitions and write it as a policy .npz. Prints "
        "one JSON line: method, samples, subset_size, features, lspi_iterations, converged, "
        "seconds.",
        epilog=METHOD_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = tr.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--samples",
        type=Path,
        metavar="FILE.npz",
        help="transitions: states, actions, rewards, next_states, absorbing [, episode]",
    )
    source.add_argument(
        "--from-logs",
        nargs="+",
        type=Path,
        metavar="PATH",
        help="CAN logs or run folders recorded by hil run/collect or can_logger: the same as "
        "`hil train --from-logs` (the controller package does the log work; this command "
        "imports it only then, the crpi library never). The states are rebuilt with the "
        "controller's own filter, and the task's train_settings are the defaults. A hil "
        "learn folder (one holding learn.json) is rebuilt with its recorded settings "
        "instead, which gives the run's final policy exactly; only --method may then be given",
    )
    add_train_options(tr)

    ex = sub.add_parser(
        "extract",
        help="turn CAN logs into a samples file",
        description="The same as `hil extract` (the controller package does the work; this "
        "command imports it only then, the crpi library never). " + EXTRACT_DESCRIPTION,
    )
    add_extract_options(ex)

    info = sub.add_parser(
        "info", help="describe a policy file", description="Print a policy file's metadata as JSON."
    )
    info.add_argument("policy", type=Path, metavar="POLICY.npz")
    return parser


def _cmd_train(args: argparse.Namespace) -> int:
    from crpi.samples import Samples

    if args.from_logs is not None:
        from hil.train import train_from_logs  # the controller's log replay: only here

        return train_from_logs(args)
    check_out(args.out)
    samples = Samples.load(args.samples, n_actions=args.n_actions)
    return train_and_print(samples, args)


def _cmd_extract(args: argparse.Namespace) -> int:
    from hil.train import extract_command  # the controller's log replay: imported only here

    return extract_command(args)


def _cmd_info(args: argparse.Namespace) -> int:
    from crpi.policy import load_policy

    policy = load_policy(args.policy)
    print(json.dumps(policy.metadata(), indent=2, sort_keys=True))
    return EXIT_OK


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "train":
        return _cmd_train(args)
    if args.command == "extract":
        return _cmd_extract(args)
    return _cmd_info(args)


def main(argv: Sequence[str] | None = None) -> int:
    from crpi.errors import CRPIError

    return run_command(build_parser(), argv, _dispatch, known=(CRPIError,))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
