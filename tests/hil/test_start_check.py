"""``hil learn --manual-reset``'s start check (``Task.start_problems`` through the episode hook
``hil.episodes.Episodes`` that ``hil learn`` builds with ``check=True``) refuses a start
outside the task's person-like box on both sides of zero: a cart left left of the centre, a
pole leaning the other way, a rig still moving backwards, as well as their mirror images.
A start just inside the box, on either side, is accepted."""

from __future__ import annotations

import numpy as np
import pytest

from hil.episodes import Episodes
from hil.tasks import get_task

TASKS = ["cartpole", "pendulum"]


def _hook(task_name: str) -> Episodes:
    return Episodes(get_task(task_name), max_steps=10, header=str, manual=True, check=True)


def _cases(kind: str) -> list[tuple[str, str, float]]:
    out = []
    for name in TASKS:
        task = get_task(name)
        names = task.person_box() if kind == "box" else task.person_speeds
        for state in names:
            for sign in (-1.0, 1.0):
                out.append((name, state, sign))
    return out


@pytest.mark.parametrize(("task_name", "state", "sign"), _cases("box"))
def test_a_start_outside_the_box_is_refused_on_either_side(task_name, state, sign):
    task = get_task(task_name)
    i = task.state_names.index(state)
    half = task.person_box()[state]
    outside = np.zeros(len(task.state_names))
    outside[i] = sign * (half + 3 * task.person_tolerance(state))
    hook = _hook(task_name)
    assert not hook.check_start(outside, np.zeros_like(outside))
    what, unit, origin = task.person_words[state]
    assert hook.refusals == 1
    assert task.start_problems(outside, np.zeros_like(outside)) == [
        f"{what} is at {outside[i]:.3f} {unit}, more than {half:g} {unit} from {origin}"
    ]
    inside = np.zeros_like(outside)
    inside[i] = sign * 0.9 * half
    assert _hook(task_name).check_start(inside, np.zeros_like(inside))


@pytest.mark.parametrize(("task_name", "state", "sign"), _cases("speeds"))
def test_a_start_still_moving_either_way_is_refused(task_name, state, sign):
    task = get_task(task_name)
    i = task.state_names.index(state)
    limit = task.person_speeds[state]
    at_rest = np.zeros(len(task.state_names))
    moving = at_rest.copy()
    moving[i] = sign * 1.5 * limit
    hook = _hook(task_name)
    assert not hook.check_start(at_rest, moving)
    (problem,) = task.start_problems(at_rest, moving)
    assert "still moving" in problem and f"({moving[i]:.2f} " in problem
    slow = at_rest.copy()
    slow[i] = sign * 0.9 * limit
    assert _hook(task_name).check_start(at_rest, slow)
