"""The commands a newcomer runs from README.md and the docs, timed as they are written.

    python -m benchmarks.commands [--repeats 3] [--only NAME[,NAME]] [--no-write]

Each command runs in a fresh folder, as a separate process with this venv's ``bin`` first on
PATH, ``--repeats`` times; the figure is the wall time of each run (the docs quote the range,
with the machine). The load average at each start is recorded beside it: the machine this was
measured on is shared, and the spread is mostly the other work on it. ``rebuild`` also
rebuilds each shipped policy from its learning run in ``logs/examples`` and compares it with
the shipped file: bit for bit or not, the largest weight difference, and on how many of the
run's and the exploration logs' states the greedy actions agree. Prints one JSON object,
writes ``benchmarks/results/commands.json`` and its table in docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks._report import ROOT, emit, machine, update_section, write_json

BIN = Path(sys.executable).parent
RESULTS = ROOT / "benchmarks" / "results"


def _env() -> dict[str, str]:
    return {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "CI": "true"}


def _run(argv: list[str], cwd: Path, timeout: float = 3600) -> tuple[float, str]:
    t0 = time.monotonic()
    proc = subprocess.run(
        argv, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout
    )
    took = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}: {proc.stderr[-800:]}")
    return took, proc.stdout


class _Serve:
    """``firmware-sim serve ... --slcan-pty`` in the background; ``channel`` is its pty."""

    def __init__(self, cwd: Path, *args: str) -> None:
        self.proc = subprocess.Popen(
            ["firmware-sim", "serve", *args], cwd=cwd, env=_env(), stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL, text=True, start_new_session=True,
        )  # fmt: skip
        assert self.proc.stdout is not None
        if not select.select([self.proc.stdout], [], [], 60)[0]:
            self.stop()
            raise RuntimeError("firmware-sim serve gave no ready line in 60 s")
        self.channel = json.loads(self.proc.stdout.readline())["channel"]

    def stop(self) -> None:
        os.killpg(self.proc.pid, signal.SIGTERM)
        self.proc.wait(30)


def demo_lockstep(cwd: Path) -> float:
    return _run(["hil", "demo", "--lockstep", "--quiet"], cwd)[0]


def demo_realtime(cwd: Path) -> float:
    return _run(["hil", "demo", "--quiet"], cwd)[0]


def demo_pendulum(cwd: Path) -> float:
    return _run(["hil", "demo", "--pendulum", "--lockstep", "--quiet"], cwd)[0]


def demo_train(cwd: Path) -> float:
    return _run(["hil", "demo", "--train", "--lockstep", "--quiet"], cwd)[0]


def _collect(cwd: Path) -> float:
    node = _Serve(cwd, "--plant", "cartpole", "--slcan-pty", "--seed", "1")
    try:
        return _run(
            ["hil", "collect", "--task", "cartpole", "--episodes", "3000", "--interface",
             "slcan", "--channel", node.channel, "--record", "logs/explore", "--quiet"],
            cwd,
        )[0]  # fmt: skip
    finally:
        node.stop()


def collect_3000(cwd: Path) -> float:
    return _collect(cwd)


_EXPLORE: list[Path] = []  # the 3,000 episodes train_3000 trains on, collected once


def train_3000(cwd: Path) -> float:
    if not _EXPLORE:
        keep = Path(tempfile.mkdtemp(prefix="cmd-explore-"))
        _collect(keep)
        _EXPLORE.append(keep)
    (cwd / "logs").mkdir()
    (cwd / "logs" / "explore").symlink_to(_EXPLORE[0] / "logs" / "explore")
    return _run(["hil", "train", "--from-logs", "logs/explore", "--out", "cartpole.npz"], cwd)[0]


#: name -> (the command as the docs write it, what it runs against, the timed function)
COMMANDS: dict[str, tuple[str, str, Callable[[Path], float]]] = {
    "demo_lockstep": ("hil demo --lockstep", "", demo_lockstep),
    "demo_realtime": ("hil demo", "", demo_realtime),
    "demo_pendulum": ("hil demo --pendulum --lockstep", "", demo_pendulum),
    "demo_train": ("hil demo --train --lockstep", "", demo_train),
    "collect_3000": (
        "hil collect --task cartpole --episodes 3000 --interface slcan --channel /dev/pts/N "
        "--record logs/explore",
        "firmware-sim serve --plant cartpole --slcan-pty --seed 1",
        collect_3000,
    ),
    "train_3000": (
        "hil train --from-logs logs/explore --out cartpole.npz",
        "the 3,000 episodes of the hil collect row",
        train_3000,
    ),
}


def rebuild(cwd: Path) -> dict[str, Any]:
    """Each shipped policy against what ``hil train --from-logs`` rebuilds here."""
    import numpy as np

    import crpi
    from hil.logs import extract
    from hil.policies import shipped_policy_path

    out: dict[str, Any] = {}
    for task in ("cartpole", "p3at"):
        folder = ROOT / "logs" / "examples" / f"{task}-learn"
        took, _ = _run(["hil", "train", "--from-logs", str(folder), "--out", f"{task}.npz"], cwd)
        shipped = crpi.load_policy(shipped_policy_path(task))
        rebuilt = crpi.load_policy(cwd / f"{task}.npz")
        diff = np.abs(shipped.weights - rebuilt.weights)
        row: dict[str, Any] = {
            "command": f"hil train --from-logs logs/examples/{task}-learn --out {task}.npz",
            "seconds": round(took, 2),
            "bit_for_bit": bool(np.array_equal(shipped.weights, rebuilt.weights)),
            "max_abs_weight_diff": float(diff.max()),
            "max_rel_weight_diff": float(diff.max() / np.abs(shipped.weights).max()),
        }
        for name in ("learn", "explore"):
            states = extract([ROOT / "logs" / "examples" / f"{task}-{name}"], task)[0]["states"]
            same = shipped(states) == rebuilt(states)
            row[f"{name}_states"] = len(states)
            row[f"{name}_same_action"] = int(np.sum(same))
        out[task] = row
    return out


def table(result: dict[str, Any]) -> str:
    m = result["machine"]
    lines = [
        "## The documented commands, timed",
        "",
        f"`python -m benchmarks.commands --repeats {result['repeats']}` ({result['date']}; "
        f"{m['cpus']} CPUs, {m['platform']}, Python {m['python']}; a machine shared with other "
        "work, whose load average at each start is in the JSON). Each command as the README "
        "and the docs write it, in a fresh folder, wall time of each run:",
        "",
        "| command | against | runs | seconds (min - max) | load average at the starts |",
        "|---|---|---:|---:|---:|",
    ]
    for row in result["commands"].values():
        loads = row["load_average"]
        against = f"`{row['against']}`" if row.get("against", "").startswith("firmware") else ""
        against = against or row.get("against", "")
        lines.append(
            f"| `{row['command']}` | {against} | {len(row['seconds'])} | "
            f"{min(row['seconds']):.1f} - {max(row['seconds']):.1f} | "
            f"{min(loads):.1f} - {max(loads):.1f} |"
        )
    if result.get("rebuild"):
        lines += [
            "",
            "The shipped policies rebuilt here from their learning runs (`logs/examples`):",
            "",
            "| task | bit for bit | largest weight difference (relative) | same action: "
            "the run's states | the exploration log's states |",
            "|---|---|---:|---:|---:|",
        ]
        for task, r in result["rebuild"].items():
            lines.append(
                f"| {task} | {'yes' if r['bit_for_bit'] else 'no'} | "
                f"{r['max_abs_weight_diff']:.1e} ({r['max_rel_weight_diff']:.1e}) | "
                f"{r['learn_same_action']:,} of {r['learn_states']:,} | "
                f"{r['explore_same_action']:,} of {r['explore_states']:,} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.commands", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--repeats", type=int, default=3, help="runs of each command [3]")
    ap.add_argument(
        "--only",
        help="comma-separated names to run (" + ", ".join([*COMMANDS, "rebuild"]) + ") [all]",
    )
    ap.add_argument("--no-write", action="store_true", help="print only; write no file")
    ap.add_argument(
        "--report",
        action="store_true",
        help="only write docs/RESULTS.md's table again from benchmarks/results/commands.json",
    )
    args = ap.parse_args(argv)
    if args.report:
        update_section("commands", table(json.loads((RESULTS / "commands.json").read_text())))
        return 0
    names = args.only.split(",") if args.only else [*COMMANDS, "rebuild"]
    unknown = sorted(set(names) - {*COMMANDS, "rebuild"})
    if unknown:
        ap.error(f"unknown --only name(s): {', '.join(unknown)}")
    result: dict[str, Any] = {
        "benchmark": "commands",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": machine(),
        "repeats": args.repeats,
        "commands": {},
    }
    for name in names:
        if name == "rebuild":
            continue
        command, against, fn = COMMANDS[name]
        row: dict[str, Any] = {
            "command": command,
            "against": against,
            "date": result["date"],
            "seconds": [],
            "load_average": [],
        }
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory(prefix=f"cmd-{name}-") as tmp:
                row["load_average"].append(round(os.getloadavg()[0], 2))
                row["seconds"].append(round(fn(Path(tmp)), 2))
            print(f"{name}: {row['seconds'][-1]:.1f} s", file=sys.stderr, flush=True)
        result["commands"][name] = row
    if "rebuild" in names:
        with tempfile.TemporaryDirectory(prefix="cmd-rebuild-") as tmp:
            result["rebuild"] = rebuild(Path(tmp))
    for keep in _EXPLORE:
        shutil.rmtree(keep, ignore_errors=True)
    emit(result)
    if not args.no_write:
        previous = RESULTS / "commands.json"
        if args.only and previous.is_file():  # keep the commands not run this time
            old = json.loads(previous.read_text())
            result["commands"] = {**old.get("commands", {}), **result["commands"]}
            result.setdefault("rebuild", old.get("rebuild"))
        write_json("commands", result)
        update_section("commands", table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
