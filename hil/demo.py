"""``hil demo``: the project's main job, on the built-in emulator, with no hardware.

1. For each task it starts ``firmware-sim serve --slcan-pty`` in a subprocess: the emulated
   device firmware and plant behind an emulated SLCAN USB-CAN adapter on a pty.
2. It loads the CRPI policy that ships in the package (``hil.policies``), or with
   ``--train`` learns one first with ``hil learn`` against a fresh emulator (person-like
   resets, recorded under ``<folder>/<task>-learn``).
3. It connects to the pty as ``--interface slcan`` (python-can's slcan with the buffered
   reader of ``hil.bus.slcan``, ``fast_slcan``) and runs the controller:
   the cart-pole balances for 20 s in real time, then the P3-AT drives from (0, 0, 0) to
   the path y = 1 m (and a few seconds along it).
4. Both runs are recorded (CAN log, rerun ``run.rrd``, ``summary.json``) under one folder.
5. It prints a short human summary and where the recordings are.

``--lockstep`` runs the same thing as fast as the two processes can go: the emulator
advances one control period per Sync. ``--interface``/``--channel`` (e.g. ``socketcan``
``vcan0``) start no emulator: each run goes over that bus to the node already serving
there for its task (``firmware-sim serve --plant P --interface ... --channel ...`` in the
same mode), whose plant is first staged at rest at the origin through SimControl (a node
that has served for a while has let its pole fall).

``--pendulum`` runs the LSPI inverted pendulum over CAN from scratch instead
(:func:`run_from_logs_demo`: ``hil collect``, ``hil train --from-logs``, ``hil run``). The
comparison of CRPI with RPI on that pendulum in pure simulation is ``python -m
benchmarks.pendulum``.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

INTERRUPTED = (130, 143)  # hil.loop.ExitCode.INTERRUPTED, TERMINATED
#: Where the comparison of CRPI with RPI in pure simulation is (``hil demo`` runs over CAN).
PURE_SIMULATION = (
    "the comparison of CRPI with RPI on the LSPI pendulum in pure simulation is "
    "python -m benchmarks.pendulum --runs R --episodes N (from the source checkout)"
)


def demo_tasks() -> list[Any]:
    """The tasks of the demo, in order: those with a ``demo_seconds`` (``hil.tasks``)."""
    from hil.tasks import TASKS

    return [t for t in TASKS.values() if t.demo_seconds is not None]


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

    from hil.emulator import ServeProcess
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
    interface: str | None = None,
    channel: str | None = None,
) -> dict[str, Any]:
    """One recorded run of ``task_name`` against a fresh emulator process, or, with
    ``interface``, against the node already serving on that bus (its plant staged at rest
    at the origin first)."""
    from hil.emulator import ServeProcess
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
        after_goal=task.demo_after_goal,
    )
    if interface is not None:
        log(f"hil demo: {task_name}: the node on {interface} {channel} ({mode})")
        summary = execute(
            task,
            policy,
            interface=interface,
            channel=channel,
            config=config,
            record=folder,
            metadata={"demo": True, "bus": {"interface": interface, "channel": channel}},
            log=log,
            start=np.zeros(len(task.plant_state_names)),
        )
        summary["emulator"] = {"interface": interface, "channel": channel}
        return summary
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
            # The plant set to its start just before the first Sync: a realtime plant runs
            # from the emulator's boot, and a busy machine took long enough to start the
            # loop for the cart-pole to fall first.
            start=[0.0] * len(task.plant_state_names),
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
    seconds: dict[str, float] | None = None,
    log: Callable[[str], None] | None = None,
    interface: str | None = None,
    channel: str | None = None,
) -> dict[str, Any]:
    """One run per demo task (:func:`demo_tasks`), ``seconds[task]`` long (default the
    task's ``demo_seconds``), each against a fresh emulator behind an SLCAN pty or, with
    ``interface``, against the nodes on that bus; returns ``{"folder", "mode", "runs":
    {task: summary}}``."""
    say = log or (lambda text: print(text, file=sys.stderr, flush=True))
    folder = Path(out) if out is not None else demo_folder()
    runs: dict[str, Any] = {}
    for task in demo_tasks():
        name = task.name
        policy = demo_policy(name, train=train, seed=seed, log=say, folder=folder / f"{name}-learn")
        runs[name] = run_task(
            name,
            policy,
            folder / name,
            lockstep=lockstep,
            seconds=(seconds or {}).get(name, task.demo_seconds),
            seed=seed,
            log=say,
            interface=interface,
            channel=channel,
        )
        if runs[name].get("exit_code") in INTERRUPTED:
            break  # Ctrl-C or SIGTERM: the stop command went out; do not start the next run
    return {
        "folder": str(folder),
        "mode": "lockstep" if lockstep else "realtime",
        "tasks": [t.name for t in demo_tasks()],
        "runs": runs,
    }


def run_from_logs_demo(
    task_name: str,
    *,
    episodes: int,
    lockstep: bool = False,
    out: Path | None = None,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The whole offline path over CAN, for one task: ``hil collect`` ``episodes``
    random-policy episodes from a fresh emulator (lockstep), ``hil train --from-logs`` on
    their CAN log, then one recorded ``hil run`` of the task's ``demo_cycles`` against
    another fresh emulator. Every step is its own process over the SLCAN pty."""
    import os
    import subprocess

    import crpi
    from hil.emulator import ServeProcess
    from hil.tasks import get_task

    task = get_task(task_name)
    say = log or (lambda text: print(text, file=sys.stderr, flush=True))
    folder = Path(out) if out is not None else demo_folder()
    folder.mkdir(parents=True, exist_ok=True)
    explore, policy_file = folder / f"{task.name}-explore", folder / f"{task.name}.npz"
    hil = [sys.executable, "-m", "hil.cli"]
    env = {**os.environ}
    t0 = time.perf_counter()
    with ServeProcess.slcan(task.name, mode="lockstep", seed=seed) as node:
        say(f"hil demo: {task.name}: collecting {episodes} episodes on {node.channel}")
        proc = subprocess.run(
            [*hil, "collect", "--task", task.name, "--episodes", str(episodes),
             "--interface", "slcan", "--channel", node.channel, "--mode", "lockstep",
             "--seed", str(seed), "--record", str(explore), "--quiet"],
            capture_output=True, text=True, env=env, timeout=3600,
        )  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"hil collect failed ({proc.returncode}): {_last_line(proc.stderr)}")
    proc = subprocess.run(
        [*hil, "train", "--from-logs", str(explore), "--out", str(policy_file),
         "--seed", str(seed)],
        capture_output=True, text=True, env=env, timeout=3600,
    )  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"hil train failed ({proc.returncode}): {_last_line(proc.stderr)}")
    trained = json.loads(proc.stdout.strip().splitlines()[-1])
    say(
        f"hil demo: {task.name}: trained {trained['method']} on {trained['samples']} samples "
        f"from the CAN log ({time.perf_counter() - t0:.1f} s so far)"
    )
    summary = run_task(
        task.name,
        crpi.load_policy(policy_file),
        folder / task.name,
        lockstep=lockstep,
        seconds=task.demo_cycles * task.period,
        seed=seed + 1,
        log=say,
    )
    summary["trained"] = trained
    return {"folder": str(folder), "mode": "lockstep" if lockstep else "realtime",
            "tasks": [task.name], "runs": {task.name: summary}}  # fmt: skip


