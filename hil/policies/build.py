"""Rebuild the shipped examples: ``python -m hil.policies.build [--task T]``.

For each task, the loop a user runs on a rig, on the emulator:

1. ``hil collect``: ``firmware-sim serve --slcan-pty`` in lockstep (seed 2014) and
   ``Task.explore_episodes`` random-policy episodes from the task's exploration distribution,
   recorded; the CAN log is kept, gzipped, as ``logs/examples/<task>-explore/can.log.gz``
   with its ``run.json`` and ``summary.json`` (the rerun recording is not kept: 15-25 MB);
2. ``crpi train --from-logs`` on that log, CRPI with K-means and the task's
   ``train_settings``; the policy goes to ``hil/policies/<task>.npz``, in the package, where
   ``hil demo`` loads it.

Prints one JSON line per task. Everything is seeded, so a rebuild on the same library
versions gives the same log and the same policy.
"""

from __future__ import annotations

import argparse
import gzip
import json
import shutil
import sys
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.policies import SHIPPED

SEED = 2014  # the paper's year; any fixed seed does
ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "logs" / "examples"


def collect_log(task_name: str, folder: Path, *, seed: int = SEED) -> dict[str, Any]:
    """Record the task's exploration episodes against the emulator into ``folder``."""
    import os

    from firmware_sim.process import ServeProcess
    from hil.collect import Episodes, RandomPolicy
    from hil.loop import LoopConfig
    from hil.run import execute
    from hil.tasks import get_task

    task = get_task(task_name)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CI": os.environ.get("CI", "true")}
    episodes = Episodes(task, task.explore_episodes, progress=False)
    with ServeProcess.slcan(task.name, mode="lockstep", seed=seed, env=env) as node:
        summary = execute(
            task,
            RandomPolicy(task.n_actions, seed),
            interface="slcan",
            channel=node.channel,
            config=LoopConfig(period=task.period, mode="lockstep", status_interval=0),
            record=folder,
            metadata={"collect": True, "episodes": task.explore_episodes, "seed": seed},
            episodes=episodes,
            signals=False,
        )
    if summary.get("exit_code") != 0 or len(episodes.lengths) != task.explore_episodes:
        raise RuntimeError(f"{task_name}: the exploration run did not complete: {summary}")
    return summary


def build(task_name: str, out: Path, examples: Path, *, seed: int = SEED) -> dict[str, Any]:
    import crpi
    from hil.logs import extract
    from hil.tasks import get_task

    task = get_task(task_name)
    dest = examples / f"{task.name}-explore"
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        collect_log(task.name, run, seed=seed)
        dest.mkdir(parents=True, exist_ok=True)
        with (run / "can.log").open("rb") as src, gzip.open(dest / "can.log.gz", "wb", 9) as dst:
            shutil.copyfileobj(src, dst)
        for name in ("run.json", "summary.json"):
            shutil.copyfile(run / name, dest / name)
    arrays, report = extract([dest / "can.log.gz"], task.name)
    samples = crpi.Samples(**arrays, n_actions=task.n_actions)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", crpi.ConvergenceWarning)
        policy, info = crpi.train(
            samples, "crpi-kmeans", seed=seed, task=task.name, **task.train_settings
        )
    path = policy.save(out / SHIPPED[task.name])
    return {
        "task": task.name,
        "log": str(dest / "can.log.gz"),
        "log_bytes": (dest / "can.log.gz").stat().st_size,
        "policy": str(path),
        "episodes": report["episodes"],
        "absorbing": int(samples.absorbing.sum()),
        "ambiguous_actions": report["ambiguous_actions"],
        **info,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hil.policies.build",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", choices=sorted(SHIPPED), action="append", help="[all]")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent, help="[the package]")
    parser.add_argument("--examples", type=Path, default=EXAMPLES, help="[logs/examples]")
    parser.add_argument("--seed", type=int, default=SEED, help=f"[{SEED}]")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.task or sorted(SHIPPED):
        print(json.dumps(build(name, args.out, args.examples, seed=args.seed)), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
