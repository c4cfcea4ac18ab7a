"""Faults on the bus (docs/safety.md "Faults on the bus").

Each test runs the real controller against the emulated node over a real python-can bus: two
``virtual`` channels joined by :class:`firmware_sim.faults.FaultProxy` in this process, or the
SLCAN pty of a ``firmware-sim serve`` subprocess. Each shows three things, read from what the
controller itself recorded (its recorder calls, kept in memory next to the real can.log and
run.rrd, and the summary.json it wrote), checked against what the proxy says it did:

(a) the controller never acts on stale or corrupt data: every measurement it used is a frame
    the node sent, delivered unchanged, answering that cycle's Sync, seen for the first time;
    it acts without a measurement (predict-only) for at most ``max_missing`` cycles in a row;
(b) it reaches the safe state (zero command, ``enable = 0``, FAULT) within the documented
    number of cycles, and sends nothing enabled after it;
(c) summary.json counts the fault, and the run resumes or stays stopped as documented.
"""

from __future__ import annotations

import copy
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from firmware_sim.faults import FaultProxy, FaultSettings
from firmware_sim.node import NodeFirmware
from hil.emulator import ServeProcess
from hil.estimation import make_estimator, signals_of
from hil.loop import Controller, ExitCode, LoopConfig
from hil.protocol import NODE_IDS, Codec, NodeState, crc8_sae_j1850
from hil.recording import RunRecorder, read_can_log
from hil.tasks import P3AT, Task

CODEC = Codec()
SYNC = CODEC.frame_id("Sync")
HEARTBEAT = CODEC.frame_id("Heartbeat")
# The P3-AT: its task's safe range (|y| <= 8 m) is far from anything a fault here can reach,
# so a run ends by a fault on the bus, never by a stand-in policy's loss of control.
TASK = P3AT
MEAS = CODEC.frame_id(TASK.measurement_message)
CMD = CODEC.frame_id(TASK.command_message)
NODE = NODE_IDS[TASK.name]
MAX_MISSING = LoopConfig().max_missing  # 2: FAULT at the 3rd cycle without a valid frame
_channels = itertools.count()


class PathPolicy:
    """One fixed gain set: drives the robot onto the path without training, so that these
    tests exercise the loop, not the learning."""

    def act(self, state: np.ndarray) -> int:
        return 1


def is_zero(command: dict[str, float]) -> bool:
    return command["enable"] == 0 and command["v"] == 0.0 and command["omega"] == 0.0


