"""How soon the node's actuator is at zero when the host misbehaves (docs/safety.md).

The node (:class:`firmware_sim.node.NodeFirmware`, in a thread) sits behind the emulated SLCAN
adapter on a pty, as ``firmware-sim serve --slcan-pty`` runs it, and a python-can host opens
the pty's slave with ``fast_slcan``. The host first behaves for ``GOOD_PERIODS`` periods (a
Sync and an enabled command with a non-zero actuator value each period), then misbehaves in
one of the :data:`SCENARIOS` ways. The node must zero its actuator:

- when no *valid* command comes: its watchdog trips more than 3 periods after the last valid
  one (realtime: on its wall clock; lockstep: at the 4th Sync without one), latches FAULT and
  says so in its Heartbeat. Invalid commands (bad crc, stale, repeated), Syncs and foreign
  frames do not feed it;
- at once when a valid command says ``enable = 0``, whatever its actuator values.

    python -m benchmarks.node_watchdog --runs 5           # realtime, every scenario
    python -m benchmarks.node_watchdog --mode lockstep

prints one JSON line and writes ``benchmarks/results/node_watchdog.json``
(``--no-write``: print only). The figures are the time from the last valid enabled command to
the zero actuator, in periods, over ``--runs`` runs of each scenario (min, median, max).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import can

from firmware_sim.node import NodeFirmware
from firmware_sim.slcan import SlcanPtyBus
from hil.protocol import Codec, E2EReceiver, E2ESender, FaultBits, NodeState, node_ids
from hil.tasks import get_task

CODEC = Codec()
GOOD_PERIODS = 10
WATCH_PERIODS = 12  # how long the host misbehaves before the scenario is over

#: The misbehaving hosts, each after GOOD_PERIODS periods of good commands. ``zero`` is what
#: the node must do: "watchdog" (FAULT more than 3 periods after the last valid command) or
#: "at once" (the actuator at zero from the first such command on, no FAULT).
SCENARIOS: dict[str, tuple[str, str]] = {
    "silent": ("watchdog", "nothing at all (the host or its adapter gone)"),
    "syncs-only": ("watchdog", "Syncs every period, no command"),
    "syncs-and-foreign": (
        "watchdog",
        "Syncs every period and foreign traffic (the other task's command, another node's "
        "Heartbeat, an id outside the contract, an extended frame), no command",
    ),
    "resends-last-command": (
        "watchdog",
        "Syncs, and after each the last valid command again, byte for byte (a stuck host)",
    ),
    "bad-crc": ("watchdog", "Syncs, each answered by a command with one bit flipped"),
    "stale": ("watchdog", "Syncs, each answered by a good-crc command for an older Sync"),
    "repeated-alive": (
        "watchdog",
        "Syncs, each answered by a good-crc command for that Sync with the alive counter of "
        "the last valid one",
    ),
    "disable": (
        "at once",
        "Syncs, each answered by a valid command with enable = 0 and the actuator values still set",
    ),
}


def _active_values(plant: str) -> dict[str, float]:
    """A non-zero value for each of the task's command signals."""
    task = get_task(plant)
    msg = CODEC.message(task.command_message)
    skip = {"enable", "sync_counter", "alive_counter", "crc"}
    return {
        s.name: 0.03 * (s.maximum if s.maximum else 1.0) for s in msg.signals if s.name not in skip
    }


@dataclass
class Outcome:
    """What one scenario did to the node."""

    scenario: str
    plant: str
    mode: str
    period: float
    zero_after_s: float | None  # last valid enabled command -> actuator at zero (None: never)
    zero_after_syncs: int | None  # Syncs sent after the last valid command until then
    zero_after_first_s: float | None  # the first misbehaving frame -> actuator at zero
    state: str  # the node's state at the end
    fault_heartbeat: bool  # a FAULT Heartbeat with the watchdog bit reached the host
    node: dict[str, int] = field(default_factory=dict)

    @property
    def zero_after_periods(self) -> float | None:
        return None if self.zero_after_s is None else self.zero_after_s / self.period


