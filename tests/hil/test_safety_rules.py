"""Safety rules that only show when something breaks (issue 15, docs/safety.md).

Each test drives the real controller against the emulated node over python-can ``virtual``
channels (with :class:`firmware_sim.faults.FaultProxy` between them where a fault on the wire
is needed), and each was seen to fail with its rule broken (the closing note of issue 15 lists
the breakages):

- an unexpected exception in the loop (a policy raising ``TypeError``, a recorder raising
  ``OSError`` on a full disk) still sends the stop command, from the ``finally`` of
  ``Controller.run``; ``summary.json`` says so and the node ends READY with a zero actuator;
- more than 10 crc/sync errors in the last 100 cycles are a FAULT even when no three answers in
  a row are missing;
- measurement frames longer than 8 bytes (9 bytes, CAN FD 12 and 64) are counted as malformed,
  never used, never a traceback;
- the error-rate rule counts stale answers (a late answer to an earlier Sync) and unreadable
  SLCAN lines as well as crc errors;
- a policy that raises ValueError, RuntimeError or IndexError (the errors a policy may raise
  on a state it cannot take) is a FAULT "policy: ...", with the stop command sent.
"""

from __future__ import annotations

import errno
import json
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from test_faults import (  # rig: the fixture of the in-process fault rig
    CODEC,
    MEAS,
    TASK,
    PathPolicy,
    check_acted_only_on_fresh_valid_data,
    cycles_of,
    rig,  # noqa: F401
    slcan_controller,
)

from firmware_sim.faults import FaultSettings
from firmware_sim.node import NodeFirmware
from firmware_sim.slcan import SlcanPtyBus
from hil.loop import ExitCode, LoopConfig
from hil.protocol import E2ESender, NodeState
from hil.recording import RunRecorder
from hil.run import execute

_n = iter(range(10**6))


class RaisingPolicy(PathPolicy):
    """Drives the robot like PathPolicy, then raises TypeError at its ``after``-th call (the
    warm-up call of ``hil.run.execute`` counts)."""

    def __init__(self, after: int) -> None:
        self.after = after
        self.calls = 0

    def act(self, state: np.ndarray) -> int:
        self.calls += 1
        if self.calls >= self.after:
            raise TypeError("unsupported operand type(s) for +: 'float' and 'NoneType'")
        return super().act(state)


@pytest.fixture
def node() -> Iterator[NodeFirmware]:
    """The P3-AT node serving in lockstep on a fresh ``virtual`` channel."""
    fw = NodeFirmware(can.Bus(interface="virtual", channel=f"safety-{next(_n)}"), TASK.name, seed=0)
    t = threading.Thread(target=fw.serve, kwargs={"max_seconds": 60})
    t.start()
    yield fw
    fw.stop()
    t.join(5)
    fw.bus.shutdown()


