"""CAN frames -> the controller's cycles, with the states of the loop's own filter.

The replay rebuilds the controller's cycles from the frames, in log order. Frame ids and
contents are used, and the direction for one thing only: in a log that records its own sent
frames (hil's, where they are "T"), a received copy of one of them is that bus's echo, never a
frame of its own (below). A third party's log, where every frame is "received", works the same.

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
  duplicating proxy) is counted in ``duplicate_frames`` / ``repeated`` and used once. The
  echo of a frame the log recorded as sent is known by that, wherever it lands: on a loaded
  host it may come in after the next frames (a Sync's echo after the next Sync, which would
  otherwise read as a jump in the counter; a reset's after the next measurement, which would
  read as a second reset). A sent frame waits for its echo for at most
  :data:`ECHO_WINDOW` frames of the log (a bus that echoes nothing, as SLCAN, leaves them
  all waiting).

States come from :class:`hil.estimation.CycleFilter`, the loop's own per-cycle code, fed the
same decoded measurements and commands, so they equal what the loop computed online.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import can
import numpy as np

from hil.estimation import CycleFilter, signals_of
from hil.protocol import Codec, E2EReceiver, E2EStatus, NodeState, ProtocolError, SimCommand
from hil.tasks import TASKS, Task

__all__ = ["ECHO_WINDOW", "ReplayCounts", "ReplayCycle", "replay_frames"]

#: How many frames of the log a sent frame's echo may come after it (see the module doc).
ECHO_WINDOW = 1000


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
class ReplayCounts:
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


def replay_frames(
    frames: Sequence[can.Message], task: Task, counts: ReplayCounts | None = None
) -> list[ReplayCycle]:
    """The cycles of one log, with the filter's states (see the module doc)."""
    c = counts if counts is not None else ReplayCounts()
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
    # The sent frames still awaiting their echo: by id and data the indices in the log, and
    # all of them in order, so that those past the window are forgotten.
    awaiting: dict[tuple[int, bytes], deque[int]] = {}
    sent: deque[tuple[int, tuple[int, bytes]]] = deque()
    for index, msg in enumerate(frames):
        c.frames += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            c.unknown_ids += 1
            continue
        fid = msg.arbitration_id
        while sent and sent[0][0] < index - ECHO_WINDOW:
            at, old = sent.popleft()
            waiting = awaiting.get(old)
            if waiting and waiting[0] == at:
                waiting.popleft()
                if not waiting:
                    del awaiting[old]
        key = (fid, bytes(msg.data))
        if not msg.is_rx:
            awaiting.setdefault(key, deque()).append(index)
            sent.append((index, key))
        elif key in awaiting:
            waiting = awaiting[key]
            waiting.popleft()  # the oldest send of this frame: its echo
            if not waiting:
                del awaiting[key]
            c.duplicate_frames += 1
            continue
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
            resets = (SimCommand.RESET_RANDOM, SimCommand.RESET_TO_STATE)
            if int(values["command"]) in resets and target in (0, task.node_id):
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
