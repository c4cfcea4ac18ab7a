"""The vcan stage's loggers (``scripts/vcan_peers.py``): a candump is stopped only once its log
holds the end marker, so a candump behind the bus still records every frame; one that
cannot catch up fails with its own message; and the count of how far each logger fell
behind names it.

The tests of a real candump are marked ``vcan`` (CI's VM runs them); they hold candump back
with SIGSTOP, as a loaded TCG guest does when it leaves candump unscheduled, while frames
queue in its socket. The counting tests read real log files and run anywhere.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from vcan_peers import MARKER_ID, behind, describe, drain
from vcan_runs import CANDUMP_OPTIONS, CHANNEL, CONTROLLER_IDS, Run, cangen_ok, lagging, read_lines

FRAMES = 500  # queued while candump is held back: well inside its 8 MiB queue


def _candump(log: Path) -> subprocess.Popen[bytes]:
    """candump as the runs start it, once it is seen to read the bus (a probe frame in its
    log), so that no frame sent after this returns can come before its socket is bound."""
    candump = shutil.which("candump")
    if candump is None:
        pytest.fail("candump (can-utils) is not on PATH: scripts/vm puts it there")
    proc = subprocess.Popen([candump, *CANDUMP_OPTIONS, CHANNEL], stdout=log.open("w"))
    with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
        end = time.monotonic() + 60
        while "7FE#" not in log.read_text():
            assert time.monotonic() < end, "candump printed no frame within 60 s"
            bus.send(can.Message(arbitration_id=0x7FE, data=b"probe", is_extended_id=False))
            time.sleep(0.2)
    return proc


def _queue_behind_a_stopped_candump(proc: subprocess.Popen[bytes]) -> list[str]:
    """Stop candump (SIGSTOP), send ``FRAMES`` frames with a counter: they wait in its
    socket's queue. Returns them as candump writes them (ID#DATA)."""
    os.kill(proc.pid, signal.SIGSTOP)
    sent = []
    with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
        for n in range(FRAMES):
            data = n.to_bytes(8, "little")
            bus.send(can.Message(arbitration_id=0x301, data=data, is_extended_id=False))
            sent.append(f"301#{data.hex().upper()}")
    return sent


def _logged(log: Path) -> list[str]:
    return [f"{ln.can_id:03X}#{ln.data}" for ln in read_lines(log) if ln.can_id == 0x301]


@pytest.mark.vcan
def test_a_candump_behind_the_bus_is_stopped_only_after_it_read_everything(
    tmp_path: Path,
) -> None:
    """A candump held back while the frames queue, then let go: drained, its log holds
    every frame and then the marker. Stopped as the runs stopped it before (SIGINT as soon
    as the run is over), the same candump leaves the queued frames unread."""
    log = tmp_path / "candump.log"
    proc = _candump(log)
    sent = _queue_behind_a_stopped_candump(proc)
    os.kill(proc.pid, signal.SIGCONT)
    d = drain(proc, log, CHANNEL, name="candump")
    assert d["read"] and d["rc"] == 0 and "error" not in d, d
    assert _logged(log) == sent
    marks = [f"{ln.can_id:03X}#{ln.data}" for ln in read_lines(log) if ln.can_id == MARKER_ID]
    assert marks == [d["marker"]]

    # The stop without the marker: SIGINT reaches candump before it reads its queue.
    old = tmp_path / "candump-old.log"
    proc = _candump(old)
    _queue_behind_a_stopped_candump(proc)
    proc.send_signal(signal.SIGINT)
    os.kill(proc.pid, signal.SIGCONT)
    assert proc.wait(30) == 0
    assert len(_logged(old)) < FRAMES // 2, "candump read its queue after SIGINT after all"


@pytest.mark.vcan
def test_a_candump_that_never_reads_the_marker_fails_with_its_own_message(
    tmp_path: Path,
) -> None:
    """A candump that stays held back (SIGSTOP) past the timeout: the drain says it had not
    read the marker, names the log, and stops it all the same."""
    log = tmp_path / "candump.log"
    proc = _candump(log)
    _queue_behind_a_stopped_candump(proc)
    d = drain(proc, log, CHANNEL, name="candump", timeout=3)
    assert not d["read"] and proc.returncode is not None, d
    assert d["error"].startswith(f"candump (candump.log) had not read the end marker {d['marker']}")
    assert "not within 3 s" in d["error"], d


def _write(path: Path, frames: list[tuple[float, int, str, str | None]]) -> None:
    """A canutils log: (time, id, data, "R"/"T" as python-can writes, None as candump)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(
        f"({t:.6f}) vcan0 {i:03X}#{d}" + ("" if rx is None else f" {rx}") + "\n"
        for t, i, d, rx in frames
    ))  # fmt: skip


def _run(folder: Path, cut: int, drained_read: bool) -> Run:
    """A run folder: 40 cycles of Sync (sent) and an answer (received) in hil's can.log;
    candump's log the same frames without its last ``cut`` lines, then the end marker."""
    ours = []
    for k in range(40):
        ours.append((100 + k * 0.05, 0x080, f"{k:02X}00000000000000", "T"))
        ours.append((100 + k * 0.05 + 0.002, 0x180, f"{k:02X}11223344556677", "R"))
    _write(folder / "run" / "can.log", ours)
    dump = [(t, i, d, None) for t, i, d, _ in ours[: len(ours) - cut]]
    _write(folder / "candump.log", [*dump, (103.0, MARKER_ID, "0100000000000000", None)])
    drained = {"peer": "candump", "log": "candump.log", "marker": "7FF#0100000000000000",
               "read": drained_read, "waited_s": 30.0, "rc": 0}  # fmt: skip
    if not drained_read:
        drained["error"] = "candump (candump.log) had not read the end marker (not within 30 s)"
    return Run(kind="lockstep", folder=folder, exit_code=0, summary={}, node_stats={},
               node_id=1, drained=[drained], task_name="cartpole")  # fmt: skip


def test_behind_names_the_logger_and_counts_the_frames_its_log_lacks(tmp_path: Path) -> None:
    r = _run(tmp_path / "cut", cut=7, drained_read=False)
    rows = {row["peer"]: row for row in behind(r.folder, CONTROLLER_IDS, read_lines)}
    assert rows["candump"]["frames"] == 7 and rows["candump"]["of"] == 80, rows
    assert rows["hil run"]["frames"] == 0, rows
    lines = lagging(r)
    assert lines[0].startswith("candump (candump.log) had not read the end marker"), lines
    assert lines[1:] == [
        "candump fell behind: candump.log lacks 7 of the 80 frames in hil run's can.log "
        f"(its last frame {rows['candump']['ends_s_before']:.1f} s earlier)"
    ]
    assert rows["candump"]["ends_s_before"] == pytest.approx(0.152, abs=1e-6)
    # a candump that read its marker and holds every frame: nothing to say
    whole = _run(tmp_path / "whole", cut=0, drained_read=True)
    assert lagging(whole) == [] and describe(behind(whole.folder, CONTROLLER_IDS, read_lines)) == []


@pytest.mark.parametrize(
    ("rc", "ours", "stderr", "ok"),
    [
        (0, False, "", True),  # ran out its -n frames
        (0, True, "", True),
        (1, True, "", True),  # our stop: the VM's cangen, seen
        (130, True, "", True),  # our stop, newer can-utils
        (1, False, "", False),  # it died before our stop
        (1, False, "write: No buffer space available\n", False),
        (130, False, "", False),
    ],
)
def test_cangen_ends_well_on_its_own_or_on_our_stop(rc, ours, stderr, ok) -> None:
    assert cangen_ok(rc, ours, stderr) is ok
