"""A fault-injecting proxy between two python-can buses.

:class:`FaultProxy` forwards every frame it receives on bus ``a`` to bus ``b`` and every frame
received on ``b`` to ``a``, one thread per direction, and on the way applies the faults of that
direction's :class:`FaultSettings`: dropped frames (at a rate, or in bursts), added latency,
duplicated frames, reordered frames (one frame held back and sent after the next one), and
flipped data bits. Decisions come from one seeded generator per direction, so a run with the
same frames in the same order gets the same faults. Every decision is counted
(:attr:`FaultProxy.counters`) and, with ``keep_log``, logged frame by frame
(:attr:`FaultProxy.log`), so a test can tell exactly which frames were dropped or damaged.

The usual wiring puts the node and the controller on two separate ``virtual`` channels::

    node_bus = can.Bus(interface="virtual", channel="node")
    ctl_bus = can.Bus(interface="virtual", channel="ctl")
    proxy = FaultProxy(
        can.Bus(interface="virtual", channel="node"),   # side a: the node's channel
        can.Bus(interface="virtual", channel="ctl"),    # side b: the controller's channel
        a_to_b=FaultSettings(drop=0.1, ids={0x180}),     # drop 10% of the encoder frames
        seed=1,
    )
    with proxy:
        ...  # run the node on node_bus and the controller on ctl_bus

``firmware-sim proxy`` (:mod:`firmware_sim.proxy_cli`) runs the same between any two python-can
channels (docs/safety.md).
"""

from __future__ import annotations

import collections
import dataclasses
import heapq
import itertools
import random
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import can

__all__ = ["DIRECTIONS", "FaultEvent", "FaultProxy", "FaultSettings", "parse_settings"]

#: The two directions, as used in :attr:`FaultProxy.counters` and :class:`FaultEvent`.
DIRECTIONS = ("a_to_b", "b_to_a")

_COUNTER_KEYS = (
    "received",  # frames taken off the source bus
    "forwarded",  # frames put on the other bus (duplicates included)
    "dropped",  # dropped at the drop rate
    "burst_dropped",  # dropped inside a burst
    "delayed",  # held back by the added latency
    "duplicated",  # extra copies sent
    "reordered",  # frames held back and sent after the next frame
    "hold_expired",  # held frames sent because no next frame came in time
    "flipped",  # frames with flipped data bits
    "send_errors",  # the destination bus refused a frame
    "recv_errors",  # the source bus raised on recv
)


