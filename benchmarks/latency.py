"""Where the loop's Sync -> command latency goes, piece by piece, on this machine.

    python -m benchmarks.latency [--samples 200] [--lockstep-cycles 3000] [--no-write]

``benchmarks.loop`` measures the latency of the whole cycle; this one takes it apart, every
piece measured in the same run with the same 50 ms idle gap between exchanges that the 20 Hz
loop has:

* ``pty_echo``: the floor of the transport. Two Python processes, one writing a line to a pty
  and waiting for the answer, the other a bare select/read/write echo. Measured with 50 ms and
  with 1 ms between exchanges: the difference is what waking an idle process costs here.
* ``emulator_rtt``: ``firmware-sim serve --mode realtime`` behind its SLCAN pty, a raw pty
  client writing Sync lines: the emulated node's answer time (adapter, firmware, plant).
  ``emulator_rtt.<plant>.node`` is the node's own measure of the same answers, from the
  Sync's bytes read off the pty to the answer line written (``answer_us_p50`` / ``p99`` /
  ``max`` of its stop line), and the most plant time it integrated between the two.
* ``slcan_recv_buffered``: python-can's ``slcan`` ``recv()`` of one frame that is already in
  the pty buffer: the cost of its byte-by-byte read.
* ``update``: the controller's work between the answer and the command (Kalman filter step
  and ``Policy.act`` with the shipped policies), back to back ("hot") and after 47 ms asleep
  ("after idle").
* ``lockstep``: the whole cycle as fast as it goes: :class:`hil.loop.Controller` against
  ``firmware-sim serve --mode lockstep`` behind its SLCAN pty, the shipped policy, the Kalman
  filter and both recordings (the lockstep run of ``benchmarks.loop``), ``--lockstep-cycles``
  cycles per task: cycles per second.

Prints one JSON object (microseconds, p50 / p99; ``command`` and ``seconds``, the run's wall
time) and writes it to benchmarks/results/latency.json and its table to docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import copy
import multiprocessing as mp
import os
import select
import sys
import time
import tty
from collections.abc import Callable
from typing import Any

import numpy as np

from benchmarks._report import ROOT, emit, machine, update_section, write_json


def _stats(values_ns: list[int]) -> dict[str, float]:
    a = np.asarray(values_ns, dtype=np.float64) / 1e3
    return {"p50_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99))}


def _echo_server(q: Any) -> None:  # pragma: no cover - runs in a child process
    master, slave = os.openpty()
    tty.setraw(slave)
    q.put(os.ttyname(slave))
    while True:
        if select.select([master], [], [], 0.01)[0]:
            data = os.read(master, 4096)
            if b"t080" in data:
                os.write(master, b"t1808" + b"00" * 8 + b"\r")


def _round_trips(
    fd: int, n: int, gap: float, line: Callable[[int], bytes], answer: bytes
) -> list[int]:
    out = []
    for k in range(n):
        while select.select([fd], [], [], 0)[0]:
            os.read(fd, 65536)
        t0 = time.perf_counter_ns()
        os.write(fd, line(k))
        buf = b""
        while answer not in buf or b"\r" not in buf.split(answer, 1)[1]:
            if not select.select([fd], [], [], 1.0)[0]:
                raise TimeoutError("no answer within 1 s")
            buf += os.read(fd, 4096)
        out.append(time.perf_counter_ns() - t0)
        time.sleep(gap)
    return out


def _open_raw(path: str) -> int:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    return fd


def pty_echo(n: int) -> dict[str, Any]:
    q: Any = mp.Queue()
    proc = mp.Process(target=_echo_server, args=(q,), daemon=True)
    proc.start()
    try:
        fd = _open_raw(q.get(timeout=10))
        line = lambda k: b"t0801%02X\r" % (k & 0xFF)  # noqa: E731
        res = {
            "gap_50ms": _stats(_round_trips(fd, n, 0.05, line, b"t180")),
            "gap_1ms": _stats(_round_trips(fd, n, 0.001, line, b"t180")),
        }
        os.close(fd)
    finally:
        proc.terminate()
        proc.join(5)
    return res


def emulator_rtt(n: int) -> dict[str, Any]:
    from hil.emulator import ServeProcess
    from hil.protocol import Codec

    codec = Codec()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CI": "true"}
    out: dict[str, Any] = {}
    for plant, answer in (("cartpole", b"t180"), ("p3at", b"t182")):
        with ServeProcess.slcan(plant, mode="realtime", env=env) as node:
            fd = _open_raw(node.channel)
            os.write(fd, b"O\r")
            time.sleep(0.2)

            def line(k: int) -> bytes:
                msg = codec.encode("Sync", {"counter": k & 0xFF})
                return b"t%03X%d%s\r" % (
                    msg.arbitration_id,
                    len(msg.data),
                    msg.data.hex().upper().encode(),
                )

            out[plant] = _stats(_round_trips(fd, n, 0.05, line, answer))
            os.write(fd, b"C\r")
            os.close(fd)
            _, stopped = node.stop()
            stats = stopped.get("stats", {})
            if "answer_us_p50" in stats:
                out[plant]["node"] = {
                    "p50_us": stats["answer_us_p50"],
                    "p99_us": stats["answer_us_p99"],
                    "max_us": stats["answer_us_max"],
                    "sync_integrated_max_us": stats["sync_integrated_us_max"],
                    "answers": stats["answers"],
                }
    return out


def slcan_recv_buffered(n: int) -> dict[str, Any]:
    import threading

    import can

    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def drain() -> None:  # the adapter's side: swallow what the host writes
        while not stop.is_set():
            if select.select([master], [], [], 0.05)[0]:
                os.read(master, 4096)

    t = threading.Thread(target=drain, daemon=True)
    t.start()
    bus = can.Bus(interface="slcan", channel=os.ttyname(slave), sleep_after_open=0)
    times = []
    try:
        for _ in range(n):
            os.write(master, b"t1808" + b"01" * 8 + b"\r")
            time.sleep(0.002)
            t0 = time.perf_counter_ns()
            msg = bus.recv(0.5)
            times.append(time.perf_counter_ns() - t0)
            if msg is None:
                raise TimeoutError("slcan recv() returned nothing")
    finally:
        bus.shutdown()
        stop.set()
        t.join(1)
        os.close(master)
        os.close(slave)
    return _stats(times)


def update(n: int) -> dict[str, Any]:
    from crpi import load_policy
    from hil.estimation import make_estimator
    from hil.policies import shipped_policy_path
    from hil.tasks import get_task

    out: dict[str, Any] = {}
    for name, meas, state in (
        ("cartpole", {"cart_position": 0.01, "pole_angle": 0.01}, np.zeros(4)),
        ("p3at", {"x": 0.1, "y": 0.2, "theta": 0.01}, np.array([0.2, 0.01, 0.0])),
    ):
        task, est = get_task(name), make_estimator(name)
        policy = load_policy(shipped_policy_path(name))
        est.reset(meas)
        cmd = task.command(0, state)

        def work() -> None:
            est.step(meas, cmd)  # noqa: B023 - used within this iteration only
            policy.act(est.policy_state())  # noqa: B023

        twin = copy.deepcopy(est)

        def warm() -> None:
            # What hil.loop does in the last LoopConfig.warm_before of its wait: the work once
            # on a twin of the estimator, then a spin to the deadline.
            twin.step(meas, cmd)  # noqa: B023
            policy.act(twin.policy_state())  # noqa: B023

        res = {}
        for label, gap in (("hot", 0.0), ("after_idle", 0.047), ("warmed", 0.047)):
            times = []
            for _ in range(n):
                if label == "warmed":
                    start = time.monotonic_ns() + int(gap * 1e9)
                    time.sleep(gap - 0.002)
                    warm()
                    while time.monotonic_ns() < start:
                        pass
                elif gap:
                    time.sleep(gap)
                t0 = time.perf_counter_ns()
                work()
                times.append(time.perf_counter_ns() - t0)
            res[label] = _stats(times)
        out[name] = res
    return out


def lockstep(n: int) -> dict[str, Any]:
    import tempfile
    from pathlib import Path

    import can

    from crpi import load_policy
    from hil.emulator import ServeProcess
    from hil.estimation import make_estimator
    from hil.loop import Controller, LoopConfig
    from hil.policies import shipped_policy_path
    from hil.recording import RunRecorder
    from hil.tasks import get_task

    env = {**os.environ, "PYTHONPATH": str(ROOT), "CI": "true"}
    out: dict[str, Any] = {}
    for name in ("p3at", "cartpole"):
        task = get_task(name)
        with (
            tempfile.TemporaryDirectory() as tmp,
            ServeProcess.slcan(name, mode="lockstep", env=env, ready_timeout=30) as node,
        ):
            policy = load_policy(shipped_policy_path(name))
            est = make_estimator(name)
            rec = RunRecorder(
                Path(tmp) / "run", name, list(est.state_names), list(task.measured_signals)
            )
            rec.warm_up()
            bus = can.Bus(interface="fast_slcan", channel=node.channel, sleep_after_open=0)
            try:
                policy.act(est.policy_state())
                controller = Controller(
                    bus,
                    task,
                    policy,
                    est,
                    recorder=rec,
                    log=lambda s: None,
                    config=LoopConfig(mode="lockstep", status_interval=0, cycles=n),
                )
                t0 = time.perf_counter()
                summary = controller.run()
                wall = time.perf_counter() - t0
            finally:
                bus.shutdown()
            rec.close(summary)
            node.stop()
        out[name] = {
            "cycles": summary["cycles"],
            "cycles_per_s": summary["cycles"] / wall,
            "latency_ms": summary["latency_ms"],
            "stale_cycles": summary["stale_cycles"],
            "state": summary["state"],
        }
    return out


def table(result: dict[str, Any]) -> str:
    def cell(s: dict[str, float]) -> str:
        return f"{s['p50_us']:.0f} / {s['p99_us']:.0f}"

    r = result
    rows = [
        (
            "bare pty echo between two Python processes, 50 ms apart",
            cell(r["pty_echo"]["gap_50ms"]),
        ),
        ("the same, 1 ms apart", cell(r["pty_echo"]["gap_1ms"])),
        (
            "emulator Sync -> answer, cart-pole (raw pty client)",
            cell(r["emulator_rtt"]["cartpole"]),
        ),
        ("emulator Sync -> answer, P3-AT", cell(r["emulator_rtt"]["p3at"])),
        *[
            (f"the same, {name}, in the node (pty read -> answer written)", cell(s["node"]))
            for name, s in r["emulator_rtt"].items()
            if "node" in s
        ],
        ("python-can slcan recv() of a frame already buffered", cell(r["slcan_recv_buffered"])),
        ("Kalman step + Policy.act, cart-pole, back to back", cell(r["update"]["cartpole"]["hot"])),
        ("the same after 47 ms asleep", cell(r["update"]["cartpole"]["after_idle"])),
        (
            "the same after 45 ms asleep, warmed up on a twin and spun 2 ms (hil.loop)",
            cell(r["update"]["cartpole"]["warmed"]),
        ),
        ("Kalman step + Policy.act, P3-AT, back to back", cell(r["update"]["p3at"]["hot"])),
        ("the same after 47 ms asleep", cell(r["update"]["p3at"]["after_idle"])),
        (
            "the same after 45 ms asleep, warmed up on a twin and spun 2 ms (hil.loop)",
            cell(r["update"]["p3at"]["warmed"]),
        ),
    ]
    rows += [
        (
            f"lockstep over the pty, {name} ({s['cycles']} cycles, both recordings): "
            "cycles per second (not us)",
            f"{s['cycles_per_s']:.0f}",
        )
        for name, s in r["lockstep"].items()
    ]
    lines = [
        "## Where the Sync -> command latency goes",
        "",
        f"`python -m benchmarks.latency --samples {r['params']['samples']} --lockstep-cycles "
        f"{r['params']['lockstep_cycles']}` (all in one run, {r['seconds']:.0f} s).",
        "",
        "| piece | p50 / p99 (us) |",
        "|---|---:|",
        *[f"| {a} | {b} |" for a, b in rows],
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.latency",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--samples", type=int, default=200, help="exchanges per measurement")
    ap.add_argument("--lockstep-cycles", type=int, default=3000, help="cycles of each lockstep run")
    ap.add_argument("--no-write", action="store_true", help="do not touch docs/ or results/")
    args = ap.parse_args(argv)
    if args.samples < 10:
        ap.error("--samples must be at least 10")
    if args.lockstep_cycles < 100:
        ap.error("--lockstep-cycles must be at least 100")
    sys.path.insert(0, str(ROOT))
    t0 = time.perf_counter()
    command = " ".join(["python -m benchmarks.latency", *(sys.argv[1:] if argv is None else argv)])
    result = {
        "benchmark": "latency",
        "command": command.strip(),
        "load_average_start": list(os.getloadavg()),
        "params": {"samples": args.samples, "lockstep_cycles": args.lockstep_cycles},
        "pty_echo": pty_echo(args.samples),
        "emulator_rtt": emulator_rtt(args.samples),
        "slcan_recv_buffered": slcan_recv_buffered(args.samples),
        "update": update(args.samples),
        "lockstep": lockstep(args.lockstep_cycles),
        "load_average_end": list(os.getloadavg()),
        "machine": machine(),
    }
    result["seconds"] = round(time.perf_counter() - t0, 1)
    if not args.no_write:
        write_json("latency", result)
        update_section("latency", table(result))
    emit(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
