"""Samples from recorded CAN logs: what ``crpi extract/train --from-logs`` and ``hil replay`` read.

A log is whatever python-can's ``can.LogReader`` reads (asc, blf, log, csv, trc, mf4 and
their .gz forms where python-can allows), recorded by ``hil run``/``hil collect`` or by any
logger on the same bus (``can_logger``). Only frame ids and contents are used, never the
direction, so a third party's log (where every frame is "received") works the same.

The replay rebuilds the controller's cycles from the frames, in log order:

* a ``Sync`` starts a cycle; a jump in its counter (frames lost, or another recording) is an
  episode boundary;
* the node's measurement frame that carries this Sync's counter and passes the E2E check
  (crc, alive counter) is the cycle's measurement; one with a bad crc, another Sync's counter
  (late) or a repeated alive counter is counted and not used, as the loop does;
* the command frame with this Sync's counter is the cycle's command (``enable`` and actuator);
* a ``SimControl`` reset (commands 0 and 3) and a ``Heartbeat`` FAULT from the node end the
  episode; the filter starts again at the next measurement, as ``hil collect`` does;
* so does a stop command between cycles: a second command frame for a Sync already commanded,
  with ``enable = 0`` (not a copy of one already seen). The loop sends it before it asks an
  operator to set the rig (``hil collect --manual-reset``; ``hil learn --manual-reset``, also
  when its start check refused the start), and starts its filter again there, so the replay
  does too (``operator_resets`` counts those a cycle follows: the run's final stop command is
  one as well, with no cycle after it);
* the same frame twice (a bus that echoes its own frames, as ``udp_multicast`` does, or a
  duplicating proxy) is counted in ``duplicate_frames`` / ``repeated`` and used once.

States come from :class:`hil.estimation.CycleFilter`, the loop's own per-cycle code, fed the
same decoded measurements and commands, so they equal what the loop computed online. A sample
is a pair of consecutive cycles of one episode, both measured, where the first sent an enabled
command: (state, action, reward, next state, absorbing) with reward and absorbing from the
task. The action is read back from the command: the force level for the cart-pole; for the
P3-AT the gain set whose PD law gives the sent omega at that state (when several gain sets give
the same, saturated omega, the transition is true for each, and one sample per gain set is
emitted and counted as ``ambiguous_actions``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil.estimation import CycleFilter, signals_of
from hil.protocol import Codec, E2EReceiver, E2EStatus, NodeState, ProtocolError
from hil.tasks import TASKS, Task, get_task

__all__ = [
    "LOG_SUFFIXES",
    "LogError",
    "LoggedEpisode",
    "ReplayCycle",
    "action_of",
    "extract",
    "load_cycles",
    "log_files",
    "logged_episodes",
    "replay_frames",
]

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


@dataclass
class ReplayCycle:
    """One controller cycle as rebuilt from the log."""

    sync: int
    timestamp: float
    episode: int
    measured: dict[str, float] | None = None
    command: dict[str, float] | None = None
    enabled: bool = False
    restart: bool = False  # an episode boundary before this cycle: the filter starts again
    state: np.ndarray | None = None  # the filter's full estimate
    policy_state: np.ndarray | None = None


@dataclass
class _Counts:
    frames: int = 0
    operator_resets: int = 0
    unknown_ids: int = 0
    undecodable: int = 0
    bad_crc: int = 0
    late_answers: int = 0
    repeated: int = 0
    duplicate_answers: int = 0
    duplicate_frames: int = 0
    cycles: int = 0
    missing_answers: int = 0
    sync_gaps: int = 0
    resets: int = 0
    node_faults: int = 0
    filter_errors: int = 0
    other_task_frames: int = 0
    extra: dict[str, int] = field(default_factory=dict)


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


def _task_of(f: Path, frames: Sequence[can.Message], codec: Codec) -> str | None:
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


def _check_readable(f: Path, report: dict[str, Any]) -> None:
    """A file that gave no frame at all and an error is not a log of the format its name
    says (a log that merely holds no frame of ours is judged later)."""
    if report["frames"] == 0 and report["error"]:
        reason = " ".join(str(report["error"]).split())[:200]
        reason = reason.encode("ascii", "backslashreplace").decode("ascii")  # no raw bytes
        raise LogError(f"{f}: not a readable {report['format']} CAN log ({reason})")


def _read(f: Path) -> tuple[list[can.Message], dict[str, Any]]:
    from hil.recording import read_can_log

    try:
        with _quiet_readers():
            return read_can_log(f)
    except (OSError, UnicodeError, EOFError, MemoryError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise LogError(f"{f}: cannot read: {reason}") from None


def replay_frames(
    frames: Sequence[can.Message], task: Task, counts: _Counts | None = None
) -> list[ReplayCycle]:
    """The cycles of one log, with the filter's states (see the module doc)."""
    c = counts if counts is not None else _Counts()
    codec = Codec()
    ids = {codec.frame_id(n): n for n in ("Sync", "SimControl", "Heartbeat")}
    meas_id = codec.frame_id(task.measurement_message)
    cmd_id = codec.frame_id(task.command_message)
    other_ids = {
        codec.frame_id(name)
        for t in TASKS.values()
        if t.name != task.name
        for name in (t.measurement_message, t.command_message)
    }
    rx = E2EReceiver(codec, task.measurement_message)
    cycles: list[ReplayCycle] = []
    episode = 0
    new_episode = False
    last_reset: bytes | None = None
    measured_since_reset = False
    cur: ReplayCycle | None = None
    commands_seen: list[bytes] = []  # the current cycle's command frames
    stopped_between = False  # a stop command between cycles since the last Sync
    for msg in frames:
        c.frames += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            c.unknown_ids += 1
            continue
        fid = msg.arbitration_id
        name = ids.get(fid)
        if name == "Sync":
            try:
                counter = int(codec.decode(msg)[1]["counter"])
            except ProtocolError:
                c.undecodable += 1
                continue
            if cur is not None and counter == cur.sync:
                c.duplicate_frames += 1  # the same Sync again (a bus that echoes, a proxy)
                continue
            if cur is not None and counter != (cur.sync + 1) & 0xFF:
                c.sync_gaps += 1
                new_episode = True
            if stopped_between:
                c.operator_resets += 1
                stopped_between = False
            if new_episode and cycles:
                episode += 1
            cur = ReplayCycle(
                sync=counter, timestamp=float(msg.timestamp), episode=episode, restart=new_episode
            )
            new_episode = False
            cycles.append(cur)
            commands_seen.clear()
        elif fid == meas_id:
            if cur is None:
                c.late_answers += 1
                continue
            status, values = rx.check(msg, expected_sync=cur.sync)
            if status is E2EStatus.OK and values is not None:
                if cur.measured is None:
                    cur.measured = signals_of(values)
                    measured_since_reset = True
                else:
                    c.duplicate_answers += 1
            elif status is E2EStatus.BAD_CRC:
                c.bad_crc += 1
            elif status is E2EStatus.WRONG_SYNC:
                c.late_answers += 1
            elif status is E2EStatus.REPEATED:
                c.repeated += 1
            else:
                c.undecodable += 1
        elif fid == cmd_id:
            try:
                _, values = codec.decode(msg)
            except ProtocolError:
                c.undecodable += 1
                continue
            if cur is not None and int(values["sync_counter"]) == cur.sync:
                data = bytes(msg.data)
                if cur.command is not None:
                    if data not in commands_seen and not values["enable"]:
                        stopped_between = new_episode = True  # the stop between cycles
                    else:
                        c.duplicate_frames += 1
                    commands_seen.append(data)
                    continue
                commands_seen.append(data)
                cur.command = signals_of(values)
                cur.enabled = bool(values["enable"])
        elif name == "SimControl":
            try:
                _, values = codec.decode(msg)
            except ProtocolError:
                c.undecodable += 1
                continue
            target = int(values.get("target_node", 0))
            if int(values["command"]) in (0, 3) and target in (0, task.node_id):
                # The same reset again before any measurement since: an echo, not a
                # second reset.
                if bytes(msg.data) == last_reset and not measured_since_reset:
                    c.duplicate_frames += 1
                    continue
                last_reset = bytes(msg.data)
                measured_since_reset = False
                c.resets += 1
                new_episode = True
        elif name == "Heartbeat":
            try:
                _, hb = codec.decode(msg)
            except ProtocolError:
                c.undecodable += 1
                continue
            if int(hb["node_id"]) == task.node_id and int(hb["state"]) == NodeState.FAULT:
                if not new_episode:
                    c.node_faults += 1
                new_episode = True
        elif fid in other_ids:
            c.other_task_frames += 1
        elif fid not in {m.frame_id for m in codec.db.messages}:
            c.unknown_ids += 1
    c.cycles += len(cycles)
    # The filter, exactly as the loop runs it.
    filt = CycleFilter(task.make_estimator(task.period))
    zero = task.zero_command()
    last_command: dict[str, float] = dict(zero)
    for cyc in cycles:
        if cyc.restart:
            filt.restart()
            last_command = dict(zero)
        if cyc.measured is None:
            c.missing_answers += 1
        try:
            est = filt.cycle(cyc.measured, last_command)
        except (ValueError, RuntimeError):
            c.filter_errors += 1
            filt.restart()
            est = None
        if est is not None:
            cyc.state = est
            cyc.policy_state = np.asarray(filt.estimator.policy_state(), dtype=np.float64)
        last_command = dict(cyc.command) if cyc.enabled and cyc.command is not None else dict(zero)
    return cycles