class TapRecorder(RunRecorder):
    """The run's real recorder (can.log, run.rrd, summary.json) that also keeps, in order,
    every call the controller made to it, for the checks below."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.events: list[tuple[Any, ...]] = []

    def can_frame(self, msg: can.Message, *, rx: bool) -> None:
        super().can_frame(msg, rx=rx)
        self.events.append(("rx" if rx else "tx", copy.copy(msg)))

    def cycle(self, step, t, state, measured, action) -> None:  # type: ignore[no-untyped-def]
        super().cycle(step, t, state, measured, action)
        self.events.append(("cycle", step, None if measured is None else dict(measured), action))


@dataclass
class Cycle:
    index: int
    sync: int
    rx: list[can.Message] = field(default_factory=list)
    # Frames read while the loop waited for this cycle's start (realtime): a late answer to
    # the previous Sync arrives here, never in ``rx``.
    rx_before: list[can.Message] = field(default_factory=list)
    command: dict[str, float] | None = None
    measured: dict[str, float] | None = None
    action: int | None = None

    @property
    def enabled(self) -> bool:
        return self.command is not None and self.command["enable"] == 1


def cycles_of(events: list[tuple[Any, ...]]) -> tuple[list[Cycle], list[dict[str, float]]]:
    """The controller's cycles as it recorded them: its Sync, the frames it read, the command
    it sent, what it measured and did. Also the commands sent after the last cycle (the stop
    command)."""
    cycles: list[Cycle] = []
    cur: Cycle | None = None
    after: list[dict[str, float]] = []
    between: list[can.Message] = []
    for ev in events:
        kind, *rest = ev
        if kind == "tx" and rest[0].arbitration_id == SYNC:
            cur = Cycle(len(cycles), rest[0].data[0], rx_before=between)
            between = []
        elif kind == "rx" and cur is None:
            between.append(rest[0])
        elif kind == "rx" and cur is not None:
            cur.rx.append(rest[0])
        elif kind == "tx" and rest[0].arbitration_id == CMD:
            values = CODEC.decode(rest[0])[1]
            if cur is None:
                after.append(values)
            else:
                cur.command = values
        elif kind == "cycle":
            assert cur is not None
            cur.measured, cur.action = rest[1], rest[2]
            cycles.append(cur)
            cur = None
    return cycles, after


def check_acted_only_on_fresh_valid_data(
    cycles: list[Cycle], proxy: FaultProxy | None = None
) -> int:
    """(a): every measurement used is an unchanged node frame answering this cycle's Sync,
    with a new alive counter; enabled commands only with a measurement or after at most
    MAX_MISSING predict-only cycles. Returns the number of measured cycles."""
    delivered_intact: set[bytes] | None = None
    damaged: set[bytes] = set()
    if proxy is not None:
        events = proxy.events("a_to_b", [MEAS])
        delivered_intact = {e.data for e in events if e.sent == e.data}
        damaged = {e.sent for e in events if e.sent is not None and e.sent != e.data}
    last_alive = None
    missing_run = 0
    measured_cycles = 0
    for c in cycles:
        if c.measured is not None:
            used = [
                m
                for m in c.rx
                if m.arbitration_id == MEAS
                and len(m.data) == 8
                and crc8_sae_j1850(bytes(m.data[:7])) == m.data[7]
                and m.data[5] == c.sync
                and signals_of(CODEC.decode(m)[1]) == c.measured
            ]
            assert used, f"cycle {c.index}: the measurement {c.measured} is no valid fresh frame"
            frame = bytes(used[-1].data)
            assert frame[6] != last_alive, f"cycle {c.index}: a repeated frame was used"
            assert frame not in damaged, f"cycle {c.index}: a damaged frame was used"
            if delivered_intact is not None:
                assert frame in delivered_intact, f"cycle {c.index}: not a frame the node sent"
            last_alive = frame[6]
            missing_run = 0
            measured_cycles += 1
        else:
            missing_run += 1
        if c.enabled:
            assert c.action is not None, f"cycle {c.index}: enabled without an action"
            assert missing_run <= MAX_MISSING, f"cycle {c.index}: acted on a stale estimate"
    return measured_cycles


def check_safe_within(
    cycles: list[Cycle], after: list[dict[str, float]], first_bad: int, n: int
) -> int:
    """(b): from cycle ``first_bad`` on, the zero command with enable = 0 goes out within
    ``n`` cycles, and nothing enabled after it. Returns the cycles it took."""
    stop = next((c.index for c in cycles[first_bad:] if not c.enabled), None)
    assert stop is not None, "never reached the safe state"
    took = stop - first_bad + 1
    assert took <= n, f"safe state after {took} cycles, documented {n}"
    for c in cycles[stop:]:
        assert c.command is not None and is_zero(c.command)
    assert after and is_zero(after[-1])
    return took


def cycle_of_sync(cycles: list[Cycle], sync: int, start: int = 0) -> int:
    return next(c.index for c in cycles[start:] if c.sync == sync)


class Rig:
    """Node <-> [FaultProxy] <-> controller over python-can ``virtual`` channels, with the
    controller's real recorder writing summary.json into ``folder``."""

    def __init__(
        self,
        folder: Path,
        *,
        a_to_b: FaultSettings | None = None,
        b_to_a: FaultSettings | None = None,
        proxy: bool = True,
        node: bool = True,
        seed: int = 0,
        node_seed: int = 0,
        mode: str = "lockstep",
        task: Task = TASK,
        **config: Any,
    ) -> None:
        n = next(_channels)
        node_ch = f"faults-node-{n}"
        ctl_ch = f"faults-ctl-{n}" if proxy else node_ch
        self.channel = ctl_ch  # the controller's channel, for more clients on its side
        self.node = (
            NodeFirmware(
                can.Bus(interface="virtual", channel=node_ch),
                task.name,
                mode=mode,
                seed=node_seed,  # type: ignore[arg-type]
            )
            if node
            else None
        )
        self.proxy = (
            FaultProxy(
                can.Bus(interface="virtual", channel=node_ch),
                can.Bus(interface="virtual", channel=ctl_ch),
                a_to_b=a_to_b,
                b_to_a=b_to_a,
                seed=seed,
                own_buses=True,
            )
            if proxy
            else None
        )
        self.bus = can.Bus(interface="virtual", channel=ctl_ch)
        estimator = make_estimator(task.name)
        self.folder = folder
        self.recorder = TapRecorder(
            folder, task.name, list(estimator.state_names), list(task.measured_signals)
        )
        self.recorder.warm_up()
        self.logs: list[str] = []
        config.setdefault("lockstep_timeout", 0.1)
        self.controller = Controller(
            self.bus,
            task,
            PathPolicy(),
            estimator,
            config=LoopConfig(mode=mode, status_interval=0, **config),
            recorder=self.recorder,
            log=self.logs.append,
        )
        self._node_thread: threading.Thread | None = None
        self._run_thread: threading.Thread | None = None
        self.summary: dict[str, Any] = {}

    def start(self) -> None:
        if self.proxy is not None:
            self.proxy.start()
        if self.node is not None:
            self._node_thread = threading.Thread(target=self.node.serve, kwargs={"max_seconds": 60})
            self._node_thread.start()

    def run(self) -> dict[str, Any]:
        """Run the loop to its end; return summary.json as written to disk."""
        self.recorder.close(self.controller.run())
        self.summary = json.loads((self.folder / "summary.json").read_text())
        return self.summary

    def run_in_background(self) -> None:
        self._run_thread = threading.Thread(target=self.run)
        self._run_thread.start()

    def wait_active(self, n: int, timeout: float = 20.0) -> None:
        end = time.monotonic() + timeout
        while self.controller.stats.active_cycles < n:
            assert time.monotonic() < end, f"not {n} active cycles in {timeout} s: {self.logs}"
            time.sleep(0.002)

    def join(self, timeout: float = 30.0) -> dict[str, Any]:
        assert self._run_thread is not None
        self._run_thread.join(timeout)
        assert not self._run_thread.is_alive(), "the loop did not end"
        return self.summary

    def close(self) -> None:
        if self.node is not None:
            self.node.stop()
        if self._node_thread is not None:
            self._node_thread.join(5)
        time.sleep(0.02)
        if self.proxy is not None:
            self.proxy.stop()
        self.bus.shutdown()
        if self.node is not None:
            self.node.bus.shutdown()

    def cycles(self) -> tuple[list[Cycle], list[dict[str, float]]]:
        return cycles_of(self.recorder.events)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Any]:
    made: list[Rig] = []

    def make(**kw: Any) -> Rig:
        r = Rig(tmp_path / f"run{len(made)}", **kw)
        made.append(r)
        r.start()
        return r

    yield make
    for r in made:
        r.close()


