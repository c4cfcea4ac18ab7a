"""Crash safety with real processes (issue 7): ``kill -9`` of ``hil run`` in mid-run, the
emulator killed under a running controller, and writers of ``summary.json`` and policy files
killed in mid-write. Everything runs over the SLCAN pty of ``firmware-sim serve``."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import pytest

from hil.emulator import ServeProcess
from hil.loop import ExitCode
from hil.policies import shipped_policy_path
from hil.protocol import Codec
from hil.recording import read_can_log

CODEC = Codec()
SYNC_ID = CODEC.frame_id("Sync")
SYNC_PREFIX = f" {SYNC_ID:03X}#".encode()


def hil_run(task: str, channel: str, mode: str, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "hil.cli",
        "run",
        "--task",
        task,
        "--policy",
        str(shipped_policy_path(task)),
        "--interface",
        "slcan",
        "--channel",
        channel,
        "--mode",
        mode,
        "--record",
        str(out),
        *extra,
    ]


def wait_for_syncs(log: Path, n: int, proc: subprocess.Popen[str], timeout: float = 90) -> int:
    """Poll the run's CAN log until it holds ``n`` Sync frames (the run is under way)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"hil run ended early ({proc.returncode}): {err}")
        if log.exists():
            found = log.read_bytes().count(SYNC_PREFIX)
            if found >= n:
                return found
        time.sleep(0.05)
    pytest.fail(f"{log} did not reach {n} Sync frames in {timeout} s")


def rrd_rows(path: Path, entity: str) -> int:
    from rerun.chunk import RrdReader

    rows = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # RerunWarning: no footer, as expected after a kill
        reader = RrdReader(path)
        for store in reader.recordings():
            for chunk in reader.stream(store=store):
                if chunk.entity_path == entity and not chunk.is_static:
                    rows += chunk.num_rows
    return rows


@pytest.fixture
def env(cli_env: dict[str, str]) -> dict[str, str]:
    return {**cli_env, "CI": "true"}


# ---------------------------------------------------------------- kill -9 of the controller
def kill_hil_run(
    out: Path, task: str, mode: str, kill_after: int, env: dict[str, str]
) -> tuple[int, int]:
    """``hil run`` recording into ``out``, SIGKILLed once its log holds ``kill_after``
    Syncs. Returns (its return code, the Syncs the node received)."""
    with ServeProcess.slcan(task, mode=mode, env=env) as node:
        proc = subprocess.Popen(
            hil_run(task, node.channel, mode, out),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        try:
            wait_for_syncs(out / "can.log", kill_after, proc)
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        time.sleep(0.3)  # the node takes the last Sync off the pty
        _, node_stats = node.stop()
    return proc.returncode, node_stats["stats"]["syncs"]


@pytest.fixture(scope="module")
def killed_cartpole(
    tmp_path_factory: pytest.TempPathFactory, cli_env: dict[str, str]
) -> tuple[Path, int, int]:
    """One cart-pole lockstep run killed after 300 cycles (shared by two tests)."""
    out = tmp_path_factory.mktemp("killed") / "run"
    code, sent = kill_hil_run(out, "cartpole", "lockstep", 300, {**cli_env, "CI": "true"})
    return out, code, sent


@pytest.mark.parametrize(
    ("task", "mode", "kill_after"),
    [("cartpole", "lockstep", 300), pytest.param("p3at", "realtime", 40, marks=pytest.mark.slow)],
)
def test_kill_9_of_hil_run_leaves_a_log_to_within_one_cycle(
    tmp_path: Path,
    env: dict[str, str],
    request: pytest.FixtureRequest,
    task: str,
    mode: str,
    kill_after: int,
) -> None:
    if task == "cartpole":
        out, returncode, sent = request.getfixturevalue("killed_cartpole")
    else:
        out = tmp_path / "run"
        returncode, sent = kill_hil_run(out, task, mode, kill_after, env)
    log = out / "can.log"
    assert returncode == -signal.SIGKILL
    # every cycle the controller began reached the node: ``sent`` Syncs

    frames, report = read_can_log(log)
    syncs = [m for m in frames if m.arbitration_id == SYNC_ID]
    # The recorder flushes at the end of each cycle: at most the cycle in progress is lost.
    assert sent - 1 <= len(syncs) <= sent, (sent, len(syncs), report)
    assert len(syncs) >= kill_after and report["bad_lines"] == 0

    from hil.logs import load_cycles

    _, cycles, _ = load_cycles(log)
    assert len(cycles) == len(syncs)
    last = cycles[-1]  # the last cycle in the log is whole: measured and commanded
    assert last.measured is not None and last.command is not None, last

    assert not (out / "summary.json").exists()
    assert json.loads((out / "run.json").read_text())["closed"] is False
    entity = f"/{task}/state/{'x' if task == 'cartpole' else 'y'}"
    rrd = rrd_rows(out / "run.rrd", entity)
    # The rrd lags: batches of 20 cycles plus rerun's 0.2 s flush tick.
    assert rrd <= len(syncs)
    print(
        f"{task} {mode}: node saw {sent} Syncs, the log holds {len(syncs)} "
        f"(cut_off {report['cut_off']}), the rrd {rrd} rows of {entity}"
    )


def crpi_train(
    paths: list[Path], out: Path, env: dict[str, str]
) -> subprocess.CompletedProcess[str]:
    """``hil train --from-logs`` with the plain method: what is checked here is how the log
    is read (the learner reads it the same way, and reports the same ``logs``)."""
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "train",
            "--learner",
            "plain",
            "--from-logs",
            *map(str, paths),
            "--out",
            str(out),
            "--n-subset",
            "60",
            "--n-features",
            "10",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )


