"""The shipped examples: the exploration logs in logs/examples and the policies trained from
them in hil/policies, as `python -m hil.policies.build` makes them."""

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


@pytest.mark.parametrize("task_name, episodes", [("cartpole", 3000), ("p3at", 2355)])
def test_the_shipped_policy_is_what_its_shipped_log_trains(task_name: str, episodes: int) -> None:
    task = get_task(task_name)
    arrays, report = extract([EXAMPLES / f"{task_name}-explore"], task_name)
    assert report["episodes"] == episodes and report["cut_files"] == []
    assert report["bad_crc"] == report["late_answers"] == report["sync_gaps"] == 0
    samples = crpi.Samples(**arrays, n_actions=task.n_actions)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        policy, _ = crpi.train(
            samples, "crpi-kmeans", seed=SEED, task=task_name, **task.train_settings
        )
    shipped = crpi.load_policy(shipped_policy_path(task_name))
    check_policy(shipped, task)
    states = samples.states[np.random.default_rng(0).choice(len(samples), 2000, replace=False)]
    agree = np.mean(policy(states) == shipped(states))
    assert agree >= 0.99, agree


def test_shipped_policy_path_errors() -> None:
    with pytest.raises(ValueError, match="no shipped policy"):
        shipped_policy_path("acrobot")
    assert isinstance(shipped_policy_path("p3at"), Path)