def dropped_syncs(proxy: FaultProxy) -> list[int]:
    """The Sync counters of the node's answers the proxy dropped, in order."""
    return [
        e.data[5]
        for e in proxy.events("a_to_b", [MEAS])
        if any(a in e.actions for a in ("dropped", "burst_dropped"))
    ]


def sim_control(bus: can.BusABC, command: int, **values: float) -> None:
    fields = {5: ("drop_percent", "corrupt_percent", "delay_ms", "silent")}.get(command, ())
    bus.send(CODEC.encode("SimControl", {"command": command, **dict.fromkeys(fields, 0), **values}))


# ---------------------------------------------------------------------- dropped frames
def test_dropped_frames_at_a_rate_are_predicted_over_and_the_run_goes_on(rig):
    r = rig(a_to_b=FaultSettings(drop=0.1, ids={MEAS}), seed=3, cycles=150)
    s = r.run()
    cycles, after = r.cycles()
    assert r.proxy is not None
    drops = dropped_syncs(r.proxy)
    assert len(drops) >= 8  # the fault happened
    missing = {c.index for c in cycles if c.measured is None}
    assert {cycle_of_sync(cycles, d) for d in drops} <= missing
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    # The documented rule decides the outcome: FAULT iff more than 2 cycles in a row missing.
    runs = [len(list(g)) for k, g in itertools.groupby(c.measured is None for c in cycles) if k]
    if max(runs) > MAX_MISSING:
        assert s["state"] == "fault" and "no valid frame for 3 cycles" in s["fault_reason"]
    else:  # this seed: isolated drops only, the run resumes after each and completes
        assert s["state"] == "stopped" and s["exit_code"] == ExitCode.OK
        assert s["cycles"] == 150 and s["active_cycles"] >= 147
    assert s["stale_cycles"] == len(missing) and s["lost_frames"] >= len(drops) - 1
    assert s["e_stops"] == int(s["state"] == "fault")
    assert after[-1]["enable"] == 0