def _actions(task: Task, cyc: ReplayCycle, resolution: dict[str, float]) -> list[int]:
    """The actions that give ``cyc``'s command at its state (see the module doc)."""
    assert cyc.command is not None and cyc.policy_state is not None and cyc.state is not None
    return task.actions_for(cyc.command, cyc.policy_state, cyc.state, resolution)


def command_resolution(task: Task, codec: Codec | None = None) -> dict[str, float]:
    """The quantum of each actuator signal of ``task``'s command frame, from the DBC."""
    msg = (codec or Codec()).message(task.command_message)
    return {s.name: float(s.scale) for s in msg.signals}


def action_of(task: Task, cyc: ReplayCycle) -> int | None:
    """The (lowest) action that gives the cycle's enabled command, or None."""
    if not cyc.enabled or cyc.command is None or cyc.policy_state is None:
        return None
    acts = _actions(task, cyc, command_resolution(task))
    return acts[0] if acts else None


def load_cycles(
    path: str | os.PathLike[str], task_name: str | None = None
) -> tuple[Task, list[ReplayCycle], dict[str, Any]]:
    """One log file (or the one log of a run folder): its task, cycles and read report."""
    files = log_files([path])
    if len(files) > 1:
        raise LogError(f"{path} holds {len(files)} CAN logs; name one of them")
    f = files[0]
    frames, report = _read(f)
    _check_readable(f, report)
    found = _task_of(f, frames, Codec())
    if found is None:
        raise LogError(f"no frame of any task in {f}")
    if task_name is not None and found != task_name:
        raise LogError(f"{f} is a log of task {found}, not {task_name}")
    task = get_task(found)
    cycles = replay_frames(frames, task)
    if not cycles:
        raise LogError(f"no cycle (no Sync frame) in {f}")
    report["path"] = str(f)
    return task, cycles, report


