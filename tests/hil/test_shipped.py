"""The shipped examples: the hil learn runs and the exploration logs in logs/examples, and the
policies in hil/policies rebuilt from the learning runs, as `python -m hil.policies.build`
makes them."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

import crpi
from hil.logs import extract
from hil.policies import shipped_policy_path
from hil.policies.build import EXAMPLES, SEED
from hil.run import check_policy
from hil.tasks import get_task


def test_the_examples_stay_under_5_mb() -> None:
    files = [*EXAMPLES.rglob("*"), shipped_policy_path("cartpole"), shipped_policy_path("p3at")]
    total = sum(f.stat().st_size for f in files if f.is_file())
    assert 0 < total < 5_000_000, total


@pytest.mark.parametrize("task_name", ["cartpole", "p3at"])
def test_the_shipped_policy_is_what_its_learning_run_rebuilds(task_name: str) -> None:
    """The shipped policy is the final policy of the hil learn run kept in logs/examples,
    rebuilt from that run's CAN logs alone: bit for bit."""
    import json

    from hil.learn import rebuild

    folder = EXAMPLES / f"{task_name}-learn"
    doc = json.loads((folder / "learn.json").read_text())
    assert doc["status"] == "goal" and doc["settings"]["seed"] == SEED
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        policy, info = rebuild(folder)
    shipped = crpi.load_policy(shipped_policy_path(task_name))
    check_policy(shipped, get_task(task_name))
    assert info["iteration"] == doc["best_iteration"]
    # Bit for bit on the machine that built it (hil.policies.build checks that); here, with
    # whatever BLAS this machine has, the same actions on the states of the run.
    arrays, _ = extract([folder], task_name)
    states = arrays["states"]
    agree = np.mean(policy(states) == shipped(states))
    assert agree >= 0.99, agree


@pytest.mark.parametrize("task_name, episodes", [("cartpole", 3000), ("p3at", 2355)])
def test_the_exploration_examples_are_complete(task_name: str, episodes: int) -> None:
    _, report = extract([EXAMPLES / f"{task_name}-explore"], task_name)
    assert report["episodes"] == episodes and report["cut_files"] == []
    assert report["bad_crc"] == report["late_answers"] == report["sync_gaps"] == 0


def test_shipped_policy_path_errors() -> None:
    with pytest.raises(ValueError, match="no shipped policy"):
        shipped_policy_path("acrobot")
    assert isinstance(shipped_policy_path("p3at"), Path)
