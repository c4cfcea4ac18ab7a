"""The loop's own figures over the full stack: SLCAN pty, Kalman filter, policy, recording.

    python -m benchmarks.loop [--minutes 10] [--hog] [--lockstep-cycles 5000] [--quick]
                              [--task p3at|cartpole] [--reader direct|thread]

Starts ``firmware-sim serve --plant TASK --slcan-pty`` in a subprocess, loads the task's
shipped CRPI policy (``hil.policies``), and runs :class:`hil.loop.Controller` against the
node twice: in realtime for ``--minutes`` (period error, overruns, Sync -> command
latency) and in lockstep for ``--lockstep-cycles`` (throughput). ``--hog`` runs a busy loop on
another core during the realtime run. Prints one JSON object; writes its table to
docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks._report import ROOT, emit, machine, update_section, write_json
from firmware_sim.process import ServeProcess


def _hog(stop_at: float) -> None:  # pragma: no cover - runs in a child process
    x = 0
    while time.time() < stop_at:
        x += 1


def _load_frames_recorded(folder: Path) -> dict[str, Any]:
    """The bus-load frames in the run's CAN log: how many, and whether their counters run
    without a gap (every frame the emulator sent while the loop ran was read and recorded)."""
    from firmware_sim.busload import BUS_LOAD_IDS
    from hil.recording.canlog import read_can_log

    frames, _ = read_can_log(folder / "can.log")
    counters = [
        int.from_bytes(bytes(m.data[:4]), "little")
        for m in frames
        if m.arbitration_id in BUS_LOAD_IDS and not m.is_extended_id
    ]
    gaps = sum(1 for a, b in itertools.pairwise(counters) if b != a + 1)
    return {"recorded": len(counters), "gaps": gaps, "first": counters[:1], "last": counters[-1:]}


def one_run(
    task_name: str,
    mode: str,
    folder: Path,
    reader: str,
    bus_load: float | None = None,
    **limits: Any,
) -> dict[str, Any]:
    from crpi import load_policy
    from hil.estimation import make_estimator
    from hil.loop import Controller, LoopConfig
    from hil.policies import shipped_policy_path
    from hil.recording import RunRecorder
    from hil.run import MEASURED_SIGNALS, open_bus, stage_start
    from hil.tasks import get_task

    task = get_task(task_name)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CI": os.environ.get("CI", "true")}
    with ServeProcess.slcan(
        task.name, mode=mode, env=env, ready_timeout=30, bus_load=bus_load
    ) as node:
        policy = load_policy(shipped_policy_path(task.name))
        est = make_estimator(task.name)
        rec = RunRecorder(folder, task.name, list(est.state_names), MEASURED_SIGNALS[task.name])
        rec.warm_up()
        bus = open_bus("slcan", node.channel)
        try:
            policy.act(est.policy_state())
            c = Controller(
                bus,
                task,
                policy,
                est,
                recorder=rec,
                log=lambda s: None,
                config=LoopConfig(mode=mode, reader=reader, status_interval=0, **limits),
            )
            # From rest at the origin: a realtime plant has run (the pole falling) since the
            # emulator started.
            stage_start(c, [0.0] * len(task.plant_state_names))
            t0 = time.perf_counter()
            cpu0 = time.process_time()
            summary = c.run()
            summary["cpu_seconds"] = time.process_time() - cpu0
            summary["wall_seconds"] = time.perf_counter() - t0
        finally:
            bus.shutdown()
        rec.close(summary)
        _, stopped = node.stop()
    summary["emulator"] = stopped
    if bus_load:
        summary["load_frames"] = _load_frames_recorded(folder)
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.loop",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--lockstep-cycles", type=int, default=5000)
    ap.add_argument("--hog", action="store_true", help="a busy loop on another core")
    ap.add_argument("--quick", action="store_true", help="0.5 minutes and 1000 lockstep cycles")
    ap.add_argument("--task", choices=("p3at", "cartpole"), default="p3at")
    ap.add_argument("--reader", choices=("direct", "thread"), default="direct")
    ap.add_argument(
        "--bus-load",
        type=float,
        metavar="HZ",
        help="the emulator also sends HZ unrelated frames/s during the realtime run "
        "(firmware-sim serve --bus-load); the report checks that every one was recorded",
    )
    ap.add_argument("--no-write", action="store_true", help="do not touch docs/ or results/")
    args = ap.parse_args(argv)
    minutes = 0.5 if args.quick else args.minutes
    cycles = 1000 if args.quick else args.lockstep_cycles
    with tempfile.TemporaryDirectory() as tmp:
        policy = args.task
        lock = one_run(policy, "lockstep", Path(tmp) / "lockstep", args.reader, cycles=cycles)
        hog = None
        if args.hog:
            hog = multiprocessing.Process(target=_hog, args=(time.time() + minutes * 60 + 30,))
            hog.start()
        try:
            real = one_run(
                policy,
                "realtime",
                Path(tmp) / "realtime",
                args.reader,
                bus_load=args.bus_load,
                duration=minutes * 60,
            )
        finally:
            if hog is not None:
                hog.terminate()
                hog.join()
    result = {
        "benchmark": "loop",
        "params": {
            "minutes": minutes,
            "lockstep_cycles": cycles,
            "hog": args.hog,
            "task": args.task,
            "reader": args.reader,
            "bus_load": args.bus_load,
        },
        "realtime": {
            k: real[k]
            for k in (
                "cycles",
                "overruns",
                "skipped_cycles",
                "period_error_ms",
                "latency_ms",
                "stale_cycles",
                "state",
                "fault_reason",
                "exit_code",
                "e_stops",
                "send_errors",
                "sync_errors",
                "crc_errors",
                "garbage_lines",
                "foreign_frames",
                "idle_frames",
                "warm_ups",
                "cpu_seconds",
                "wall_seconds",
            )
        },
        "lockstep": {
            "cycles": lock["cycles"],
            "cycles_per_s": lock["cycles"] / lock["wall_seconds"],
            "latency_ms": lock["latency_ms"],
            "stale_cycles": lock["stale_cycles"],
        },
        "machine": machine(),
    }
    result["realtime"]["cpu_percent"] = 100 * real["cpu_seconds"] / real["wall_seconds"]
    if args.bus_load:
        result["realtime"]["load_frames"] = real["load_frames"]
        result["realtime"]["load_sent"] = real["emulator"].get("bus_load", {}).get("sent")
    name = (
        "loop" + ("-hog" if args.hog else "") + (f"-load{args.bus_load:g}" if args.bus_load else "")
    )
    if not args.no_write:
        write_json(name, result)
        r, lk = result["realtime"], result["lockstep"]
        cmd = (
            "python -m benchmarks.loop"
            + (" --quick" if args.quick else "")
            + (" --hog" if args.hog else "")
            + (f" --task {args.task}" if args.task != "p3at" else "")
            + (f" --reader {args.reader}" if args.reader != "direct" else "")
            + (f" --bus-load {args.bus_load:g}" if args.bus_load else "")
            + (f" --minutes {args.minutes:g}" if not args.quick and args.minutes != 10 else "")
        )
        pe, lat = r["period_error_ms"], r["latency_ms"]
        title = (
            "## The loop over the full stack"
            + (" (CPU hog on the other core)" if args.hog else "")
            + (f" ({args.bus_load:,.0f} unrelated frames/s)" if args.bus_load else "")
        )
        lines = [
            title,
            "",
            f"Made by `{cmd}`: the {args.task} node behind the SLCAN pty in a subprocess, "
            f"Kalman filter, the shipped CRPI policy, both recordings, reader {args.reader}.",
            "",
            "| measurement | value | target |",
            "|---|---|---|",
            f"| realtime {minutes:g} min: cycles, overruns | {r['cycles']}, {r['overruns']} "
            "| 0 overruns |",
            f"| period error p50 / p99 / max | {pe['p50']:.3f} / {pe['p99']:.3f} / "
            f"{pe['max']:.3f} ms | p99 < 0.5 ms |",
            f"| Sync -> command latency p50 / p99 / max | {lat['p50']:.2f} / "
            f"{lat['p99']:.2f} / {lat['max']:.2f} ms | p99 < 2 ms |",
            f"| lockstep throughput ({lk['cycles']} cycles) | {lk['cycles_per_s']:.0f} "
            "cycles/s | >= 500 |",
            f"| stale cycles, send errors | {r['stale_cycles']}, {r['send_errors']} | 0 |",
            f"| realtime run ended | {r['state']}"
            + (f": {r['fault_reason']}" if r["fault_reason"] else "")
            + " | the full duration |",
            f"| controller CPU (realtime run) | {r['cpu_percent']:.1f} % of a core | |",
        ]
        if args.bus_load:
            lf = r["load_frames"]
            lines.append(
                f"| load frames sent, recorded, gaps | {r['load_sent']}, {lf['recorded']}, "
                f"{lf['gaps']} | every frame recorded, 0 gaps |"
            )
        update_section(name, "\n".join(lines))
    emit(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