@pytest.mark.parametrize("burst, faults", [(2, False), (3, True)])
def test_a_burst_of_dropped_frames_faults_at_the_third_missing_cycle(rig, burst, faults):
    r = rig(a_to_b=FaultSettings(ids={MEAS}), cycles=80)
    r.run_in_background()
    assert r.proxy is not None
    r.wait_active(20)
    r.proxy.burst("a_to_b", burst)
    s = r.join()
    cycles, after = r.cycles()
    drops = dropped_syncs(r.proxy)
    assert len(drops) == burst
    first = cycle_of_sync(cycles, drops[0], start=15)
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    if faults:
        assert check_safe_within(cycles, after, first, 3) == 3
        assert s["state"] == "fault" and s["exit_code"] == ExitCode.FAULT
        assert "no valid frame for 3 cycles" in s["fault_reason"] and s["e_stops"] == 1
        assert s["cycles"] == first + 3  # stays stopped: the loop ended there
    else:
        # Two predict-only cycles, then the next frame is used and the run goes on.
        assert [cycles[first + i].measured is None for i in range(3)] == [True, True, False]
        assert all(cycles[first + i].enabled for i in range(4))
        assert s["state"] == "stopped" and s["exit_code"] == ExitCode.OK and s["cycles"] == 80
    assert s["stale_cycles"] >= burst


# ---------------------------------------------------------------------- latency
def test_latency_inside_the_deadline_changes_nothing(rig):
    """Realtime: the answer is waited for until 60% of the period (30 ms)."""
    r = rig(a_to_b=FaultSettings(latency=0.008), mode="realtime", duration=2.0)
    s = r.run()
    cycles, _ = r.cycles()
    assert r.proxy is not None and r.proxy.counters["a_to_b"]["delayed"] >= 40
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    assert s["state"] == "stopped" and s["exit_code"] == ExitCode.OK
    assert s["stale_cycles"] <= 2  # a scheduling stall of this shared machine, at most
    assert s["latency_ms"]["p50"] >= 8.0  # the latency was there