def test_crpi_train_accepts_a_killed_run_and_reports_the_cut(
    tmp_path: Path, env: dict[str, str], killed_cartpole: tuple[Path, int, int]
) -> None:
    out = killed_cartpole[0]
    log = out / "can.log"
    _, report = read_can_log(log)
    n_syncs = log.read_bytes().count(SYNC_PREFIX)

    # The killed run itself.
    done = crpi_train([out], tmp_path / "policy.npz", env)
    assert done.returncode == 0, done.stderr
    logs = json.loads(done.stdout.strip().splitlines()[-1])["logs"]
    assert logs["cycles"] == n_syncs and logs["samples"] > 0
    assert logs["cut_files"] == ([str(log)] if report["cut_off"] else [])

    # The same log cut inside its last line, as a kill during a write of more than one
    # buffer (or a crash of the machine) leaves it.
    cut = tmp_path / "cut"
    cut.mkdir()
    shutil.copy(out / "run.json", cut / "run.json")
    raw = log.read_bytes()
    last_line = raw.rstrip(b"\n").rfind(b"\n") + 1
    (cut / "can.log").write_bytes(raw[: last_line + 12])
    done = crpi_train([cut], tmp_path / "policy-cut.npz", env)
    assert done.returncode == 0, done.stderr
    logs = json.loads(done.stdout.strip().splitlines()[-1])["logs"]
    assert logs["cut_files"] == [str(cut / "can.log")]
    assert "cut_files" in done.stderr  # the warning line
    assert logs["cycles"] in (n_syncs - 1, n_syncs)  # the half line is dropped, not misread


