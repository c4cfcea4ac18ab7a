"""Checks of the runs of CI's vcan stage (``scripts/vcan_runs.py``): the socketcan path under
a real Linux kernel, with can-utils as the peers no one here wrote.

The runs (their folders: candump's logs, the runs' own recordings, ``vcan-run.json``) come
from ``CRPI_VCAN_RUNS``: ``scripts/vcan_ci.sh`` makes them inside a VM and then runs this
module on the host, where reading the logs is some 25 times faster than under TCG. Without
``CRPI_VCAN_RUNS`` and with vcan0 up (a Linux machine: ``scripts/vcan_setup.sh``) the module
makes them itself, in about 5 minutes; without either, it skips (a failure with
``CRPI_REQUIRE_VCAN=1``). The checks are marked ``slow``: the README's test command leaves
them out.

What is checked, per run (``RUN_IDS``: realtime and lockstep, per demo task):

* a realtime run: the summary checks of the SLCAN-pty realtime test (tests/hil/test_run_e2e.py):
  the full duration, no overrun, at most 2 stale cycles (none under the foreign load),
  stopped, never a whole period late, and the task's goal. A lockstep run: all its cycles,
  no stale cycle, the goal;
* the recording, like any run's: summary.json, can.log and run.rrd, readable;
* each candump read the whole run: its log holds the end marker sent after it
  (scripts/vcan_peers.py); a failure names the logger that fell behind and by how many
  frames;
* candump's log against the run's own can.log, frame for frame: the frames the controller
  sent, in order, and every frame the kernel delivered while the controller was on the bus,
  in the bus's order, with the same receive timestamps (the kernel's, to the microsecond);
* candump's log read by ``hil replay`` (in the bus's order: the can.log's cycles,
  measurements, commands and filter states) and by cantools with the project's DBC (every
  frame decodes, every crc checks, as many frames of each message as in the can.log);
* the foreign load: cangen's counter without a gap, every frame delivered while the
  controller was on the bus in its can.log and counted, none reaching the node's process
  (kernel filters);
* the bad-crc command from cansend: counted by the node and not taken (its Heartbeat stays
  READY, BAD_CRC set), while the same command with its crc right is taken (ACTIVE, then the
  watchdog trips: FAULT, WATCHDOG).

A run made under TCG (``accel`` "tcg": ``scripts/vm``, no KVM here) does not hold 20 Hz:
the guest runs Python some 20-30x slower than the host. Its realtime summary check is then
an expected failure (XFAIL, XPASS when it holds) unless ``CRPI_VCAN_STRICT_REALTIME=1``, and
so is the cangen check of a realtime run that a missed deadline ended early (its load ended
with it); everything else, candump's logs of the realtime runs included, is checked in full.
"""

from __future__ import annotations

import json
import os
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.protocol import DBC_PATH, FaultBits, NodeState, crc8_sae_j1850

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from vcan_peers import MARKER_ID, behind, describe
from vcan_runs import (
    CHANNEL,
    CODEC,
    CONTROLLER_IDS,
    LOAD_ID,
    LOADED,
    LOCKSTEP_CYCLES,
    RUN_IDS,
    SECONDS,
    Line,
    Run,
    by_kernel_time,
    counter_of,
    decode,
    lagging,
    make_runs,
    read_lines,
)

STRICT_REALTIME = os.environ.get("CRPI_VCAN_STRICT_REALTIME") == "1"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Run]]:
    """The runs in ``CRPI_VCAN_RUNS``, or made now where vcan0 is up."""
    from hosts import REQUIRE_VCAN, has_vcan0

    kept = os.environ.get("CRPI_VCAN_RUNS")
    if kept:
        yield {rid: Run.load_from(Path(kept) / rid) for rid in RUN_IDS}
    elif has_vcan0():
        yield make_runs(tmp_path_factory.mktemp("vcan"))
    elif REQUIRE_VCAN:
        pytest.fail("CRPI_REQUIRE_VCAN=1 but neither CRPI_VCAN_RUNS nor vcan0 is there")
    else:
        pytest.skip("no vcan runs to check: CRPI_VCAN_RUNS is not set and there is no vcan0 "
                    "(scripts/vcan_ci.sh makes them in a VM)")  # fmt: skip