def test_latency_past_the_deadline_makes_answers_stale_and_faults(rig):
    r = rig(a_to_b=FaultSettings(latency=0.040, ids={MEAS}, skip=20), mode="realtime", duration=5.0)
    s = r.run()
    cycles, after = r.cycles()
    assert r.proxy is not None
    late = [e.data[5] for e in r.proxy.events("a_to_b", [MEAS]) if "delayed" in e.actions]
    first = cycle_of_sync(cycles, late[0])
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    check_safe_within(cycles, after, first, 3)
    # Each late answer arrived after its cycle's deadline (read while the loop waited for
    # the next cycle), was recognised as stale and dropped.
    stale_seen = [m for c in cycles[first:] for m in c.rx_before + c.rx if m.arbitration_id == MEAS]
    assert stale_seen
    assert all(
        m.data[5] != c.sync for c in cycles[first:] for m in c.rx if m.arbitration_id == MEAS
    )
    assert s["state"] == "fault" and "no valid frame for 3 cycles" in s["fault_reason"]
    assert s["sync_errors"] >= 1 and s["stale_cycles"] >= 3


# ---------------------------------------------------------------------- duplicates, reorders
def test_duplicated_frames_are_used_once_both_ways(rig):
    r = rig(a_to_b=FaultSettings(duplicate=0.3), b_to_a=FaultSettings(duplicate=0.3), cycles=120)
    s = r.run()
    cycles, _ = r.cycles()
    assert r.proxy is not None and r.node is not None
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    dup_answers = sum("duplicated" in e.actions for e in r.proxy.events("a_to_b", [MEAS]))
    assert dup_answers >= 10
    # Every duplicate answer was read (in the next cycle) and dropped as repeated; the one
    # after the last Sync may be unread when the loop ends.
    assert dup_answers - 1 <= s["repeated_frames"] <= dup_answers
    assert s["state"] == "stopped" and s["exit_code"] == ExitCode.OK and s["stale_cycles"] == 0
    # The node advanced its plant once per Sync and applied each command once.
    time.sleep(0.05)
    dup_syncs = sum("duplicated" in e.actions for e in r.proxy.events("b_to_a", [SYNC]))
    dup_cmds = sum("duplicated" in e.actions for e in r.proxy.events("b_to_a", [CMD]))
    assert dup_syncs >= 10 and dup_cmds >= 10
    assert r.node.stats.syncs == s["cycles"] and r.node.stats.repeated_syncs == dup_syncs
    assert r.node.stats.repeated == dup_cmds


def test_reordered_frames_are_never_used_late(rig):
    r = rig(a_to_b=FaultSettings(reorder=0.3, ids={MEAS}), cycles=120)
    s = r.run()
    cycles, _ = r.cycles()
    assert r.proxy is not None
    held = r.proxy.counters["a_to_b"]["reordered"]
    assert held >= 10
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    # A held answer either still came inside its cycle (behind a heartbeat) and was used, or
    # came after the next answer: then it is older than the accepted frame, and dropped.
    assert s["out_of_order_frames"] >= 1 and s["sync_errors"] >= s["out_of_order_frames"]
    assert s["state"] == "stopped" and s["exit_code"] == ExitCode.OK


# ---------------------------------------------------------------------- bit flips
@pytest.mark.parametrize("bits", [1, 2])
def test_flipped_bits_are_caught_by_the_crc(rig, bits):
    r = rig(
        a_to_b=FaultSettings(flip=0.05, flip_bits=bits, ids={MEAS}),
        b_to_a=FaultSettings(flip=0.05, flip_bits=bits, ids={CMD}),
        seed=1,
        cycles=100,
    )
    s = r.run()
    cycles, _ = r.cycles()
    assert r.proxy is not None and r.node is not None
    flipped = r.proxy.counters["a_to_b"]["flipped"]
    assert flipped >= 3, (s, r.logs)
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    assert s["crc_errors"] in (flipped - 1, flipped)  # every one caught (the last maybe unread)
    assert s["state"] == "stopped" and s["exit_code"] == ExitCode.OK
    time.sleep(0.05)
    assert r.node.stats.bad_crc == r.proxy.counters["b_to_a"]["flipped"] >= 3


