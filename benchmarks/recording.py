"""The cost of :meth:`hil.recording.RunRecorder.cycle` in the 20 Hz loop (docs/recording.md).

    python -m benchmarks.recording [--cycles 2000] [--rrd-batch 200] [--fsync-interval S]

Records ``--cycles`` cart-pole cycles into a temporary folder (removed after) and prints one
JSON object: the microseconds per ``cycle()`` and per cycle's three ``can_frame()`` calls,
warm-up and close times, rrd bytes per cycle, and the resident memory's growth. It writes
nothing into docs/RESULTS.md; docs/recording.md quotes its figures.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can

from hil.recording import RunRecorder


def bench(
    n: int = 2000, *, rrd_batch: int = 200, fsync_interval: float | None = None
) -> dict[str, Any]:
    """Microseconds per ``cycle()`` (median, mean, p99, max) for cartpole: 4 state values,
    2 measured signals and the action, with the 3 frames of a cycle recorded before it (their
    ``can_frame`` calls are timed apart), and the process's resident memory (VmRSS) after
    warm-up and before close: rerun keeps memory per chunk sent, so its growth depends on
    ``rrd_batch`` (``--cycles 72000`` is one hour at 20 Hz). The run goes to a temporary
    folder, removed after."""
    import shutil
    import statistics
    from array import array

    def rss_mb() -> float | None:
        try:
            with open("/proc/self/status", encoding="ascii") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) / 1024
        except OSError:
            pass
        return None

    root = Path(tempfile.mkdtemp(prefix="crpi-hil-bench-"))
    try:
        from hil.tasks import CARTPOLE

        rec = RunRecorder(
            root / "run",
            CARTPOLE.name,
            CARTPOLE.state_names,
            CARTPOLE.measured_signals,
            rrd_batch=rrd_batch,
            fsync_interval=fsync_interval,
        )
        t = time.perf_counter()
        rec.warm_up()
        warm_up_s = time.perf_counter() - t
        rss_start = rss_mb()
        sync = can.Message(arbitration_id=0x080, data=[0], is_extended_id=False)
        enc = can.Message(arbitration_id=0x180, data=bytes(8), is_extended_id=False)
        cmd = can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False)
        # Preallocated, so the timings themselves do not add to the RSS growth measured.
        frame_us = array("d", bytes(8 * n))
        cycle_us = array("d", bytes(8 * n))
        for i in range(n):
            a = time.perf_counter()
            rec.can_frame(sync, rx=False)
            enc.timestamp = time.time()
            rec.can_frame(enc, rx=True)
            rec.can_frame(cmd, rx=False)
            b = time.perf_counter()
            measured = {"cart_position": 0.01 * i, "pole_angle": 0.02}
            rec.cycle(i, i * 0.05, (0.01 * i, 0.1, 0.02, 0.3), measured, i % 3)
            c = time.perf_counter()
            frame_us[i] = (b - a) * 1e6
            cycle_us[i] = (c - b) * 1e6
            time.sleep(0.001)
        rss_end = rss_mb()
        t = time.perf_counter()
        rec.close({"bench_cycles": n})
        close_s = time.perf_counter() - t
        rrd_bytes = rec.paths["rrd"].stat().st_size
    finally:
        shutil.rmtree(root, ignore_errors=True)

    def q(xs: Sequence[float], p: float) -> float:
        return sorted(xs)[min(len(xs) - 1, int(p * len(xs)))]

    return {
        "cycles": n,
        "rrd_batch": rrd_batch,
        "fsync_interval": fsync_interval,
        "cycle_us": {
            "median": round(statistics.median(cycle_us), 1),
            "mean": round(statistics.fmean(cycle_us), 1),
            "p99": round(q(cycle_us, 0.99), 1),
            "max": round(max(cycle_us), 1),
        },
        "can_frame_x3_us": {
            "median": round(statistics.median(frame_us), 1),
            "p99": round(q(frame_us, 0.99), 1),
        },
        "warm_up_s": round(warm_up_s, 4),
        "close_s": round(close_s, 4),
        "rrd_bytes_per_cycle": round(rrd_bytes / n, 1),
        "rss_mb_after_warm_up": None if rss_start is None else round(rss_start, 1),
        "rss_growth_mb": (
            None if rss_start is None or rss_end is None else round(rss_end - rss_start, 2)
        ),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.recording", description="measure the cost of RunRecorder.cycle()"
    )
    parser.add_argument(
        "--cycles", type=int, default=2000, help="cycles to record (72000: an hour at 20 Hz)"
    )
    parser.add_argument("--rrd-batch", type=int, default=200, help="RunRecorder's rrd_batch")
    parser.add_argument(
        "--fsync-interval", type=float, default=None, help="RunRecorder's fsync_interval (s)"
    )
    args = parser.parse_args(argv)
    result = bench(args.cycles, rrd_batch=args.rrd_batch, fsync_interval=args.fsync_interval)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover - a measurement, not a test
    raise SystemExit(main())
