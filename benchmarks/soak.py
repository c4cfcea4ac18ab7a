"""Soak and load: the cart-pole in real time over the SLCAN pty, recorded, for an hour.

    python -m benchmarks.soak --minutes 60 [--hog] [--bus-load 2000] [--rt]
                              [--rrd-batch 200] [--sample-interval 5] [--keep DIR]

Starts ``firmware-sim serve --plant cartpole --slcan-pty --mode realtime`` (with
``--bus-load HZ`` when asked: that many unrelated frames/s on the same bus), then the
controller in its own process: ``hil.run.execute`` with the shipped CRPI policy, realtime,
recording to a run folder, the node reset to the upright state at the start (SimControl) so
that the pole has not fallen while the controller started, and again each time the policy
lets the state reach the task's absorbing limits (:class:`Rearm`; the re-arms are counted).
``--hog`` runs a busy loop on
the other core (``benchmarks.loop``'s) for the whole run. ``--rt`` gives the controller
SCHED_FIFO (``hil run --rt``) and the emulator's threads too (it stands in for hardware).
``--rrd-batch`` sets the recorder's rrd batch: rerun-sdk 0.41 keeps memory per batch sent
until the recording closes (about 185 B/cycle at 20, 46 B/cycle at 200).

While the run goes on, every ``--sample-interval`` seconds this process samples the
controller's resident set size (``/proc/PID/status`` VmRSS) and the sizes of ``can.log`` and
``run.rrd``; every minute it rewrites the partial result (``"complete": false``), so a long
run that is cut short still leaves its figures. At the end it reports the targets:

* overruns: 0;
* period error p99 (the wake-up lateness of each cycle): under 0.5 ms;
* RSS growth after the warm-up (the first ``--warmup`` seconds, default the lesser of 60 s
  and a quarter of the run): under 5 MB;
* log growth linear (r^2 of a straight line through the size samples) and as predicted:
  bytes per cycle = frames per cycle (Sync, the measurement, the command, heartbeats at
  10 Hz and the bus load, times the period) times the canutils line length, against the
  measured slope.

Writes ``benchmarks/results/soak[-hog][-loadHZ].json`` and the section of the same name in
docs/RESULTS.md (``--no-write``: neither).
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks._report import ROOT, emit, machine, update_section, write_json
from benchmarks.loop import _hog

HEARTBEAT_HZ = 10.0  # each node's Heartbeat (DESIGN.md section 3)
FRAMES_PER_CYCLE = 3  # Sync, CartPoleEncoders, CartPoleCommand
TARGETS = {"overruns": 0, "period_error_p99_ms": 0.5, "rss_growth_mb": 5.0}


# ---------------------------------------------------------------- the controller process
class Rearm:
    """Episode hook of the soak. It resets the node to the upright state (``hil.run.stage_start``)
    as the loop starts, so that the pole has not fallen while the controller started, and
    again whenever the state reaches the task's absorbing limits (|theta| > 12 degrees or
    |x| > 0.4 m, inside the safety range of 0.45 m). The shipped policy balances the pole but
    lets the cart drift to the track end within a minute or two in some runs; the soak
    measures the loop (timing, memory, logs) over the whole hour, so it re-arms instead of
    ending there, as an operator would. It counts the re-arms and the length of each
    balanced stretch, and both are reported."""

    def __init__(self, task: Any) -> None:
        self.task = task
        self.begun = 0
        self.lengths: list[int] = []

    @property
    def rearms(self) -> int:
        return max(0, self.begun - 1)

    def begin(self, controller: Any) -> bool:
        from hil.run import stage_start

        self.begun += 1
        stage_start(controller, [0.0] * len(self.task.plant_state_names))
        return True

    def done(self, state: Any, steps: int) -> bool:
        over = bool(self.task.absorbing(state))
        if over:
            self.lengths.append(steps)
        return over


def child(
    channel: str,
    record: Path,
    seconds: float,
    rt: bool = False,
    rrd_batch: int = 200,
    reader: str = "direct",
) -> int:
    """The controller: one realtime cart-pole run over ``channel``, recorded to ``record``;
    the summary as one JSON line on stdout. ``rt``: ask for SCHED_FIFO (``hil run --rt``)."""
    from crpi import load_policy
    from hil.loop import LoopConfig
    from hil.policies import shipped_policy_path
    from hil.run import execute, request_realtime
    from hil.tasks import get_task

    scheduling = request_realtime() if rt else "normal priority"

    task = get_task("cartpole")
    policy = load_policy(shipped_policy_path("cartpole"))
    hook = Rearm(task)
    summary = execute(
        task,
        policy,
        interface="slcan",
        channel=channel,
        config=LoopConfig(mode="realtime", duration=seconds, reader=reader),
        record=record,
        metadata={"benchmark": "soak"},
        episodes=hook,
        recorder_options={"rrd_batch": rrd_batch},
    )
    summary["scheduling"] = scheduling
    summary["rearms"] = hook.rearms
    summary["balanced_stretches"] = {
        "ended_at_the_limits": len(hook.lengths),
        "shortest_cycles": min(hook.lengths) if hook.lengths else None,
        "median_cycles": sorted(hook.lengths)[len(hook.lengths) // 2] if hook.lengths else None,
    }
    print(json.dumps(summary), flush=True)
    return int(summary["exit_code"])


# ---------------------------------------------------------------- measuring
def fifo_all_threads(pid: int, priority: int) -> str:
    """SCHED_FIFO for every thread of ``pid`` (the emulator stands in for hardware, which
    no other job on the machine can preempt); says what happened."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        for tid in tids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO could not be had ({exc})"
    return f"SCHED_FIFO priority {priority} on {len(tids)} threads"