def test_every_frame_flipped_faults_within_3_cycles(rig):
    r = rig(a_to_b=FaultSettings(flip=1.0, ids={MEAS}, skip=30), cycles=100)
    s = r.run()
    cycles, after = r.cycles()
    assert r.proxy is not None
    first_flip = next(e for e in r.proxy.events("a_to_b", [MEAS]) if "flipped" in e.actions)
    first = cycle_of_sync(cycles, first_flip.data[5])
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    assert check_safe_within(cycles, after, first, 3) == 3
    assert s["state"] == "fault" and s["crc_errors"] == 3 and s["cycles"] == first + 3


# ---------------------------------------------------------------------- node reboot
def test_a_rebooted_node_faults_at_its_boot_heartbeat_and_stays_stopped(rig):
    r = rig(proxy=False, cycles=1000)
    r.run_in_background()
    r.wait_active(20)
    sim_control(r.bus, 7, target_node=NODE)
    s = r.join()
    cycles, after = r.cycles()
    assert r.node is not None and r.node.stats.reboots == 1
    boot = next(  # after the one the node sent at start-up
        c.index
        for c in cycles[10:]
        for m in c.rx
        if m.arbitration_id == HEARTBEAT and m.data[1] == NodeState.BOOT
    )
    check_acted_only_on_fresh_valid_data(cycles)
    assert check_safe_within(cycles, after, boot, 1) == 1  # the same cycle
    assert s["state"] == "fault" and "node rebooted: its Heartbeat says BOOT" in s["fault_reason"]
    assert s["node_reboots"] == 1 and s["exit_code"] == ExitCode.FAULT
    assert s["cycles"] == boot + 1


def test_a_reboot_whose_heartbeat_is_lost_is_seen_in_the_alive_counter(rig):
    r = rig(a_to_b=FaultSettings(drop=1.0, ids={HEARTBEAT}), cycles=1000)
    r.run_in_background()
    r.wait_active(20)
    sim_control(r.bus, 7, target_node=NODE)
    s = r.join()
    cycles, after = r.cycles()
    # The first frame after the reboot carries alive counter 0 (and the proxy dropped every
    # Heartbeat): it is not used; the loop faults in that cycle.
    restart = next(
        c.index for c in cycles[5:] for m in c.rx if m.arbitration_id == MEAS and m.data[6] == 0
    )
    assert cycles[restart].measured is None
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    assert check_safe_within(cycles, after, restart, 1) == 1
    assert s["state"] == "fault" and "node rebooted: alive counter" in s["fault_reason"]
    assert s["node_reboots"] == 1 and s["heartbeats"] == 0


# ---------------------------------------------------------------------- silent bus
def test_a_bus_that_goes_silent_faults_at_the_third_cycle(rig):
    r = rig(cycles=1000)
    r.run_in_background()
    assert r.proxy is not None
    r.wait_active(20)
    r.proxy.set("a_to_b", FaultSettings(drop=1.0))
    s = r.join()
    cycles, after = r.cycles()
    first = next(
        cycle_of_sync(cycles, e.data[5], start=10)
        for e in r.proxy.events("a_to_b", [MEAS])
        if "dropped" in e.actions
    )
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    assert check_safe_within(cycles, after, first, 3) == 3
    assert s["state"] == "fault" and "no valid frame for 3 cycles" in s["fault_reason"]
    assert s["stale_cycles"] >= 3 and s["cycles"] == first + 3


def test_a_bus_silent_from_the_start_never_enables(rig):
    r = rig(proxy=False, node=False, cycles=100)
    s = r.run()
    cycles, after = r.cycles()
    assert [c.enabled for c in cycles] == [False] * 3
    # Nothing of the node ever came: not a safety fault of a node but the lack of one.
    assert s["state"] == "fault" and s["exit_code"] == ExitCode.NO_LINK
    assert s["fault_reason"].startswith("no node answered"), s["fault_reason"]
    assert s["active_cycles"] == 0 and s["stale_cycles"] == 3 and s["heartbeats"] == 0
    assert after[-1]["enable"] == 0