class _Host:
    """The host end of the pty, with the node serving in a thread behind it."""

    def __init__(self, plant: str, mode: str, seed: int) -> None:
        self.adapter = SlcanPtyBus(io_thread=False)
        self.node = NodeFirmware(self.adapter, plant, mode=mode, seed=seed, noise=False)  # type: ignore[arg-type]
        self.thread = threading.Thread(target=self.node.serve, kwargs={"max_seconds": 120})
        self.thread.start()
        self.bus = can.Bus(
            interface="fast_slcan", channel=self.adapter.slave_path, sleep_after_open=0
        )
        self.task = self.node.task
        self.cmd = E2ESender(CODEC, self.task.command_message)
        self.rx = E2EReceiver(CODEC, self.task.measurement_message)
        self.hb_id = CODEC.frame_id("Heartbeat")
        self.counter = 0
        self.heartbeats: list[dict[str, Any]] = []
        self.last_values: dict[str, Any] = {}  # the last valid answer's signals

    def close(self) -> None:
        self.bus.shutdown()
        self.node.stop()
        self.thread.join(timeout=10)
        self.adapter.shutdown()

    def read(self, until: float, answer_to: int | None = None) -> bool:
        """Read frames until the monotonic time ``until`` (or the answer to Sync
        ``answer_to``); Heartbeats are kept. True when that answer came."""
        while (left := until - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=min(left, 0.005))
            if msg is None:
                continue
            if msg.arbitration_id == self.hb_id:
                self.heartbeats.append(CODEC.decode(msg)[1])
            elif answer_to is not None and msg.arbitration_id == self.rx.frame_id:
                status, values = self.rx.check(msg, expected_sync=answer_to)
                if values is not None and status.value == "ok":
                    self.last_values = values
                    return True
        return False

    def sync(self, timeout: float) -> int:
        c = self.counter
        self.counter = (c + 1) & 0xFF
        self.bus.send(CODEC.encode("Sync", {"counter": c}))
        self.read(time.monotonic() + timeout, answer_to=c)
        return c

    def sim_control(self, **signals: float) -> None:
        """Send SimControl and give the node a moment to act on it."""
        self.bus.send(CODEC.encode("SimControl", signals))
        self.read(time.monotonic() + 0.05)

    def reset_at_rest(self) -> None:
        """SimControl 2 and 3: the plant at its zero state, at rest."""
        self.sim_control(command=2, state_0=0.0, state_1=0.0)
        self.sim_control(command=3, state_2=0.0, state_3=0.0)

    def zero(self) -> bool:
        return all(v == 0.0 for v in self.node.adapter.command)


def _misbehave(host: _Host, scenario: str, sync: int, last: can.Message) -> None:
    """What the misbehaving host sends after Sync ``sync`` (``last``: the last valid command)."""
    values = {**_active_values(host.node.kind), "enable": 1}
    if scenario in ("silent", "syncs-only"):
        return
    if scenario == "syncs-and-foreign":
        other = next(t for t in _command_messages() if t != host.task.command_message)
        host.bus.send(E2ESender(CODEC, other).frame(_values_of(other), sync))
        node_ids = [v for v in _node_ids() if v != host.node.node_id]
        host.bus.send(CODEC.encode("Heartbeat", {"node_id": node_ids[0], "state": 2, "faults": 0}))
        host.bus.send(can.Message(arbitration_id=0x7F0, data=b"\x00" * 8, is_extended_id=False))
        host.bus.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x01" * 8, is_extended_id=True))
    elif scenario == "resends-last-command":
        host.bus.send(last)
    elif scenario == "bad-crc":
        good = host.cmd.frame(values, sync)
        data = bytearray(good.data)
        data[1] ^= 0x10
        host.bus.send(
            can.Message(arbitration_id=good.arbitration_id, data=bytes(data), is_extended_id=False)
        )
    elif scenario == "stale":
        host.bus.send(host.cmd.frame(values, (sync - 5) & 0xFF))
    elif scenario == "repeated-alive":
        host.cmd.alive = int(last.data[E2EReceiver(CODEC, host.task.command_message).alive_byte])
        host.bus.send(host.cmd.frame(values, sync))
    elif scenario == "disable":
        host.bus.send(host.cmd.frame({**values, "enable": 0}, sync))
    else:
        raise ValueError(f"unknown scenario {scenario!r}; one of {', '.join(SCENARIOS)}")


def _command_messages() -> list[str]:
    from hil.tasks import TASKS

    return sorted({t.command_message for t in TASKS.values()})


def _values_of(message: str) -> dict[str, float]:
    from hil.tasks import TASKS

    task = next(t for t in TASKS.values() if t.command_message == message)
    return {**_active_values(task.name), "enable": 1}


def _node_ids() -> list[int]:
    return sorted(node_ids(CODEC.db).values())