def rss_kb(pid: int) -> int | None:
    """VmRSS of ``pid`` in KiB, or None once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def linear_fit(xs: list[float], ys: list[float]) -> dict[str, float | None]:
    """Least-squares line y = a + b x: slope, intercept and r^2 (None with < 3 points or no
    spread)."""
    import numpy as np

    if len(xs) < 3:
        return {"slope": None, "intercept": None, "r2": None}
    x, y = np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)
    if np.ptp(x) == 0:
        return {"slope": None, "intercept": None, "r2": None}
    b, a = np.polyfit(x, y, 1)
    ss_res = float(np.sum((y - (a + b * x)) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0
    return {"slope": float(b), "intercept": float(a), "r2": r2}


def canutils_line_bytes(timestamp: float | None = None) -> int:
    """Bytes of one 8-byte frame's line in python-can's canutils log, as the recorder writes
    it (``(seconds.micro) can0 ID#DATA R``), at ``timestamp`` (now by default)."""
    import can

    buf = io.StringIO()
    writer = can.CanutilsLogWriter(buf, channel="can0")
    msg = can.Message(
        arbitration_id=0x180,
        data=bytes(8),
        is_extended_id=False,
        timestamp=time.time() if timestamp is None else timestamp,
        is_rx=True,
    )
    writer.on_message_received(msg)
    return len(buf.getvalue().encode())


def predicted_bytes_per_cycle(period: float, bus_load: float) -> dict[str, float]:
    frames = FRAMES_PER_CYCLE + HEARTBEAT_HZ * period + bus_load * period
    line = canutils_line_bytes()
    return {"frames_per_cycle": frames, "line_bytes": line, "bytes_per_cycle": frames * line}


def count_lines(path: Path) -> int:
    """Newlines in a (possibly large) file, read in 1 MiB blocks."""
    n = 0
    with path.open("rb") as f:
        while block := f.read(1 << 20):
            n += block.count(b"\n")
    return n


def analyse(
    samples: list[dict[str, Any]],
    summary: dict[str, Any] | None,
    *,
    warmup: float,
    period: float,
    bus_load: float,
    can_log: Path | None,
) -> dict[str, Any]:
    """The figures of a run from its samples and the controller's summary."""
    out: dict[str, Any] = {}
    s = summary or {}
    pe = s.get("period_error_ms") or {}
    out["loop"] = {
        k: s.get(k)
        for k in (
            "cycles",
            "active_cycles",
            "overruns",
            "skipped_cycles",
            "period_error_ms",
            "latency_ms",
            "stale_cycles",
            "sync_errors",
            "crc_errors",
            "send_errors",
            "state",
            "fault_reason",
            "exit_code",
            "outcome",
            "rearms",
            "balanced_stretches",
        )
    }
    live = [x for x in samples if x["rss_kb"] is not None]
    after = [x for x in live if x["t"] >= warmup]
    rss: dict[str, Any] = {"warmup_s": warmup, "samples": len(after)}
    if after:
        first, last = after[0]["rss_kb"], after[-1]["rss_kb"]
        fit = linear_fit([x["t"] for x in after], [x["rss_kb"] for x in after])
        rss.update(
            start_mb=first / 1024,
            end_mb=last / 1024,
            max_mb=max(x["rss_kb"] for x in after) / 1024,
            growth_mb=(last - first) / 1024,
            slope_mb_per_hour=None if fit["slope"] is None else fit["slope"] * 3600 / 1024,
        )
    out["rss"] = rss
    pred = predicted_bytes_per_cycle(period, bus_load)
    logs: dict[str, Any] = {"predicted": pred}
    for key in ("can_bytes", "rrd_bytes"):
        pts = [x for x in samples if x[key] > 0]
        fit = linear_fit([x["t"] for x in pts], [x[key] for x in pts])
        per_cycle = None if fit["slope"] is None else fit["slope"] * period
        logs[key] = {
            "final": pts[-1][key] if pts else 0,
            "slope_bytes_per_s": fit["slope"],
            "r2": fit["r2"],
            "bytes_per_cycle": per_cycle,
        }
    can_fit = logs["can_bytes"]["bytes_per_cycle"]
    logs["can_measured_over_predicted"] = (
        None if can_fit is None else can_fit / pred["bytes_per_cycle"]
    )
    if can_log is not None and can_log.exists() and s.get("cycles"):
        lines = count_lines(can_log)
        total = can_log.stat().st_size
        logs["can_file"] = {
            "bytes": total,
            "lines": lines,
            "frames_per_cycle": lines / s["cycles"],
            "line_bytes": total / lines if lines else None,
            "bytes_per_cycle": total / s["cycles"],
            "predicted_bytes": pred["bytes_per_cycle"] * s["cycles"],
        }
    out["logs"] = logs
    p99 = pe.get("p99")
    growth = rss.get("growth_mb")
    can_r2 = logs["can_bytes"]["r2"]
    ratio = logs["can_measured_over_predicted"]
    out["targets"] = {
        "zero_overruns": s.get("overruns") == 0,
        "period_error_p99_under_0.5_ms": p99 is not None and p99 < TARGETS["period_error_p99_ms"],
        "rss_growth_under_5_mb": growth is not None and growth < TARGETS["rss_growth_mb"],
        "log_growth_linear": can_r2 is not None and can_r2 > 0.999,
        "log_growth_as_predicted": ratio is not None and abs(ratio - 1) < 0.05,
    }
    return out


# ---------------------------------------------------------------- the run
def soak(
    minutes: float,
    *,
    hog: bool,
    bus_load: float,
    sample_interval: float,
    warmup: float | None,
    folder: Path,
    partial: Any = None,
    rt: bool = False,
    rrd_batch: int = 200,
    reader: str = "direct",
) -> dict[str, Any]:
    from hil.emulator import ServeProcess

    seconds = minutes * 60
    warm = min(60.0, seconds / 4) if warmup is None else warmup
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CI": os.environ.get("CI", "true")}
    hog_proc = None
    if hog:
        hog_proc = multiprocessing.Process(target=_hog, args=(time.time() + seconds + 120,))
        hog_proc.start()
    record = folder / "run"
    samples: list[dict[str, Any]] = []
    summary: dict[str, Any] | None = None
    node_stats: dict[str, Any] = {}
    self_rss: list[int] = []
    emulator_scheduling = "normal priority"
    try:
        with ServeProcess.slcan(
            "cartpole", mode="realtime", bus_load=bus_load or None, env=env, ready_timeout=60
        ) as node:
            if rt:
                time.sleep(0.3)  # the bus-load thread starts after the ready line
                emulator_scheduling = fifo_all_threads(node.proc.pid, 40)
            with (folder / "controller.stderr").open("w") as err:
                ctl = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "benchmarks.soak",
                        "--child",
                        node.channel,
                        str(record),
                        str(seconds),
                        "rt" if rt else "normal",
                        str(rrd_batch),
                        reader,
                    ],
                    stdout=subprocess.PIPE,
                    stderr=err,
                    text=True,
                    env=env,
                    cwd=str(ROOT),
                )
                can_log, rrd = record / "can.log", record / "run.rrd"
                t0 = None
                next_sample = time.monotonic()
                next_partial = time.monotonic() + 60
                limit = time.monotonic() + seconds + 300  # bounded: start-up and close
                while ctl.poll() is None and time.monotonic() < limit:
                    now = time.monotonic()
                    if t0 is None and size(can_log) > 0:
                        t0 = now  # the loop has started: its first cycle is on disk
                    if t0 is not None and now >= next_sample:
                        next_sample += sample_interval
                        samples.append(
                            {
                                "t": round(now - t0, 3),
                                "rss_kb": rss_kb(ctl.pid),
                                "can_bytes": size(can_log),
                                "rrd_bytes": size(rrd),
                            }
                        )
                        own = rss_kb(os.getpid())
                        if own is not None:
                            self_rss.append(own)
                    if partial is not None and now >= next_partial:
                        next_partial += 60
                        partial({"complete": False, "samples": samples})
                    time.sleep(min(0.2, sample_interval / 4))
                if ctl.poll() is None:
                    ctl.kill()
                out, _ = ctl.communicate(timeout=60)
            lines = [ln for ln in out.splitlines() if ln.startswith("{")]
            summary = json.loads(lines[-1]) if lines else None
            _, node_stats = node.stop()
    finally:
        if hog_proc is not None:
            hog_proc.terminate()
            hog_proc.join()
    result = analyse(
        samples,
        summary,
        warmup=warm,
        period=0.05,
        bus_load=bus_load,
        can_log=record / "can.log",
    )
    result["controller_exit_code"] = ctl.returncode
    result["scheduling"] = {
        "controller": (summary or {}).get("scheduling"),
        "emulator": emulator_scheduling,
    }
    result["emulator"] = node_stats
    result["samples"] = samples
    result["benchmark_rss_mb"] = {
        "first": self_rss[0] / 1024 if self_rss else None,
        "last": self_rss[-1] / 1024 if self_rss else None,
    }
    if summary is None:
        result["controller_stderr_tail"] = (folder / "controller.stderr").read_text()[-2000:]
    return result


