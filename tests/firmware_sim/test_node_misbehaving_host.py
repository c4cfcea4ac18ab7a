"""The node against a host that misbehaves, over the emulated SLCAN adapter on a pty.

The node's promises (docs/safety.md, "The node against a misbehaving host"): only a valid
command (good crc, the last Sync's counter, a new alive counter) feeds its watchdog, so a host
that re-sends an old frame, sends bad-crc, stale or repeated commands, only Syncs, or only
foreign traffic has the actuator at zero more than 3 periods after its last valid command, with
FAULT latched; a valid command with ``enable = 0`` zeroes the actuator at once, whatever its
actuator values, and does not clear a latched FAULT (only SimControl does).

The host is a python-can ``fast_slcan`` bus on the pty's slave, the node serves in a thread
behind :class:`firmware_sim.slcan.SlcanPtyBus` (as ``firmware-sim serve --slcan-pty`` runs it).
The scenarios are ``benchmarks.node_watchdog``'s, which measures the same over repeated runs.
"""

from __future__ import annotations

import time

import pytest

from benchmarks.node_watchdog import (
    GOOD_PERIODS,
    SCENARIOS,
    WATCH_PERIODS,
    Outcome,
    _active_values,
    _Host,
    run_scenario,
)
from hil.protocol import Codec, FaultBits, NodeState, SimCommand, signal_scale

CODEC = Codec()

WATCHDOG = [name for name, (rule, _) in SCENARIOS.items() if rule == "watchdog"]


def check_counted(o: Outcome) -> None:
    """The node counted each misbehaving frame as what it is, and took no command of them."""
    n = o.node
    sent = WATCH_PERIODS
    expected_ok = GOOD_PERIODS + (sent if o.scenario == "disable" else 0)
    assert n["commands_ok"] == expected_ok, n
    if o.scenario == "bad-crc":
        assert n["bad_crc"] == sent, n
    elif o.scenario == "stale":
        assert n["stale_sync"] == sent, n
    elif o.scenario == "repeated-alive":
        assert n["repeated"] == sent, n
    elif o.scenario == "resends-last-command":
        assert n["repeated"] + n["stale_sync"] == sent, n
    elif o.scenario == "syncs-and-foreign":
        assert n["other_frames"] + n["unknown_frames"] == 4 * sent, n


@pytest.mark.parametrize("plant", ["cartpole", "p3at"])
@pytest.mark.parametrize("scenario", [s for s in SCENARIOS if s != "silent"])
def test_lockstep_node_zeroes_the_actuator_against_a_misbehaving_host(scenario: str, plant: str):
    """Lockstep: the watchdog counts Syncs; the 4th Sync with no valid command since the last
    one trips it (the plant is integrated 3 periods on the last command, then at zero).
    ``enable = 0`` is zero from the first such command."""
    o = run_scenario(scenario, plant, "lockstep")
    check_counted(o)
    if SCENARIOS[scenario][0] == "watchdog":
        assert o.zero_after_syncs == 4, o
        assert o.state == "FAULT" and o.fault_heartbeat, o
        assert o.node["watchdog_trips"] == 1
    else:
        assert o.zero_after_syncs == 1, o  # the first enable = 0 command
        assert o.state == "READY" and not o.fault_heartbeat, o
        assert o.node["watchdog_trips"] == 0


def _realtime_ok(o: Outcome) -> bool:
    if SCENARIOS[o.scenario][0] == "watchdog":
        return (
            o.zero_after_s is not None
            and 3 * o.period - 0.005 <= o.zero_after_s <= 4 * o.period
            and o.state == "FAULT"
            and o.fault_heartbeat
        )
    return (
        o.zero_after_first_s is not None
        and o.zero_after_first_s < 0.5 * o.period
        and o.state == "READY"
        and not o.fault_heartbeat
    )