def wait_for(pred, timeout: float = 2.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(0.005)
    return True


def check_stopped_by_the_error(folder: Path, node: NodeFirmware, kind: str) -> dict:
    """summary.json on disk says FAULT on the error with the stop command sent, and the node
    took that command: READY, actuator zero."""
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["stop_sent"] is True, summary
    assert summary["state"] == "fault" and summary["exit_code"] == ExitCode.FAULT
    assert summary["fault_reason"].startswith(f"unexpected error: {kind}")
    assert summary["error"].startswith(kind)
    assert summary["active_cycles"] >= 15  # it was running, ACTIVE, when the error came
    assert wait_for(lambda: node.state is NodeState.READY), node.state
    assert node.adapter.command == (0.0, 0.0)
    return summary


def run_execute(node: NodeFirmware, folder: Path, policy, **kw):  # type: ignore[no-untyped-def]
    return execute(
        TASK,
        policy,
        interface="virtual",
        channel=node.bus.channel_id,
        config=LoopConfig(mode="lockstep", cycles=400, lockstep_timeout=0.5, status_interval=0),
        record=folder,
        signals=False,
        log=lambda _text: None,
        **kw,
    )


def test_a_policy_that_raises_still_sends_the_stop_command(tmp_path, node):
    folder = tmp_path / "run"
    with pytest.raises(TypeError, match="unsupported operand"):
        run_execute(node, folder, RaisingPolicy(after=21))
    check_stopped_by_the_error(folder, node, "TypeError")


def test_a_recorder_that_raises_oserror_mid_run_still_sends_the_stop_command(
    tmp_path, node, monkeypatch
):
    real = RunRecorder.cycle
    calls = {"n": 0}

    def full_disk(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 25:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(RunRecorder, "cycle", full_disk)
    folder = tmp_path / "run"
    with pytest.raises(OSError, match="No space left"):
        run_execute(node, folder, PathPolicy())
    summary = check_stopped_by_the_error(folder, node, "OSError")
    assert summary["cycles"] == 24  # the 25th cycle raised before it was counted


def test_hil_run_reports_an_unexpected_error_in_one_line_with_exit_code_3(
    tmp_path, node, monkeypatch, capsys
):
    """The command line: one ``error:`` line, the summary JSON, exit code 3, the stop sent."""
    import crpi.policy
    from hil.cli import main
    from hil.policies import shipped_policy_path

    calls = {"n": 0}
    real = crpi.policy.Policy.act

    def act(self, state):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 30:
            raise TypeError("bad state type")
        return real(self, state)

    monkeypatch.setattr(crpi.policy.Policy, "act", act)
    # hil run installs its own handlers: put pytest's back afterwards (its Ctrl-C must work)
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    folder = tmp_path / "run"
    try:
        code = main(
            [
                "run", "--task", TASK.name, "--policy", str(shipped_policy_path(TASK.name)),
                "--interface", "virtual", "--channel", node.bus.channel_id,
                "--mode", "lockstep", "--cycles", "300", "--record", str(folder),
            ]
        )  # fmt: skip
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    out, err = capsys.readouterr()
    assert code == ExitCode.FAULT
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "TypeError: bad state type" in errors[0], err
    assert "the stop command was sent" in errors[0]
    assert "Traceback" not in err
    assert json.loads(out.strip().splitlines()[-1])["stop_sent"] is True
    check_stopped_by_the_error(folder, node, "TypeError")


def test_more_than_10_crc_errors_in_100_cycles_fault_without_3_missing_in_a_row(rig):  # noqa: F811
    """A bit flipped in every third answer: never two answers missing in a row, so only the
    error-rate rule can stop the run, at the 11th bad crc."""
    r = rig(a_to_b=FaultSettings(flip_every=3, ids=frozenset({MEAS}), skip=30), cycles=300)
    s = r.run()
    assert s["state"] == "fault" and s["exit_code"] == ExitCode.FAULT
    assert s["fault_reason"].startswith("11 crc/sync errors in the last"), s["fault_reason"]
    assert s["crc_errors"] == 11 and s["sync_errors"] == 0
    assert s["stale_cycles"] == 11  # each flipped answer is one predict-only cycle
    assert r.proxy is not None and r.proxy.counters["a_to_b"]["flipped"] == 11
    cycles, after = r.cycles()
    assert cycles[-1].command is not None and cycles[-1].command["enable"] == 0
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    missing = [c.measured is None for c in cycles]
    assert not any(missing[i] and missing[i + 1] for i in range(len(missing) - 1))
    assert after and after[-1]["enable"] == 0


LONG = [(9, False), (12, True), (64, True)]  # data bytes, CAN FD


def long_frames(sync: int, sender: E2ESender) -> list[can.Message]:
    """Frames under the node's measurement id that start with a valid 8-byte answer to
    ``sync`` (good crc, new alive counter) and go on: a receiver that looked only at the
    first 8 bytes would take them."""
    out = []
    for length, fd in LONG:
        good = sender.frame({"x": 0.0, "y": 1.0, "theta": 0.0}, sync)
        data = bytes(good.data) + bytes(range(length - 8))
        out.append(can.Message(arbitration_id=MEAS, data=data, is_fd=fd, is_extended_id=False))
    return out


def test_frames_longer_than_8_bytes_are_malformed_never_used_never_a_traceback(rig):  # noqa: F811
    r = rig(cycles=80)
    injector = can.Bus(interface="virtual", channel=r.channel)
    sender = E2ESender(CODEC, TASK.measurement_message)
    sender.alive = 200  # far from the node's own counter
    syncs = {10, 20, 30}  # three cycles, three lengths each: 9 errors, under the limit of 10
    sent: list[can.Message] = []
    stop = threading.Event()

    def inject() -> None:
        while not stop.is_set():
            msg = injector.recv(timeout=0.05)
            if msg is not None and msg.arbitration_id == CODEC.frame_id("Sync"):
                if msg.data[0] in syncs:
                    for frame in long_frames(msg.data[0], sender):
                        injector.send(frame)
                        sent.append(frame)

    t = threading.Thread(target=inject)
    t.start()
    try:
        s = r.run()
    finally:
        stop.set()
        t.join(5)
        injector.shutdown()
    assert len(sent) == 9
    assert s["state"] == "stopped" and s["exit_code"] == ExitCode.OK, s["fault_reason"]
    assert s["malformed_frames"] == 9 and s["crc_errors"] == 0 and s["cycles"] == 80
    cycles, _ = r.cycles()
    seen = [m for c in cycles for m in c.rx if len(m.data) > 8]
    assert sorted(len(m.data) for m in seen) == [9, 9, 9, 12, 12, 12, 64, 64, 64]
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)  # used only 8-byte node frames


def test_more_than_10_stale_answers_in_100_cycles_fault_without_3_missing_in_a_row(rig):  # noqa: F811
    """Every third answer comes late (0.45 s, past the 0.3 s the lockstep loop waits): its
    cycle runs on the prediction and the answer arrives in a later cycle, with the old
    ``sync_counter``. Never two cycles missing in a row, so only the error-rate rule can stop
    the run, at the 11th stale answer."""
    # The loop waits 0.3 s for an answer in lockstep; a late one comes 0.45 s after its Sync,
    # inside the wait of a later cycle. Wide margins: a loaded host delays answers too.
    late = FaultSettings(latency=0.45, delay_every=3, ids=frozenset({MEAS}), skip=30)
    r = rig(a_to_b=late, cycles=300, lockstep_timeout=0.3)
    s = r.run()
    assert s["state"] == "fault" and s["exit_code"] == ExitCode.FAULT
    assert s["fault_reason"].startswith("11 crc/sync errors in the last"), s["fault_reason"]
    assert s["sync_errors"] == 11 and s["crc_errors"] == 0
    assert r.proxy is not None and r.proxy.counters["a_to_b"]["delayed"] >= 11
    cycles, after = r.cycles()
    check_acted_only_on_fresh_valid_data(cycles, r.proxy)
    missing = [c.measured is None for c in cycles]
    assert not any(missing[i] and missing[i + 1] for i in range(len(missing) - 1))
    assert 11 <= sum(missing) <= 12  # the 12th late cycle may be the one that faults
    assert after and after[-1]["enable"] == 0


def test_more_than_10_unreadable_slcan_lines_in_100_cycles_fault(tmp_path):
    """Over the SLCAN pty, a line of noise before every frame line the adapter sends (the
    frame itself intact): every answer arrives and is used, no cycle is missing, and the
    unreadable lines alone fault the run at the 11th (or 12th, when that cycle brought two)."""
    adapter = SlcanPtyBus(io_thread=False)
    node = NodeFirmware(adapter, TASK.name, seed=0)
    t = threading.Thread(target=node.serve, kwargs={"max_seconds": 60})
    t.start()
    bus = can.Bus(interface="fast_slcan", channel=adapter.slave_path, sleep_after_open=0)
    try:
        c, rec = slcan_controller(bus, tmp_path / "run", cycles=300)
        noise_from: list[int] = []

        def noise_on() -> None:
            while c.stats.active_cycles < 20 and c.state.value != "fault":
                time.sleep(0.001)
            noise_from.append(c.stats.cycles)
            adapter.set_line_noise(1.0, seed=0, kinds=("noise_line",))

        noise = threading.Thread(target=noise_on)
        noise.start()
        rec.close(c.run())
        noise.join(10)
    finally:
        bus.shutdown()
        node.stop()
        t.join(5)
        adapter.shutdown()
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["state"] == "fault" and s["exit_code"] == ExitCode.FAULT
    # the rule is checked once a cycle, and a cycle may bring two lines of noise
    n = s["garbage_lines"]
    assert n in (11, 12) and s["crc_errors"] == 0 and s["sync_errors"] == 0, s
    assert s["fault_reason"].startswith(f"{n} crc/sync errors in the last"), s["fault_reason"]
    assert s["stale_cycles"] == 0  # every answer came, intact, and was used
    assert adapter.stats["garbled_lines"] >= 11
    cycles, after = cycles_of(rec.events)
    check_acted_only_on_fresh_valid_data(cycles)
    assert s["cycles"] - noise_from[0] <= 10  # 1-2 lines of noise a cycle (answer, heartbeat)
    assert after and after[-1]["enable"] == 0


class OnceRaisingPolicy(PathPolicy):
    """Drives the robot like PathPolicy, but raises ``error`` once, at its ``at``-th call:
    a policy that only logged it would run on."""

    def __init__(self, error: type[Exception], at: int) -> None:
        self.error, self.at, self.calls = error, at, 0

    def act(self, state: np.ndarray) -> int:
        self.calls += 1
        if self.calls == self.at:
            raise self.error("the state has 2 dimensions, the policy takes 4")
        return super().act(state)


@pytest.mark.parametrize("error", [ValueError, RuntimeError, IndexError])
def test_a_policy_that_raises_an_expected_error_faults_the_run(tmp_path, node, error):
    """The errors a policy may raise on a state it cannot take are a FAULT of the loop (not an
    unexpected error, and not a log line): the zero command goes out at once, the run stays
    stopped, and summary.json names the policy."""
    folder = tmp_path / "run"
    summary = run_execute(node, folder, OnceRaisingPolicy(error, at=25))
    on_disk = json.loads((folder / "summary.json").read_text())
    assert summary["state"] == on_disk["state"] == "fault", on_disk
    assert on_disk["exit_code"] == ExitCode.FAULT and on_disk["stop_sent"] is True
    assert on_disk["fault_reason"] == "policy: the state has 2 dimensions, the policy takes 4"
    assert 15 <= on_disk["active_cycles"] < 25 and on_disk["cycles"] < 400
    assert wait_for(lambda: node.state is NodeState.READY), node.state
    assert node.adapter.command == (0.0, 0.0)