SLOW = pytest.mark.slow  # the runs take minutes to make
ALL = pytest.mark.parametrize("rid", RUN_IDS)
REALTIME = pytest.mark.parametrize("rid", [r for r in RUN_IDS if r.startswith("realtime")])


# ---------------------------------------------------------------------- the checks
def _figures(r: Run) -> dict[str, Any]:
    s = r.summary
    out = {k: s.get(k) for k in ("state", "fault_reason", "cycles", "overruns", "stale_cycles",
                                 "period_error_ms", "latency_ms")}  # fmt: skip
    out["node_answer_ms_p50_p99"] = (
        r.node_stats.get("answer_us_p50", 0) / 1e3, r.node_stats.get("answer_us_p99", 0) / 1e3
    )  # fmt: skip
    return out


@SLOW
@REALTIME
def test_the_realtime_run_holds_the_slcan_summary_checks(
    rid: str, runs: dict[str, Run], request: pytest.FixtureRequest
) -> None:
    """The checks of tests/hil/test_run_e2e.py's realtime run over the SLCAN pty, and the
    task's goal (the cart-pole balanced, the P3-AT at its path)."""
    r = runs[rid]
    if r.accel == "tcg" and not STRICT_REALTIME:
        request.applymarker(
            pytest.mark.xfail(
                reason="realtime at 20 Hz in a VM under TCG emulation (no KVM): Python runs "
                "some 20-30x slower there than on the host (docs/RESULTS.md)",
                strict=False,
            )
        )
    s, figures = r.summary, _figures(r)
    assert r.exit_code == 0, (figures, r.stderr[-2000:])
    assert s["cycles"] == round(SECONDS / r.task.period) and s["overruns"] == 0, figures
    # As over the SLCAN pty: a scheduling stall can delay one answer past the deadline; it
    # is counted as stale and never used. Under the foreign load, none.
    assert s["stale_cycles"] <= (0 if r.load else 2) and s["state"] == "stopped", figures
    assert s["period_error_ms"]["max"] < 50.0, figures  # never a whole period late
    assert r.task.goal_met(s), (s["outcome"], figures)


@SLOW
@pytest.mark.parametrize("rid", [r for r in RUN_IDS if r.startswith("lockstep")])
def test_the_lockstep_run_ends_as_asked_without_a_stale_cycle(
    rid: str, runs: dict[str, Run]
) -> None:
    r = runs[rid]
    s = r.summary
    assert r.exit_code == 0 and s["state"] == "stopped", _figures(r)
    assert s["cycles"] == LOCKSTEP_CYCLES and s["stale_cycles"] == 0 and s["crc_errors"] == 0
    assert r.task.goal_met(s), s["outcome"]


@SLOW
@ALL
def test_the_run_records_like_any_run(rid: str, runs: dict[str, Run]) -> None:
    from hil.recording import read_can_log
    from hil.replay import check_rrd

    r = runs[rid]
    if r.kind == "realtime":
        assert r.serve_ready["interface"] == "socketcan", r.serve_ready
        assert len(r.serve_ready["kernel_filters"]) == 3, r.serve_ready
    assert "error" not in r.summary, r.summary
    on_disk = json.loads((r.folder / "run" / "summary.json").read_text())
    assert on_disk["cycles"] == r.summary["cycles"] >= 1
    frames, report = read_can_log(r.can_log)
    assert report["bad_lines"] == 0 and not report["cut_off"] and len(frames) > 0
    syncs = [m for m in frames if m.arbitration_id == CODEC.frame_id("Sync") and not m.is_rx]
    assert len(syncs) == r.summary["cycles"]
    assert f"/{r.task.name}/" in " ".join(check_rrd(r.folder / "run" / "run.rrd")["entities"])


def received_on_the_bus(r: Run) -> tuple[list[Line], list[Line]]:
    """(candump's frames from other senders while the controller was on the bus, the
    can.log's received frames), both in the bus's order. python-can's canutils writer writes
    no time before its first line's: the frames the kernel had queued before the
    controller's first send carry that time. They are matched to candump's last frames
    before it, in the order received; every later frame by its kernel time."""
    ours = read_lines(r.can_log)
    dump = [ln for ln in by_kernel_time(read_lines(r.candump)) if ln.can_id not in CONTROLLER_IDS]
    cut = ours[0].micros
    early = [ln for ln in ours if ln.rx and ln.micros <= cut]
    later = by_kernel_time([ln for ln in ours if ln.rx and ln.micros > cut])
    before = [ln for ln in dump if ln.micros <= cut]
    end = later[-1].micros if later else cut
    window = before[len(before) - len(early) :] + [ln for ln in dump if cut < ln.micros <= end + 1]
    return window, align_near_ties(window, early + later)