def extract(
    paths: Sequence[str | os.PathLike[str]], task_name: str | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The samples (the arrays ``crpi.Samples`` takes) and a report of everything counted.

    Raises :class:`LogError` for a missing or unreadable input, a log of another task than
    ``task_name``, logs of two tasks mixed, or no usable cycle.
    """
    files = log_files(paths)
    if not files:
        raise LogError("no log given")
    codec = Codec()
    per_file: list[dict[str, Any]] = []
    loaded: list[tuple[Path, list[can.Message]]] = []
    tasks: set[str] = set()
    for f in files:
        frames, rep = _read(f)
        _check_readable(f, rep)
        found = _task_of(f, frames, codec)
        rep["task"] = found
        per_file.append(rep)
        if found is None:
            continue
        if task_name is not None and found != task_name:
            raise LogError(f"{f} is a log of task {found}, not {task_name}")
        tasks.add(found)
        loaded.append((f, frames))
    if len(tasks) > 1:
        raise LogError(f"the logs mix tasks ({', '.join(sorted(tasks))}); give one task's logs")
    name = task_name or (tasks.pop() if tasks else None)
    if name is None:
        raise LogError(f"no frame of any task in {', '.join(map(str, files))}")
    task = get_task(name)
    resolution = command_resolution(task, codec)
    counts = _Counts()
    rows: list[tuple[Any, ...]] = []
    ambiguous = unmatched = 0
    episode_offset = 0
    for _, frames in loaded:
        cycles = replay_frames(frames, task, counts)
        for a, b in itertools.pairwise(cycles):
            if a.episode != b.episode or not a.enabled or a.command is None:
                continue
            if a.measured is None or b.measured is None:
                continue
            if a.policy_state is None or b.policy_state is None:
                continue
            acts = _actions(task, a, resolution)
            if not acts:
                unmatched += 1
                continue
            if len(acts) > 1:
                ambiguous += 1
            s2 = b.policy_state
            for act in acts:
                rows.append(
                    (
                        a.policy_state,
                        act,
                        task.reward(s2),
                        s2,
                        task.absorbing(s2),
                        episode_offset + a.episode,
                    )
                )
        if cycles:
            episode_offset += cycles[-1].episode + 1
    report: dict[str, Any] = {
        "task": name,
        "files": per_file,
        "cut_files": [r["path"] for r in per_file if r["cut_off"]],
        **{k: v for k, v in vars(counts).items() if k != "extra"},
        "ambiguous_actions": ambiguous,
        "unmatched_commands": unmatched,
        "samples": len(rows),
    }
    if not rows:
        raise LogError(
            f"no usable cycle in {', '.join(map(str, files))} for task {name} "
            f"({counts.cycles} cycles, {counts.missing_answers} without an answer, "
            f"{counts.bad_crc} bad crc)"
        )
    names = ("states", "actions", "rewards", "next_states", "absorbing", "episode")
    cols = list(zip(*rows, strict=True))
    samples = {n: np.array(col) for n, col in zip(names, cols, strict=True)}
    report["episodes"] = len(np.unique(samples["episode"]))
    return samples, report


@dataclass
class LoggedEpisode:
    """One episode of a log, for a learner (``hil.learning.api.EpisodeResult``'s arrays).

    samples : the episode's transitions, as :func:`extract` makes them
    readings : (C, m) the raw encoder readings of every cycle of the episode, the task's
        ``measured_signals`` in order, NaN where no valid answer came
    commands : (C, k) the actuator values sent in each cycle (the keys of the task's
        ``zero_command``), 0 while not enabled
    steps : the cycles that sent an enabled command
    """

    samples: dict[str, np.ndarray]
    readings: np.ndarray
    commands: np.ndarray
    steps: int
    source: str = ""


def _episode_of(
    task: Task, cycles: Sequence[ReplayCycle], resolution: dict[str, float]
) -> LoggedEpisode:
    names = tuple(task.measured_signals)
    actuators = tuple(task.zero_command())
    readings = np.full((len(cycles), len(names)), np.nan)
    commands = np.zeros((len(cycles), len(actuators)))
    for i, c in enumerate(cycles):
        if c.measured is not None:
            readings[i] = [c.measured.get(n, np.nan) for n in names]
        if c.enabled and c.command is not None:
            commands[i] = [c.command.get(n, 0.0) for n in actuators]
    rows = []
    for a, b in itertools.pairwise(cycles):
        if not a.enabled or a.command is None or a.measured is None or b.measured is None:
            continue
        if a.policy_state is None or b.policy_state is None:
            continue
        acts = _actions(task, a, resolution)
        if acts:
            s2 = b.policy_state
            rows.append((a.policy_state, acts[0], task.reward(s2), s2, task.absorbing(s2)))
    d = task.state_dim
    keys = ("states", "actions", "rewards", "next_states", "absorbing")
    if rows:
        samples = {k: np.array(col) for k, col in zip(keys, zip(*rows, strict=True), strict=True)}
    else:
        samples = {
            "states": np.empty((0, d)), "actions": np.empty(0, dtype=np.int64),
            "rewards": np.empty(0), "next_states": np.empty((0, d)),
            "absorbing": np.empty(0, dtype=bool),
        }  # fmt: skip
    steps = sum(1 for c in cycles if c.enabled)
    return LoggedEpisode(samples, readings, commands, steps)


def logged_episodes(
    paths: Sequence[str | os.PathLike[str]], task_name: str | None = None
) -> tuple[Task, list[LoggedEpisode]]:
    """Every episode of the logs (episodes end at resets, node faults and Sync gaps, as in
    :func:`extract`), with its raw readings and commands: what a model-based learner fits
    its model to. Episodes that never sent an enabled command are left out."""
    files = log_files(paths)
    if not files:
        raise LogError("no log given")
    out: list[LoggedEpisode] = []
    task: Task | None = None
    for f in files:
        t, cycles, _ = load_cycles(f, task_name)
        if task is not None and t.name != task.name:
            raise LogError(f"the logs mix tasks ({task.name}, {t.name}); give one task's logs")
        task, task_name = t, t.name
        resolution = command_resolution(t)
        for _, group in itertools.groupby(cycles, key=lambda c: c.episode):
            ep = _episode_of(t, list(group), resolution)
            if ep.steps:
                ep.source = str(f)
                out.append(ep)
    if task is None or not out:
        raise LogError(f"no episode that acted in {', '.join(map(str, files))}")
    return task, out
