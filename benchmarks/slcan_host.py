"""CPU per received frame: the ``fast_slcan`` host against python-can's ``slcan``, side by side.

    python -m benchmarks.slcan_host [--frames 20000] [--rounds 3] [--no-write]

A child process writes 8-byte frame lines (``t3xx8...``, as a busy bus delivers them) into the
master side of a pty as fast as the host reads them; this process opens the slave with one
host and ``recv()``s every frame. The figure is this process's CPU time (user + system) per
frame; the rounds alternate (python-can, fast, python-can, fast, ...) so that both see the
same machine, and the medians and their ratio are reported. Prints one JSON object and
writes its table to docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import select
import statistics
import time
import tty
from typing import Any

import can

from benchmarks._report import emit, machine, update_section, write_json

LINE = b"t3018" + b"0123456789ABCDEF" + b"\r"


def _writer(master: int, n: int, rate: float, go: Any) -> None:  # pragma: no cover - a child
    go.wait()
    t0 = time.monotonic()
    sent = 0
    while sent < n:
        due = n if rate <= 0 else min(n, int((time.monotonic() - t0) * rate) + 1)
        view = memoryview(LINE * (due - sent))
        sent = due
        while view:
            select.select([], [master], [], 1.0)
            try:
                view = view[os.write(master, view[:65536]) :]
            except BlockingIOError:
                continue
        if rate > 0:
            time.sleep(0.001)  # a USB-CAN adapter delivers its frames once per USB frame


def one_round(interface: str, n: int, rate: float = 0.0) -> dict[str, float]:
    master, slave = os.openpty()
    tty.setraw(slave)
    bus = can.Bus(interface=interface, channel=os.ttyname(slave), sleep_after_open=0)
    while select.select([master], [], [], 0)[0]:
        os.read(master, 4096)  # the host's O
    go = mp.Event()
    proc = mp.Process(target=_writer, args=(master, n, rate, go), daemon=True)
    proc.start()
    try:
        got = 0
        c0 = time.process_time()
        t0 = time.perf_counter()
        go.set()
        while got < n:
            msg = bus.recv(timeout=2.0)
            if msg is None:
                raise TimeoutError(f"{interface}: {got} of {n} frames")
            got += 1
        cpu = time.process_time() - c0
        wall = time.perf_counter() - t0
    finally:
        proc.join(10)
        bus.shutdown()
        os.close(master)
        os.close(slave)
    return {"cpu_us_per_frame": cpu / n * 1e6, "frames_per_s": n / wall}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20_000, help="frames per round")
    ap.add_argument("--rounds", type=int, default=3, help="rounds per host (alternating)")
    ap.add_argument(
        "--rate",
        type=float,
        default=4000.0,
        help="frames/s of the paced runs (a busy bus; the flood runs write as fast as read)",
    )
    ap.add_argument("--no-write", action="store_true", help="do not touch docs/ or results/")
    args = ap.parse_args(argv)
    if args.frames < 100 or args.rounds < 1 or args.rate <= 0:
        ap.error("--frames must be >= 100, --rounds >= 1 and --rate > 0")
    paced_frames = min(args.frames, int(args.rate * 3))  # about 3 s a round
    result: dict[str, Any] = {
        "benchmark": "slcan_host",
        "machine": machine(),
        "params": {"frames": args.frames, "rounds": args.rounds, "rate": args.rate},
    }
    for mode, n, rate in (("flood", args.frames, 0.0), ("paced", paced_frames, args.rate)):
        runs: dict[str, list[dict[str, float]]] = {"slcan": [], "fast_slcan": []}
        for _ in range(args.rounds):
            for interface in runs:
                runs[interface].append(one_round(interface, n, rate))
        med = {
            name: {
                k: statistics.median(r[k] for r in rs) for k in ("cpu_us_per_frame", "frames_per_s")
            }
            for name, rs in runs.items()
        }
        ratio = med["slcan"]["cpu_us_per_frame"] / med["fast_slcan"]["cpu_us_per_frame"]
        result[mode] = {"frames": n, "median": med, "rounds": runs, "cpu_ratio": ratio}
    emit(result)
    if not args.no_write:
        write_json("slcan_host", result)
        lines = [
            "`python -m benchmarks.slcan_host` (CPU of the receiving process per 8-byte frame; "
            f"{args.rounds} alternating rounds per host, medians; flood: {args.frames} frames "
            f"written as fast as they are read; paced: {paced_frames} frames at "
            f"{args.rate:,.0f} frames/s in 1 ms batches):",
            "",
            "| stream | host | CPU per frame | frames/s received | python-can / fast |",
            "|---|---|---|---|---|",
        ]
        for mode in ("flood", "paced"):
            r = result[mode]
            for name, m in r["median"].items():
                lines.append(
                    f"| {mode} | `{name}` | {m['cpu_us_per_frame']:.1f} us "
                    f"| {m['frames_per_s']:,.0f} | {r['cpu_ratio']:.1f}x |"
                )
        update_section("slcan_host", "\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
