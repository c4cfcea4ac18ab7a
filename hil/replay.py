"""``hil replay PATH [--out FILE.rrd] [--spawn]``: a CAN log as a rerun recording.

PATH is a CAN log (any ``can.LogReader`` format), a run folder (its ``can.*`` log), or an
existing ``.rrd``. A log is replayed with the controller's own filter (``hil.logs``) and
written with :class:`hil.recording.RunRecorder`, so the entities (``/<task>/state/<name>``,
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
    from hil.logs import action_of, load_cycles
    from hil.recording import RunRecorder

    task, cycles, report = load_cycles(path, task_name)
    if out.exists():
        raise FileExistsError(f"{out} exists; choose another --out")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"the folder of --out {out} does not exist")
    t0 = cycles[0].timestamp
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".replay-") as tmp:
        rec = RunRecorder(
            Path(tmp) / "run",
            task.name,
            list(task.make_estimator().state_names),
            list(task.measured_signals),
            metadata={"replay_of": str(report["path"])},
            start_unix=t0,
        )
        rows = 0
        for k, cyc in enumerate(cycles):
            state = None if cyc.state is None else cyc.state.tolist()
            rec.cycle(k, cyc.timestamp - t0, state, cyc.measured, action_of(task, cyc))
            rows += cyc.state is not None
        summary = {"replay_of": report["path"], "cycles": len(cycles), "state_rows": rows}
        rec.close(summary)
        shutil.move(str(Path(tmp) / "run" / "run.rrd"), out)
    return {
        "out": str(out),
        "task": task.name,
        **summary,
        "cut_off": report["cut_off"],
        "bad_lines": report["bad_lines"],
    }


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
        "the time timeline and the cycle index on step. The states are rebuilt with the "
        "controller's own Kalman filter. Writes the file and prints one JSON line; works "
        "headless. Given an .rrd, checks that it reads back and lists its entities. --spawn "
        "opens the result in the rerun viewer.",
    )
    p.add_argument("path", metavar="PATH", help="a CAN log, a run folder, or an .rrd")
    p.add_argument(
        "--out", help="the .rrd to write [<folder>/replay.rrd or <log>.replay.rrd beside it]"
    )
    p.add_argument("--task", choices=tuple(TASKS), help="[read from the log]")
    p.add_argument("--spawn", action="store_true", help="open the result in the rerun viewer")
