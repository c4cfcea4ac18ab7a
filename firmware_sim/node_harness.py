"""What the emulator does to its node beyond the device firmware: the SimControl frames of
the test harness and the trainer (resets, seed, fault injection, reboot, line noise) and the
plant set by hand (the person of ``--hands``, or a test's scripted operator).

:class:`NodeHarness` is the base of :class:`firmware_sim.node.NodeFirmware`; the firmware's
own work (Sync, commands, watchdog, heartbeat, the serve loop) is in that module.
"""

from __future__ import annotations

import math
import queue
import time
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from firmware_sim.hands import KEPT_STARTS, Hands
from firmware_sim.node_stats import Injection, NodeStats
from hil.protocol import (
    Codec,
    E2EReceiver,
    E2ESender,
    FaultBits,
    NodeState,
    ProtocolError,
    SimCommand,
)
from hil.tasks import Task

if TYPE_CHECKING:
    from firmware_sim.plants import NodePlant

__all__ = ["NodeHarness"]


class NodeHarness:
    """SimControl and the hands on the plant, for :class:`~firmware_sim.node.NodeFirmware`
    (which sets every attribute declared here and implements the methods that raise
    NotImplementedError)."""

    bus: can.BusABC
    kind: str
    task: Task
    node_id: int
    codec: Codec
    rng: np.random.Generator
    adapter: NodePlant
    sender: E2ESender
    cmd_rx: E2EReceiver
    state: NodeState
    faults: int
    injection: Injection
    stats: NodeStats
    hands: Hands | None
    last_sync: int | None
    _last_sync_time: float
    _fresh: bool
    _missed: int
    _plant_time: float
    _staged: dict[str, float]
    _by_hand: queue.SimpleQueue[np.ndarray]

    def _undo_ahead(self) -> None:
        raise NotImplementedError

    def _send_heartbeat(self) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ SimControl
    def _on_sim_control(self, msg: can.Message) -> None:
        try:
            _, v = self.codec.decode(msg)
        except ProtocolError:
            self.stats.wrong_length += 1
            return
        target = int(v.get("target_node", 0))
        if target not in (0, self.node_id):
            return
        self.stats.sim_controls += 1
        self._undo_ahead()  # as if the period were still to be integrated at the next Sync
        cmd = int(v["command"])
        if self.hands is not None and cmd in (SimCommand.RESET_RANDOM, SimCommand.RESET_TO_STATE):
            self.hands.let_go()  # the test or trainer sets the plant, not the person
        if cmd == SimCommand.RESET_RANDOM:
            self._reset(self.task.initial_state(self.rng))
        elif cmd == SimCommand.CLEAR_FAULTS:
            self._clear_faults()
        elif cmd == SimCommand.STAGE_STATE_01:
            self._staged = {"state_0": v["state_0"], "state_1": v["state_1"]}
        elif cmd == SimCommand.RESET_TO_STATE:
            st = [
                self._staged.get("state_0", 0.0),
                self._staged.get("state_1", 0.0),
                v["state_2"],
                v["state_3"],
            ]
            n = len(self.task.plant_state_names)
            self._reset(np.asarray(st[:n], dtype=np.float64))
        elif cmd == SimCommand.SEED:
            self.rng = np.random.default_rng(int(v["seed"]))
            self.adapter.rng = self.rng
            self.adapter.make()
            if self.hands is not None:
                self.hands.reseed(int(v["seed"]))
        elif cmd == SimCommand.FAULTS:
            self.injection = Injection(
                drop=float(v["drop_percent"]) / 100.0,
                corrupt=float(v["corrupt_percent"]) / 100.0,
                delay=float(v["delay_ms"]) / 1000.0,
                silent=bool(v["silent"]),
            )
            self.faults |= FaultBits.INJECTION
        elif cmd == SimCommand.CLEAR_FAULT_INJECTION:
            self.injection = Injection()
            self.faults &= ~FaultBits.INJECTION
        elif cmd == SimCommand.REBOOT:
            self.reboot()
        elif cmd == SimCommand.LINE_NOISE:
            set_noise = getattr(self.bus, "set_line_noise", None)
            if set_noise is None:
                self.stats.count("line_noise_unsupported")
            else:
                set_noise(float(v["garbage_percent"]) / 100.0, int(self.rng.integers(2**32)))

    def reboot(self) -> None:
        """Restart the firmware (SimControl 7): what lives in its RAM is lost. The actuator
        goes to zero, the alive counter starts again at 0, the last command and Sync and the
        latched faults are forgotten, and the node passes BOOT (one Heartbeat) to READY as at
        power-up. The plant, being physics, goes on; fault injection (the test harness's,
        not the firmware's) stays."""
        self.stats.reboots += 1
        self._undo_ahead()
        self.adapter.zero()
        self.sender.reset()
        self.cmd_rx.reset()
        self.last_sync = None
        self._last_sync_time = -math.inf
        self._missed = 0
        self.faults &= FaultBits.INJECTION
        self.state = NodeState.BOOT
        self._send_heartbeat()
        self.state = NodeState.READY
        self._send_heartbeat()

    def _reset(self, state: np.ndarray) -> None:
        self.adapter.reset(state)
        self._fresh = True
        self._missed = 0
        self.stats.resets += 1
        self._clear_faults()
        self._plant_time = time.monotonic()

    def _clear_faults(self) -> None:
        self.faults &= FaultBits.INJECTION
        self.adapter.zero()
        self.state = NodeState.READY
        self._missed = 0

    # ------------------------------------------------------------------ by hand
    def set_by_hand(self, state: Any) -> None:
        """Put the plant at ``state`` (the plant's state, ``Task.plant_state_names``) by
        hand, as a person at the rig does: no frame on the bus, no fault cleared. Safe from
        another thread (a test's scripted operator): the serve loop applies it at its next
        tick (within ``IDLE_WAIT``); ``stats.by_hand`` counts it then. In lockstep the next
        Sync samples that state."""
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        n = len(self.task.plant_state_names)
        if s.shape != (n,) or not np.all(np.isfinite(s)):
            raise ValueError(
                f"a {self.kind} state is {n} finite numbers "
                f"({', '.join(self.task.plant_state_names)}), got {state!r}"
            )
        self._by_hand.put(s)

    def _hands_tick(self) -> None:
        """Between frames: a state a scripted operator set, or (realtime) the hands' start
        once the plant has been at rest for their moment."""
        while not self._by_hand.empty():
            try:
                state = self._by_hand.get_nowait()
            except queue.Empty:
                break
            if self.hands is not None:
                self.hands.let_go()  # someone else set the rig
            self._place(state)
        if self.hands is not None and self.hands.due_at_tick(time.monotonic()):
            self._place(self.hands.start())

    def _hands_at_sync(self, now: float) -> None:
        """At a Sync, before its answer: the host's loop runs, so the hands let go of a plant
        they hold; in lockstep, the start is set here when the period at rest has passed."""
        assert self.hands is not None
        if self.hands.holding:
            self.hands.release()
        elif self.hands.due_at_sync(now):
            self._place(self.hands.start(), at_sync=True)
            self.hands.release()

    def _place(self, state: np.ndarray, *, at_sync: bool = False) -> None:
        """Set the plant's state by hand. Between Syncs (``at_sync`` False) this is what a
        SimControl reset does to the plant (the period integrated early is undone first, and
        in lockstep the next Sync samples the state); at a Sync the Sync's period is already
        done and its answer samples the state. The actuator is at zero until the next
        command (as the plant's reset leaves it: the hands act only while no enabled command
        comes); faults, the watchdog and the lifecycle state are the firmware's and stay."""
        if not at_sync:
            self._undo_ahead()
            self._fresh = True
        try:
            self.adapter.reset(state)
        except ValueError:  # a state the plant cannot take (a cart beyond the track ends)
            self.stats.count("by_hand_refused")
            return
        self._plant_time = time.monotonic()
        self.stats.by_hand += 1
        self.stats.by_hand_starts.append([float(v) for v in state])
        del self.stats.by_hand_starts[:-KEPT_STARTS]