@dataclass
class FaultSettings:
    """The faults of one direction. Rates are probabilities per frame (0..1).

    ``ids`` limits the faults to frames with these arbitration ids (None: every frame);
    other frames pass untouched. ``skip`` lets that many matching frames pass untouched
    first, so a fault can start at a known frame of a run.
    """

    drop: float = 0.0  # drop a frame
    burst_rate: float = 0.0  # start a burst of `burst_length` dropped frames
    burst_length: int = 0
    latency: float = 0.0  # seconds added to a frame
    latency_rate: float = 1.0  # the fraction of frames that get the latency
    delay_every: int = 0  # give the latency to every Nth faulty frame only (0: by latency_rate)
    duplicate: float = 0.0  # send a frame twice
    reorder: float = 0.0  # hold a frame and send it after the next one (a swap)
    hold_timeout: float = 0.2  # a held frame goes out after this long without a next frame
    flip: float = 0.0  # flip `flip_bits` random data bits of a frame
    flip_bits: int = 1
    flip_every: int = 0  # also flip every Nth faulty frame (0: never), deterministic
    ids: frozenset[int] | None = None
    skip: int = 0

    def __post_init__(self) -> None:
        for name in ("drop", "burst_rate", "latency_rate", "duplicate", "reorder", "flip"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
        for name in ("latency", "hold_timeout"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0 s, got {getattr(self, name)}")
        if self.burst_length < 0 or self.skip < 0:
            raise ValueError("burst_length and skip must be >= 0")
        for name in ("flip_every", "delay_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 1 <= self.flip_bits <= 64:
            raise ValueError(f"flip_bits must be 1..64, got {self.flip_bits}")
        if self.ids is not None:
            self.ids = frozenset(int(i) for i in self.ids)

    def matches(self, msg: can.Message) -> bool:
        return self.ids is None or msg.arbitration_id in self.ids


@dataclass(frozen=True)
class FaultEvent:
    """What the proxy did with one frame: ``actions`` is a tuple of ``"dropped"``,
    ``"burst_dropped"``, ``"delayed"``, ``"duplicated"``, ``"reordered"``, ``"flipped"``
    (empty: forwarded untouched). ``data`` is what the source sent, ``sent`` what went out
    (None when dropped)."""

    direction: str
    seq: int  # the frame's number in its direction, from 0
    time: float  # time.monotonic() when it was received
    arbitration_id: int
    data: bytes
    sent: bytes | None
    actions: tuple[str, ...]


class _Direction:
    """One direction's forwarding thread: recv, decide, schedule, send."""

    def __init__(
        self,
        name: str,
        src: can.BusABC,
        dst: can.BusABC,
        settings: FaultSettings,
        rng: random.Random,
        proxy: FaultProxy,
    ) -> None:
        self.name = name
        self.src, self.dst = src, dst
        self.settings = settings
        self.rng = rng
        self.proxy = proxy
        self.counters = dict.fromkeys(_COUNTER_KEYS, 0)
        self._matched = 0
        self._burst_left = 0
        self._seq = itertools.count()
        self._order = itertools.count()
        # (due time, order, frame): frames waiting for their latency to pass
        self._due: list[tuple[float, int, can.Message]] = []
        self._held: can.Message | None = None
        self._held_due = 0.0
        self.thread = threading.Thread(target=self._run, name=f"fault-proxy {name}", daemon=True)

    # ------------------------------------------------------------------ decisions
    def _decide(self, msg: can.Message, now: float) -> None:
        s = self.settings
        data = bytes(msg.data)
        actions: list[str] = []
        out: list[can.Message] = []
        if s.matches(msg) and not msg.is_error_frame:
            self._matched += 1
        faulty = s.matches(msg) and not msg.is_error_frame and self._matched > s.skip
        if faulty and self._burst_left > 0:
            self._burst_left -= 1
            actions.append("burst_dropped")
        elif (
            faulty and s.burst_length > 0 and s.burst_rate > 0 and self.rng.random() < s.burst_rate
        ):
            self._burst_left = s.burst_length - 1
            actions.append("burst_dropped")
        elif faulty and s.drop > 0 and self.rng.random() < s.drop:
            actions.append("dropped")
        if actions:
            self._count(actions)
            self._log(msg, data, None, actions, now)
            self._release_held(now)  # a dropped frame still counts as "the next frame"
            return
        fwd = _copy(msg)
        every = s.flip_every > 0 and (self._matched - s.skip) % s.flip_every == 0
        if faulty and len(data) > 0 and (every or (s.flip > 0 and self.rng.random() < s.flip)):
            flipped = bytearray(data)
            n_bits = min(s.flip_bits, 8 * len(data))
            for bit in self.rng.sample(range(8 * len(data)), n_bits):
                flipped[bit // 8] ^= 1 << (bit % 8)
            fwd.data = flipped
            actions.append("flipped")
        due = now
        if faulty and s.latency > 0 and self._late():
            due = now + s.latency
            actions.append("delayed")
        out.append(fwd)
        if faulty and s.duplicate > 0 and self.rng.random() < s.duplicate:
            out.append(_copy(fwd))
            actions.append("duplicated")
        hold = (
            faulty
            and self._held is None
            and s.reorder > 0
            and "delayed" not in actions
            and self.rng.random() < s.reorder
        )
        self._count(actions)
        if hold:
            self.counters["reordered"] += 1
            actions.append("reordered")
            self._log(msg, data, bytes(fwd.data), actions, now)
            self._held, self._held_due = out[0], now + s.hold_timeout
            for extra in out[1:]:
                self._schedule(due, extra)
            return
        self._log(msg, data, bytes(fwd.data), actions, now)
        for frame in out:
            self._schedule(due, frame)
        self._release_held(now)

    def _late(self) -> bool:
        """Whether this faulty frame gets the latency: every Nth (``delay_every``), or at
        ``latency_rate``."""
        s = self.settings
        if s.delay_every > 0:
            return (self._matched - s.skip) % s.delay_every == 0
        return s.latency_rate >= 1 or self.rng.random() < s.latency_rate

    def _count(self, actions: Iterable[str]) -> None:
        for a in actions:
            self.counters[a] += 1

    def _log(
        self, msg: can.Message, data: bytes, sent: bytes | None, actions: list[str], now: float
    ) -> None:
        seq = next(self._seq)
        if self.proxy.keep_log:
            self.proxy.log.append(
                FaultEvent(self.name, seq, now, msg.arbitration_id, data, sent, tuple(actions))
            )

    def _schedule(self, due: float, frame: can.Message) -> None:
        heapq.heappush(self._due, (due, next(self._order), frame))

    def _release_held(self, now: float, *, expired: bool = False) -> None:
        if self._held is not None:
            held, self._held = self._held, None
            if expired:
                self.counters["hold_expired"] += 1
            self._schedule(now, held)

    # ------------------------------------------------------------------ the thread
    def _send_due(self, now: float) -> None:
        while self._due and self._due[0][0] <= now:
            _, _, frame = heapq.heappop(self._due)
            try:
                self.dst.send(frame, timeout=0.05)
                self.counters["forwarded"] += 1
            except can.CanError:
                self.counters["send_errors"] += 1

    def _run(self) -> None:
        stop = self.proxy._stop
        while not stop.is_set():  # bounded by stop()
            now = time.monotonic()
            if self._held is not None and now >= self._held_due:
                self._release_held(now, expired=True)
            self._send_due(now)
            wait = 0.005
            if self._due:
                wait = min(wait, max(0.0, self._due[0][0] - time.monotonic()))
            try:
                msg = self.src.recv(timeout=wait) if wait > 0 else None
            except (can.CanError, OSError, ValueError):
                self.counters["recv_errors"] += 1
                stop.wait(0.01)
                continue
            if msg is None:
                continue
            self.counters["received"] += 1
            with self.proxy._lock:
                self._decide(msg, time.monotonic())
        # Frames still scheduled or held when stopped are not sent.


def _copy(msg: can.Message) -> can.Message:
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        dlc=msg.dlc,
        data=bytes(msg.data),
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
    )


class FaultProxy:
    """Forwards frames between buses ``a`` and ``b`` (both ways, one thread each), injecting
    the faults of ``a_to_b`` and ``b_to_a``. ``seed`` makes the decisions repeatable.

    ``start()`` / ``stop()`` (or a ``with`` block) run it; the buses stay the caller's to
    shut down unless ``own_buses``. ``set(direction, settings)`` changes a direction's
    faults while running. ``counters`` is a dict per direction (see ``_COUNTER_KEYS``).
    """

    def __init__(
        self,
        a: can.BusABC,
        b: can.BusABC,
        *,
        a_to_b: FaultSettings | None = None,
        b_to_a: FaultSettings | None = None,
        seed: int = 0,
        keep_log: bool = True,
        log_size: int = 100_000,
        own_buses: bool = False,
    ) -> None:
        self.a, self.b = a, b
        self.keep_log = keep_log
        self.log: collections.deque[FaultEvent] = collections.deque(maxlen=log_size)
        self.own_buses = own_buses
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._dirs = {
            "a_to_b": _Direction(
                "a_to_b", a, b, a_to_b or FaultSettings(), random.Random(seed * 2 + 0), self
            ),
            "b_to_a": _Direction(
                "b_to_a", b, a, b_to_a or FaultSettings(), random.Random(seed * 2 + 1), self
            ),
        }
        self._started = False

    def start(self) -> FaultProxy:
        if not self._started:
            self._started = True
            for d in self._dirs.values():
                d.thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop both threads (frames still held or delayed are not sent)."""
        self._stop.set()
        for d in self._dirs.values():
            if d.thread.is_alive():
                d.thread.join(timeout)
        if self.own_buses:
            for bus in (self.a, self.b):
                bus.shutdown()

    def set(self, direction: str, settings: FaultSettings) -> None:
        """Change the faults of ``direction`` ("a_to_b" or "b_to_a") from now on (``skip``
        counts again from here; a burst in progress ends)."""
        d = self._dirs[direction]
        with self._lock:
            d.settings = settings
            d._matched = 0
            d._burst_left = 0

    def burst(self, direction: str, n: int) -> None:
        """Drop the next ``n`` frames of ``direction`` that its settings' ``ids`` match."""
        d = self._dirs[direction]
        with self._lock:
            d._burst_left = int(n)

    @property
    def counters(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {name: dict(d.counters) for name, d in self._dirs.items()}

    def events(
        self, direction: str | None = None, ids: Iterable[int] | None = None
    ) -> list[FaultEvent]:
        """The logged frames, optionally of one direction and some ids, in order."""
        wanted = None if ids is None else set(ids)
        with self._lock:
            return [
                e
                for e in self.log
                if (direction is None or e.direction == direction)
                and (wanted is None or e.arbitration_id in wanted)
            ]

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


_FIELDS = {f.name: f for f in dataclasses.fields(FaultSettings)}


def parse_settings(text: str) -> FaultSettings:
    """``"drop=0.1,latency=0.02,ids=0x180+0x700"`` -> FaultSettings (the CLI's syntax):
    comma-separated ``name=value``; ``ids`` is a ``+``-separated list of ids (hex with 0x)."""
    values: dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in _FIELDS:
            raise ValueError(
                f"bad fault setting {part!r}; use name=value with names {', '.join(_FIELDS)}"
            )
        try:
            if name == "ids":
                values[name] = frozenset(int(v, 0) for v in value.split("+") if v)
            elif name in ("burst_length", "flip_bits", "flip_every", "delay_every", "skip"):
                values[name] = int(value)
            else:
                values[name] = float(value)
        except ValueError:
            raise ValueError(f"bad value in fault setting {part!r}") from None
    return FaultSettings(**values)