def align_near_ties(want: list[Line], got: list[Line], tolerance_us: int = 2) -> list[Line]:
    """``got`` with the frames whose kernel times are within ``tolerance_us`` of each other put
    in ``want``'s order: two frames received within a microsecond have no order that both logs
    must agree on (python-can's float of the time rounds the last microsecond, and the sort
    by time then may swap them). Every other frame keeps its place."""
    out = list(got)
    for i, w in enumerate(want[: len(out)]):
        if out[i].frame == w.frame:
            continue
        for j in range(i + 1, len(out)):
            if out[j].micros - out[i].micros > tolerance_us:
                break
            if out[j].frame == w.frame:
                out.insert(i, out.pop(j))
                break
    return out


def fell_behind(r: Run) -> str:
    """Which logger fell behind in the run, and by how many frames (for a check's message)."""
    return "; ".join(describe(behind(r.folder, CONTROLLER_IDS, read_lines))) or "none fell behind"


@SLOW
@ALL
def test_every_candump_read_the_whole_run(rid: str, runs: dict[str, Run]) -> None:
    """Each candump (the run's, and the injection's in a loaded run) was stopped only after
    its log held the end marker sent after the run (scripts/vcan_peers.py): it had read
    everything the bus carried before. A failure names the logger that fell behind and by
    how many frames."""
    r = runs[rid]
    assert [d["log"] for d in r.drained] == ["candump.log"] + (
        ["candump-cansend.log"] if rid in LOADED else []
    ), r.drained
    assert not lagging(r), "\n".join(lagging(r))
    for d in r.drained:  # the marker is in the log, and it is the marker's frame
        marks = [ln for ln in read_lines(r.folder / d["log"]) if ln.can_id == MARKER_ID]
        assert [f"{ln.can_id:03X}#{ln.data}" for ln in marks] == [d["marker"]], (d, marks)


@SLOW
@ALL
def test_candump_matches_the_can_log_frame_for_frame(rid: str, runs: dict[str, Run]) -> None:
    r = runs[rid]
    ours, dump = read_lines(r.can_log), by_kernel_time(read_lines(r.candump))
    sent = [ln.frame for ln in ours if ln.rx is False]
    assert sent and any(ln.rx for ln in ours)
    # What the controller sent: in candump, in the same order, and nothing else with the
    # controller's ids in between.
    dump_sent = [ln.frame for ln in dump if ln.can_id in CONTROLLER_IDS]
    k = dump_sent.index(sent[0])
    assert dump_sent[k : k + len(sent)] == sent, fell_behind(r)
    # What the controller received: every frame the kernel delivered while it was on the
    # bus, in the bus's order, stamped with the kernel's receive time (python-can's float
    # of it may round the last microsecond).
    window, got = received_on_the_bus(r)
    assert [ln.frame for ln in window] == [ln.frame for ln in got], fell_behind(r)
    cut = ours[0].micros
    late = [(a.stamp, b.stamp) for a, b in zip(window, got, strict=True)
            if b.micros > cut and abs(a.micros - b.micros) > 1]  # fmt: skip
    assert not late, late[:5]
    # The node's first heartbeat (BOOT) is in candump: it recorded the whole run.
    hb = CODEC.frame_id("Heartbeat")
    if r.kind == "realtime":
        assert any(ln.can_id == hb and int(ln.data[2:4], 16) == NodeState.BOOT for ln in dump)
    print(f"{rid}: {len(sent)} frames sent, {len(got)} received; candump has the same")


