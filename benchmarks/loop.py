"""The loop's own figures over the full stack: the bus, Kalman filter, policy, recording.

    python -m benchmarks.loop [--minutes 10] [--hog] [--lockstep-cycles 5000] [--quick]
                              [--task p3at|cartpole] [--reader direct|thread]
                              [--interface slcan|socketcan|both] [--channel vcan0]
                              [--bus-load HZ | --cangen "OPTIONS"]

Starts ``firmware-sim serve --plant TASK`` in a subprocess (``--slcan-pty``, or with
``--interface socketcan`` on ``--channel``, e.g. vcan0), loads the task's shipped CRPI
policy (``hil.policies``), and runs :class:`hil.loop.Controller` against the node twice: in
realtime for ``--minutes`` (period error, overruns, Sync -> command latency) and in
lockstep for ``--lockstep-cycles`` (throughput). ``--interface both`` does it over each of
the two, one after the other, into one table. ``--hog`` runs a busy loop on another core
during the realtime run; ``--bus-load HZ`` has the emulator send unrelated frames;
``--cangen OPTIONS`` (socketcan) has can-utils' ``cangen CHANNEL OPTIONS -I 300 -L 8 -D i``
send them from outside, counted by a ``candump`` with a kernel filter on that id. Prints one
JSON object (with the command and the seconds it took); writes it to benchmarks/results/
and its table to docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing
import os
import shlex
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks._report import ROOT, emit, machine, update_section, write_json
from hil.emulator import ServeProcess


def _hog(stop_at: float) -> None:  # pragma: no cover - runs in a child process
    x = 0
    while time.time() < stop_at:
        x += 1


CANGEN_ID = 0x300  # outside the contract (firmware_sim.busload.BUS_LOAD_IDS)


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


class Cangen:
    """can-utils' cangen as the foreign load on a socketcan ``channel`` (a counter in its
    8 data bytes, id 0x300), and a candump that only takes that id (a kernel filter) as the
    count of what it sent. :meth:`stop` ends cangen, then candump, and returns the count."""

    def __init__(self, channel: str, options: list[str], folder: Path) -> None:
        for tool in ("cangen", "candump"):
            if shutil.which(tool) is None:
                raise SystemExit(f"error: --cangen needs {tool} (can-utils) on PATH")
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.dump_path = folder / "cangen-candump.log"
        with self.dump_path.open("w") as fh:
            self.dump = subprocess.Popen(
                ["candump", "-L", "-r", str(8 << 20), "-d", f"{channel},{CANGEN_ID:X}:7FF"],
                stdout=fh,
            )
        time.sleep(0.5)
        self.argv = ["cangen", channel, *options, "-I", f"{CANGEN_ID:X}", "-L", "8", "-D", "i"]

    def run_for(self, seconds: float, done: threading.Event) -> threading.Thread:
        """Send from now for ``seconds`` (or until ``done``), in a thread."""

        def send() -> None:
            self.started = time.time()
            gen = subprocess.Popen(self.argv)
            done.wait(max(0.0, seconds))
            self.stopped = time.time()
            gen.send_signal(signal.SIGINT)
            self.rc = gen.wait(30)

        self.started = self.stopped = time.time()
        self.rc: int | None = None
        thread = threading.Thread(target=send)
        thread.start()
        return thread

    def stop(self) -> dict[str, Any]:
        stopped = self.stopped
        rc = self.rc
        time.sleep(0.5)
        self.dump.send_signal(signal.SIGINT)
        self.dump.wait(30)
        counters, dropped = [], 0
        for line in self.dump_path.read_text().splitlines():
            if line.startswith("DROPCOUNT"):
                dropped += 1
                continue
            data = line.split()[2].partition("#")[2]
            counters.append(int.from_bytes(bytes.fromhex(data), "little"))
        gaps = sum(1 for a, b in itertools.pairwise(counters) if b != a + 1)
        seconds = stopped - self.started
        return {"argv": self.argv, "rc": rc, "sent": len(counters), "gaps_seen": gaps,
                "candump_drops": dropped, "seconds": seconds,
                "rate": len(counters) / seconds if seconds > 0 else None}  # fmt: skip


def _cangen_recorded(folder: Path) -> dict[str, Any]:
    """cangen's frames in the run's CAN log (its counter: 8 bytes, little-endian)."""
    from hil.recording.canlog import read_can_log

    frames, _ = read_can_log(folder / "can.log")
    counters = [
        int.from_bytes(bytes(m.data), "little")
        for m in frames
        if m.arbitration_id == CANGEN_ID and not m.is_extended_id
    ]
    gaps = sum(1 for a, b in itertools.pairwise(counters) if b != a + 1)
    return {"recorded": len(counters), "gaps": gaps, "first": counters[:1], "last": counters[-1:]}


def _serve(
    task: str, mode: str, interface: str, channel: str, env: dict[str, str], bus_load: float | None
) -> Any:

    if interface == "slcan":
        return ServeProcess.slcan(task, mode=mode, env=env, ready_timeout=600, bus_load=bus_load)
    args = ["--plant", task, "--interface", interface, "--channel", channel, "--mode", mode,
            "--seed", "0"]  # fmt: skip
    if bus_load is not None:
        args += ["--bus-load", f"{bus_load:g}"]
    return ServeProcess(args, env=env, ready_timeout=600)


def one_run(
    task_name: str,
    mode: str,
    folder: Path,
    reader: str,
    bus_load: float | None = None,
    interface: str = "slcan",
    channel: str = "vcan0",
    cangen: list[str] | None = None,
    **limits: Any,
) -> dict[str, Any]:
    from crpi import load_policy
    from hil.bus import open_bus
    from hil.estimation import make_estimator
    from hil.loop import Controller, LoopConfig
    from hil.policies import shipped_policy_path
    from hil.recording import RunRecorder
    from hil.run import stage_start
    from hil.tasks import get_task

    task = get_task(task_name)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CI": os.environ.get("CI", "true")}
    load = None
    with _serve(task.name, mode, interface, channel, env, bus_load) as node:
        policy = load_policy(shipped_policy_path(task.name))
        est = make_estimator(task.name)
        rec = RunRecorder(folder, task.name, list(est.state_names), list(task.measured_signals))
        rec.warm_up()
        bus = open_bus(interface, node.channel)
        sender, done = None, threading.Event()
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
            if cangen is not None:
                # The load starts now (the bus is open: what comes before the first Sync is
                # drained and recorded) and stops 2 s before the run's end, so that every
                # frame it sent came while the loop read the bus.
                load = Cangen(channel, cangen, folder.parent / f"{folder.name}-cangen")
                sender = load.run_for(limits.get("duration", 0) - 2.0, done)
            t0 = time.perf_counter()
            cpu0 = time.process_time()
            summary = c.run()
            summary["cpu_seconds"] = time.process_time() - cpu0
            summary["wall_seconds"] = time.perf_counter() - t0
        finally:
            done.set()
            if sender is not None:
                sender.join(60)
            bus.shutdown()
        if load is not None:
            summary_load = load.stop()
        rec.close(summary)
        _, stopped = node.stop()
    summary["emulator"] = stopped
    if bus_load:
        summary["load_frames"] = _load_frames_recorded(folder)
    if load is not None:
        summary["cangen"] = {**summary_load, **_cangen_recorded(folder)}
    return summary


REALTIME_KEYS = (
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
TRANSPORTS = {"slcan": "SLCAN pty", "socketcan": "socketcan"}


def measure(
    args: argparse.Namespace, interface: str, minutes: float, cycles: int
) -> dict[str, Any]:
    """One lockstep run and one realtime run over ``interface``: their figures."""
    cangen = shlex.split(args.cangen) if args.cangen else None
    with tempfile.TemporaryDirectory() as tmp:
        lock = one_run(
            args.task, "lockstep", Path(tmp) / "lockstep", args.reader,
            interface=interface, channel=args.channel, cycles=cycles,
        )  # fmt: skip
        hog = None
        if args.hog:
            hog = multiprocessing.Process(target=_hog, args=(time.time() + minutes * 60 + 30,))
            hog.start()
        try:
            real = one_run(
                args.task, "realtime", Path(tmp) / "realtime", args.reader,
                bus_load=args.bus_load, interface=interface, channel=args.channel,
                cangen=cangen, duration=minutes * 60,
            )  # fmt: skip
        finally:
            if hog is not None:
                hog.terminate()
                hog.join()
    out: dict[str, Any] = {
        "realtime": {k: real[k] for k in REALTIME_KEYS},
        "lockstep": {
            "cycles": lock["cycles"],
            "cycles_per_s": lock["cycles"] / lock["wall_seconds"],
            "latency_ms": lock["latency_ms"],
            "stale_cycles": lock["stale_cycles"],
        },
    }
    r = out["realtime"]
    r["cpu_percent"] = 100 * real["cpu_seconds"] / real["wall_seconds"]
    for block, run in ((r, real), (out["lockstep"], lock)):
        stats = run["emulator"].get("stats", {})  # the node's own: Sync arrival -> answer sent
        block["node_answer_ms"] = {
            q: stats[f"answer_us_{q}"] / 1e3
            for q in ("p50", "p99", "max")
            if f"answer_us_{q}" in stats
        }
    if args.bus_load:
        r["load_frames"] = real["load_frames"]
        r["load_sent"] = real["emulator"].get("bus_load", {}).get("sent")
    if cangen is not None:
        r["cangen"] = real["cangen"]
    return out


def _rows(
    args: argparse.Namespace, minutes: float, run: dict[str, Any]
) -> list[tuple[str, str, str]]:
    """(measurement, value, target) rows of one interface's runs."""
    r, lk = run["realtime"], run["lockstep"]
    pe, lat = r["period_error_ms"], r["latency_ms"]

    def ms(d: dict[str, Any], key: str, digits: int) -> str:
        return "n/a" if d.get(key) is None else f"{d[key]:.{digits}f}"

    rows = [
        (f"realtime {minutes:g} min: cycles, overruns", f"{r['cycles']}, {r['overruns']}",
         "0 overruns"),
        ("period error p50 / p99 / max", f"{ms(pe, 'p50', 3)} / {ms(pe, 'p99', 3)} / "
         f"{ms(pe, 'max', 3)} ms", "p99 < 0.5 ms"),
        ("Sync -> command latency p50 / p99 / max", f"{ms(lat, 'p50', 2)} / "
         f"{ms(lat, 'p99', 2)} / {ms(lat, 'max', 2)} ms", "p99 < 2 ms"),
        ("the node's answer time p50 / p99 / max (realtime; from the Sync's arrival)",
         f"{ms(r['node_answer_ms'], 'p50', 2)} / {ms(r['node_answer_ms'], 'p99', 2)} / "
         f"{ms(r['node_answer_ms'], 'max', 2)} ms", ""),
        (f"lockstep throughput ({lk['cycles']} cycles)", f"{lk['cycles_per_s']:.0f} cycles/s",
         ">= 500"),
        ("lockstep Sync -> command latency p50 / p99", f"{ms(lk['latency_ms'], 'p50', 2)} / "
         f"{ms(lk['latency_ms'], 'p99', 2)} ms", ""),
        ("stale cycles, send errors", f"{r['stale_cycles']}, {r['send_errors']}", "0"),
        ("realtime run ended", r["state"] + (f": {r['fault_reason']}" if r["fault_reason"] else ""),
         "the full duration"),
        ("controller CPU (realtime run)", f"{r['cpu_percent']:.1f} % of a core", ""),
    ]  # fmt: skip
    if args.bus_load:
        lf = r["load_frames"]
        rows.append(("load frames sent, recorded, gaps",
                     f"{r['load_sent']}, {lf['recorded']}, {lf['gaps']}",
                     "every frame recorded, 0 gaps"))  # fmt: skip
    if "cangen" in r:
        g = r["cangen"]
        rate = "n/a" if g["rate"] is None else f"{g['rate']:,.0f}"
        rows.append(("cangen frames sent (its candump), frames/s, recorded, gaps",
                     f"{g['sent']}, {rate}, {g['recorded']}, {g['gaps']}",
                     "every frame recorded, 0 gaps"))  # fmt: skip
    return rows


