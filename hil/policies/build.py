"""Rebuild the shipped policies: ``python -m hil.policies.build [--task T] [--out DIR]``.

For each task: random-policy episodes of its Gymnasium environment (the emulator's plant,
true state, exploration starts from the task), seeded so that the samples are the same on
every run; CRPI with K-means and the task's ``train_settings``; the policy saved with the
task's name. Prints one JSON line per task (samples, training info, file).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.policies import SHIPPED

SEED = 2014  # the paper's year; any fixed seed does


def build(task_name: str, out: Path, *, seed: int = SEED) -> dict[str, Any]:
    import crpi
    from firmware_sim.envs import random_episodes
    from hil.tasks import get_task

    task = get_task(task_name)
    env_id = {"cartpole": "crpi-hil/CartPole-v0", "p3at": "crpi-hil/P3at-v0"}[task.name]
    samples = crpi.Samples(
        **random_episodes(env_id, task.explore_episodes, seed=seed), n_actions=task.n_actions
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        policy, info = crpi.train(
            samples, "crpi-kmeans", seed=seed, task=task.name, **task.train_settings
        )
    path = policy.save(out / SHIPPED[task.name])
    return {
        "task": task.name,
        "episodes": task.explore_episodes,
        "absorbing": int(samples.absorbing.sum()),
        "file": str(path),
        **info,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.policies.build", description=__doc__)
    parser.add_argument("--task", choices=sorted(SHIPPED), action="append", help="[all]")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent, help="[the package]")
    parser.add_argument("--seed", type=int, default=SEED, help=f"[{SEED}]")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.task or sorted(SHIPPED):
        print(json.dumps(build(name, args.out, seed=args.seed)), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