def name_of(hog: bool, bus_load: float, rt: bool = False) -> str:
    return (
        "soak"
        + ("-rt" if rt else "")
        + ("-hog" if hog else "")
        + (f"-load{bus_load:g}" if bus_load else "")
    )


def _fmt(value: Any, spec: str = ".3f") -> str:
    return "n/a" if value is None else format(value, spec)


def table(result: dict[str, Any]) -> str:
    p = result["params"]
    loop, rss, logs, tg = result["loop"], result["rss"], result["logs"], result["targets"]
    pe = loop.get("period_error_ms") or {}
    lat = loop.get("latency_ms") or {}
    can_b, rrd_b, pred = logs["can_bytes"], logs["rrd_bytes"], logs["predicted"]
    slope = rss.get("slope_mb_per_hour")
    slope_60 = None if slope is None else slope * (60 - rss["warmup_s"] / 60) / 60
    cmd = (
        f"python -m benchmarks.soak --minutes {p['minutes']:g}"
        + (" --rt" if p.get("rt") else "")
        + (" --hog" if p["hog"] else "")
        + (f" --rrd-batch {p['rrd_batch']}" if p.get("rrd_batch", 200) != 200 else "")
        + (f" --bus-load {p['bus_load']:g}" if p["bus_load"] else "")
        + (" --reader thread" if p.get("reader") == "thread" else "")
    )
    title = f"## Soak: cart-pole in real time for {p['minutes']:g} min" + (
        " (CPU hog on the other core)" if p["hog"] else ""
    )
    if p["bus_load"]:
        title += f", {p['bus_load']:g} unrelated frames/s on the bus"
    if p.get("rt"):
        title += ", SCHED_FIFO"
    sched = result.get("scheduling", {})

    def ok(key: str) -> str:
        return "yes" if tg[key] else "**no**"

    lines = [
        title,
        "",
        f"Made by `{cmd}` on {result['when']}: firmware-sim serve (realtime) behind the SLCAN "
        "pty, the controller in its own process (shipped CRPI policy, Kalman filter, CAN log "
        "and rrd recorded), RSS and file sizes sampled every "
        f"{p['sample_interval']:g} s. Scheduling: controller {sched.get('controller')}, "
        f"emulator {sched.get('emulator')}. {result.get('note', '')}",
        "",
        "| measurement | value | target | met |",
        "|---|---|---|---|",
        f"| cycles, overruns (skipped) | {loop.get('cycles')}, {loop.get('overruns')} "
        f"({loop.get('skipped_cycles')}) | 0 overruns | {ok('zero_overruns')} |",
        f"| period error p50 / p99 / max | {_fmt(pe.get('p50'))} / {_fmt(pe.get('p99'))} / "
        f"{_fmt(pe.get('max'))} ms | p99 < 0.5 ms | {ok('period_error_p99_under_0.5_ms')} |",
        f"| Sync -> command latency p50 / p99 / max | {_fmt(lat.get('p50'), '.2f')} / "
        f"{_fmt(lat.get('p99'), '.2f')} / {_fmt(lat.get('max'), '.2f')} ms | | |",
        f"| stale cycles, late answers, crc errors | {loop.get('stale_cycles')}, "
        f"{loop.get('sync_errors')}, {loop.get('crc_errors')} | 0 | |",
        f"| re-arms at the absorbing limits (the policy let the pole or cart go), median "
        f"stretch | {loop.get('rearms')}, "
        f"{(loop.get('balanced_stretches') or {}).get('median_cycles')} cycles | | |",
        f"| RSS after {rss['warmup_s']:g} s warm-up: start -> end (max) | "
        f"{_fmt(rss.get('start_mb'), '.1f')} -> {_fmt(rss.get('end_mb'), '.1f')} "
        f"({_fmt(rss.get('max_mb'), '.1f')}) MB | | |",
        f"| RSS growth in this run (fitted slope) | {_fmt(rss.get('growth_mb'), '.2f')} MB "
        f"({_fmt(rss.get('slope_mb_per_hour'), '.2f')} MB/h, so "
        f"{_fmt(slope_60, '.1f')} MB in 60 min) | < 5 MB | {ok('rss_growth_under_5_mb')} |",
        f"| can.log growth: fitted, r^2 | {_fmt(can_b['bytes_per_cycle'], '.1f')} B/cycle, "
        f"{_fmt(can_b['r2'], '.6f')} | linear | {ok('log_growth_linear')} |",
        f"| can.log predicted: {pred['frames_per_cycle']:g} frames/cycle x "
        f"{pred['line_bytes']} B | {pred['bytes_per_cycle']:.1f} B/cycle "
        f"(measured/predicted {_fmt(logs['can_measured_over_predicted'], '.3f')}) | +-5% | "
        f"{ok('log_growth_as_predicted')} |",
        f"| run.rrd growth: fitted, r^2 | {_fmt(rrd_b['bytes_per_cycle'], '.1f')} B/cycle, "
        f"{_fmt(rrd_b['r2'], '.6f')} | | |",
        f"| files at the end: can.log, run.rrd | {can_b['final'] / 1e6:.2f} MB, "
        f"{rrd_b['final'] / 1e6:.2f} MB | | |",
        f"| run ended | {loop.get('state')}"
        + (f": {loop['fault_reason']}" if loop.get("fault_reason") else "")
        + " | the full duration | |",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        return child(
            argv[1],
            Path(argv[2]),
            float(argv[3]),
            rt=argv[4] == "rt",
            rrd_batch=int(argv[5]),
            reader=argv[6] if len(argv) > 6 else "direct",
        )
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.soak",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--minutes", type=float, default=60.0, help="realtime run length [60]")
    ap.add_argument("--hog", action="store_true", help="a busy loop on the other core")
    ap.add_argument(
        "--bus-load", type=float, default=0.0, metavar="HZ", help="unrelated frames/s [0]"
    )
    ap.add_argument(
        "--rt",
        action="store_true",
        help="SCHED_FIFO for the controller (hil run --rt) and the emulator's threads",
    )
    ap.add_argument(
        "--rrd-batch",
        type=int,
        default=200,
        help="RunRecorder's rrd_batch (cycles per rerun send): the rrd's memory cost [200]",
    )
    ap.add_argument(
        "--reader",
        choices=("direct", "thread"),
        default="direct",
        help="the loop's reader (hil.loop.LoopConfig.reader): direct reads on the loop's "
        "thread, thread in a can.Notifier [direct]",
    )
    ap.add_argument("--sample-interval", type=float, default=5.0, help="seconds [5]")
    ap.add_argument("--warmup", type=float, help="seconds excluded from the RSS growth")
    ap.add_argument("--keep", type=Path, help="keep the run folder here (else a temporary one)")
    ap.add_argument("--note", default="", help="a sentence added to the RESULTS.md section")
    ap.add_argument("--no-write", action="store_true", help="do not touch docs/ or results/")
    args = ap.parse_args(argv)
    if not args.minutes > 0 or not args.sample_interval > 0 or args.bus_load < 0:
        print(
            "error: --minutes and --sample-interval must be > 0, --bus-load >= 0", file=sys.stderr
        )
        return 2
    name = (
        name_of(args.hog, args.bus_load, args.rt)
        + (f"-rrd{args.rrd_batch}" if args.rrd_batch != 200 else "")
        + ("-thread" if args.reader == "thread" else "")
    )
    params = {
        "minutes": args.minutes,
        "rt": args.rt,
        "rrd_batch": args.rrd_batch,
        "reader": args.reader,
        "hog": args.hog,
        "bus_load": args.bus_load,
        "sample_interval": args.sample_interval,
    }
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())

    def partial(extra: dict[str, Any]) -> None:
        if not args.no_write:
            write_json(name, {"benchmark": "soak", "params": params, "when": when, **extra})

    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        folder_cm: Any = None
        folder = args.keep
    else:
        folder_cm = tempfile.TemporaryDirectory(prefix="crpi-hil-soak-")
        folder = Path(folder_cm.name)
    try:
        result = soak(
            args.minutes,
            hog=args.hog,
            bus_load=args.bus_load,
            sample_interval=args.sample_interval,
            warmup=args.warmup,
            folder=folder,
            partial=partial,
            rt=args.rt,
            rrd_batch=args.rrd_batch,
            reader=args.reader,
        )
    finally:
        if folder_cm is not None:
            folder_cm.cleanup()
    result = {
        "benchmark": "soak",
        "complete": True,
        "params": params,
        "when": when,
        "note": args.note,
        **result,
        "machine": machine(),
    }
    if not args.no_write:
        write_json(name, result)
        update_section(name, table(result))
    emit({k: v for k, v in result.items() if k != "samples"})
    return 0 if all(result["targets"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
