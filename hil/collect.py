"""``hil collect``: exploration episodes with the random policy, recorded as CAN logs.

Each episode starts from the task's exploration distribution: on the emulator through a
``SimControl`` reset (command 0, drawn by the node from ``Task.initial_state``); on a real rig
(``--manual-reset``) the loop stops safely, the operator puts the rig in its start position and
confirms at the terminal, and the next episode begins. An episode ends as the task says: at an
absorbing state (the cart-pole leaving its reward region, the P3-AT in the path band) or after
``Task.max_episode_steps`` actions (10 for the P3-AT). The state that ends it is measured but
not acted on; a zero command with ``enable = 0`` goes out instead. After each reset the loop
reads 3 frames with ``enable = 0`` before it acts again (the filter's warm-up), so an episode's
first state is the reset state after 3 periods at rest.

Everything goes into the run folder like any ``hil run``: the CAN log is the dataset
(``crpi extract --from-logs`` / ``crpi train --from-logs`` turn it into samples).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from hil.bus import add_bus_options
from hil.loop import Controller, LoopConfig
from hil.protocol import SimCommand
from hil.tasks import Task, get_task


class RandomPolicy:
    """Uniformly random actions from a seeded generator."""

    def __init__(self, n_actions: int, seed: int | None = None) -> None:
        self.n_actions = n_actions
        self.state_dim = 0  # not checked: it fits every task
        self.task = None
        self.rng = np.random.default_rng(seed)

    def act(self, state: Any) -> int:
        return int(self.rng.integers(self.n_actions))


class Episodes:
    """The episode hook of :class:`hil.loop.Controller` for exploration."""

    def __init__(
        self,
        task: Task,
        n_episodes: int,
        *,
        manual_reset: bool = False,
        progress: bool = True,
        prompt: Any = None,
    ) -> None:
        from tqdm import tqdm

        self.task = task
        self.n_episodes = n_episodes
        self.manual_reset = manual_reset
        self.started = 0
        self.steps_total = 0
        self.lengths: list[int] = []
        self.prompt = prompt or self._ask
        self.bar = tqdm(
            total=n_episodes, unit="episode", disable=not progress, file=sys.stderr, leave=True
        )

    @staticmethod
    def _ask(text: str) -> None:
        from tqdm import tqdm

        tqdm.write(text, file=sys.stderr)  # on a line of its own: the bar is cleared for it
        sys.stderr.flush()
        input()

    def done(self, state: np.ndarray, steps: int) -> bool:
        limit = self.task.max_episode_steps
        over = bool(self.task.absorbing(state)) or (limit is not None and steps >= limit)
        if over:
            self.lengths.append(steps)
            self.steps_total += steps
            self.bar.update(1)
            self.bar.set_postfix(samples=self.steps_total)
        return over

    def begin(self, controller: Controller) -> bool:
        if self.started >= self.n_episodes:
            return False
        self.started += 1
        if self.manual_reset:
            controller.send_stop()
            self.prompt(
                f"hil collect: episode {self.started} of {self.n_episodes}: put the rig in its "
                "start position, then press Enter"
            )
        else:
            controller.send_frame(
                controller.codec.encode(
                    "SimControl",
                    {"command": SimCommand.RESET_RANDOM, "target_node": self.task.node_id},
                )
            )
        return True

    def close(self) -> None:
        self.bar.close()


def collect(args: argparse.Namespace) -> int:
    from hil.recording import default_run_folder
    from hil.run import RunError, ended_line, execute, mode_text

    task = get_task(args.task)
    if args.episodes < 1:
        raise RunError(f"--episodes must be >= 1, got {args.episodes}")
    if args.manual_reset and not sys.stdin.isatty():
        print("hil collect: --manual-reset reads the confirmations from stdin", file=sys.stderr)
    record = Path(args.record) if args.record else default_run_folder(f"{task.name}-explore")
    episodes = Episodes(
        task, args.episodes, manual_reset=args.manual_reset, progress=not args.quiet
    )
    # In lockstep the emulator answers when it is scheduled: a host busy with other work can
    # stall it past the loop's default 1 s, which would cut an episode in two in the log.
    # Waiting longer costs nothing there (hil learn waits as long).
    # A random policy balances nothing: the task's outcome is left out of the summary.
    config = LoopConfig(
        period=task.period,
        mode=args.mode,
        status_interval=0,
        outcome=False,
    )
    print(
        f"hil collect: task {task.name}, {args.episodes} episodes, mode "
        f"{mode_text(args.mode, task.period)}",
        file=sys.stderr,
    )
    try:
        summary = execute(
            task,
            RandomPolicy(task.n_actions, args.seed),
            interface=args.interface,
            channel=args.channel,
            config=config,
            record=record,
            metadata={"collect": True, "episodes": args.episodes, "seed": args.seed},
            episodes=episodes,
        )
    finally:
        episodes.close()
    if "error" in summary:
        print(f"error: {summary['error']}", file=sys.stderr)
        return int(summary["exit_code"])
    summary["collect"] = {
        "episodes": len(episodes.lengths),
        "samples": episodes.steps_total,
        "mean_length": float(np.mean(episodes.lengths)) if episodes.lengths else 0.0,
    }
    line = ended_line("hil collect", summary)
    if line is not None:
        print(line, file=sys.stderr, flush=True)
    print(json.dumps(summary), flush=True)
    return int(summary["exit_code"])


def add_parser(sub: Any) -> None:
    from hil.run import add_mode_option, add_task_option

    p = sub.add_parser(
        "collect",
        help="record exploration episodes with the random policy",
        description="Run random-policy exploration episodes against a node and record them "
        "(CAN log, rerun run.rrd, summary.json). On the emulator each episode starts from the "
        "task's exploration distribution through SimControl; --manual-reset is for a real "
        "rig. Train from the recording with crpi train --from-logs FOLDER.",
    )
    add_task_option(p)
    p.add_argument("--episodes", required=True, type=int, help="how many episodes")
    add_bus_options(p)
    add_mode_option(p, "lockstep")
    p.add_argument("--record", help="the run folder [logs/<time>-<task>-explore/]")
    p.add_argument("--seed", type=int, help="seed of the random actions")
    p.add_argument(
        "--manual-reset",
        action="store_true",
        help="a real rig: stop after each episode and wait for the operator to press Enter",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