@SLOW
@ALL
def test_hil_replay_reads_the_candump_log_as_the_can_log(
    rid: str,
    runs: dict[str, Run],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``hil replay`` reads candump's log as it is; in the bus's order (by kernel time) its
    cycles are the can.log's: the same Syncs and commands, the same measurement wherever the
    controller used one, and the same filter states. Where the controller counted a cycle
    stale (its answer read after the deadline) the bus may show the answer in time: then
    the states part from there on, and such cycles are at most the run's stale cycles."""
    from hil.cli import main
    from hil.logs import load_cycles

    r = runs[rid]
    name = r.task.name
    out = tmp_path / "candump.rrd"
    assert main(["replay", str(r.candump), "--out", str(out), "--task", name]) == 0
    replayed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert replayed["task"] == name and replayed["bad_lines"] == 0 and out.stat().st_size > 0
    ordered = tmp_path / "candump-by-time.log"
    ordered.write_text(
        "".join(f"({ln.stamp}) {CHANNEL} {ln.can_id:03X}#{ln.data}\n"
                for ln in by_kernel_time(read_lines(r.candump)))
    )  # fmt: skip
    _, theirs, _ = load_cycles(ordered, name)
    _, ours, _ = load_cycles(r.can_log, name)
    assert replayed["cycles"] == len(theirs) == len(ours) == r.summary["cycles"]
    parted = None
    for k, (a, b) in enumerate(zip(theirs, ours, strict=True)):
        assert (a.sync, a.command, a.enabled) == (b.sync, b.command, b.enabled), k
        if b.measured is not None:
            assert a.measured == b.measured, k
        elif a.measured is not None:
            parted = k if parted is None else parted
        if parted is None and a.state is not None:
            np.testing.assert_allclose(a.state, b.state, rtol=0, atol=1e-12)
    in_time_on_the_bus = sum(a.measured is not None and b.measured is None
                             for a, b in zip(theirs, ours, strict=True))  # fmt: skip
    assert in_time_on_the_bus <= r.summary["stale_cycles"]


@SLOW
@ALL
def test_cantools_decodes_the_candump_log_with_the_dbc(rid: str, runs: dict[str, Run]) -> None:
    """cantools alone (no code of ours but the DBC): every frame candump saw is a message of
    the DBC (or the foreign load), decodes, and its crc checks; the run's frames of each
    message are as many as in the can.log."""
    import cantools

    r = runs[rid]
    db = cantools.database.load_file(str(DBC_PATH))
    by_id = {m.frame_id: m for m in db.messages}
    for ln in read_lines(r.candump):
        msg = by_id.get(ln.can_id)
        if msg is None:
            assert ln.can_id in (LOAD_ID, MARKER_ID), f"a frame outside the contract: {ln}"
            continue
        data = bytes.fromhex(ln.data)
        values = msg.decode(data)
        if "crc" in values:
            assert values["crc"] == crc8_sae_j1850(data[:7]), (msg.name, ln)
    window, got = received_on_the_bus(r)
    names = lambda lines: Counter(by_id[ln.can_id].name for ln in lines if ln.can_id in by_id)  # noqa: E731
    assert names(window) == names(got)
    ours = read_lines(r.can_log)
    sent = names(ln for ln in ours if ln.rx is False)
    dump = by_kernel_time(read_lines(r.candump))
    k = [ln.frame for ln in dump].index(next(ln.frame for ln in ours if ln.rx is False))
    theirs = names(ln for ln in dump[k:] if ln.can_id in CONTROLLER_IDS)
    for message in ("Sync", r.task.command_message):
        assert theirs[message] >= sent[message] > 0, (message, theirs, sent)
    assert names(got)[r.task.measurement_message] > 0


@SLOW
@pytest.mark.parametrize("rid", LOADED)
def test_every_cangen_frame_is_counted(
    rid: str, runs: dict[str, Run], request: pytest.FixtureRequest
) -> None:
    """cangen's frames carry a counter (``-D i``): candump saw them all, without a gap, and
    every one the kernel delivered while the controller was on the bus is in the can.log,
    in order, and counted among its foreign frames. The node's kernel filters kept them
    from its process (it counted no unknown frame). A realtime run under TCG that a missed
    deadline ended early stopped its cangen early too: expected to fail, as the realtime
    checks are."""
    r = runs[rid]
    if r.kind == "realtime" and r.accel == "tcg" and r.exit_code != 0 and not STRICT_REALTIME:
        request.applymarker(
            pytest.mark.xfail(
                reason=f"the realtime run under TCG ended early (exit {r.exit_code}), and its "
                "load with it",
                strict=False,
            )
        )
    assert r.load is not None and r.load.get("ok", r.load["rc"] == 0), r.load
    dump = by_kernel_time([ln for ln in read_lines(r.candump) if ln.can_id == LOAD_ID])
    ours = by_kernel_time([ln for ln in read_lines(r.can_log) if ln.can_id == LOAD_ID])
    sent = [counter_of(ln) for ln in dump]
    assert sent and sent == list(range(len(sent))), "candump saw a gap in cangen's counter"
    end = max(ln.micros for ln in read_lines(r.can_log) if ln.rx)
    during = [counter_of(ln) for ln in dump if ln.micros <= end + 1]
    assert during, "no cangen frame came while the controller was on the bus"
    assert [counter_of(ln) for ln in ours] == during
    assert r.summary["foreign_frames"] >= len(during)
    assert r.node_stats["unknown_frames"] == 0, r.node_stats
    rate = len(dump) / (r.load["stopped"] - r.load["started"])
    print(f"{rid}: cangen {' '.join(r.load['argv'][2:])}: {len(dump)} frames at {rate:.0f}/s; "
          f"{len(during)} while the controller was on the bus, all recorded")  # fmt: skip
    (r.folder / "cangen.json").write_text(
        json.dumps({"argv": r.load["argv"], "frames": len(dump), "rate": rate,
                    "during_the_run": len(during), "recorded": len(ours)})
    )  # fmt: skip


@SLOW
@pytest.mark.parametrize("rid", LOADED)
def test_the_node_refuses_a_cansend_command_with_a_bad_crc(rid: str, runs: dict[str, Run]) -> None:
    """The bad-crc command is counted (``bad_crc``) and not taken: the node's Heartbeat stays
    READY with the BAD_CRC bit. The same command with its crc right is taken: the node goes
    ACTIVE, and its watchdog trips 3 periods later (FAULT, WATCHDOG)."""
    r = runs[rid]
    assert r.injected is not None
    t = r.injected["times"]
    hb = CODEC.frame_id("Heartbeat")
    beats = [(ln.t, decode(ln)) for ln in read_lines(r.folder / "candump-cansend.log")
             if ln.can_id == hb]  # fmt: skip
    ours = [(when, v) for when, v in beats if int(v["node_id"]) == r.node_id]
    after_bad = [v for when, v in ours if t["bad_crc"] < when < t["good_crc"]]
    after_good = [v for when, v in ours if when > t["good_crc"]]
    assert r.node_stats["bad_crc"] == 1, r.node_stats
    # Not taken: no Heartbeat between the two commands says ACTIVE (or FAULT, which a taken
    # command would have become), and the node reports the bad crc (latched) before the
    # good command comes.
    assert after_bad and all(int(v["state"]) == NodeState.READY for v in after_bad), after_bad
    assert int(after_bad[-1]["faults"]) & FaultBits.BAD_CRC, after_bad
    tripped = [v for v in after_good if int(v["state"]) == NodeState.FAULT]
    assert tripped and int(tripped[-1]["faults"]) & FaultBits.WATCHDOG, after_good


def test_every_test_that_needs_vcan0_is_marked() -> None:
    """A test file that opens a socketcan bus carries the ``vcan`` mark, so the VM stage
    runs it (and the host skips it with the reason)."""
    root = Path(__file__).resolve().parent
    opens = ('interface="socketcan"', '"--interface", "socketcan"')
    # Files that name socketcan only for a kernel without it (the error it then gives).
    without_can = {"test_commands.py"}
    unmarked = [
        str(p.relative_to(root))
        for p in root.rglob("test_*.py")
        if any(o in (text := p.read_text()) for o in opens)
        and "pytest.mark.vcan" not in text
        and p.name not in without_can
    ]
    assert not unmarked, unmarked


def test_the_controllers_receive_queue_is_deepened() -> None:
    """hil run's socketcan socket asks for ``SOCKETCAN_RECEIVE_BUFFER``: here on a UDP
    socket (the same SOL_SOCKET options), the kernel grants it (doubled) with CAP_NET_ADMIN,
    else as much as ``net.core.rmem_max`` allows."""
    import socket
    from types import SimpleNamespace

    from hil.bus.open import SOCKETCAN_RECEIVE_BUFFER, deepen_receive_queue

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        before = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        got = deepen_receive_queue(SimpleNamespace(socket=sock))
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    allowed = (
        SOCKETCAN_RECEIVE_BUFFER if os.geteuid() == 0 else min(SOCKETCAN_RECEIVE_BUFFER, rmem_max)
    )
    assert got == 2 * allowed and got >= before
    assert deepen_receive_queue(SimpleNamespace()) == 0  # a bus without a socket