# ---------------------------------------------------------------- the emulator dies
@pytest.mark.parametrize(
    ("task", "mode"),
    [pytest.param("cartpole", "lockstep", marks=pytest.mark.slow), ("p3at", "realtime")],
)
def test_emulator_killed_mid_run_faults_and_exits_link_lost(
    tmp_path: Path, env: dict[str, str], task: str, mode: str
) -> None:
    out = tmp_path / "run"
    node = ServeProcess.slcan(task, mode=mode, env=env)
    try:
        proc = subprocess.Popen(
            hil_run(task, node.channel, mode, out, "--duration", "600"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        try:
            wait_for_syncs(out / "can.log", 40, proc)
            t_kill = time.time()
            os.kill(node.proc.pid, signal.SIGKILL)
            stdout, stderr = proc.communicate(timeout=60)
            t_exit = time.time()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    finally:
        node.proc.kill()
        node.proc.communicate()
    assert proc.returncode == ExitCode.LINK_LOST, stderr
    assert "Traceback" not in stderr and "FAULT:" in stderr, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == {k: v for k, v in summary.items() if k != "record"}
    assert summary["state"] == "fault" and summary["exit_code"] == ExitCode.LINK_LOST
    assert "bus" in summary["fault_reason"] and summary["stop_sent"] is False
    assert json.loads((out / "run.json").read_text())["closed"] is True

    frames, report = read_can_log(out / "can.log")
    syncs = [m for m in frames if m.arbitration_id == SYNC_ID]
    # Cycles whose Sync could not go out are not in the log: the FAULT came within 2 cycles
    # (a read error at once; a send error on the third failed send in a row).
    failed = summary["cycles"] - len(syncs)
    assert 0 <= failed <= 2, (summary["cycles"], len(syncs))
    assert sum(1 for m in syncs if m.timestamp > t_kill) <= 1
    assert report["bad_lines"] == 0 and not report["cut_off"]
    print(
        f"{task} {mode}: FAULT '{summary['fault_reason']}' after {failed} failed cycles, "
        f"exit {proc.returncode} {t_exit - t_kill:.2f} s after the kill"
    )


# ---------------------------------------------------------------- atomic writes
# A process that forks writer children and SIGKILLs each at a random moment, checking what is
# on disk after every kill. Forking (no new interpreter per kill) makes a kill cost some 40
# ms, so that enough of them land inside a write: the slow writer's file (atomic_write with
# a content written in 64 flushed pieces, about 20 ms) is in mid-write most of its time, and
# a writer that wrote the target in place would leave it torn in most of the kills.
KILLER = r"""
import json, os, random, signal, sys, time
from pathlib import Path
from crpi import load_policy
from crpi._io import atomic_write
from hil.recording import write_json_atomic

folder, policy_path = Path(sys.argv[1]), sys.argv[2]
kills, seed = int(sys.argv[3]), int(sys.argv[4])
policy = load_policy(policy_path)
PIECES = 64

def write_slowly(fh, gen):
    line = f"{gen:012d}".encode() * 80 + b"\n"
    for _ in range(PIECES):
        fh.write(line)
        fh.flush()
        time.sleep(0.0002)
    fh.write(b"end\n")

def write(kind, gen, where=folder):
    if kind == "slow":
        atomic_write(where / "slow.txt", lambda fh: write_slowly(fh, gen))
    elif kind == "summary":
        write_json_atomic(where / "summary.json", {"generation": gen, "end": "complete"})
    else:
        policy.training = {**(policy.training or {}), "generation": gen}
        policy.save(where / "policy.npz")

KINDS = ("slow", "summary", "policy")

def child(base, w, first):
    # each child starts with another of the three writers, so that kills land in each
    order = KINDS[first:] + KINDS[:first]
    for gen in range(base, base + 100_000):  # bounded; killed long before
        for kind in order:
            write(kind, gen)
            os.write(w, f"{kind} {gen}\n".encode())

def read(kind):
    path = folder / {"slow": "slow.txt", "summary": "summary.json", "policy": "policy.npz"}[kind]
    if not path.exists():
        return None
    if kind == "slow":
        lines = path.read_bytes().split(b"\n")
        gens = {ln[:12] for ln in lines[:PIECES]}
        if len(lines) != PIECES + 2 or lines[PIECES] != b"end" or len(gens) != 1:
            raise ValueError(f"torn: {len(lines)} lines")
        return int(gens.pop())
    if kind == "summary":
        data = json.loads(path.read_text())
        if data["end"] != "complete":
            raise ValueError("incomplete")
        return data["generation"]
    return load_policy(path).training["generation"]

# The kills land within 1.5 times one round of the three writes, timed here first (in a
# folder of its own): on a loaded machine a round takes longer, and a fixed window would
# then kill every writer before its first write completed.
scratch = folder.parent / (folder.name + "-timing")
scratch.mkdir(exist_ok=True)
t0 = time.perf_counter()
for kind in KINDS:
    write(kind, 0, scratch)
window = max(0.04, 1.5 * (time.perf_counter() - t0))
rng = random.Random(seed)
before, problems, mid_write, temps, seen = {}, [], 0, 0, set()
for i in range(kills):
    base = (i + 1) * 1_000_000
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            child(base, w, i % 3)
        finally:
            os._exit(0)
    os.close(w)
    time.sleep(rng.uniform(0.0, window))
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    with os.fdopen(r) as fh:
        reported = [ln.split() for ln in fh.read().splitlines() if ln]
    last = {kind: int(gen) for kind, gen in reported}
    now = {}
    for kind in ("slow", "summary", "policy"):
        if kind in last:
            allowed = {last[kind], last[kind] + 1}
        else:
            allowed = {before[kind], base} if kind in before else {base}
        try:
            gen = read(kind)
        except Exception as exc:
            problems.append(f"kill {i}: {kind}: {type(exc).__name__}: {exc}")
            continue
        if gen is None:
            if kind in last or kind in before:
                problems.append(f"kill {i}: {kind} vanished")
        elif gen not in allowed:
            problems.append(f"kill {i}: {kind} holds generation {gen}, not one of {allowed}")
        else:
            now[kind] = gen
            seen.add(kind)
    before = now
    names = sorted(p.name for p in folder.iterdir())
    for name in names:
        if name not in ("slow.txt", "summary.json", "policy.npz"):
            if not (name.startswith(".") and name.endswith(".tmp")):
                problems.append(f"kill {i}: a leftover named like an output: {name}")
    n = sum(name.endswith(".tmp") for name in names)
    mid_write += n > temps  # this kill left a temporary: it landed inside a write
    temps = n
print(json.dumps({"kills": kills, "mid_write": mid_write, "leftover_temporaries": temps,
                  "written": sorted(seen), "window_s": round(window, 4), "problems": problems}))
"""


def _kill_writers(tmp_path: Path, env: dict[str, str], n: int) -> dict[str, Any]:
    folder = tmp_path / "out"
    folder.mkdir()
    run = subprocess.run(
        [
            sys.executable,
            "-c",
            KILLER,
            str(folder),
            str(shipped_policy_path("cartpole")),
            str(n),
            "0",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_writers_killed_mid_write_leave_old_or_complete_files(
    tmp_path: Path, env: dict[str, str]
) -> None:
    """30 writers killed at random moments: after each kill every file is absent (never
    written), the old one or the new one complete, and leftovers are hidden temporaries."""
    result = _kill_writers(tmp_path, env, 30)
    print({k: v for k, v in result.items() if k != "problems"})
    assert result["problems"] == [], "\n".join(result["problems"][:20])
    assert result["mid_write"] >= 5  # else too few kills tested the interesting moment
    assert result["written"] == ["policy", "slow", "summary"]


@pytest.mark.slow
def test_writers_killed_mid_write_leave_old_or_complete_files_many_times(
    tmp_path: Path, env: dict[str, str]
) -> None:
    result = _kill_writers(tmp_path, env, 1000)
    print({k: v for k, v in result.items() if k != "problems"})
    assert result["problems"] == [], "\n".join(result["problems"][:20])
    assert result["mid_write"] >= 200
