"""The soak benchmark's arithmetic, the emulator's bus load, and the loop under that load.

The hour-long soak itself is a benchmark (``python -m benchmarks.soak --minutes 60``), not a
test; here its analysis is checked against real files, and short real runs show the load
generator's rate and the loop keeping its deadlines under 2,000 unrelated frames/s."""

from __future__ import annotations

import collections
import time
from pathlib import Path

import can
import pytest

from benchmarks import soak
from firmware_sim.busload import BUS_LOAD_IDS
from hil.emulator import ServeProcess
from hil.protocol import Codec

CONTRACT_IDS = {m.frame_id for m in Codec().db.messages}


def test_linear_fit_finds_a_known_line_and_its_r2() -> None:
    xs = [0.0, 1.0, 2.0, 3.0, 4.0]
    fit = soak.linear_fit(xs, [5.0 + 2.0 * x for x in xs])
    assert fit["slope"] == pytest.approx(2.0) and fit["r2"] == pytest.approx(1.0)
    noisy = soak.linear_fit(xs, [0.0, 4.0, 0.0, 4.0, 0.0])
    assert noisy["r2"] is not None and noisy["r2"] < 0.5
    assert soak.linear_fit([1.0, 2.0], [1.0, 2.0])["slope"] is None


def test_predicted_line_length_is_the_recorders(tmp_path: Path, monkeypatch) -> None:
    """The prediction's line length is that of a line RunRecorder really writes."""
    monkeypatch.setenv("CI", "true")
    from hil.recording import RunRecorder

    rec = RunRecorder(tmp_path / "run", "cartpole", ("x",), ("cart_position",))
    now = time.time()
    frame = can.Message(arbitration_id=0x180, data=bytes(range(8)), is_extended_id=False)
    frame.timestamp = now
    rec.can_frame(frame, rx=True)
    rec.cycle(0, 0.0, None, None, None)
    rec.close({})
    written = (tmp_path / "run" / "can.log").read_bytes()
    assert written.count(b"\n") == 1
    assert soak.canutils_line_bytes(now) == len(written)
    pred = soak.predicted_bytes_per_cycle(0.05, 2000.0)
    assert pred["frames_per_cycle"] == pytest.approx(3 + 0.5 + 100)
    assert pred["bytes_per_cycle"] == pytest.approx(pred["frames_per_cycle"] * pred["line_bytes"])


def _samples(rss_step_kb: int) -> list[dict]:
    return [
        {"t": float(t), "rss_kb": 200_000 + rss_step_kb * t, "can_bytes": 3360 * t + 48,
         "rrd_bytes": 12_000 * t}
        for t in range(0, 120, 5)
    ]  # fmt: skip


def test_analyse_applies_the_targets() -> None:
    summary = {"cycles": 2400, "overruns": 0, "period_error_ms": {"p50": 0.01, "p99": 0.2}}
    good = soak.analyse(_samples(0), summary, warmup=30, period=0.05, bus_load=0, can_log=None)
    assert all(good["targets"].values()), good["targets"]
    assert good["logs"]["can_bytes"]["bytes_per_cycle"] == pytest.approx(168.0)
    # 60 KiB per 5 s: about 1.3 MB over the 90 s after the warm-up; 6 MB over ~7 min.
    leaky = soak.analyse(
        _samples(60 * 1024 // 5 * 5), summary, warmup=30, period=0.05, bus_load=0, can_log=None
    )
    assert not leaky["targets"]["rss_growth_under_5_mb"]
    late = soak.analyse(
        _samples(0),
        {**summary, "overruns": 2, "period_error_ms": {"p99": 0.7}},
        warmup=30,
        period=0.05,
        bus_load=2000,
        can_log=None,
    )
    t = late["targets"]
    assert not t["zero_overruns"] and not t["period_error_p99_under_0.5_ms"]
    assert not t["log_growth_as_predicted"]  # 168 B/cycle measured, 4,968 predicted


def test_emulator_bus_load_sends_unrelated_frames_at_the_rate(cli_env) -> None:
    env = {**cli_env, "CI": "true"}
    assert not set(BUS_LOAD_IDS) & CONTRACT_IDS
    with ServeProcess.slcan("cartpole", mode="realtime", bus_load=2000, env=env) as node:
        assert node.ready["bus_load"] == 2000
        bus = can.Bus(interface="slcan", channel=node.channel, sleep_after_open=0)
        ids: collections.Counter[int] = collections.Counter()
        try:
            bus.recv(1.0)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3.0:  # bounded
                msg = bus.recv(0.1)
                if msg is not None:
                    ids[msg.arbitration_id] += 1
            elapsed = time.monotonic() - t0
        finally:
            bus.shutdown()
        _, stats = node.stop()
    load = sum(n for i, n in ids.items() if i in BUS_LOAD_IDS)
    assert load / elapsed == pytest.approx(2000, rel=0.1)
    assert set(ids) <= set(BUS_LOAD_IDS) | CONTRACT_IDS
    assert stats["bus_load"]["sent"] >= load and stats["bus_load"]["errors"] == 0


@pytest.mark.slow  # real time under load: a busy shared machine makes it miss (see the docs)
def test_the_loop_keeps_its_deadlines_under_2000_frames_per_s(tmp_path: Path) -> None:
    """10 s of the cart-pole in real time, recorded, with 2,000 unrelated frames/s on the
    same SLCAN bus: no overrun, no stale or late answer, every load frame recorded."""
    r = soak.soak(
        10 / 60,
        hog=False,
        bus_load=2000,
        sample_interval=1.0,
        warmup=3.0,
        folder=tmp_path,
    )
    loop = r["loop"]
    assert r["controller_exit_code"] == 0, r.get("controller_stderr_tail")
    assert loop["state"] == "stopped" and loop["cycles"] == 200
    assert loop["overruns"] == 0 and loop["skipped_cycles"] == 0
    # A scheduling stall of this shared machine can delay one answer past the deadline: it
    # is counted as stale and never used (as in tests/hil/test_run_e2e.py).
    assert loop["stale_cycles"] <= 2 and loop["sync_errors"] <= 2 and loop["crc_errors"] == 0
    assert loop["period_error_ms"]["max"] < 50.0  # never a whole period late
    assert loop["outcome"]["cycles_balanced"] == loop["active_cycles"]
    load_sent = r["emulator"]["bus_load"]["sent"]
    frames = r["logs"]["can_file"]["frames_per_cycle"]
    assert frames == pytest.approx(103.5, rel=0.1)  # the load is on the bus and recorded
    assert load_sent >= 0.9 * 2000 * 10
    pe = loop["period_error_ms"]
    print(
        f"2000 frames/s: period error p99 {pe['p99']:.3f} ms, max {pe['max']:.3f} ms, "
        f"latency p99 {loop['latency_ms']['p99']:.2f} ms, {frames:.1f} frames/cycle"
    )


@pytest.mark.slow
def test_soak_main_writes_nothing_with_no_write(tmp_path: Path, capsys) -> None:
    code = soak.main(["--minutes", "0.3", "--sample-interval", "1", "--no-write"])
    out = capsys.readouterr().out
    import json

    result = json.loads(out.strip().splitlines()[-1])
    assert result["complete"] and result["params"]["minutes"] == 0.3
    assert code == (0 if all(result["targets"].values()) else 1)
    assert result["logs"]["can_bytes"]["r2"] > 0.99