@pytest.mark.parametrize(
    "scenario", ["syncs-only", "syncs-and-foreign", "resends-last-command", "stale", "disable"]
)
def test_realtime_node_zeroes_the_actuator_against_a_misbehaving_host(scenario: str):
    """Realtime, on the node's wall clock: FAULT and a zero actuator between 3 periods (less
    5 ms: the host's clock reads the command's send, the node its arrival) and 4 periods after
    the last valid command, also while Syncs and foreign frames keep coming; ``enable = 0``
    zero within half a period of its arrival (the node's loop wakes at least every 1 ms).

    The host polls the actuator every millisecond from this process: on a loaded machine its
    thread (or the node's) can miss its period now and then, which moves the measured time,
    and a host that misses 3 periods in its good phase lets the watchdog trip legitimately.
    A scenario is therefore run up to 3 times and must hold in one of them; a broken rule
    (the watchdog fed by any frame, or made slower) fails all three."""
    outcomes = []
    for attempt in range(3):
        try:
            o = run_scenario(scenario, "cartpole", "realtime", seed=attempt)
        except RuntimeError as exc:  # the host itself missed its periods before the test
            outcomes.append(str(exc))
            continue
        check_counted(o)
        outcomes.append(o)
        if _realtime_ok(o):
            return
    raise AssertionError(f"{scenario}: the rule did not hold in 3 runs: {outcomes}")


def _settle(host: _Host, syncs: int = 1) -> None:
    for _ in range(syncs):
        host.sync(timeout=1.0)
    host.read(time.monotonic() + 0.03)


def test_an_enable_0_command_does_not_clear_a_latched_fault():
    """The watchdog trips; a valid ``enable = 0`` command (what the controller's stop command
    is) leaves the node in FAULT, so the next enabled command still gets a zero actuator. Only
    SimControl 1 (clear) makes it READY; after that, enabled commands drive again."""
    host = _Host("cartpole", "lockstep", seed=0)
    try:
        values = {**_active_values("cartpole"), "enable": 1}
        for _ in range(3):
            s = host.sync(timeout=1.0)
            host.bus.send(host.cmd.frame(values, s))
        _settle(host)
        assert host.node.state is NodeState.ACTIVE and not host.zero()
        _settle(host, 4)  # no command for 4 Syncs: the watchdog trips
        assert host.node.state is NodeState.FAULT and host.zero()
        s = host.sync(timeout=1.0)
        host.bus.send(host.cmd.frame({**values, "enable": 0}, s))  # the stop command
        _settle(host, 2)
        assert host.node.stats.commands_ok == 4  # it was valid, and taken as valid
        assert host.node.state is NodeState.FAULT, "enable = 0 cleared the latched FAULT"
        s = host.sync(timeout=1.0)
        host.bus.send(host.cmd.frame(values, s))
        _settle(host, 2)
        assert host.node.state is NodeState.FAULT and host.zero()
        assert host.heartbeats[-1]["state"] == NodeState.FAULT
        assert host.heartbeats[-1]["faults"] & FaultBits.WATCHDOG
        host.sim_control(command=1, target_node=host.node.node_id)
        assert host.node.state is NodeState.READY
        s = host.sync(timeout=1.0)
        host.bus.send(host.cmd.frame(values, s))
        _settle(host)
        assert host.node.state is NodeState.ACTIVE and not host.zero()
    finally:
        host.close()


@pytest.mark.parametrize(
    ("plant", "signal", "position"),
    [("cartpole", "force", "cart_position"), ("p3at", "v", "x")],
)
def test_enable_0_applies_no_actuator_value(plant: str, signal: str, position: str):
    """Commands with ``enable = 0`` and a non-zero actuator value, 20 periods from rest: the
    plant does not move (measured through the wire, within one encoder quantum). The same
    commands with ``enable = 1`` then move it, so the measurement can see the difference."""
    host = _Host(plant, "lockstep", seed=0)
    quantum = signal_scale(host.task.measurement_message, position)
    try:
        values = {**_active_values(plant), "enable": 0}
        assert values[signal] != 0.0
        seen = []
        for enable in (0, 1):
            host.reset_at_rest()
            xs = []
            for _ in range(20):
                s = host.sync(timeout=1.0)
                xs.append(host.last_values[position])
                host.bus.send(host.cmd.frame({**values, "enable": enable}, s))
                if enable == 0:
                    assert host.zero(), host.node.adapter.command
            seen.append(max(abs(x - xs[0]) for x in xs))
        assert host.node.state is NodeState.ACTIVE
    finally:
        host.close()
    assert seen[0] <= quantum, f"moved {seen[0]} with enable = 0"
    assert seen[1] > 10 * quantum, f"moved only {seen[1]} with enable = 1"


