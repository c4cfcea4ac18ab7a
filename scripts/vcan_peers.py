"""The loggers of CI's vcan stage (``scripts/vcan_runs.py``), stopped only once they have read
everything, and a count of how far each fell behind.

candump prints a frame (and flushes its output) when it reads it from its socket; on SIGINT
it leaves its loop and exits, whatever its socket still holds. Under TCG on a loaded host
candump falls seconds behind the bus, so stopping it right after the run cut its log's tail
(seen: candump's log ending 4 s before hil's own, 477 of 600 cycles). Before a candump is
stopped, ``drain`` sends an end marker with cansend, a frame that follows every frame of the
run into candump's socket queue, and waits until candump's log holds it: then candump has
read everything before it. The marker's id is ``MARKER_ID`` (0x7FF, the lowest-priority
standard id, in no message of the DBC, and outside the foreign load's 0x300-0x30F); the
node's kernel filters keep it from the node, and the runs send it only when no controller
is on the bus. Its payload is a count of the markers sent, so that each is its own.

``behind`` counts, for a run's folder, the frames each logger lacks that another one
recorded: candump against hil run's can.log, hil run against candump (while the controller
was on the bus), candump's log of the injection against what cansend sent. The stage prints
these counts for a run that failed (``scripts/vcan_ci.sh``), and the checks name them.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path
from typing import Any

MARKER_ID = 0x7FF
# How long a candump may take to read its queue after the run (at most some 10,000 frames:
# its 8 MiB queue). Under TCG beside a busy host it took well under a second.
DRAIN_SECONDS = 30.0
_sent = 0


def marker_frame() -> str:
    """The next end marker, as cansend takes it (and candump -L writes it)."""
    global _sent
    _sent += 1
    return f"{MARKER_ID:03X}#{_sent.to_bytes(8, 'little').hex().upper()}"


def _tail_holds(path: Path, offset: int, text: str) -> bool:
    try:
        with path.open("rb") as fh:
            fh.seek(max(0, offset))
            return text.encode() in fh.read()
    except FileNotFoundError:
        return False


def drain(
    proc: subprocess.Popen[Any],
    log: Path,
    channel: str,
    *,
    name: str,
    timeout: float = DRAIN_SECONDS,
) -> dict[str, Any]:
    """Send an end marker on ``channel``, wait until ``log`` (``proc``'s candump output) holds
    it, then stop ``proc`` (SIGINT). Returns what happened: ``read`` is False when the marker
    had not arrived after ``timeout`` seconds (or candump had already exited), and then
    ``error`` says so."""
    marker = marker_frame()
    offset = log.stat().st_size if log.exists() else 0
    t0 = time.monotonic()
    cansend = shutil.which("cansend")
    sent = cansend is not None and subprocess.run([cansend, channel, marker]).returncode == 0
    read = False
    if sent:
        end = t0 + timeout
        while time.monotonic() < end and proc.poll() is None:
            if _tail_holds(log, offset - 64, f" {marker}\n"):
                read = True
                break
            time.sleep(0.05)
        read = read or _tail_holds(log, offset - 64, f" {marker}\n")
    waited = time.monotonic() - t0
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        proc.send_signal(signal.SIGCONT)  # a candump stopped (SIGSTOP) takes the SIGINT now
    try:
        rc = proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = proc.wait(10)
    out: dict[str, Any] = {"peer": name, "log": log.name, "marker": marker, "read": read,
                           "waited_s": round(waited, 3), "rc": rc}  # fmt: skip
    if not read:
        why = (
            "cansend could not send it" if not sent
            else f"it had exited ({rc}) first" if proc.returncode is not None and waited < timeout
            else f"not within {timeout:g} s"
        )  # fmt: skip
        out["error"] = (
            f"{name} ({log.name}) had not read the end marker {marker} ({why}): it was stopped "
            "behind the bus, its log lacks the run's last frames"
        )
    return out


# ---------------------------------------------------------------------- how far behind
def lacks(peer: str, log: str, against: str, want: list[Any], got: list[Any]) -> dict[str, Any]:
    """How far ``peer``, whose log ``log`` holds ``got``, is behind ``against``, which holds
    ``want`` (read_lines' lines): ``frames``, how many of ``want``'s ``of`` frames ``got``
    lacks (as multisets of id and data), and ``ends_s_before``, how much earlier ``got``'s
    last frame is than ``want``'s."""
    missing = Counter(ln.frame for ln in want) - Counter(ln.frame for ln in got)
    ends = max(ln.t for ln in want) - max(ln.t for ln in got) if want and got else None
    return {"peer": peer, "log": log, "against": against, "frames": sum(missing.values()),
            "of": len(want), "ends_s_before": None if ends is None else round(ends, 3)}  # fmt: skip


def behind(folder: Path, controller_ids: set[int], read_lines: Any) -> list[dict[str, Any]]:
    """``lacks`` for each logger of the run in ``folder``: candump against hil run's can.log;
    hil run against candump, for the frames of other senders while the controller was on
    the bus (``ends_s_before`` None: it leaves the bus first); the injection's candump
    against what cansend sent (``cansend.txt``). ``read_lines`` is
    scripts/vcan_runs.read_lines; the end markers are left out."""
    out = []
    can_log, dump = folder / "run" / "can.log", folder / "candump.log"
    if can_log.is_file() and dump.is_file():
        ours = read_lines(can_log)
        theirs = [ln for ln in read_lines(dump) if ln.can_id != MARKER_ID]
        out.append(lacks("candump", dump.name, "hil run's can.log", ours, theirs))
        if ours:
            first = min(ln.t for ln in ours)
            end = max((ln.t for ln in ours if ln.rx), default=first)
            seen = [ln for ln in theirs
                    if ln.can_id not in controller_ids and first < ln.t <= end + 1e-6]  # fmt: skip
            row = lacks("hil run", "run/can.log", dump.name, seen, [ln for ln in ours if ln.rx])
            out.append({**row, "ends_s_before": None})
    inject = folder / "candump-cansend.log"
    if inject.is_file() and (folder / "cansend.txt").is_file():
        got = [ln for ln in read_lines(inject) if ln.can_id != MARKER_ID]
        sent = read_lines(folder / "cansend.txt")
        out.append(lacks("candump (cansend)", inject.name, "what cansend sent", sent, got))
    return out


def describe(rows: list[dict[str, Any]]) -> list[str]:
    """One line per logger that fell behind (an empty list when none did)."""
    lines = []
    for r in rows:
        if r["frames"]:
            when = r["ends_s_before"]
            tail = "" if when is None else f" (its last frame {when:.1f} s earlier)"
            lines.append(f"{r['peer']} fell behind: {r['log']} lacks {r['frames']} of the "
                         f"{r['of']} frames in {r['against']}{tail}")  # fmt: skip
    return lines
