"""The ``hil`` command: ``demo`` (the main job), ``run`` (one controller run), ``collect``
(exploration episodes), ``learn`` (learning on the rig) and ``replay`` (a CAN log as a rerun
recording)."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

#: The largest magnitude of a number on the command line (seconds, periods): far beyond any
#: run, and small enough that nanosecond deadlines stay exact integers.
MAX_NUMBER = 1e9
MAX_PERIOD = 10.0

_ALLOW_NETWORK_HELP = (
    "allow an interface that carries CAN frames over IP (udp_multicast, socketcand) although "
    "this machine has a network besides loopback; CAN has no authentication, so any host "
    "there could then command the rig (docs/safety.md)"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Hardware-in-the-loop controller with policies learned by CRPI.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    demo = sub.add_parser(
        "demo",
        help="the main job: balance the cart-pole and drive the P3-AT on the emulator",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Start the built-in emulator (firmware-sim serve --slcan-pty) and run the "
        "controller against it over python-can's slcan interface, with the CRPI policies that "
        "ship in the package: the cart-pole balances for 20 s in real time, then the P3-AT "
        "drives from (0, 0, 0) to the path y = 1 m. Both runs are recorded (CAN log, rerun "
        "run.rrd, summary.json) and a short summary is printed.",
        epilog="exit codes: 0 both runs met their goal, 1 a run did not (the summary says "
        "which), 2 bad arguments, 130/143 stopped by SIGINT/SIGTERM (the stop command was "
        "sent)\n\n"
        "--pendulum (or the older --episodes/--runs) instead compares CRPI with RPI on the "
        "LSPI inverted pendulum in pure simulation.",
    )
    demo.add_argument(
        "--lockstep",
        action="store_true",
        help="the emulator advances one period per Sync: the same runs, as fast as possible",
    )
    demo.add_argument(
        "--train",
        action="store_true",
        help="learn the policies first with hil learn on a fresh emulator (person-like resets, "
        "recorded beside the runs) instead of loading the shipped ones",
    )
    demo.add_argument("--out", type=Path, help="the folder for both recordings [logs/<time>-demo]")
    demo.add_argument(
        "--cartpole-seconds", type=float, default=20.0, help="cart-pole run length [20]"
    )
    demo.add_argument(
        "--p3at-seconds",
        type=float,
        default=60.0,
        help="P3-AT run limit; it ends 3 s after reaching the path [60]",
    )
    demo.add_argument("--seed", type=int, default=0, help="emulator (and training) seed [0]")
    demo.add_argument("--json", action="store_true", help="print the result as one JSON line")
    demo.add_argument("--quiet", action="store_true", help="no progress on stderr")
    demo.add_argument(
        "--pendulum",
        action="store_true",
        help="instead: CRPI against RPI on the simulated LSPI inverted pendulum",
    )
    demo.add_argument(
        "--episodes", type=int, help="--pendulum: random training episodes per run [100]"
    )
    demo.add_argument("--runs", type=int, help="--pendulum: independent learning runs [5]")
    from hil.collect import add_parser as add_collect
    from hil.run import add_parser

    add_parser(sub)
    add_collect(sub)
    from hil.replay import add_parser as add_replay

    add_replay(sub)
    from hil.learn import add_parser as add_learn

    add_learn(sub)
    for name in ("run", "collect", "learn"):
        sub.choices[name].add_argument(
            "--allow-network", action="store_true", help=_ALLOW_NETWORK_HELP
        )
    return parser


def check_arguments(args: argparse.Namespace) -> None:
    """Checks shared by every subcommand, before anything starts: every number given is
    finite, and a transport that reaches the network is used only when allowed."""
    for key, value in vars(args).items():
        option = "--" + key.replace("_", "-")
        if isinstance(value, float) and not (math.isfinite(value) and abs(value) <= MAX_NUMBER):
            raise ValueError(
                f"{option} must be a finite number within +-{MAX_NUMBER:g}, got {value}"
            )
    seed = getattr(args, "seed", None)
    if seed is not None and seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    period = getattr(args, "period", None)
    if period is not None and not 0 < period <= MAX_PERIOD:
        raise ValueError(f"--period must be in (0, {MAX_PERIOD:g}] s, got {period}")
    if args.command in ("run", "collect", "learn"):
        from hil.protocol.transport import check_transport, configured_interface

        check_transport(
            configured_interface(args.interface, args.channel),
            allow_network=args.allow_network,
        )


def error_line(exc: BaseException) -> str:
    """The one line ``error: ...`` for an exception; its type too when it is not one of the
    expected kinds (bad values, files, the bus)."""
    import can

    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, MemoryError):
        text = f"out of memory ({text}); the input asks for more than this machine has"
    elif not isinstance(exc, ValueError | OSError | can.CanError):
        text = f"{type(exc).__name__}: {text} (give --debug for the traceback)"
    return f"error: {text}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_arguments(args)
        if args.command == "run":
            from hil.run import run

            return run(args)
        if args.command == "collect":
            from hil.collect import collect

            return collect(args)
        if args.command == "learn":
            from hil.learn import learn_command

            return learn_command(args)
        if args.command == "replay":
            from hil.replay import main_replay

            return main_replay(args)
        from hil.demo import main_demo

        return main_demo(args)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.debug:
            raise
        print(error_line(exc), file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
