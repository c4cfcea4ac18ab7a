"""The CAN log files: which files are logs, reading one, and the task whose frames it holds.

A log is whatever python-can's ``can.LogReader`` reads (asc, blf, log, csv, trc, mf4 and
their .gz forms where python-can allows), recorded by ``hil run``/``hil collect`` or by any
logger on the same bus (``can_logger``). A log's task is the one whose measurement frames it
holds, checked against the ``run.json`` beside it when there is one (a run folder).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import can

from hil.protocol import Codec
from hil.tasks import TASKS

__all__ = ["LOG_SUFFIXES", "LogError", "check_readable", "log_files", "read_log", "task_of_log"]

# What python-can 4.6 reads, with the compressed forms it accepts.
LOG_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc")


class LogError(ValueError):
    """A log that cannot give samples: reported as ``error: ...`` with exit code 2."""


def _is_log(path: Path) -> bool:
    name = path.name.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    return any(name.endswith(s) for s in LOG_SUFFIXES)


def log_files(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """The log files named, folders expanded (recursively, sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.rglob("*") if f.is_file() and _is_log(f))
            if not found:
                raise LogError(f"{p}: no CAN log in this folder ({', '.join(LOG_SUFFIXES)})")
            out += found
        elif p.is_file():
            if not _is_log(p):
                raise LogError(f"{p}: not a CAN log python-can reads ({', '.join(LOG_SUFFIXES)})")
            out.append(p)
        else:
            raise LogError(f"{p}: no such file or folder")
    return out


def _task_of_frames(frames: Sequence[can.Message], codec: Codec) -> str | None:
    votes = {
        name: sum(1 for m in frames if m.arbitration_id == codec.frame_id(t.measurement_message))
        for name, t in TASKS.items()
    }
    best = max(votes, key=lambda k: votes[k])
    return best if votes[best] > 0 else None


def _task_of_folder(path: Path) -> str | None:
    """The task named by the ``run.json`` beside a log (a run folder), None without one.

    A ``run.json`` that is there but unreadable, not a JSON object, or names no known task is
    refused (:class:`LogError`) rather than silently ignored: it is not what its name says.
    A ``run.json`` of another program (no ``format: crpi-hil-run``) is ignored."""
    meta = path.parent / "run.json"
    if not meta.exists():
        return None
    try:
        data = json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, UnicodeError, ValueError, RecursionError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise LogError(f"{meta}: not a readable run description ({reason})") from None
    if not isinstance(data, dict):
        raise LogError(f"{meta}: not a run description (a JSON {type(data).__name__})")
    if data.get("format") != "crpi-hil-run":
        return None
    task = data.get("task")
    if task not in TASKS:
        raise LogError(f"{meta}: unknown task {task!r}; expected one of {', '.join(TASKS)}")
    return str(task)


def task_of_log(f: Path, frames: Sequence[can.Message], codec: Codec) -> str | None:
    """The log's task: its run.json's, checked against the frames, else the frames'."""
    by_frames = _task_of_frames(frames, codec)
    by_folder = _task_of_folder(f)
    if by_folder is not None and by_frames is not None and by_folder != by_frames:
        raise LogError(
            f"{f}: its run.json says task {by_folder} but the log holds {by_frames} frames"
        )
    return by_folder or by_frames


@contextlib.contextmanager
def _quiet_readers() -> Iterator[None]:
    """python-can's readers log a warning per line they cannot parse (TRCReader does);
    :func:`hil.recording.read_can_log` counts those lines, so the warnings are held back
    while a log is read and the user sees the count instead."""
    log = logging.getLogger("can.io")
    old = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(old)


def check_readable(f: Path, report: dict[str, Any]) -> None:
    """A file that gave no frame at all and an error is not a log of the format its name
    says (a log that merely holds no frame of ours is judged later)."""
    if report["frames"] == 0 and report["error"]:
        reason = " ".join(str(report["error"]).split())[:200]
        reason = reason.encode("ascii", "backslashreplace").decode("ascii")  # no raw bytes
        raise LogError(f"{f}: not a readable {report['format']} CAN log ({reason})")


def read_log(f: Path) -> tuple[list[can.Message], dict[str, Any]]:
    from hil.recording import read_can_log

    try:
        with _quiet_readers():
            return read_can_log(f)
    except (OSError, UnicodeError, EOFError, MemoryError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise LogError(f"{f}: cannot read: {reason}") from None