# ---------------------------------------------------------------------- SLCAN serial line
def slcan_host(channel: str) -> can.BusABC:
    return can.Bus(interface="slcan", channel=channel, sleep_after_open=0)


def slcan_controller(
    bus: can.BusABC, folder: Path, **config: Any
) -> tuple[Controller, TapRecorder]:
    est = make_estimator(TASK.name)
    rec = TapRecorder(folder, TASK.name, list(est.state_names), list(TASK.measured_signals))
    rec.warm_up()
    c = Controller(
        bus,
        TASK,
        PathPolicy(),
        est,
        config=LoopConfig(mode="lockstep", status_interval=0, lockstep_timeout=0.2, **config),
        recorder=rec,
        log=lambda text: None,
    )
    return c, rec


@pytest.mark.parametrize("reader", ["direct", "thread"])
def test_garbage_on_the_slcan_line_is_counted_and_never_used(tmp_path, cli_env, reader):
    """Across processes: the emulator garbles frame lines on the pty to the host
    (SimControl 8); python-can's slcan raises on some, decodes others to wrong frames."""
    with ServeProcess.slcan(TASK.name, seed=5, env=cli_env) as node:
        bus = slcan_host(node.channel)
        try:
            bus.send(CODEC.encode("SimControl", {"command": 8, "garbage_percent": 4}))
            c, rec = slcan_controller(bus, tmp_path / "low", cycles=200, reader=reader)
            rec.close(c.run())
            low = json.loads((tmp_path / "low" / "summary.json").read_text())
            low_cycles, _ = cycles_of(rec.events)
            # Then, while ACTIVE, every frame line garbled: the loop must stop.
            c2, rec2 = slcan_controller(bus, tmp_path / "high", cycles=400, reader=reader)
            noise_from: list[int] = []

            def noise_on() -> None:
                while c2.stats.active_cycles < 20 and c2.state.value != "fault":
                    time.sleep(0.002)
                noise_from.append(c2.stats.cycles)
                bus.send(CODEC.encode("SimControl", {"command": 8, "garbage_percent": 100}))

            t = threading.Thread(target=noise_on)
            t.start()
            rec2.close(c2.run())
            t.join(10)
            high = json.loads((tmp_path / "high" / "summary.json").read_text())
            high_cycles, high_after = cycles_of(rec2.events)
        finally:
            bus.shutdown()
    # Low rate: counted, never used, and the run completes.
    assert low["garbage_lines"] >= 1 and low["garbage_lines"] + low["crc_errors"] >= 4
    check_acted_only_on_fresh_valid_data(low_cycles)
    assert low["state"] == "stopped" and low["exit_code"] == ExitCode.OK and low["cycles"] == 200
    # Every line garbled: FAULT within the e2e window's 11 errors or 3 missing cycles.
    check_acted_only_on_fresh_valid_data(high_cycles)
    assert high["state"] == "fault" and high["exit_code"] == ExitCode.FAULT
    assert high["garbage_lines"] >= 1
    took = check_safe_within(high_cycles, high_after, noise_from[0], 12)
    print(f"garbage on every line: safe after {took} cycles ({high['fault_reason']})")


