"""The ``firmware-sim`` command: serve an emulated CAN node, or list the plants.

``firmware-sim serve`` prints one JSON line on stdout once it is ready, naming the channel to
connect to (for ``--slcan-pty``, the pty's slave path), then serves until SIGINT or SIGTERM
and shuts down cleanly. Its statistics go to stderr as one JSON line at exit. Bad arguments
give ``error: ...`` and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from collections.abc import Sequence
from dataclasses import asdict
from types import FrameType
from typing import Any

PLANTS = {
    "cartpole": "the paper's cart-pole rig: a cart on a track carrying a pole (CAN node 1)",
    "p3at": "the Pioneer 3-AT skid-steer robot with wheel odometry (CAN node 2)",
    "lspi-pendulum": "the inverted pendulum of LSPI (Lagoudakis & Parr 2003), pure simulation",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="firmware-sim",
        description="Emulator of the device firmware and its plants, speaking the crpi-hil "
        "CAN contract.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    sub.add_parser("plants", help="list the plants this emulator models")
    serve = sub.add_parser(
        "serve",
        help="serve one emulated node on a CAN bus",
        description="Serve one emulated node. With --slcan-pty (the default) it emulates a "
        "LAWICEL/SLCAN USB-CAN adapter on a pty; connect with python-can's slcan interface "
        "to the channel printed in the ready line. With --interface/--channel it joins any "
        "python-can bus (virtual, socketcan, udp_multicast, ...).",
    )
    serve.add_argument("--plant", required=True, choices=("cartpole", "p3at"))
    how = serve.add_mutually_exclusive_group()
    how.add_argument(
        "--slcan-pty", action="store_true", help="emulate an SLCAN adapter on a new pty (default)"
    )
    how.add_argument("--interface", help="a python-can interface name, e.g. virtual, socketcan")
    serve.add_argument("--channel", help="the python-can channel, with --interface")
    serve.add_argument(
        "--allow-network",
        action="store_true",
        help="allow an --interface that carries CAN frames over IP (udp_multicast, "
        "socketcand) although this machine has a network besides loopback; CAN has no "
        "authentication, so any host there could then talk to the node (docs/safety.md)",
    )
    serve.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: one period per Sync; realtime: the wall clock [lockstep]",
    )
    serve.add_argument("--seed", type=int, help="seed of the plant noise and exploration starts")
    serve.add_argument("--no-noise", action="store_true", help="switch the plant noise off")
    serve.add_argument(
        "--max-seconds", type=float, help="stop by itself after this many seconds (for scripts)"
    )
    serve.add_argument(
        "--bus-load",
        type=float,
        metavar="HZ",
        help="also send HZ frames/s of unrelated traffic (ids 0x300-0x30F, outside the "
        "contract) on the bus, as other nodes would; counted in the exit statistics",
    )
    from firmware_sim.faults import add_proxy_parser

    add_proxy_parser(sub)
    return parser


def _serve(args: argparse.Namespace) -> int:
    import can

    from firmware_sim.node import NodeFirmware

    if args.channel is not None and args.interface is None:
        raise ValueError("--channel needs --interface")
    if args.max_seconds is not None and not 0 < args.max_seconds <= 1e9:
        raise ValueError(f"--max-seconds must be in (0, 1e9], got {args.max_seconds}")
    if args.seed is not None and args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    from hil.protocol.transport import check_transport

    check_transport(args.interface, allow_network=args.allow_network)
    if args.bus_load is not None and not 0 < args.bus_load <= 20_000:
        raise ValueError(f"--bus-load must be in (0, 20000] frames/s, got {args.bus_load:g}")
    bus: can.BusABC
    ready: dict[str, Any] = {
        "ready": True,
        "plant": args.plant,
        "mode": args.mode,
        "pid": os.getpid(),
    }
    if args.interface is None:
        from firmware_sim.slcan import SlcanPtyBus

        pty_bus = SlcanPtyBus()
        bus = pty_bus
        ready.update(interface="slcan", channel=pty_bus.slave_path)
    else:
        try:
            bus = can.Bus(interface=args.interface, channel=args.channel)
        except (can.CanError, ValueError, ImportError, OSError) as exc:
            raise ValueError(f"cannot open interface {args.interface!r}: {exc}") from None
        ready.update(interface=args.interface, channel=args.channel)
    try:
        node = NodeFirmware(
            bus, args.plant, mode=args.mode, seed=args.seed, noise=not args.no_noise
        )
        ready["node_id"] = node.node_id

        def on_signal(signum: int, frame: FrameType | None) -> None:
            node.stop()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        load = None
        if args.bus_load is not None:
            from firmware_sim.busload import BusLoad

            load = BusLoad(bus, args.bus_load)
            ready["bus_load"] = args.bus_load
        print(json.dumps(ready), flush=True)
        if load is not None:
            load.start()
        try:
            stats = node.serve(max_seconds=args.max_seconds)
        finally:
            load_stats = load.stop() if load is not None else None
    finally:
        bus.shutdown()
    stopped: dict[str, Any] = {"stopped": True, "stats": asdict(stats)}
    if load_stats is not None:
        stopped["bus_load"] = load_stats
    print(json.dumps(stopped), file=sys.stderr, flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "plants":
            for name, text in PLANTS.items():
                print(f"{name:16s} {text}")
            return 0
        if args.command == "proxy":
            from firmware_sim.faults import run_proxy

            return run_proxy(args)
        return _serve(args)
    except Exception as exc:
        if args.debug:
            raise
        text = " ".join(str(exc).split()) or type(exc).__name__
        if not isinstance(exc, ValueError | OSError):
            text = f"{type(exc).__name__}: {text} (give --debug for the traceback)"
        print(f"error: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
