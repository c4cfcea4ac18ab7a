"""``firmware-sim serve --hands``: the person at the rig, over the SLCAN pty from a host in this
process (python-can's ``slcan`` interface), the emulator in a subprocess.

The host drives the plant out of the person-like box with enabled commands, sends the stop
command (enable 0), and reads on: the first answer after the stop must show a new start in
the box, drawn from the seed, with a small residual motion (the node reports the true starts
in its exit statistics, ``by_hand_starts``)."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from typing import Any

import can
import pytest

from firmware_sim.hands import RESIDUAL_SPEED
from hil.emulator import ServeProcess
from hil.protocol import Codec, E2EReceiver, E2ESender, E2EStatus, signal_scale
from hil.tasks import get_task

CODEC = Codec()


class _Host:
    """Syncs and commands over the pty, one cycle at a time."""

    def __init__(self, channel: str, plant: str) -> None:
        self.task = get_task(plant)
        self.bus = can.Bus(interface="slcan", channel=channel, sleep_after_open=0)
        self.tx = E2ESender(CODEC, self.task.command_message)
        self.rx = E2EReceiver(CODEC, self.task.measurement_message)
        self.counter = 0

    def sync(self) -> tuple[int, dict[str, Any]]:
        """One Sync; (its counter, the answer's signals)."""
        c = self.counter
        self.counter = (c + 1) & 0xFF
        self.bus.send(CODEC.encode("Sync", {"counter": c}))
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            msg = self.bus.recv(timeout=0.5)
            if msg is not None and msg.arbitration_id == self.rx.frame_id:
                status, values = self.rx.check(msg, expected_sync=c)
                assert status is E2EStatus.OK and values is not None, status
                return c, values
        raise AssertionError(f"no answer to Sync {c}")

    def command(self, sync: int, force: float, enable: int) -> None:
        self.bus.send(self.tx.frame({"force": force, "enable": enable}, sync))

    def close(self) -> None:
        self.bus.shutdown()


def _angle(values: dict[str, Any]) -> float:
    return float(values["pole_angle"])


def _drive_and_stop(host: _Host, force: float, cycles: int) -> tuple[dict[str, Any], dict]:
    """Push with ``force`` for ``cycles`` enabled cycles, then the stop command; the last
    answer before the stop and the first one after it."""
    last: dict[str, Any] = {}
    for _ in range(cycles):
        c, last = host.sync()
        host.command(c, force, 1)
    c, last = host.sync()
    host.command(c, 0.0, 0)  # the stop
    _, after = host.sync()
    return last, after


def _in_box(task: Any, values: dict[str, Any]) -> bool:
    """A measured pose inside the task's person-like box (one encoder count of rounding)."""
    for name, half in task.person_box().items():
        signal = task.rerun_pairs[name]
        if abs(float(values[signal])) > half + signal_scale(task.measurement_message, signal):
            return False
    return True


def _run(plant: str, seed: int, force: float, stops: int, env: dict[str, str]) -> dict[str, Any]:
    """Drive and stop ``stops`` times; check each new start against the answers, return the
    node's statistics."""
    task = get_task(plant)
    with ServeProcess.slcan(plant, seed=seed, hands=True, env=env) as node:
        assert node.ready["hands"] is True
        host = _Host(node.channel, plant)
        try:
            _, first = host.sync()  # the start the hands set at power-up
            answers = [first]
            for _ in range(stops):
                before, after = _drive_and_stop(host, force, 8)
                assert not _in_box(task, before), f"the plant was not driven away: {before}"
                answers.append(after)
        finally:
            host.close()
        code, stopped = node.stop()
    assert code == 0
    stats = stopped["stats"]
    assert stats["by_hand"] == stops + 1 and stats["resets"] == 0  # no SimControl
    starts = stats["by_hand_starts"]
    names = task.plant_state_names
    for start, answer in zip(starts, answers, strict=True):
        state = dict(zip(names, start, strict=True))
        for name, half in task.person_box().items():
            assert abs(state[name]) <= half, (name, state)
            # The first answer after the stop is that start, rounded to encoder counts.
            signal = task.rerun_pairs[name]
            q = signal_scale(task.measurement_message, signal)
            assert abs(float(answer[signal]) - state[name]) <= 0.5 * q + 1e-12, (answer, state)
        speeds = [abs(state[n]) for n in names if n.endswith("_dot")]
        assert all(s <= RESIDUAL_SPEED for s in speeds), state
        assert any(s > 0 for s in speeds), f"no residual motion: {state}"
    return stats


@pytest.mark.parametrize("plant", ["cartpole", "pendulum"])
def test_hands_put_the_plant_at_a_seeded_person_like_start_after_each_stop(plant, cli_env):
    force = 4.0 if plant == "cartpole" else 40.0
    stats = _run(plant, 11, force, 3, cli_env)
    if plant != "cartpole":
        return
    # The same seed gives the same starts, whatever the plant did before (another push: the
    # plant noise draws differ); another seed other starts.
    again = _run(plant, 11, -3.0, 3, cli_env)
    assert again["by_hand_starts"] == stats["by_hand_starts"]
    other = _run(plant, 12, force, 3, cli_env)
    assert other["by_hand_starts"] != stats["by_hand_starts"]


def test_realtime_hands_hold_the_start_until_the_next_sync(cli_env):
    """Realtime: the plant integrates on the wall clock. After the stop the hands set the start
    and hold it: a Sync 0.6 s later reads the start itself, although a pole let go near
    upright would have leant visibly by then (the upright pole diverges at about 5 /s)."""
    task = get_task("cartpole")
    with ServeProcess.slcan("cartpole", mode="realtime", seed=4, hands=True, env=cli_env) as node:
        host = _Host(node.channel, "cartpole")
        try:
            for _ in range(8):
                c, before = host.sync()
                host.command(c, 4.0, 1)
                time.sleep(task.period)
            c, _ = host.sync()
            host.command(c, 0.0, 0)  # the stop
            time.sleep(0.6)
            _, held = host.sync()
            time.sleep(0.6)
            _, later = host.sync()  # let go at the Sync before: it has moved since
        finally:
            host.close()
        _, stopped = node.stop()
    stats = stopped["stats"]
    assert stats["by_hand"] == 2  # power-up and the stop
    x, _, theta, _ = stats["by_hand_starts"][-1]
    q_theta = signal_scale(task.measurement_message, "pole_angle")
    assert not _in_box(task, before)
    assert abs(_angle(held) - theta) <= 0.5 * q_theta + 1e-12, (held, theta)
    assert abs(float(held["cart_position"]) - x) <= 1e-4
    assert abs(_angle(later) - theta) > 5 * q_theta, "the hands did not let go at the Sync"


def test_hands_refuse_a_plant_without_a_person_like_start(cli_env):
    proc = subprocess.run(
        [sys.executable, "-m", "firmware_sim.cli", "serve", "--plant", "p3at", "--hands"],
        capture_output=True, text=True, env=cli_env, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2 and proc.stdout == ""
    errors = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(errors) == 1 and errors[0].startswith("error: --hands"), proc.stderr
    assert "p3at" in errors[0] and "cartpole" in errors[0] and "Traceback" not in proc.stderr


def test_no_hands_without_the_flag(cli_env):
    """Without --hands the stop leaves the plant where it is."""
    with ServeProcess.slcan("cartpole", seed=11, env=cli_env) as node:
        host = _Host(node.channel, "cartpole")
        try:
            host.sync()
            before, after = _drive_and_stop(host, 4.0, 8)
        finally:
            host.close()
        _, stopped = node.stop()
    assert stopped["stats"]["by_hand"] == 0
    assert not _in_box(get_task("cartpole"), after)
    assert math.isclose(float(after["cart_position"]), float(before["cart_position"]), abs_tol=0.05)
