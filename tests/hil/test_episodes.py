"""The episode hook of hil collect and hil learn (hil.episodes.Episodes), against a stand-in
for the controller: how episodes begin, end, and how the operator's starts are checked."""

from __future__ import annotations

import io
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from hil.episodes import MAX_START_REFUSALS, Episodes, Stopped, ask_operator
from hil.protocol import Codec, SimCommand
from hil.tasks import CARTPOLE, P3AT


class FakeController:
    def __init__(self) -> None:
        self.codec = Codec()
        self.stats = SimpleNamespace(cycles=0)
        self.events: list[Any] = []

    def send_stop(self) -> bool:
        self.events.append("stop")
        return True

    def send_frame(self, msg: Any) -> bool:
        self.events.append(self.codec.decode(msg))
        return True


def test_the_emulator_resets_each_episode_and_the_last_begin_ends_the_run():
    c = FakeController()
    ended: list[int] = []
    hook = Episodes(P3AT, 2, max_steps=P3AT.max_episode_steps, header=str, on_end=ended.append)
    assert hook.begin(c)
    assert c.events == [
        ("SimControl", {"command": SimCommand.RESET_RANDOM, "target_node": P3AT.node_id})
    ]
    assert hook.done(np.array([5.0, 0.0]), 9) is False
    assert hook.done(np.array([5.0, 0.0]), 10) is True  # the task's 10-step limit
    assert hook.begin(c) and len(c.events) == 2
    assert hook.done(np.array([1.0, 0.0]), 3) is True  # in the path band: absorbing
    assert not hook.begin(c)  # no third episode
    assert hook.lengths == ended == [10, 3] and hook.absorbed
    assert hook.check_start(np.zeros(2), np.zeros(2))  # nothing is checked on the emulator


def test_the_random_reset_targets_the_tasks_node_and_a_given_start_is_staged():
    c = FakeController()
    Episodes(CARTPOLE, max_steps=None, header=str).begin(c)
    assert c.events == [
        ("SimControl", {"command": SimCommand.RESET_RANDOM, "target_node": CARTPOLE.node_id})
    ]
    c.events.clear()
    Episodes(CARTPOLE, max_steps=None, header=str, start=np.array([0.1, 0, 0.02, 0])).begin(c)
    assert [e[1]["command"] for e in c.events] == [
        SimCommand.STAGE_STATE_01, SimCommand.RESET_TO_STATE
    ]  # fmt: skip


def test_the_operator_is_asked_after_the_stop_command_and_a_refused_start_again():
    c = FakeController()
    asked: list[str] = []

    def prompt(text: str) -> None:
        c.events.append("prompt")
        asked.append(text)

    hook = Episodes(
        CARTPOLE, max_steps=100, header=lambda n: f"episode {n}", manual=True, check=True,
        prompt=prompt,
    )  # fmt: skip
    assert hook.begin(c)
    assert c.events == ["stop", "prompt"]
    assert asked[0] == (
        f"episode 1: the actuator is off; {CARTPOLE.reset_instructions(None)}; let go as the "
        "loop starts, when you press Enter"
    )
    tilted = np.array([0.0, 0.0, 0.2, 0.0])
    assert not hook.check_start(tilted, tilted)
    c.stats.cycles = 7
    assert hook.begin(c)  # the same episode, asked again
    assert "the pole is at 0.200 rad" in asked[1] and asked[1].endswith(
        "set it again, then press Enter"
    )
    assert hook.cycles_refused == 7 and hook.refusals == 1 and hook.started == 1
    assert hook.check_start(np.zeros(4), np.zeros(4))  # upright, at rest: accepted


def test_the_start_check_stops_the_run_at_the_20th_refusal_in_a_row():
    c = FakeController()
    hook = Episodes(
        CARTPOLE, max_steps=100, header=str, manual=True, check=True, prompt=lambda t: None
    )
    assert hook.begin(c)
    moving = np.array([0.0, 0.5, 0.0, 0.0])  # in the box, the cart still rolling
    for _ in range(MAX_START_REFUSALS - 1):
        assert not hook.check_start(np.zeros(4), moving) and hook.begin(c)
    assert not hook.check_start(np.zeros(4), moving)
    with pytest.raises(Stopped) as stop:
        hook.begin(c)
    assert stop.value.exit_code == 3 and f"refused {MAX_START_REFUSALS} times" in str(stop.value)
    assert "still moving" in str(stop.value)


def test_stdin_closed_at_the_prompt_stops_with_exit_code_2():
    ask_operator("press Enter", io.StringIO("\n"))  # one Enter: it returns
    with pytest.raises(Stopped) as stop:
        ask_operator("press Enter", io.StringIO(""))
    assert stop.value.exit_code == 2 and "stdin closed" in str(stop.value)
