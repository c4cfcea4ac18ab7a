"""What the emulated node counts and measures (:class:`NodeStats`, the ``stats`` of
``firmware-sim serve``'s stop line), and the faults a SimControl injects into its answers
(:class:`Injection`)."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ANSWER_SAMPLES", "Injection", "NodeStats"]

ANSWER_SAMPLES = 4096  # answer times kept for the percentiles (the latest ones)


@dataclass
class Injection:
    """Faults injected through SimControl."""

    drop: float = 0.0
    corrupt: float = 0.0
    delay: float = 0.0
    silent: bool = False

    @property
    def active(self) -> bool:
        return self.drop > 0 or self.corrupt > 0 or self.delay > 0 or self.silent


@dataclass
class NodeStats:
    syncs: int = 0
    answers: int = 0
    commands_ok: int = 0
    bad_crc: int = 0
    stale_sync: int = 0
    repeated: int = 0
    wrong_length: int = 0
    unknown_frames: int = 0
    other_frames: int = 0
    watchdog_trips: int = 0
    heartbeats: int = 0
    resets: int = 0
    dropped_injected: int = 0
    corrupted_injected: int = 0
    sim_controls: int = 0
    reboots: int = 0
    repeated_syncs: int = 0
    extra: dict[str, int] = field(default_factory=dict)
    # Answer time in the node: from the Sync's arrival (``msg.timestamp``: for the SLCAN pty
    # the moment its bytes were read) to the answer's write, over the latest ANSWER_SAMPLES
    # answers (the percentiles are refreshed by :meth:`summarize`, which serve() calls).
    answer_us_p50: float = 0.0
    answer_us_p99: float = 0.0
    answer_us_max: float = 0.0
    # The most plant time integrated between a Sync's arrival and its answer (us): realtime,
    # the remainder since the last tick; lockstep, a period when the Sync advanced it.
    sync_integrated_us_max: float = 0.0
    # lockstep: periods integrated at the cycle's command (ahead of the Sync), at the Sync,
    # and early advances undone (a second command or a SimControl came first)
    advanced_at_command: int = 0
    advanced_at_sync: int = 0
    ahead_undone: int = 0
    # Starts set by hand (the hands of ``--hands`` or :meth:`NodeFirmware.set_by_hand`), not
    # by SimControl: how many, and the latest ones (plant states, oldest first).
    by_hand: int = 0
    by_hand_starts: list[list[float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._answer_us: collections.deque[float] = collections.deque(maxlen=ANSWER_SAMPLES)
        self._integrated_us: collections.deque[float] = collections.deque(maxlen=ANSWER_SAMPLES)

    def count(self, key: str) -> None:
        """One more of ``extra[key]`` (the rare events: encode and send errors, ...)."""
        self.extra[key] = self.extra.get(key, 0) + 1

    def record_answer(self, us: float, integrated_us: float) -> None:
        self._answer_us.append(us)
        self._integrated_us.append(integrated_us)
        if us > self.answer_us_max:
            self.answer_us_max = us
        if integrated_us > self.sync_integrated_us_max:
            self.sync_integrated_us_max = integrated_us

    def answer_times_us(self) -> list[float]:
        """The answer times kept (the latest ANSWER_SAMPLES), oldest first."""
        return list(self._answer_us)

    def integrated_times_us(self) -> list[float]:
        """The plant time integrated between each of those Syncs and its answer (us)."""
        return list(self._integrated_us)

    def summarize(self) -> NodeStats:
        """Refresh ``answer_us_p50`` and ``answer_us_p99`` from the answer times kept."""
        if self._answer_us:
            a = np.asarray(self._answer_us, dtype=np.float64)
            self.answer_us_p50 = float(np.percentile(a, 50))
            self.answer_us_p99 = float(np.percentile(a, 99))
        return self
