"""The 20 Hz controller loop: read -> update -> write over python-can, with safety.

Each cycle (DESIGN.md section 3, ros2_control's read/update/write):

1. **read**: send ``Sync``; wait, up to a deadline inside the period, for the node's frame
   answering it; check its crc, alive counter and sync counter (:class:`E2EReceiver`);
2. **update**: run the Kalman filter (predict-only when the frame is missing), check safety,
   ask the policy for an action;
3. **write**: turn the action into the task's command and send it, ``enable = 1`` only while
   ACTIVE.

Two ways to take frames off the bus (``LoopConfig.reader``). ``direct`` (the default): the
loop's own thread calls ``bus.recv(timeout)`` with the time left to the deadline, and keeps
reading until the frame answering this cycle's Sync arrives, so older frames are consumed and
never mistaken for it. ``thread``: python-can's :class:`can.Notifier` thread moves frames into
a queue that the loop drains the same way. Both give latest-value semantics and stay correct
on ``slcan``, whose ``recv(timeout=0)`` returns None on an ack line even with frames queued
behind it: neither ever calls ``recv(0)``, and a None before the deadline only means "read
on". ``direct`` saves a thread hand-off per frame (docs/loop.md has the measurements).

Deadlines are absolute (``time.monotonic_ns``); an overrun is counted, the missed cycles are
skipped, and the warning is rate-limited. The real-time path never raises: every
failure becomes a state (FAULT or STOPPED) and the loop sends a zero command with
``enable = 0`` before it returns.
"""

from __future__ import annotations

import collections
import enum
import gc
import math
import queue
import sys
import threading
import time
from array import array
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import can
import numpy as np

from hil.estimation import CycleFilter, signals_of
from hil.protocol import (
    Codec,
    E2EReceiver,
    E2ESender,
    E2EStatus,
    NodeState,
    ProtocolError,
)
from hil.tasks import Task


class LoopState(enum.Enum):
    INACTIVE = "inactive"  # states are read, commands carry enable = 0
    ACTIVE = "active"  # commands flow with enable = 1
    FAULT = "fault"  # stopped by a safety check
    STOPPED = "stopped"  # stopped on request or at the end of the run


class ExitCode(enum.IntEnum):
    """``hil run``'s exit codes."""

    OK = 0  # the run ended as asked (cycles or duration reached)
    BAD_INPUT = 2  # bad arguments or files; nothing moved
    FAULT = 3  # a safety check stopped the run; the stop command was sent
    NO_LINK = 4  # the bus could not be opened or never answered
    LINK_LOST = 5  # FAULT with the bus gone (e.g. the adapter's pty): the stop command failed
    INTERRUPTED = 130  # SIGINT; the stop command was sent
    TERMINATED = 143  # SIGTERM; the stop command was sent


class EstimatorLike(Protocol):
    def reset(self, measurement: Mapping[str, float] | None = None) -> None: ...

    def step(
        self, measurement: Mapping[str, float] | None, command: Mapping[str, float] | None = None
    ) -> np.ndarray: ...

    def policy_state(self) -> np.ndarray: ...

    @property
    def state(self) -> np.ndarray: ...


class EpisodeHook(Protocol):
    """Episodes within one run (``hil collect``): ``begin`` starts the next one (a SimControl
    reset, or the operator's confirmation) and returns False when there is none left;
    ``done`` says whether the episode is over at this state, after ``steps`` actions."""

    def begin(self, controller: Controller) -> bool: ...

    def done(self, state: np.ndarray, steps: int) -> bool: ...


class PolicyLike(Protocol):
    def act(self, state: Any) -> int: ...


class RecorderLike(Protocol):
    def can_frame(self, msg: can.Message, *, rx: bool) -> None: ...

    def cycle(
        self,
        step: int,
        t: float,
        state: Any,
        measured: Mapping[str, float] | None,
        action: int | None,
    ) -> None: ...


