"""``firmware-sim proxy``: :class:`firmware_sim.faults.FaultProxy` between two python-can
buses (or a bus and an emulated SLCAN adapter on a new pty), as a command."""

from __future__ import annotations

import json
import signal
import sys
import threading
from typing import Any

import can

from firmware_sim.faults import FaultProxy, parse_settings

__all__ = ["PROXY_DESCRIPTION", "add_proxy_parser", "run_proxy"]

PROXY_DESCRIPTION = """\
Forward CAN frames between two python-can buses, a and b, injecting faults on the way: dropped \
frames (at a rate or in bursts), added latency, duplicated and reordered frames, flipped data \
bits. Each direction has its own settings, given as comma-separated name=value pairs: drop, \
burst_rate, burst_length, latency (s), latency_rate, delay_every (the latency for every Nth frame \
only), duplicate, reorder, hold_timeout (s), flip, flip_bits, flip_every (also flip every Nth \
frame), ids (0x180+0x700: only these ids get faults), \
skip (the first N matching frames pass untouched). Rates are probabilities per frame. Decisions \
are repeatable from --seed. A JSON ready line goes to stdout (with the b side's pty for \
--b-slcan-pty); the counters go to stderr as one JSON line at exit (SIGINT, SIGTERM or \
--max-seconds). Example, a node behind `firmware-sim serve --slcan-pty` on /dev/pts/3 and the \
controller on a new pty:  firmware-sim proxy --a-interface slcan --a-channel /dev/pts/3 \
--b-slcan-pty --a-to-b drop=0.05,ids=0x182"""


def add_proxy_parser(sub: Any) -> None:
    """The ``proxy`` subcommand of ``firmware-sim``."""
    p = sub.add_parser(
        "proxy", help="forward frames between two CAN buses, injecting faults",
        description=PROXY_DESCRIPTION,
    )  # fmt: skip
    p.add_argument("--a-interface", required=True, help="side a: a python-can interface")
    p.add_argument("--a-channel", help="side a: its channel (e.g. the node's SLCAN pty)")
    b = p.add_mutually_exclusive_group(required=True)
    b.add_argument("--b-interface", help="side b: a python-can interface")
    b.add_argument(
        "--b-slcan-pty", action="store_true", help="side b: emulate an SLCAN adapter on a new pty"
    )
    p.add_argument("--b-channel", help="side b: its channel, with --b-interface")
    p.add_argument("--a-to-b", default="", metavar="SETTINGS", help="faults on frames a -> b")
    p.add_argument("--b-to-a", default="", metavar="SETTINGS", help="faults on frames b -> a")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault decisions [0]")
    p.add_argument("--max-seconds", type=float, help="stop by itself after this many seconds")
    from hil.bus.open import ALLOW_NETWORK_HELP

    p.add_argument("--allow-network", action="store_true", help=ALLOW_NETWORK_HELP)


def run_proxy(args: Any) -> int:
    """``firmware-sim proxy``: run until SIGINT / SIGTERM / --max-seconds; 0 when stopped."""
    a_to_b, b_to_a = parse_settings(args.a_to_b), parse_settings(args.b_to_a)
    if args.max_seconds is not None and not args.max_seconds > 0:
        raise ValueError(f"--max-seconds must be > 0, got {args.max_seconds}")
    if args.b_channel is not None and args.b_interface is None:
        raise ValueError("--b-channel needs --b-interface")
    from hil.bus import check_transport, open_bus

    # Either side may be a transport over IP: each is refused as every command that opens a
    # bus refuses it (docs/safety.md, "Security and threat model"), before anything is opened.
    check_transport(args.a_interface, allow_network=args.allow_network)
    if not args.b_slcan_pty:
        check_transport(args.b_interface, allow_network=args.allow_network)
    a = open_bus(args.a_interface, args.a_channel)
    ready: dict[str, Any] = {"ready": True, "a": {"interface": args.a_interface}}
    ready["a"]["channel"] = args.a_channel
    try:
        if args.b_slcan_pty:
            from firmware_sim.slcan import SlcanPtyBus

            pty = SlcanPtyBus()
            b: can.BusABC = pty
            ready["b"] = {"interface": "slcan", "channel": pty.slave_path}
        else:
            b = open_bus(args.b_interface, args.b_channel)
            ready["b"] = {"interface": args.b_interface, "channel": args.b_channel}
    except BaseException:
        a.shutdown()
        raise
    proxy = FaultProxy(a, b, a_to_b=a_to_b, b_to_a=b_to_a, seed=args.seed, keep_log=False)
    done = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        done.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    proxy.start()
    print(json.dumps(ready), flush=True)
    try:
        done.wait(args.max_seconds)
    finally:
        proxy.stop()
        for bus in (a, b):
            try:
                bus.shutdown()
            except (can.CanError, OSError):
                pass  # the other side (e.g. the node's pty) is already gone
    print(json.dumps({"stopped": True, "counters": proxy.counters}), file=sys.stderr, flush=True)
    return 0