def test_an_extended_frame_with_a_contract_id_is_foreign_never_a_command():
    """The node acts only on standard 11-bit frames. A 29-bit frame whose id equals the
    command's, the Sync's or SimControl's, carrying a payload that would be valid as a
    standard frame (good crc, this Sync's counter, a new alive counter), is counted as
    unknown and does nothing: it feeds no watchdog (the 4th Sync without a standard command
    trips it), sets no actuator value, answers no Sync, and clears no latched FAULT."""
    host = _Host("cartpole", "lockstep", seed=0)
    try:
        values = {**_active_values("cartpole"), "enable": 1}
        for _ in range(3):
            s = host.sync(timeout=1.0)
            host.bus.send(host.cmd.frame(values, s))
        _settle(host)
        assert host.node.state is NodeState.ACTIVE and not host.zero()
        before = host.node.adapter.command
        ok, syncs, unknown = (
            host.node.stats.commands_ok,
            host.node.stats.syncs,
            host.node.stats.unknown_frames,
        )
        sent = 0
        for _ in range(4):  # 4 Syncs with only extended copies of the contract's frames
            s = host.sync(timeout=1.0)
            pushed = host.cmd.frame({**values, "force": 8.0}, s)
            pushed.is_extended_id = True
            extended_sync = CODEC.encode("Sync", {"counter": (s + 1) & 0xFF})
            extended_sync.is_extended_id = True
            host.bus.send(pushed)
            host.bus.send(extended_sync)
            sent += 2
            host.read(time.monotonic() + 0.03)
            if host.node.state is NodeState.ACTIVE:
                assert host.node.adapter.command == before, "an extended frame set the actuator"
        _settle(host, 0)
        stats = host.node.stats
        assert stats.commands_ok == ok, "an extended frame was taken as a command"
        assert stats.syncs == syncs + 4, "an extended frame was taken as a Sync"
        assert stats.unknown_frames == unknown + sent
        assert host.node.state is NodeState.FAULT and host.zero()
        assert stats.watchdog_trips == 1
        clear = CODEC.encode("SimControl", {"command": 1, "target_node": host.node.node_id})
        clear.is_extended_id = True
        host.bus.send(clear)
        _settle(host)
        assert host.node.state is NodeState.FAULT, "an extended SimControl cleared the FAULT"
    finally:
        host.close()


def test_a_reboot_loses_the_command_and_comes_back_ready_with_the_watchdog_armed():
    """SimControl 7 (reboot) while the host drives 8 N: no command follows the reboot, only
    Syncs. The node says BOOT then READY, its actuator is zero at once and stays zero (the
    cart coasts: its velocity does not grow as 8 N would make it), and its watchdog is armed
    again: one enabled command makes it ACTIVE, and the 4th Sync without one trips it."""
    host = _Host("cartpole", "lockstep", seed=0)
    try:
        host.reset_at_rest()
        values = {**_active_values("cartpole"), "force": 8.0, "enable": 1}
        for _ in range(3):
            s = host.sync(timeout=1.0)
            host.bus.send(host.cmd.frame(values, s))
        _settle(host)
        assert host.node.state is NodeState.ACTIVE and host.node.adapter.command[0] == 8.0
        n_hb = len(host.heartbeats)
        host.sim_control(command=SimCommand.REBOOT, target_node=host.node.node_id)
        states = [hb["state"] for hb in host.heartbeats[n_hb:]]
        assert states[:2] == [NodeState.BOOT, NodeState.READY], states
        assert host.node.state is NodeState.READY and host.zero()
        speeds = []
        for _ in range(10):  # Syncs only: nobody commands the rebooted node
            host.sync(timeout=1.0)
            speeds.append(float(host.node.true_state()[1]))
            assert host.zero(), f"the rebooted node applies {host.node.adapter.command}"
        assert host.node.state is NodeState.READY
        # 8 N on the cart would add about 8 / 0.9 * 0.05 = 0.4 m/s per period; friction and
        # the pole alone change the coasting speed far less.
        assert max(speeds) - speeds[0] < 0.1, speeds
        s = host.sync(timeout=1.0)
        host.bus.send(host.cmd.frame(values, s))
        _settle(host)
        assert host.node.state is NodeState.ACTIVE
        _settle(host, 4)
        assert host.node.state is NodeState.FAULT and host.zero()
        assert host.node.stats.watchdog_trips == 1
    finally:
        host.close()
