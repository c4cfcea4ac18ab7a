"""``hil replay PATH [--out FILE.rrd] [--spawn]``: a CAN log as a rerun recording.

PATH is a CAN log (any ``can.LogReader`` format), a run folder (its ``can.*`` log; a folder
of several logs, such as a ``hil learn`` run with one per episode, becomes one recording with
the logs one after the other on its timelines), or an existing ``.rrd``. A log is replayed
with the controller's own filter (``hil.logs``) and written with
:class:`hil.recording.RunRecorder`, so the entities (``/<task>/state/<name>``,
``/<task>/measured/<name>``, ``/<task>/action``, the P3-AT's ``/world``) and the blueprint are
those of a live run; ``step`` is the cycle index and ``time`` runs from the log's first
timestamp, which is also the recording's start time. Without ``--spawn`` the command only
writes the file and works headless; ``--spawn`` opens it in the rerun viewer. An ``.rrd`` is
checked (it must read back with ``rerun.chunk.RrdReader``) and, with ``--spawn``, opened.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from hil.tasks import TASKS


def replay_log(path: Path, out: Path, task_name: str | None = None) -> dict[str, Any]:
    """Write ``out``, the rerun recording of the CAN log(s) at ``path``: one log, or every
    log of a folder (a ``hil learn`` folder holds one per episode) as one timeline. Each log
    is replayed with a filter of its own (an episode starts afresh, as it did live), in the
    order of their first Sync; ``step`` counts the cycles across them and ``time`` runs from
    the first log's first Sync, so the episodes lie one after the other as they happened."""
    from hil.logs import action_of, load_cycles, log_files

    if out.exists():
        raise FileExistsError(f"{out} exists; choose another --out")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"the folder of --out {out} does not exist")
    loaded = []
    for f in log_files([path]):
        task, cycles, report = load_cycles(f, task_name)
        task_name = task.name  # every further log must be of the same task
        loaded.append((task, cycles, report))
    loaded.sort(key=lambda item: item[1][0].timestamp)
    task = loaded[0][0]
    t0 = loaded[0][1][0].timestamp
    from hil.recording import RunRecorder

    episodes: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".replay-") as tmp:
        rec = RunRecorder(
            Path(tmp) / "run",
            task.name,
            list(task.make_estimator().state_names),
            list(task.measured_signals),
            metadata={"replay_of": str(path), "logs": [r["path"] for _, _, r in loaded]},
            start_unix=t0,
        )
        k = rows = 0
        for _, cycles, report in loaded:
            episodes.append({"log": report["path"], "first_step": k, "cycles": len(cycles)})
            for cyc in cycles:
                state = None if cyc.state is None else cyc.state.tolist()
                rec.cycle(k, cyc.timestamp - t0, state, cyc.measured, action_of(task, cyc))
                rows += cyc.state is not None
                k += 1
        replay_of = loaded[0][2]["path"] if len(loaded) == 1 else str(path)
        summary = {"replay_of": replay_of, "cycles": k, "state_rows": rows}
        rec.close({**summary, "episodes": episodes})
        shutil.move(str(Path(tmp) / "run" / "run.rrd"), out)
    result: dict[str, Any] = {
        "out": str(out),
        "task": task.name,
        **summary,
        "cut_off": any(r["cut_off"] for _, _, r in loaded),
        "bad_lines": sum(r["bad_lines"] for _, _, r in loaded),
    }
    if len(loaded) > 1:
        result["logs"] = episodes
    return result


def check_rrd(path: Path) -> dict[str, Any]:
    from rerun.chunk import RrdReader

    try:
        entities = sorted({c.entity_path for c in RrdReader(path).stream()})
    except Exception as exc:  # rerun raises its own error types on a bad file
        raise ValueError(f"{path} is not a readable rerun recording: {exc}") from None
    return {"rrd": str(path), "entities": entities}


def main_replay(args: argparse.Namespace) -> int:
    path = Path(args.path)
    if path.suffix == ".rrd":
        result = check_rrd(path)
        rrd = path
    else:
        out = Path(args.out) if args.out else _default_out(path)
        result = replay_log(path, out, args.task)
        rrd = out
    if args.spawn:
        # The viewer that ships with rerun-sdk, in its own process.
        subprocess.Popen(viewer_argv(rrd))
        result["spawned"] = True
    print(json.dumps(result), flush=True)
    return 0


def viewer_argv(rrd: Path) -> list[str]:
    """The rerun viewer's command line. The viewer also starts a gRPC server, which rerun
    binds to 0.0.0.0 unless told otherwise: here it listens on loopback only."""
    return [sys.executable, "-m", "rerun", "--bind", "127.0.0.1", str(rrd)]


def _default_out(path: Path) -> Path:
    """``<folder>/replay.rrd`` for a run folder, ``<log>.rrd`` beside a log file."""
    if path.is_dir():
        return path / "replay.rrd"
    name = path.name[:-3] if path.name.endswith(".gz") else path.name
    return path.with_name(Path(name).stem + ".replay.rrd")


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "replay",
        help="turn a CAN log into a rerun recording (or open an .rrd)",
        description="Turn a CAN log (any can.LogReader format) or a run folder into a rerun "
        "recording with the entities and blueprint of a live run, the log's own timestamps on "
        "the time timeline and the cycle index on step. A folder of several logs (a hil learn "
        "run: one per episode) becomes one recording, the logs one after the other. The "
        "states are rebuilt with the controller's own Kalman filter. Writes the file and "
        "prints one JSON line; works headless. Given an .rrd, checks that it reads back and "
        "lists its entities. --spawn opens the result in the rerun viewer.",
    )
    p.add_argument("path", metavar="PATH", help="a CAN log, a run folder, or an .rrd")
    p.add_argument(
        "--out", help="the .rrd to write [<folder>/replay.rrd or <log>.replay.rrd beside it]"
    )
    p.add_argument("--task", choices=tuple(TASKS), help="[read from the log]")
    p.add_argument("--spawn", action="store_true", help="open the result in the rerun viewer")