def command_line(args: argparse.Namespace) -> str:
    return (
        "python -m benchmarks.loop"
        + (" --quick" if args.quick else "")
        + (" --hog" if args.hog else "")
        + (f" --task {args.task}" if args.task != "p3at" else "")
        + (f" --reader {args.reader}" if args.reader != "direct" else "")
        + (f" --interface {args.interface}" if args.interface != "slcan" else "")
        + (f" --channel {args.channel}" if args.interface != "slcan" and args.channel != "vcan0"
           else "")
        + (f" --bus-load {args.bus_load:g}" if args.bus_load else "")
        + (f" --cangen {shlex.quote(args.cangen)}" if args.cangen else "")
        + (f" --minutes {args.minutes:g}" if not args.quick and args.minutes != 10 else "")
        + (f" --lockstep-cycles {args.lockstep_cycles}"
           if not args.quick and args.lockstep_cycles != 5000 else "")
    )  # fmt: skip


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
        "--interface",
        choices=("slcan", "socketcan", "both"),
        default="slcan",
        help="the bus: the emulator's SLCAN pty, socketcan on --channel (a Linux kernel "
        "with CAN: vcan0; scripts/vm gives one), or both, one after the other [slcan]",
    )
    ap.add_argument("--channel", default="vcan0", help="the socketcan channel [vcan0]")
    load = ap.add_mutually_exclusive_group()
    load.add_argument(
        "--bus-load",
        type=float,
        metavar="HZ",
        help="the emulator also sends HZ unrelated frames/s during the realtime run "
        "(firmware-sim serve --bus-load); the report checks that every one was recorded",
    )
    load.add_argument(
        "--cangen",
        metavar="OPTIONS",
        help="socketcan: can-utils' cangen sends unrelated frames during the realtime run "
        "(cangen CHANNEL OPTIONS -I 300 -L 8 -D i, e.g. OPTIONS '-g 0.125', 8,000 frames/s "
        "nominal), stopped 2 s before its end; a candump on that id counts what it sent",
    )
    ap.add_argument("--no-write", action="store_true", help="do not touch docs/ or results/")
    args = ap.parse_args(argv)
    if args.cangen and args.interface == "slcan":
        ap.error("--cangen needs --interface socketcan (an SLCAN pty has two ends)")
    minutes = 0.5 if args.quick else args.minutes
    cycles = 1000 if args.quick else args.lockstep_cycles
    interfaces = ["slcan", "socketcan"] if args.interface == "both" else [args.interface]
    t0 = time.perf_counter()
    measured = {i: measure(args, i, minutes, cycles) for i in interfaces}
    cmd = command_line(args)
    result: dict[str, Any] = {
        "benchmark": "loop",
        "command": cmd,
        "seconds": round(time.perf_counter() - t0, 1),
        "params": {
            "minutes": minutes,
            "lockstep_cycles": cycles,
            "hog": args.hog,
            "task": args.task,
            "reader": args.reader,
            "bus_load": args.bus_load,
            "interface": args.interface,
            "channel": args.channel if args.interface != "slcan" else None,
            "cangen": args.cangen,
        },
        "machine": machine(),
        "vm": {"accel": os.environ.get("CRPI_VM_ACCEL"), "kernel": os.uname().release},
    }
    if len(interfaces) == 1:
        result.update(measured[interfaces[0]])
    else:
        result["interfaces"] = measured
    name = (
        "loop"
        + ("-hog" if args.hog else "")
        + (f"-load{args.bus_load:g}" if args.bus_load else "")
        + (f"-{args.interface}" if args.interface != "slcan" else "")
        + ("-cangen" if args.cangen else "")
    )
    if not args.no_write:
        write_json(name, result)
        where = {
            "slcan": "behind the SLCAN pty",
            "socketcan": f"on socketcan {args.channel}",
        }
        title = (
            "## The loop over the full stack"
            + (
                f" ({' and '.join(TRANSPORTS[i] for i in interfaces)})"
                if args.interface != "slcan"
                else ""
            )
            + (" (CPU hog on the other core)" if args.hog else "")
            + (f" ({args.bus_load:,.0f} unrelated frames/s)" if args.bus_load else "")
            + (f" (cangen {args.cangen})" if args.cangen else "")
        )
        vm = result["vm"]["accel"]
        lines = [
            title,
            "",
            f"Made by `{cmd}` ({result['seconds']:.0f} s"
            + (f"; inside `scripts/vm`: kernel {result['vm']['kernel']}, qemu under "
               f"{vm.upper()}" if vm else "")
            + f"): the {args.task} node "
            + " and ".join(where[i] for i in interfaces)
            + f" in a subprocess, Kalman filter, the shipped CRPI policy, both recordings, "
            f"reader {args.reader}.",
            "",
        ]  # fmt: skip
        rows = {i: _rows(args, minutes, measured[i]) for i in interfaces}
        if len(interfaces) == 1:
            lines += ["| measurement | value | target |", "|---|---|---|"]
            lines += [f"| {m} | {v} | {t} |" for m, v, t in rows[interfaces[0]]]
        else:
            head = " | ".join(TRANSPORTS[i] for i in interfaces)
            lines += [
                f"| measurement | {head} | target |",
                "|---|" + "---|" * len(interfaces) + "---|",
            ]
            for k, (m, _, t) in enumerate(rows[interfaces[0]]):
                values = " | ".join(rows[i][k][1] for i in interfaces)
                lines.append(f"| {m} | {values} | {t} |")
        update_section(name, "\n".join(lines))
    emit(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