def _last_line(text: str) -> str:
    lines = text.strip().splitlines()
    return lines[-1] if lines else "no output"


def _ms(block: dict[str, Any], key: str) -> str:
    value = block.get(key)
    return "n/a" if value is None else f"{value:.2f} ms"


def _signal_name(code: Any) -> str:
    return "SIGTERM" if code == 143 else "SIGINT"


def format_summary(res: dict[str, Any]) -> str:
    """A few lines a person reads: what happened, where the recordings are, and a closing
    line that says whether the demo worked (:func:`closing_line`)."""
    from hil.loop import LoopConfig
    from hil.tasks import get_task

    lines = [f"hil demo ({res['mode']}), recordings in {res['folder']}/"]
    for task_name, s in res["runs"].items():
        if "error" in s and "state" not in s:
            lines.append(f"  {task_name}: could not run: {s['error']}")
            continue
        lines.append(f"  {task_name:8s} {get_task(task_name).summary_line(s)}")
        state = s["state"] if s.get("fault_reason") is None else f"FAULT: {s['fault_reason']}"
        if s.get("exit_code") in INTERRUPTED:
            state = f"INTERRUPTED by {_signal_name(s['exit_code'])} (the stop command was sent)"
        warm = min(int(s["cycles"]), LoopConfig.warmup_cycles)
        lines.append(
            f"           {s['cycles']} cycles (the first {warm}: the filter's warm-up, read at "
            f"rest, not acted on), ended {state}; overruns {s['overruns']}, "
            f"stale {s['stale_cycles']}, crc errors {s['crc_errors']}; period error p99 "
            f"{_ms(s['period_error_ms'], 'p99')}, Sync->command p99 {_ms(s['latency_ms'], 'p99')}"
        )
        if "record" in s:
            lines.append(f"           {s['record']}/ (can.log, run.rrd, summary.json)")
    for task_name in not_run(res):
        lines.append(f"  {task_name:8s} NOT RUN: the demo stopped before it")
    rrds = [f"{s['record']}/run.rrd" for s in res["runs"].values() if "record" in s]
    if rrds:
        lines.append(f"  replay: {rerun_command()} {' '.join(rrds)}")
        if not has_display():
            lines.append(
                f"  (a window, which needs a display; here there is none: {rerun_command()} "
                f"--serve-web {' '.join(rrds)} serves the viewer to a browser at "
                f"http://127.0.0.1:9090 until Ctrl-C, {rerun_command()} rrd print FILE prints "
                "one as text)"
            )
    lines.append(closing_line(res))
    return "\n".join(lines)


