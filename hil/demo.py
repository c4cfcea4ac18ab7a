"""``hil demo``: the project's main job, on the built-in emulator, with no hardware.

1. For each task it starts ``firmware-sim serve --slcan-pty`` in a subprocess: the emulated
   device firmware and plant behind an emulated SLCAN USB-CAN adapter on a pty.
2. It loads the CRPI policy that ships in the package (``hil.policies``), or with
   ``--train`` learns one first with ``hil learn`` against a fresh emulator (person-like
   resets, recorded under ``<folder>/<task>-learn``).
3. It connects to the pty with python-can's ``slcan`` interface and runs the controller:
   the cart-pole balances for 20 s in real time, then the P3-AT drives from (0, 0, 0) to
   the path y = 1 m (and a few seconds along it).
4. Both runs are recorded (CAN log, rerun ``run.rrd``, ``summary.json``) under one folder.
5. It prints a short human summary and where the recordings are.

``--lockstep`` runs the same thing as fast as the two processes can go: the emulator
advances one control period per Sync. ``--pendulum`` (or the old ``--episodes``/``--runs``
flags) runs the learning comparison on the LSPI inverted pendulum that ``hil demo`` was
before the CAN loop existed.
"""

from __future__ import annotations

import json
import math
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

# What each demo run does: (task, seconds of control, what "done" means).
CARTPOLE_SECONDS = 20.0
P3AT_SECONDS = 60.0  # the upper bound; the run ends AFTER_GOAL s after reaching the path
AFTER_GOAL = 3.0
INTERRUPTED = (130, 143)  # hil.loop.ExitCode.INTERRUPTED, TERMINATED


def demo_folder(root: str | Path = "logs") -> Path:
    """``<root>/<time>-demo``, numbered when it exists."""
    from hil.recording import default_run_folder

    return default_run_folder("demo", root)


def demo_policy(
    task_name: str,
    *,
    train: bool,
    seed: int,
    log: Callable[[str], None],
    folder: Path | None = None,
) -> Any:
    """The shipped policy of the task, or (``train``) one learned now by ``hil learn`` on a
    fresh emulator (lockstep; person-like resets staged through SimControl), recorded in
    ``folder``."""
    import crpi
    from hil.policies import shipped_policy_path

    if not train:
        return crpi.load_policy(shipped_policy_path(task_name))
    import os
    import subprocess
    import tempfile

    from firmware_sim.process import ServeProcess
    from hil.learn import emulator_command

    root = Path(folder) if folder is not None else Path(tempfile.mkdtemp()) / f"{task_name}-learn"
    out = root.with_name(f"{root.name}.npz")
    root.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with ServeProcess.slcan(task_name, mode="lockstep", seed=seed) as node:
        proc = subprocess.run(
            emulator_command(task_name, node.channel, root, out, seed=seed),
            capture_output=True, text=True, env={**os.environ}, timeout=3600,
        )  # fmt: skip
    if proc.returncode not in (0, 1) or not out.is_file():
        tail = proc.stderr.strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"hil learn for {task_name} failed ({proc.returncode}): {tail[0]}")
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    log(
        f"hil demo: hil learn for {task_name}: {line['status']} after {line['resets']} resets, "
        f"{line['rig_seconds']:.0f} s of rig time, {line['samples']} samples "
        f"({time.perf_counter() - t0:.1f} s); recorded in {root}"
    )
    return crpi.load_policy(out)