def run_scenario(
    scenario: str, plant: str = "cartpole", mode: str = "realtime", seed: int = 0
) -> Outcome:
    """Run one scenario against a fresh node and measure when its actuator went to zero."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; one of {', '.join(SCENARIOS)}")
    host = _Host(plant, mode, seed)
    try:
        period = host.node.period
        host.reset_at_rest()
        values = {**_active_values(plant), "enable": 1}
        realtime = mode == "realtime"
        start = time.monotonic()
        last = None
        last_t = 0.0
        for k in range(GOOD_PERIODS):
            sync = host.sync(timeout=0.03 if realtime else 1.0)
            last = host.cmd.frame(values, sync)
            host.bus.send(last)
            last_t = time.monotonic()
            if realtime:
                host.read(start + (k + 1) * period)
        assert last is not None
        host.read(time.monotonic() + (0.0 if realtime else 0.02))
        if host.zero() or host.node.state is not NodeState.ACTIVE:
            raise RuntimeError(f"the node did not take the good commands ({host.node.state})")
        zero_at: float | None = None
        zero_syncs: int | None = None
        first_t: float | None = None
        base = start + GOOD_PERIODS * period
        for k in range(WATCH_PERIODS):
            if scenario != "silent":
                sync = host.sync(timeout=0.03 if realtime else 1.0)
                if zero_at is None and host.zero():  # lockstep: tripped at this Sync
                    zero_at, zero_syncs = time.monotonic(), k + 1
                _misbehave(host, scenario, sync, last)
            if first_t is None:
                first_t = time.monotonic()
            # poll the actuator every millisecond until the next period
            until = base + (k + 1) * period if realtime else time.monotonic() + 0.01
            while time.monotonic() < until:
                host.read(min(until, time.monotonic() + 0.001))
                if zero_at is None and host.zero():
                    zero_at, zero_syncs = time.monotonic(), k + 1
        host.read(time.monotonic() + 0.25)  # the Heartbeats of the next 2 periods
        stats = host.node.stats
        node = {
            "commands_ok": stats.commands_ok,
            "bad_crc": stats.bad_crc,
            "stale_sync": stats.stale_sync,
            "repeated": stats.repeated,
            "watchdog_trips": stats.watchdog_trips,
            "syncs": stats.syncs,
            "other_frames": stats.other_frames,
            "unknown_frames": stats.unknown_frames,
        }
        fault_hb = any(
            hb["state"] == NodeState.FAULT and hb["faults"] & FaultBits.WATCHDOG
            for hb in host.heartbeats
        )
        return Outcome(
            scenario,
            plant,
            mode,
            period,
            None if zero_at is None else zero_at - last_t,
            zero_syncs,
            None if zero_at is None or first_t is None else max(0.0, zero_at - first_t),
            host.node.state.name,
            fault_hb,
            node,
        )
    finally:
        host.close()


def _spread(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {
        "min": round(min(values), 3),
        "median": round(statistics.median(values), 3),
        "max": round(max(values), 3),
    }


def main(argv: list[str] | None = None) -> int:
    from benchmarks._report import emit, machine, write_json

    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.node_watchdog",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
        allow_abbrev=False,
    )
    parser.add_argument("--runs", type=int, default=5, help="runs of each scenario (default 5)")
    parser.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime")
    parser.add_argument("--plant", default="cartpole", help="the node's plant (default cartpole)")
    parser.add_argument("--scenario", action="append", choices=list(SCENARIOS), help="only these")
    parser.add_argument("--no-write", action="store_true", help="print only, write no JSON")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be >= 1")
    t0 = time.monotonic()
    chosen = args.scenario or list(SCENARIOS)
    rows: dict[str, Any] = {}
    progress: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    retried = 0

    def one(name: str, seed: int) -> Outcome:
        """A run; again (at most 3 times) when the host itself missed its periods before the
        misbehaviour began (the node then faulted for a good reason)."""
        nonlocal retried
        for attempt in range(3):
            try:
                return run_scenario(name, args.plant, args.mode, seed=seed + 1000 * attempt)
            except RuntimeError:
                retried += 1
        raise RuntimeError(f"{name}: the host missed its periods in 3 tries (a loaded machine)")

    for name in chosen:
        outs = [one(name, i) for i in range(args.runs)]
        periods = [o.zero_after_periods for o in outs if o.zero_after_periods is not None]
        syncs = [float(o.zero_after_syncs) for o in outs if o.zero_after_syncs is not None]
        first = [o.zero_after_first_s * 1e3 for o in outs if o.zero_after_first_s is not None]
        rows[name] = {
            "what": SCENARIOS[name][1],
            "rule": SCENARIOS[name][0],
            "zeroed": f"{len(periods)}/{len(outs)}",
            "zero_after_periods": _spread(periods),
            "zero_after_syncs": _spread(syncs),
            "zero_after_first_frame_ms": _spread(first),
            "fault_heartbeat": sum(o.fault_heartbeat for o in outs),
            "end_state": sorted({o.state for o in outs}),
            "runs": [asdict(o) for o in outs],
        }
        progress(f"{name}: zero after {rows[name]['zero_after_periods']} periods")
    payload = {
        "benchmark": "node_watchdog",
        "command": "python -m benchmarks.node_watchdog " + " ".join(argv or sys.argv[1:]),
        "seconds": round(time.monotonic() - t0, 1),
        "machine": machine(),
        "mode": args.mode,
        "plant": args.plant,
        "runs": args.runs,
        "retried": retried,
        "load_average": list(os.getloadavg()),
        "scenarios": rows,
    }
    if not args.no_write:
        suffix = "" if args.mode == "realtime" else f"-{args.mode}"
        write_json(f"node_watchdog{suffix}", payload)
    emit(
        {k: v for k, v in payload.items() if k != "scenarios"}
        | {
            "scenarios": {
                k: {kk: vv for kk, vv in v.items() if kk != "runs"} for k, v in rows.items()
            }
        }
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
