"""Defaults that come from one place: an estimator made without a period gets its task's
(the pendulum's is 0.1 s, not the loop's 0.05 s), and the command's resolution is read from
the DBC once, not on every call (``hil replay`` asks every cycle)."""

from __future__ import annotations

import pytest

import hil.logs
from hil.estimation import make_estimator
from hil.logs import command_resolution
from hil.tasks import TASKS, get_task


@pytest.mark.parametrize("name", sorted(TASKS))
def test_an_estimator_made_without_a_period_has_its_tasks(name: str) -> None:
    task = get_task(name)
    assert make_estimator(name).period == task.period
    assert make_estimator(task).period == task.period
    assert make_estimator(name, 0.02).period == 0.02


def test_the_command_resolution_reads_the_dbc_once(monkeypatch: pytest.MonkeyPatch) -> None:
    task = get_task("cartpole")
    first = command_resolution(task)
    assert first["force"] > 0

    def no_codec() -> None:
        raise AssertionError("the DBC was read again")

    monkeypatch.setattr(hil.logs, "Codec", no_codec)
    for _ in range(3):
        again = command_resolution(task)
        assert again == first
        again["force"] = -1.0  # a caller's copy: the next call is unchanged