def run_task(
    task_name: str,
    policy: Any,
    folder: Path,
    *,
    lockstep: bool,
    seconds: float,
    seed: int,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """One recorded run of ``task_name`` against a fresh emulator process."""
    from firmware_sim.process import ServeProcess
    from hil.loop import LoopConfig
    from hil.run import check_policy, execute
    from hil.tasks import get_task

    task = get_task(task_name)
    check_policy(policy, task)
    mode = "lockstep" if lockstep else "realtime"
    config = LoopConfig(
        period=task.period,
        mode=mode,
        cycles=round(seconds / task.period),
        after_goal=AFTER_GOAL if task_name == "p3at" else None,
    )
    with ServeProcess.slcan(task_name, mode=mode, seed=seed) as node:
        log(f"hil demo: {task_name}: firmware-sim serve on {node.channel} ({mode})")
        summary = execute(
            task,
            policy,
            interface="slcan",
            channel=node.channel,
            config=config,
            record=folder,
            metadata={"demo": True, "emulator": node.ready},
            log=log,
        )
        code, stats = node.stop()
    summary["emulator"] = {"exit_code": code, "stats": stats.get("stats", {})}
    return summary


def run_demo(
    *,
    lockstep: bool = False,
    train: bool = False,
    out: Path | None = None,
    seed: int = 0,
    cartpole_seconds: float = CARTPOLE_SECONDS,
    p3at_seconds: float = P3AT_SECONDS,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Both demo runs; returns ``{"folder", "runs": {task: summary}}``."""
    say = log or (lambda text: print(text, file=sys.stderr, flush=True))
    folder = Path(out) if out is not None else demo_folder()
    runs: dict[str, Any] = {}
    for task_name, seconds in (("cartpole", cartpole_seconds), ("p3at", p3at_seconds)):
        policy = demo_policy(
            task_name, train=train, seed=seed, log=say, folder=folder / f"{task_name}-learn"
        )
        runs[task_name] = run_task(
            task_name,
            policy,
            folder / task_name,
            lockstep=lockstep,
            seconds=seconds,
            seed=seed,
            log=say,
        )
        if runs[task_name].get("exit_code") in INTERRUPTED:
            break  # Ctrl-C or SIGTERM: the stop command went out; do not start the next run
    return {"folder": str(folder), "mode": "lockstep" if lockstep else "realtime", "runs": runs}


def _ms(block: dict[str, Any], key: str) -> str:
    value = block.get(key)
    return "n/a" if value is None else f"{value:.2f} ms"


def format_summary(res: dict[str, Any]) -> str:
    """A few lines a person reads: what happened and where the recordings are."""
    from hil.tasks import CARTPOLE

    lines = [f"hil demo ({res['mode']}), recordings in {res['folder']}/"]
    for task_name, s in res["runs"].items():
        if "error" in s:
            lines.append(f"  {task_name}: could not run: {s['error']}")
            continue
        o = s.get("outcome", {})
        period = s["period"]
        if task_name == "cartpole":
            limit = math.degrees(CARTPOLE.angle_limit)
            what = (
                f"balanced {o.get('cycles_balanced', 0)} of {s['active_cycles']} cycles "
                f"({o.get('cycles_balanced', 0) * period:.1f} s inside |theta| <= {limit:.0f} deg, "
                f"|x| <= {CARTPOLE.position_limit} m)"
            )
        elif "cycles_to_path" in o:
            what = (
                f"reached the path y = 1 m from (0, 0, 0) after {o['time_to_path_s']:.2f} s "
                f"({o['cycles_to_path']} cycles)"
            )
        else:
            what = f"did not reach the path in {s['active_cycles'] * period:.1f} s"
        lines.append(f"  {task_name:8s} {what}")
        state = s["state"] if s.get("fault_reason") is None else f"FAULT: {s['fault_reason']}"
        lines.append(
            f"           {s['cycles']} cycles, ended {state}; overruns {s['overruns']}, "
            f"stale {s['stale_cycles']}, crc errors {s['crc_errors']}; period error p99 "
            f"{_ms(s['period_error_ms'], 'p99')}, Sync->command p99 {_ms(s['latency_ms'], 'p99')}"
        )
        if "record" in s:
            lines.append(f"           {s['record']}/ (can.log, run.rrd, summary.json)")
    rrds = [f"{s['record']}/run.rrd" for s in res["runs"].values() if "record" in s]
    if rrds:
        lines.append(f"  replay: rerun {' '.join(rrds)}")
    return "\n".join(lines)


def demo_ok(res: dict[str, Any]) -> bool:
    """Both runs ended as asked: the cart-pole stayed up, the P3-AT reached the path."""
    cp, p3 = res["runs"].get("cartpole", {}), res["runs"].get("p3at", {})
    return (
        cp.get("exit_code") == 0
        and cp.get("outcome", {}).get("cycles_balanced") == cp.get("active_cycles")
        and p3.get("exit_code") == 0
        and "cycles_to_path" in p3.get("outcome", {})
    )


# ---------------------------------------------------------------------- the pendulum mode
def run_pendulum_demo(
    *,
    episodes: int = 100,
    runs: int = 5,
    seed: int = 0,
    max_steps: int = 3000,
    progress: bool = True,
) -> dict[str, Any]:
    """CRPI (K-means) against RPI (random subset) on the LSPI inverted pendulum, in pure
    simulation: how long each learned policy balances."""
    from tqdm import tqdm

    from crpi import Samples, train
    from firmware_sim.plants.pendulum import balance_steps, collect_random_episodes

    results: dict[str, Any] = {
        "task": "lspi-pendulum",
        "episodes": episodes,
        "runs": runs,
        "max_steps": max_steps,
        "methods": {},
    }
    t0 = time.perf_counter()
    for method in ("crpi-kmeans", "rpi-random"):
        policies = []
        sizes = []
        for r in tqdm(
            range(runs), desc=f"training {method}", disable=not progress, unit="run", leave=False
        ):
            rng = np.random.default_rng(seed + r)
            samples = Samples(**collect_random_episodes(episodes, rng))
            sizes.append(len(samples))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                policy, _ = train(samples, method, seed=seed + r)
            policies.append(policy.act)
        steps = balance_steps(policies, np.random.default_rng(seed + 10_000), max_steps=max_steps)
        results["methods"][method] = {
            "balanced_steps": steps.tolist(),
            "median_steps": float(np.median(steps)),
            "success_rate": float(np.mean(steps >= max_steps)),
            "mean_samples": float(np.mean(sizes)),
        }
    results["seconds"] = round(time.perf_counter() - t0, 2)
    return results


def format_pendulum_summary(res: dict[str, Any]) -> str:
    lines = [
        f"LSPI inverted pendulum: {res['runs']} learning runs, {res['episodes']} random "
        f"episodes each, balancing capped at {res['max_steps']} steps (0.1 s each)",
    ]
    for method, r in res["methods"].items():
        lines.append(
            f"  {method:12s} median {r['median_steps']:6.0f} steps, "
            f"{100 * r['success_rate']:5.1f}% of runs balance {res['max_steps']} steps "
            f"(~{r['mean_samples']:.0f} samples per run)"
        )
    lines.append(f"  took {res['seconds']:.1f} s")
    return "\n".join(lines)


def main_demo(args: Any) -> int:
    if args.pendulum or args.episodes is not None or args.runs is not None:
        episodes = 100 if args.episodes is None else args.episodes
        runs = 5 if args.runs is None else args.runs
        if episodes < 1 or runs < 1:
            raise ValueError("--episodes and --runs must be at least 1")
        res = run_pendulum_demo(
            episodes=episodes, runs=runs, seed=args.seed, progress=not args.quiet
        )
        print(json.dumps(res) if args.json else format_pendulum_summary(res), flush=True)
        return 0
    if args.cartpole_seconds <= 0 or args.p3at_seconds <= 0:
        raise ValueError("--cartpole-seconds and --p3at-seconds must be > 0")
    log = (lambda text: None) if args.quiet else None
    res = run_demo(
        lockstep=args.lockstep,
        train=args.train,
        out=args.out,
        seed=args.seed,
        cartpole_seconds=args.cartpole_seconds,
        p3at_seconds=args.p3at_seconds,
        log=log,
    )
    res["ok"] = demo_ok(res)
    print(json.dumps(res) if args.json else format_summary(res), flush=True)
    for summary in res["runs"].values():
        if summary.get("exit_code") in INTERRUPTED:
            return int(summary["exit_code"])
    return 0 if res["ok"] else 1
