"""The runs of CI's vcan stage, made inside the VM (``scripts/vcan_vm.sh``): the socketcan
path under a real Linux kernel, with can-utils as the peers no one here wrote.

    python scripts/vcan_runs.py OUT

One after the other on vcan0 (``RUN_IDS``):

* **realtime**, per demo task (the cart-pole, the P3-AT): ``candump -L vcan0`` from before
  the node boots to after the run; ``firmware-sim serve --plant P --interface socketcan
  --channel vcan0 --mode realtime`` and ``hil run`` against it in realtime for
  ``CRPI_VCAN_SECONDS`` (60 s), recorded. In the P3-AT's run ``cangen vcan0 -g 0.25`` loads
  the bus (other ECUs' frames, with a counter), and after it ``cansend`` injects a command
  with a bad crc, then the same command with its crc right.
* **lockstep**, the cart-pole: the same commands and peers in lockstep, ``LOCKSTEP_CYCLES``
  cycles, cangen sending ``LOCKSTEP_LOAD`` frames during the run. Lockstep has no deadline
  to miss, so the checks of the peers hold on a full run also under TCG, where the
  realtime runs end within seconds (docs/RESULTS.md).

``hil run`` is started through ``scripts/after_node.py``: its imports overlap the node's
start; it waits until serve has printed its ready line, then runs ``hil run`` in that
process.

Each candump is stopped only once it has read the whole run: after the run (and after the
injection) ``scripts/vcan_peers.py`` sends an end marker (id 0x7FF) with cansend and waits
until candump's log holds it; a candump that has not read it within 30 s is a failure that
says which log fell behind and by how many frames (and this script exits 1).

Each run leaves a folder ``OUT/<kind>-<task>``: ``candump.log``, the run's own ``run/``
(can.log, run.rrd, summary.json), ``candump-cansend.log`` and ``cansend.txt`` (what cansend
sent), and ``vcan-run.json`` (the commands, exit codes, the summary, the node's statistics,
the load, the injection, each candump's end marker (``drained``), the seconds it took, and
``accel``: "tcg" inside ``scripts/vm``). ``tests/test_vcan.py`` checks
them (on the host, where the checks run at native speed: ``CRPI_VCAN_RUNS=OUT``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import can  # noqa: E402
from vcan_peers import behind, describe, drain  # noqa: E402

from hil.demo import demo_tasks  # noqa: E402
from hil.protocol import Codec, E2ESender  # noqa: E402
from hil.tasks import Task, get_task  # noqa: E402

CHANNEL = os.environ.get("CRPI_VCAN_CHANNEL", "vcan0")
SECONDS = float(os.environ.get("CRPI_VCAN_SECONDS", "60"))
# 4,000 frames/s nominal; -p: when the kernel's queue is full (ENOBUFS), cangen waits up to
# 1 s for room instead of exiting (a TCG guest on a loaded host falls behind now and then)
CANGEN = os.environ.get("CRPI_VCAN_CANGEN", "-g 0.25 -p 1000").split()
LOAD_ID = 0x300  # outside the contract (firmware_sim.busload.BUS_LOAD_IDS)
# candump's log format, a receive queue of 8 MiB (some 10,000 frames: seconds of the load
# while candump is not scheduled), and a DROPCOUNT line (which fails the checks) for any
# frame its socket dropped all the same.
CANDUMP_OPTIONS = ("-L", "-r", str(8 << 20), "-d")
LOCKSTEP_CYCLES = int(os.environ.get("CRPI_VCAN_LOCKSTEP_CYCLES", "600"))
LOCKSTEP_LOAD = 10_000  # cangen frames during the lockstep run
LAUNCHER = ROOT / "scripts" / "after_node.py"
CODEC = Codec()
TASKS = demo_tasks()
CONTROLLER_IDS = {CODEC.frame_id("Sync"), CODEC.frame_id("SimControl")} | {
    CODEC.frame_id(t.command_message) for t in TASKS
}
# A realtime run per demo task, and one lockstep run (the first task: its goal holds for
# any number of cycles). The foreign load and the injection come in the last task's
# realtime run and in the lockstep run: each task has its loaded run.
RUN_IDS = [f"realtime-{t.name}" for t in TASKS] + [f"lockstep-{TASKS[0].name}"]
LOADED = [f"realtime-{TASKS[-1].name}", f"lockstep-{TASKS[0].name}"]


# ---------------------------------------------------------------------- canutils lines
@dataclass(frozen=True)
class Line:
    """One line of a canutils log (``candump -L``, or python-can's writer, which adds R/T)."""

    t: float
    stamp: str  # the timestamp as written, "seconds.micros"
    can_id: int
    data: str  # hex, upper case
    rx: bool | None  # None: candump writes no direction

    @property
    def frame(self) -> tuple[int, str]:
        return self.can_id, self.data

    @property
    def micros(self) -> int:
        sec, _, frac = self.stamp.partition(".")
        return int(sec) * 1_000_000 + int(frac.ljust(6, "0")[:6])


def read_lines(path: Path) -> list[Line]:
    """Every frame line of a canutils log; ValueError for a line that is not one (such as
    candump's DROPCOUNT line: its socket dropped frames)."""
    out = []
    for n, text in enumerate(path.read_text().splitlines(), 1):
        parts = text.split()
        if not (len(parts) in (3, 4) and parts[0][0] == "(" and "#" in parts[2]):
            raise ValueError(f"{path}:{n}: not a frame: {text!r}")
        can_id, _, data = parts[2].partition("#")
        stamp = parts[0][1:-1]
        direction = None if len(parts) == 3 else parts[3] == "R"
        out.append(Line(float(stamp), stamp, int(can_id, 16), data.upper(), direction))
    return out


def by_kernel_time(lines: list[Line]) -> list[Line]:
    """candump writes frames in the order its socket got them, which on a guest with two
    CPUs is not always the order of their kernel timestamps (seen: an answer printed before
    the Sync it answers, each sender's frames queued on its own CPU). Ordered by the kernel's
    receive time, the log is the bus's order."""
    return sorted(lines, key=lambda ln: ln.micros)


def decode(line: Line) -> dict[str, Any]:
    """A contract frame's signals, with the project's codec."""
    msg = can.Message(
        arbitration_id=line.can_id, is_extended_id=False, data=bytes.fromhex(line.data)
    )
    return CODEC.decode(msg)[1]


def counter_of(line: Line) -> int:
    """cangen -D i: the payload is a little-endian counter from 0."""
    return int.from_bytes(bytes.fromhex(line.data), "little")


# ---------------------------------------------------------------------- the runs
def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        raise FileNotFoundError(f"{name} (can-utils) is not on PATH")
    return path


def cangen_ok(rc: int, stopped_by_us: bool, stderr: str) -> bool:
    """Whether cangen kept sending for as long as it should: it ran out its ``-n`` frames
    (exit 0), or it was still sending when this script stopped it (SIGINT), whatever it
    exited with then. Its exit after our stop is no verdict on the load: the VM's cangen
    (Debian's can-utils) exited 0 on one such stop and 1, with nothing on stderr, on two
    others; newer can-utils exit 128 + 2. ``stderr`` is kept in the run's record all the
    same. What it sent is checked frame by frame on its own."""
    del stderr  # recorded beside the verdict, not part of it
    return rc == 0 or stopped_by_us


def _stop(proc: subprocess.Popen[Any], sig: int = signal.SIGINT, timeout: float = 30) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(10)


@dataclass
class Run:
    """Everything one run left behind, and what was done around it. ``kind`` "realtime":
    ``firmware-sim serve`` and ``hil run`` as commands, in realtime; "lockstep": the node
    firmware in a thread and the controller in this process, in lockstep (no deadline to
    miss, so the checks of the peers hold on a full run under TCG too)."""

    kind: str
    folder: Path
    exit_code: int
    summary: dict[str, Any]
    node_stats: dict[str, Any]
    node_id: int
    commands: dict[str, list[str]] = field(default_factory=dict)
    stderr: str = ""
    serve_ready: dict[str, Any] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    load: dict[str, Any] | None = None
    injected: dict[str, Any] | None = None
    drained: list[dict[str, Any]] = field(default_factory=list)  # vcan_peers.drain, per candump
    task_name: str = ""
    accel: str | None = field(default_factory=lambda: os.environ.get("CRPI_VM_ACCEL"))

    @property
    def task(self) -> Task:
        return get_task(self.task_name)

    @property
    def candump(self) -> Path:
        return self.folder / "candump.log"

    @property
    def can_log(self) -> Path:
        return self.folder / "run" / "can.log"

    def one_line(self) -> str:
        s = self.summary
        lat = s.get("latency_ms") or {}
        p99 = "n/a" if lat.get("p99") is None else f"{lat['p99']:.1f} ms"
        why = f" ({s['fault_reason']})" if s.get("fault_reason") else ""
        took = self.seconds.get("until_run_ended", 0)
        return (f"exit {self.exit_code}, {s.get('state')}{why}, {s.get('cycles')} cycles, "
                f"{s.get('overruns')} overruns, {s.get('stale_cycles')} stale, "
                f"Sync->command p99 {p99}, {took:.0f} s")  # fmt: skip

    def save(self) -> None:
        (self.folder / "vcan-run.json").write_text(json.dumps(vars(self), default=str, indent=1))

    @classmethod
    def load_from(cls, folder: Path) -> Run:
        kept = json.loads((folder / "vcan-run.json").read_text())
        kept["folder"] = folder  # wherever the folders were copied to
        return cls(**kept)


def _wait_for(predicate: Any, timeout: float, step: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return False


def _bus_open(can_log: Path) -> bool:
    """The controller opened the bus: its first frames (the SimControl staging) are in its
    can.log (the recorder writes them as it sends them, flushed at the first cycle)."""
    try:
        return can_log.stat().st_size > 0
    except FileNotFoundError:
        return False


def _cangen(*extra: str) -> list[str]:
    return [_tool("cangen"), CHANNEL, *extra, "-I", f"{LOAD_ID:X}", "-L", "8", "-D", "i"]


def _inject(task: Task, folder: Path, can_log: Path, node_id: int) -> dict[str, Any]:
    """cansend, as any tool on the bus would: clear the node's faults, a Sync, then the
    task's command (enabled, answering that Sync, the next alive counter) with its crc
    flipped, two more Syncs, the same command with its crc right (answering the last Sync),
    and six more Syncs. In lockstep the node's heartbeat comes every second Sync and its
    watchdog counts Syncs (it trips at the 4th without a command); in realtime both go by the
    clock (0.2 s between the frames).
    candump records it."""
    cansend = _tool("cansend")
    cmd_id, sync_id = CODEC.frame_id(task.command_message), CODEC.frame_id("Sync")
    sent = [ln for ln in read_lines(can_log) if ln.can_id == cmd_id]
    alive = (int(sent[-1].data[12:14], 16) + 1) & 0xFF if sent else 0
    k = 0xA0

    def command(sync: int) -> bytes:
        sender = E2ESender(CODEC, task.command_message)
        sender.alive = alive
        return bytes(sender.frame({**task.zero_command(), "enable": 1}, sync).data)

    bad = command(k)
    bad = bad[:7] + bytes([bad[7] ^ 0xFF])
    good = command(k + 2)
    clear = CODEC.encode("SimControl", {"command": 1, "target_node": node_id})
    steps = [("clear", clear.arbitration_id, bytes(clear.data))]
    steps += [("sync", sync_id, bytes([k] + [0] * 7)), ("bad_crc", cmd_id, bad)]
    steps += [("sync", sync_id, bytes([k + n] + [0] * 7)) for n in (1, 2)]
    steps += [("good_crc", cmd_id, good)]
    steps += [("sync", sync_id, bytes([k + n] + [0] * 7)) for n in range(3, 9)]
    times: dict[str, float] = {}
    log = folder / "candump-cansend.log"
    # what cansend sent, in canutils' format (vcan_peers.behind counts candump's log against it)
    with log.open("w") as fh, (folder / "cansend.txt").open("w") as sent:
        dump = subprocess.Popen([_tool("candump"), *CANDUMP_OPTIONS, CHANNEL], stdout=fh)
        time.sleep(0.5)
        for name, fid, payload in steps:
            now = time.time()
            times.setdefault(name, now)
            frame = f"{fid:03X}#{payload.hex().upper()}"
            sent.write(f"({now:.6f}) {CHANNEL} {frame}\n")
            subprocess.run([cansend, CHANNEL, frame], check=True)
            time.sleep(0.2)
        drained = drain(dump, log, CHANNEL, name="candump (cansend)")
    return {"times": times, "bad": bad.hex().upper(), "good": good.hex().upper(),
            "drained": drained}  # fmt: skip


def _start_args(task: Task) -> str:
    return ",".join("0" for _ in task.plant_state_names)  # at rest at the origin


def cli_run(task: Task, folder: Path, env: dict[str, str], *, mode: str, load: bool) -> Run:
    """``firmware-sim serve`` and ``hil run`` in ``mode``, candump from before the node boots
    to after the run; with ``load``, cangen during the run and cansend after it. Realtime:
    ``SECONDS`` long, the controller under SCHED_FIFO 50 (``hil run --rt``), the node 40 (as
    benchmarks.soak runs them). Lockstep: ``LOCKSTEP_CYCLES`` cycles, and cangen sends
    ``LOCKSTEP_LOAD`` frames."""
    from hil.policies import shipped_policy_path

    bindir = Path(sys.executable).parent
    folder.mkdir(parents=True)
    t0 = time.monotonic()
    seconds: dict[str, float] = {}
    serve_argv = [
        str(bindir / "firmware-sim"), "serve", "--plant", task.name,
        "--interface", "socketcan", "--channel", CHANNEL, "--mode", mode, "--seed", "0",
    ]  # fmt: skip
    length = (
        ["--duration", f"{SECONDS:g}", "--rt"]
        if mode == "realtime"
        else ["--cycles", str(LOCKSTEP_CYCLES)]
    )
    hil_argv = [
        "hil", "run", "--task", task.name, "--policy", str(shipped_policy_path(task.name)),
        "--interface", "socketcan", "--channel", CHANNEL, "--mode", mode, *length,
        f"--start={_start_args(task)}", "--record", str(folder / "run"),
    ]  # fmt: skip
    # hil run's imports overlap the node's start (scripts/after_node.py), then it runs.
    ready_file = folder / ".serve-ready"
    launch = [sys.executable, str(LAUNCHER), "--ready-file", str(ready_file), "--", *hil_argv]
    load_info: dict[str, Any] | None = None
    with (folder / "candump.log").open("w") as dump_file:
        dump = subprocess.Popen([_tool("candump"), *CANDUMP_OPTIONS, CHANNEL], stdout=dump_file)
        time.sleep(0.5)  # candump has its socket bound before the node boots
        node = subprocess.Popen(
            serve_argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )
        hil = subprocess.Popen(
            launch, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )
        cangen = None
        try:
            assert node.stdout is not None
            ready = json.loads(node.stdout.readline() or "{}")
            if not ready.get("ready"):
                raise RuntimeError(f"firmware-sim serve did not start: {node.stderr}")
            os.sched_setscheduler(node.pid, os.SCHED_FIFO, os.sched_param(40))
            ready_file.touch()  # hil run may start now
            seconds["serve_ready"] = time.monotonic() - t0
            if load:
                can_log = folder / "run" / "can.log"
                _wait_for(lambda: _bus_open(can_log) or hil.poll() is not None, 900)
                if mode == "realtime":
                    argv = _cangen(*CANGEN)
                else:
                    argv = _cangen(*CANGEN, "-n", str(LOCKSTEP_LOAD))
                cangen = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
                started = time.time()
                # Realtime: stop the load 3 s before the run's end (or when the run ends
                # early), so that every frame it sent came while the controller was on the
                # bus. Lockstep: cangen stops after its frames (or with the run).
                limit = SECONDS - 3 if mode == "realtime" else 900
                _wait_for(lambda: hil.poll() is not None or cangen.poll() is not None, limit)
                stopped = time.time()
                ours = cangen.poll() is None  # still sending: this script stops it
                rc = _stop(cangen)
                err = cangen.stderr.read() if cangen.stderr is not None else ""
                load_info = {"argv": argv, "started": started, "stopped": stopped, "rc": rc,
                             "stopped_by_us": ours, "stderr": err[-2000:],
                             "ok": cangen_ok(rc, ours, err)}  # fmt: skip
            out, err = hil.communicate(timeout=SECONDS + 900)
            seconds["until_run_ended"] = time.monotonic() - t0
        finally:
            for proc in (cangen, hil):
                if proc is not None and proc.poll() is None:
                    proc.kill()
                    proc.wait(10)
            # candump is stopped once it has read the end marker, i.e. the whole run
            drained = [drain(dump, folder / "candump.log", CHANNEL, name="candump")]
        injected = None
        try:
            if load:
                injected = _inject(task, folder, folder / "run" / "can.log", task.node_id)
        finally:
            _stop(node, signal.SIGTERM)
            _, node_err = node.communicate()
    stats = [ln for ln in node_err.splitlines() if ln.startswith("{")]
    run = Run(
        kind=mode, folder=folder, exit_code=hil.returncode,
        summary=json.loads(out.strip().splitlines()[-1]) if out.strip() else {},
        node_stats=json.loads(stats[-1])["stats"] if stats else {}, node_id=task.node_id,
        commands={"serve": serve_argv, "hil_run": hil_argv}, stderr=err[-4000:],
        serve_ready=ready, seconds=seconds, load=load_info, injected=injected,
        drained=drained + ([injected["drained"]] if injected else []), task_name=task.name,
    )  # fmt: skip
    run.save()
    return run


def make_runs(root: Path, env: dict[str, str] | None = None) -> dict[str, Run]:
    """All the runs (``RUN_IDS``), one after the other on one bus, under ``root``."""
    if not os.path.exists(f"/sys/class/net/{CHANNEL}"):
        raise FileNotFoundError(f"no {CHANNEL} here (scripts/vm brings one up)")
    env = dict(os.environ if env is None else env)
    env["PYTHONPATH"] = str(ROOT) + (
        os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else ""
    )
    env["CI"] = "true"
    made: dict[str, Run] = {}
    for rid in RUN_IDS:
        mode, _, name = rid.partition("-")
        made[rid] = cli_run(get_task(name), root / rid, env, mode=mode, load=rid in LOADED)
        print(f"vcan_runs: {rid}: {made[rid].one_line()}", flush=True)
        for line in lagging(made[rid]):
            print(f"vcan_runs: {rid}: error: {line}", flush=True)
    return made


def lagging(run: Run) -> list[str]:
    """What went wrong with the run's loggers: each candump that had not read its end marker
    when it was stopped, and then (counted from the logs) each logger that fell behind and
    by how many frames. Empty when every candump read the whole run."""
    errors = [d["error"] for d in run.drained if not d.get("read")]
    if not run.drained:
        errors.append("no candump was drained (a run of an older scripts/vcan_runs.py)")
    if errors:
        errors += describe(behind(run.folder, CONTROLLER_IDS, read_lines))
    return errors


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python scripts/vcan_runs.py OUT", file=sys.stderr)
        return 2
    root = Path(args[0])
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    made = make_runs(root)
    print(f"vcan_runs: {len(RUN_IDS)} runs in {time.monotonic() - t0:.0f} s", flush=True)
    return 1 if any(lagging(run) for run in made.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