def test_an_slcan_adapter_that_disappears_faults_with_exit_code_5(tmp_path, cli_env):
    """Across processes: ``hil run`` over the pty of ``firmware-sim serve``, which is killed
    (the USB adapter pulled out): the pty's master closes under the host."""
    from hil.policies import shipped_policy_path

    env = {**cli_env, "CI": "true"}
    out = tmp_path / "run"
    node = ServeProcess.slcan(TASK.name, mode="realtime", seed=2, env=env)
    try:
        run = subprocess.Popen(
            [
                sys.executable, "-m", "hil.cli", "run", "--task", TASK.name,
                "--policy", str(shipped_policy_path(TASK.name)), "--interface", "slcan",
                "--channel", node.channel, "--mode", "realtime", "--duration", "30",
                "--record", str(out),
            ],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        deadline = time.monotonic() + 30
        while not (out / "can.log").exists() or (out / "can.log").stat().st_size < 5_000:
            assert time.monotonic() < deadline and run.poll() is None, run.communicate()
            time.sleep(0.05)
        os.kill(node.proc.pid, signal.SIGKILL)
        killed = time.time()
        _, stderr = run.communicate(timeout=30)
    finally:
        if run.poll() is None:
            run.kill()
        node.proc.kill()
        node.proc.communicate()
    assert run.returncode == ExitCode.LINK_LOST, stderr
    assert "Traceback" not in stderr and "FAULT:" in stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["state"] == "fault" and s["exit_code"] == ExitCode.LINK_LOST
    assert s["read_errors"] + s["send_errors"] >= 1 and not s["stop_sent"]
    assert "bus" in s["fault_reason"] or "no valid frame" in s["fault_reason"]
    # Nothing was sent enabled after the adapter was gone (what the host could still send,
    # it recorded); within 3 cycles the loop had stopped.
    frames, _ = read_can_log(out / "can.log")
    sent_after = [m for m in frames if not m.is_rx and m.timestamp > killed]
    assert len([m for m in sent_after if m.arbitration_id == SYNC]) <= 3
    enabled = [m for m in sent_after if m.arbitration_id == CMD and CODEC.decode(m)[1]["enable"]]
    assert len(enabled) <= MAX_MISSING
    print(f"adapter gone: {s['fault_reason']}; sent after the kill: {len(sent_after)} frames")


def test_hil_run_through_the_proxy_cli_across_three_processes(tmp_path, cli_env):
    """``firmware-sim serve`` -> ``firmware-sim proxy`` (SLCAN host on the node's pty, a new
    SLCAN pty for the controller) -> ``hil run``: dropped answers are stale cycles."""
    from hil.policies import shipped_policy_path

    env = {**cli_env, "CI": "true"}
    out = tmp_path / "run"
    with ServeProcess.slcan(TASK.name, mode="realtime", seed=4, env=env) as node:
        proxy = subprocess.Popen(
            [
                sys.executable, "-m", "firmware_sim.cli", "proxy", "--a-interface", "slcan",
                "--a-channel", node.channel, "--b-slcan-pty", "--seed", "2",
                "--a-to-b", f"drop=0.15,ids={MEAS:#x}", "--max-seconds", "60",
            ],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        try:
            assert proxy.stdout is not None
            ready = json.loads(proxy.stdout.readline())
            run = subprocess.run(
                [
                    sys.executable, "-m", "hil.cli", "run", "--task", TASK.name,
                    "--policy", str(shipped_policy_path(TASK.name)), "--interface", "slcan",
                    "--channel", ready["b"]["channel"], "--mode", "realtime",
                    "--duration", "4", "--record", str(out),
                ],
                capture_output=True, text=True, env=env, timeout=60,
            )  # fmt: skip
        finally:
            proxy.send_signal(signal.SIGTERM)
            _, err = proxy.communicate(timeout=10)
    counters = json.loads(err.strip().splitlines()[-1])["counters"]
    dropped = counters["a_to_b"]["dropped"]
    s = json.loads((out / "summary.json").read_text())
    assert dropped >= 3 and proxy.returncode == 0, (counters, s, run.stderr[-2000:])
    assert s["stale_cycles"] >= dropped - 1 and s["lost_frames"] >= dropped - 2
    if s["state"] == "fault":  # three in a row: the documented rule
        assert "no valid frame for 3 cycles" in s["fault_reason"] and run.returncode == 3
    else:
        assert run.returncode == 0 and s["cycles"] + s["skipped_cycles"] == 80, run.stderr
    print(f"through the proxy CLI: {dropped} dropped, summary {s['stale_cycles']} stale")