@dataclass
class LoopConfig:
    period: float = 0.05
    mode: str = "realtime"  # or "lockstep"
    cycles: int | None = None
    duration: float | None = None
    deadline_fraction: float = 0.6  # realtime: wait for the answer until this part of the period
    lockstep_timeout: float = 1.0  # lockstep: how long to wait for an answer
    max_missing: int = 2  # FAULT when no valid frame for more than this many cycles
    e2e_window: int = 100
    max_e2e_errors: int = 10  # FAULT when crc/sync errors in the window exceed this
    warmup_cycles: int = 2  # valid frames read INACTIVE before going ACTIVE
    warn_interval: float = 5.0  # seconds between repeated overrun warnings
    reader: str = "direct"  # or "thread": a can.Notifier thread feeds a queue
    status_interval: float = 2.0  # seconds between progress lines on the log (0: none)
    after_goal: float | None = None  # p3at: stop this many seconds after reaching the path


@dataclass
class LoopStats:
    cycles: int = 0
    active_cycles: int = 0
    overruns: int = 0
    skipped_cycles: int = 0
    missing: int = 0
    e_stops: int = 0
    send_errors: int = 0
    heartbeats: int = 0
    node_faults: int = 0
    node_reboots: int = 0  # a BOOT heartbeat or an alive counter restart from our node
    garbage_lines: int = 0  # lines the interface could not parse (SLCAN line noise)
    out_of_order: int = 0  # measurement frames older than the last accepted one
    read_errors: int = 0  # the bus raised on recv (the adapter gone)
    foreign_frames: int = 0  # frames the contract does not assign to our node: not acted on
    drained_at_start: int = 0  # frames queued before the first Sync, consumed, never used
    # array("d"): 8 bytes a value, not a 32-byte float object and pointer (a list grew the
    # controller by 4.6 MB an hour at 20 Hz; these arrays grow by 1.2 MB an hour).
    period_errors_ms: array[float] = field(default_factory=lambda: array("d"))
    latencies_ms: array[float] = field(default_factory=lambda: array("d"))
    fault_reason: str | None = None