def not_run(res: dict[str, Any]) -> list[str]:
    """The demo's tasks that never ran (a signal stopped the demo before them)."""
    return [t for t in res.get("tasks", []) if t not in res["runs"]]


def closing_line(res: dict[str, Any]) -> str:
    """One line: the demo worked, it was interrupted (and what did not run), or what failed."""
    from hil.tasks import get_task

    runs = res["runs"]
    skipped = not_run(res)
    for name, s in runs.items():
        if s.get("exit_code") in INTERRUPTED:
            rest = f"; not run: {', '.join(skipped)}" if skipped else ""
            return (
                f"hil demo: INTERRUPTED by {_signal_name(s['exit_code'])} during the {name} run "
                f"(the stop command was sent){rest}"
            )
    failed = [name for name, s in runs.items() if not get_task(name).goal_met(s)]
    if failed or skipped or not runs:
        what = [f"{n} did not meet its goal" for n in failed]
        what += [f"{n} did not run" for n in skipped]
        return f"hil demo: FAILED: {'; '.join(what) or 'nothing ran'}"
    return f"hil demo: it worked: every run met its goal ({', '.join(runs)})"


def has_display() -> bool:
    """Whether a window can open here (the rerun viewer's needs X11 or Wayland; macOS and
    Windows always have one)."""
    import os

    if not sys.platform.startswith("linux"):
        return True
    return any(os.environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def rerun_command() -> str:
    """``rerun`` as this shell can run it: when the ``rerun`` on PATH is not the one beside
    this Python (the venv was not activated), the path of the venv's own ``bin/rerun``,
    relative when it lies under the current folder (``.venv/bin/rerun``)."""
    import shutil

    beside = Path(sys.executable).with_name("rerun")
    found = shutil.which("rerun")
    if not beside.is_file() or (found is not None and Path(found).samefile(beside)):
        return "rerun"
    try:
        return str(beside.relative_to(Path.cwd()))
    except ValueError:
        return str(beside)


def demo_ok(res: dict[str, Any]) -> bool:
    """Every task of the demo ran and did its job (``Task.goal_met``): the cart-pole stayed
    up, the P3-AT reached the path, ..."""
    from hil.tasks import get_task

    runs = res["runs"]
    return (
        bool(runs)
        and not not_run(res)
        and all(get_task(name).goal_met(s) for name, s in runs.items())
    )


def main_demo(args: Any) -> int:
    from hil.tasks import TASKS

    from_logs = [t for t in TASKS.values() if getattr(args, f"demo_{t.name}", False)]
    if args.episodes is not None and not from_logs:
        raise ValueError(
            "--episodes goes with "
            + " or ".join(f"--{t.name}" for t in TASKS.values() if t.demo_from_logs_episodes)
            + f" (the episodes it collects); {PURE_SIMULATION}"
        )
    interface, channel = getattr(args, "interface", None), getattr(args, "channel", None)
    if channel is not None and interface is None:
        raise ValueError("--channel needs --interface")
    if interface is not None and from_logs:
        raise ValueError(
            f"--interface runs the main demo against nodes on that bus; --{from_logs[0].name} "
            "starts its own emulators"
        )
    log = (lambda text: None) if args.quiet else None
    if from_logs:
        task = from_logs[0]
        episodes = int(
            args.episodes if args.episodes is not None else task.demo_from_logs_episodes or 0
        )
        if episodes < 1:
            raise ValueError("--episodes must be at least 1")
        res = run_from_logs_demo(
            task.name, episodes=episodes, lockstep=args.lockstep, out=args.out,
            seed=args.seed, log=log,
        )  # fmt: skip
    else:
        seconds = {t.name: getattr(args, f"{t.name}_seconds") for t in demo_tasks()}
        bad = [f"--{n}-seconds" for n, v in seconds.items() if not v > 0]
        if bad:
            raise ValueError(f"{' and '.join(bad)} must be > 0")
        res = run_demo(
            lockstep=args.lockstep, train=args.train, out=args.out, seed=args.seed,
            seconds=seconds, log=log, interface=interface, channel=channel,
        )  # fmt: skip
    res["ok"] = demo_ok(res)
    res["not_run"] = not_run(res)
    print(json.dumps(res) if args.json else format_summary(res), flush=True)
    for summary in res["runs"].values():
        if summary.get("exit_code") in INTERRUPTED:
            return int(summary["exit_code"])
    return 0 if res["ok"] else 1