def _percentiles(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    arr = np.asarray(values)
    return {
        "p50": float(np.percentile(arr, 50)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
    }


def _is_line_garbage(exc: BaseException) -> bool:
    """Whether a ``recv`` error is one unreadable line, not a lost bus: python-can's ``slcan``
    raises ValueError / IndexError on a line it cannot parse, and CanOperationError from a
    UnicodeDecodeError on a line that is not ASCII."""
    if isinstance(exc, (ValueError, IndexError)):
        return True
    return isinstance(exc, can.CanError) and isinstance(exc.__cause__, UnicodeDecodeError)


def _drop_bad_line(bus: can.BusABC) -> None:
    """python-can 4.6.1's ``slcan`` keeps a line that does not decode as text in its line
    buffer and fails again on every later read: drop that line (up to its terminator),
    keeping what was read after it."""
    buf = getattr(bus, "_buffer", None)
    if isinstance(buf, bytearray):
        ends = [i for i in (buf.find(b"\r"), buf.find(b"\x07")) if i >= 0]
        del buf[: min(ends) + 1 if ends else len(buf)]


# The channel of the error frames _QueueListener makes from recv errors (real error frames
# from the bus carry the bus's channel): data b"garbage" for an unreadable line.
_READ_ERROR = "hil.loop: recv error"
_GARBAGE = b"garbage"


class _QueueListener(can.Listener):
    def __init__(self, q: queue.SimpleQueue[can.Message], bus: can.BusABC | None = None) -> None:
        self.q = q
        self.bus = bus

    def on_message_received(self, msg: can.Message) -> None:
        self.q.put(msg)

    def on_error(self, exc: Exception) -> None:
        if _is_line_garbage(exc):
            if self.bus is not None:
                _drop_bad_line(self.bus)  # in the notifier's thread, the one that reads
            self.q.put(can.Message(is_error_frame=True, channel=_READ_ERROR, data=_GARBAGE))
            return
        data = str(exc).encode()[:8]
        self.q.put(can.Message(is_error_frame=True, channel=_READ_ERROR, data=data))
        time.sleep(0.005)  # a bus that is gone raises at once: do not spin


class Controller:
    """One run of the loop over ``bus`` (see the module doc)."""

    def __init__(
        self,
        bus: can.BusABC,
        task: Task,
        policy: PolicyLike,
        estimator: EstimatorLike,
        *,
        config: LoopConfig | None = None,
        recorder: RecorderLike | None = None,
        log: Callable[[str], None] | None = None,
        episodes: EpisodeHook | None = None,
    ) -> None:
        self.bus = bus
        self.episodes = episodes
        self._episode_steps = 0
        self._episode_over = False
        self._rebase = False
        self.task = task
        self.policy = policy
        self.estimator = estimator
        self.config = config or LoopConfig()
        self.recorder = recorder
        self.log = log or (lambda text: print(text, file=sys.stderr, flush=True))
        self.codec = Codec()
        self.sender = E2ESender(self.codec, task.command_message)
        self.rx = E2EReceiver(self.codec, task.measurement_message)
        self.meas_id = self.codec.frame_id(task.measurement_message)
        self.cmd_id = self.codec.frame_id(task.command_message)
        self.hb_id = self.codec.frame_id("Heartbeat")
        self.node_id = task.node_id
        self.state = LoopState.INACTIVE
        self.stats = LoopStats()
        self.exit_code = ExitCode.OK
        self.stop_sent = False  # whether the final stop command went out
        self.counter = 0
        self.last_command: dict[str, float] = self._zero_command()
        self._outcome_tracker = task.outcome(self.config.period)
        self.outcome: dict[str, Any] = self._outcome_tracker.result
        self._stop_request: ExitCode | None = None
        self._queue: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._errors: collections.deque[int] = collections.deque(maxlen=self.config.e2e_window)
        self._missing_run = 0
        self._send_fail_run = 0  # failed sends of any frame in a row
        self._command_fail_run = 0  # failed command sends in a row (Syncs between them)
        self._stopping = False  # sending the final stop command
        self.filter = CycleFilter(estimator)
        self._last_warn = -math.inf
        self._t0 = 0.0
        self._last_status = 0
        self._last_pstate: np.ndarray | None = None

    # ------------------------------------------------------------------ control
    def request_stop(self, code: ExitCode = ExitCode.INTERRUPTED) -> None:
        """Ask the loop to stop after this cycle (safe from a signal handler)."""
        self._stop_request = code

    def _zero_command(self) -> dict[str, float]:
        return self.task.zero_command()

    def _fault(self, reason: str) -> None:
        if self.state is not LoopState.FAULT:
            self.state = LoopState.FAULT
            self.stats.e_stops += 1
            self.stats.fault_reason = reason
            self.exit_code = ExitCode.FAULT
            self.log(f"FAULT: {reason}")

    # ------------------------------------------------------------------ I/O
    def _send(self, msg: can.Message) -> bool:
        """Send one frame. A failure is counted; more than ``max_missing`` in a row is a
        FAULT. One failure alone is not: pyserial (under python-can's ``slcan``) raises
        "Write timeout" when a write took longer than its timeout even though every byte
        went out, which a scheduling stall of the process causes."""
        command = msg.arbitration_id == self.cmd_id
        try:
            self.bus.send(msg, timeout=self.config.period)
        except can.CanError as exc:
            self.stats.send_errors += 1
            self._send_fail_run += 1
            if command:
                self._command_fail_run += 1
            if self._send_fail_run > self.config.max_missing:
                self._fault(f"cannot send on the bus ({self._send_fail_run} times in a row): {exc}")
            elif self._command_fail_run > self.config.max_missing:
                # Syncs go out and answers come back, but the node gets no command: its own
                # watchdog would stop the actuator; the loop stops first.
                self._fault(
                    f"cannot send the command ({self._command_fail_run} cycles in a row): {exc}"
                )
            return False
        self._send_fail_run = 0
        if command:
            self._command_fail_run = 0
        if self.recorder is not None:
            if self._stopping:
                try:
                    self.recorder.can_frame(msg, rx=False)
                except Exception as exc:  # the stop went out; a broken recorder cannot undo it
                    self.log(f"the stop command went out but could not be recorded: {exc}")
            else:
                self.recorder.can_frame(msg, rx=False)
        return True

    def _send_command(self, signals: Mapping[str, float], enable: bool, sync: int) -> bool:
        try:
            msg = self.sender.frame({**signals, "enable": int(enable)}, sync)
        except ProtocolError as exc:
            self._fault(f"command out of range: {exc}")
            msg = self.sender.frame({**self._zero_command(), "enable": 0}, sync)
            enable = False
        # The estimator's input is the command as the node decodes it (the frame's
        # resolution), which is also what a replay of the CAN log sees.
        self.last_command = (
            signals_of(self.codec.decode(msg)[1]) if enable else self._zero_command()
        )
        return self._send(msg)

    def send_stop(self) -> bool:
        """The stop command: zero actuator, enable = 0. False when it could not be sent."""
        return self._send_command(self._zero_command(), False, (self.counter - 1) & 0xFF)

    def _take(self, msg: can.Message) -> None:
        """Handle a frame that is not the answer we wait for. The contract assigns our node
        two ids the controller acts on: its measurement frame (handled in ``_read``) and its
        ``Heartbeat`` (node_id = ours). Everything else (the other task's frames, other
        nodes' heartbeats, ``SimControl``, commands, ids outside the contract, extended or
        remote frames) is counted in ``foreign_frames`` and never reaches the filter, the
        policy or the safety state."""
        if msg.is_error_frame:
            return
        if msg.arbitration_id != self.hb_id or msg.is_extended_id or msg.is_remote_frame:
            self.stats.foreign_frames += 1
            return
        try:
            _, hb = self.codec.decode(msg)
        except ProtocolError:
            self.stats.foreign_frames += 1
            return
        if int(hb["node_id"]) != self.node_id:
            self.stats.foreign_frames += 1
            return  # another node's heartbeat: not ours to act on
        self.stats.heartbeats += 1
        if int(hb["state"]) == NodeState.BOOT and self.rx.last_alive is not None:
            self._node_rebooted("its Heartbeat says BOOT")
        if int(hb["state"]) == NodeState.FAULT and self.state is LoopState.ACTIVE:
            self.stats.node_faults += 1
            self._fault(f"node reports FAULT (faults=0x{int(hb['faults']):04x})")

    def _node_rebooted(self, how: str) -> None:
        """A node that restarted lost its state (latched faults, the command, on real
        hardware its encoder reference): FAULT, and stay stopped."""
        if self.state is not LoopState.FAULT:
            self.stats.node_reboots += 1
        self._fault(f"node rebooted: {how}")

    def _garbage(self, exc: BaseException) -> None:
        """One unreadable line: counted like a bad crc (it was most likely a frame)."""
        self.stats.garbage_lines += 1
        self._errors.append(1)
        if isinstance(exc.__cause__, UnicodeDecodeError):
            _drop_bad_line(self.bus)

    def _read(self, sync: int, deadline_ns: int) -> dict[str, float] | None:
        """Wait until ``deadline_ns`` for the frame answering Sync ``sync``."""
        while True:
            left = (deadline_ns - time.monotonic_ns()) / 1e9
            if left <= 0:
                return None
            if self.config.reader == "direct":
                try:
                    got = self.bus.recv(timeout=left)
                except (can.CanError, OSError, ValueError, IndexError) as exc:
                    if _is_line_garbage(exc):
                        self._garbage(exc)
                        continue
                    self.stats.read_errors += 1
                    self._fault(f"cannot read from the bus: {exc}")
                    return None
                if got is None:
                    continue  # an ack line or a timeout: the deadline check decides
                msg = got
            else:
                try:
                    msg = self._queue.get(timeout=left)
                except queue.Empty:
                    return None
            if self.recorder is not None and not msg.is_error_frame:
                self.recorder.can_frame(msg, rx=True)
            if msg.is_error_frame and msg.channel == _READ_ERROR:
                if bytes(msg.data) == _GARBAGE:
                    self._garbage(ValueError("unreadable line"))
                    continue
                self.stats.read_errors += 1
                self._fault(f"cannot read from the bus: {bytes(msg.data)!r}")
                return None
            if msg.arbitration_id != self.meas_id or msg.is_extended_id or msg.is_error_frame:
                self._take(msg)
                continue
            last_alive, lost = self.rx.last_alive, self.rx.lost
            status, values = self.rx.check(msg, expected_sync=sync)
            if status is E2EStatus.OK and values is not None:
                if self.rx.lost - lost > self.config.max_missing:
                    # More frames skipped than the loop lets pass without a fault: the
                    # sender's counter restarted (a reboot), this is not the same run.
                    self._node_rebooted(
                        f"alive counter {last_alive} -> {int(values['alive_counter'])}"
                    )
                    return None
                return values
            alive = self.rx.alive_of(msg)
            if status is E2EStatus.WRONG_SYNC and last_alive is not None and alive is not None:
                if 0 < (last_alive - alive) & 0xFF < 128:
                    self.stats.out_of_order += 1  # older than the frame already accepted
            # The receiver counts every status (self.rx.counts, the summary's crc_errors,
            # sync_errors, repeated_frames, malformed_frames); a bad crc, a late answer to an
            # earlier Sync (stale) and a wrong length are errors of the crc/sync rule. A
            # repeated frame is not.
            if status in (E2EStatus.BAD_CRC, E2EStatus.WRONG_SYNC, E2EStatus.WRONG_LENGTH):
                self._errors.append(1)

    # ------------------------------------------------------------------ the loop
    def _safe(self, state: np.ndarray) -> str | None:
        if not np.all(np.isfinite(state)):
            return f"non-finite state {state}"
        limits = self.task.safe_limits  # wider than the task's reward region
        names = getattr(self.estimator, "state_names", self.task.state_names)
        for name, limit in limits.items():
            if name in names and abs(state[list(names).index(name)]) > limit:
                return f"{name} = {state[list(names).index(name)]:.3f} outside +-{limit}"
        return None

    def cycle(self, k: int, sync_ns: int, deadline_ns: int) -> None:
        sync = self.counter
        self.counter = (self.counter + 1) & 0xFF
        sent = self._send(self.codec.encode("Sync", {"counter": sync}))
        values = self._read(sync, deadline_ns) if sent else None
        measured = None
        if values is None:
            self.stats.missing += 1
            self._missing_run += 1
            if self._missing_run > self.config.max_missing:
                self._fault(f"no valid frame for {self._missing_run} cycles")
        else:
            self._missing_run = 0
            self._errors.append(0)
            measured = signals_of(values)
        if sum(self._errors) > self.config.max_e2e_errors:
            self._fault(f"{sum(self._errors)} crc/sync errors in the last {len(self._errors)}")
        action: int | None = None
        est = None
        if self.state in (LoopState.INACTIVE, LoopState.ACTIVE):
            try:
                est = self.filter.cycle(measured, self.last_command)
            except (ValueError, RuntimeError) as exc:
                self._fault(f"estimator: {exc}")
        if est is not None and self.state is not LoopState.FAULT and not self._episode_ends(est):
            reason = self._safe(np.asarray(est))
            if reason:
                self._fault(f"unsafe state: {reason}")
        if (
            self.state is LoopState.INACTIVE
            and self.filter.valid_frames > self.config.warmup_cycles
        ):
            self.state = LoopState.ACTIVE
        if self.state is LoopState.ACTIVE and est is not None:
            try:
                pstate = np.asarray(self.estimator.policy_state(), dtype=np.float64)
                action = int(self.policy.act(pstate))
                command = self.task.command(action, self.task.command_input(pstate, est))
            except (ValueError, RuntimeError, IndexError) as exc:
                self._fault(f"policy: {exc}")
            else:
                self._send_command(command, True, sync)
                self.stats.latencies_ms.append((time.monotonic_ns() - sync_ns) / 1e6)
                self.stats.active_cycles += 1
                self._outcome_tracker.update(pstate, self.stats.active_cycles)
                self._last_pstate = pstate
                self._episode_steps += 1
        if self.state is not LoopState.ACTIVE:
            self._send_command(self._zero_command(), False, sync)
        if self.recorder is not None:
            self.recorder.cycle(
                k, (sync_ns / 1e9) - self._t0, None if est is None else est, measured, action
            )
        self.stats.cycles += 1
        if self._episode_over:
            self._episode_over = False
            self._begin_episode()

    def _episode_ends(self, est: np.ndarray) -> bool:
        """With an episode hook, while ACTIVE: is the episode over at this (finite) state?
        Then it is not acted on (a zero command goes out), the safety range is not checked
        (the episode's end already stops the actuator), and the next episode begins after
        this cycle is recorded."""
        if self.episodes is None or self.state is not LoopState.ACTIVE:
            return False
        if not np.all(np.isfinite(est)):
            return False  # a non-finite state is a FAULT, never an episode end
        pstate = np.asarray(self.estimator.policy_state(), dtype=np.float64)
        if not self.episodes.done(pstate, self._episode_steps):
            return False
        self.state = LoopState.INACTIVE
        self.filter.restart()
        self._episode_steps = 0
        self._episode_over = True
        return True

    def _begin_episode(self) -> None:
        assert self.episodes is not None
        if not self.episodes.begin(self):
            if self._stop_request is None:  # a signal's code is kept
                self._stop_request = ExitCode.OK
        else:
            # What queued while the rig was reset (an operator may take minutes on a busy
            # bus) is consumed now, as before the first Sync, so the next answer is not late.
            self.stats.drained_at_start += self._drain_queued()
        self._rebase = True  # a reset or a wait for the operator: restart the schedule

    def send_frame(self, msg: can.Message) -> bool:
        """Send (and record) one more frame, e.g. a SimControl reset from an episode hook."""
        return self._send(msg)

    def run(self) -> dict[str, Any]:
        """Run until the cycle or duration limit, a fault, or a stop request."""
        cfg = self.config
        if cfg.reader not in ("direct", "thread"):
            raise ValueError(f"reader must be 'direct' or 'thread', got {cfg.reader!r}")
        notifier = (
            can.Notifier(self.bus, [_QueueListener(self._queue, self.bus)], timeout=0.005)
            if cfg.reader == "thread"
            else None
        )
        period_ns = round(cfg.period * 1e9)
        realtime = cfg.mode == "realtime"
        gc.collect()
        gc.freeze()  # start-up objects out of the collector's way for the whole run
        try:
            self.stats.drained_at_start = self._drain_queued()
            start = time.monotonic_ns()
            self._t0 = start / 1e9
            self._last_status = start
            k = 0
            if self.episodes is not None:
                self._begin_episode()
            scheduled = time.monotonic_ns()
            self._rebase = False
            while True:
                if cfg.cycles is not None and self.stats.cycles >= cfg.cycles:
                    break
                if cfg.duration is not None and (scheduled - start) / 1e9 >= cfg.duration:
                    break
                if self._stop_request is not None:
                    self.exit_code = self._stop_request
                    break
                if cfg.after_goal is not None and "cycles_to_path" in self.outcome:
                    if self.stats.active_cycles - self.outcome["cycles_to_path"] >= round(
                        cfg.after_goal / cfg.period
                    ):
                        break
                if self.state is LoopState.FAULT:
                    break
                if realtime:
                    self._sleep_until(scheduled)
                    now = time.monotonic_ns()
                    self.stats.period_errors_ms.append((now - scheduled) / 1e6)
                    deadline = scheduled + int(period_ns * cfg.deadline_fraction)
                else:
                    now = time.monotonic_ns()
                    deadline = now + int(cfg.lockstep_timeout * 1e9)
                self.cycle(k, now, deadline)
                k += 1
                if self._rebase:
                    self._rebase = False
                    scheduled = time.monotonic_ns()  # the next cycle at once, then on period
                if cfg.status_interval > 0 and now - self._last_status > cfg.status_interval * 1e9:
                    self._last_status = now
                    self.log(self.status_line(now - start))
                scheduled += period_ns
                if realtime:
                    late = time.monotonic_ns() - scheduled
                    if late > 0:
                        missed = late // period_ns + 1
                        self.stats.overruns += 1
                        self.stats.skipped_cycles += int(missed)
                        scheduled += int(missed) * period_ns
                        k += int(missed)
                        t = time.monotonic()
                        if t - self._last_warn > cfg.warn_interval:
                            self._last_warn = t
                            self.log(
                                f"overrun: cycle {k} late by {late / 1e6:.2f} ms "
                                f"({self.stats.overruns} so far)"
                            )
        except Exception as exc:
            # An error no rule foresaw (a policy raising TypeError, a full disk under the
            # recorder, a bug): FAULT, the stop command below, then the error goes on to the
            # caller with the summary telling how the run ended.
            self._fault(f"unexpected error: {type(exc).__name__}: {exc}")
            raise
        finally:
            if self.state is not LoopState.FAULT:
                self.state = LoopState.STOPPED
            self._stopping = True
            self.stop_sent = self.send_stop()
            if not self.stop_sent and self.state is LoopState.FAULT:
                # The bus is gone (or refuses our command): only the node's own watchdog can
                # stop the actuator now.
                self.exit_code = ExitCode.LINK_LOST
                self.log("the stop command could not be sent: the bus is gone")
            if notifier is not None:
                notifier.stop(timeout=1.0)
            gc.unfreeze()
        return self.summary()

    def _drain_queued(self, limit_s: float = 1.0) -> int:
        """Before the first Sync, consume the frames queued since the bus was opened: on a
        busy bus (2,000 frames/s) the 0.1-0.3 s of start-up leave hundreds, and python-can's
        slcan reader (about 0.1 ms a frame) would make the first cycles' answers late until
        it caught up (FAULT after 3). They are recorded and heartbeats checked, as in any
        cycle; none is used as a measurement. Bounded by ``limit_s``; a read error is left
        to the first cycle."""
        end = time.monotonic_ns() + int(limit_s * 1e9)
        n = 0
        while time.monotonic_ns() < end:
            if self.config.reader == "direct":
                try:
                    msg = self.bus.recv(timeout=0.002)
                except (can.CanError, OSError, ValueError, IndexError):
                    return n
            else:
                try:
                    msg = self._queue.get(timeout=0.002)
                except queue.Empty:
                    return n
            if msg is None or msg.is_error_frame:
                return n
            n += 1
            if self.recorder is not None:
                self.recorder.can_frame(msg, rx=True)
            if msg.arbitration_id != self.meas_id:
                self._take(msg)
        return n

    @staticmethod
    def _sleep_until(target_ns: int) -> None:
        """Sleep to ``target_ns`` on an absolute deadline: coarse sleep, then a short spin."""
        while True:
            left = target_ns - time.monotonic_ns()
            if left <= 0:
                return
            if left > 300_000:
                time.sleep((left - 200_000) / 1e9)

    def status_line(self, elapsed_ns: int) -> str:
        """One progress line: where the run is, the state, and the counters."""
        s = self.stats
        parts = [f"{self.task.name} {self.state.value}", f"cycle {s.cycles}"]
        parts.append(f"{elapsed_ns / 1e9:.1f} s")
        if self._last_pstate is not None:
            parts.append(
                " ".join(
                    f"{n}={v:+.3f}"
                    for n, v in zip(self.task.state_names, self._last_pstate, strict=True)
                )
            )
        for key, value in sorted(self.outcome.items()):
            parts.append(f"{key} {value:g}" if isinstance(value, float) else f"{key} {value}")
        parts.append(f"overruns {s.overruns} stale {s.missing} crc {self.rx.counts['bad_crc']}")
        return " | ".join(parts)

    def summary(self) -> dict[str, Any]:
        s = self.stats
        return {
            "task": self.task.name,
            "mode": self.config.mode,
            "period": self.config.period,
            "state": self.state.value,
            "exit_code": int(self.exit_code),
            "fault_reason": s.fault_reason,
            "cycles": s.cycles,
            "active_cycles": s.active_cycles,
            "overruns": s.overruns,
            "skipped_cycles": s.skipped_cycles,
            "period_error_ms": _percentiles(s.period_errors_ms),
            "latency_ms": _percentiles(s.latencies_ms),
            "crc_errors": self.rx.counts[E2EStatus.BAD_CRC.value],
            "sync_errors": self.rx.counts[E2EStatus.WRONG_SYNC.value],
            "repeated_frames": self.rx.counts[E2EStatus.REPEATED.value],
            "lost_frames": self.rx.lost,
            "stale_cycles": s.missing,
            "e_stops": s.e_stops,
            "stop_sent": self.stop_sent,
            "send_errors": s.send_errors,
            "heartbeats": s.heartbeats,
            "foreign_frames": s.foreign_frames,
            "drained_at_start": s.drained_at_start,
            "node_faults": s.node_faults,
            "node_reboots": s.node_reboots,
            "garbage_lines": s.garbage_lines,
            "malformed_frames": self.rx.counts[E2EStatus.WRONG_LENGTH.value],
            "out_of_order_frames": s.out_of_order,
            "read_errors": s.read_errors,
            "outcome": dict(self.outcome),
        }


def install_signal_handlers(controller: Controller) -> None:
    """SIGINT and SIGTERM stop the loop after the current cycle; the stop command is sent."""
    import signal

    def handler(signum: int, frame: Any) -> None:
        controller.request_stop(
            ExitCode.TERMINATED if signum == signal.SIGTERM else ExitCode.INTERRUPTED
        )

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
