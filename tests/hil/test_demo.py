"""`hil demo`, the main job, end to end through a real subprocess."""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import can
import pytest
from rerun.chunk import RrdReader

from hil.protocol import Codec


def run_hil(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


@pytest.mark.parametrize(
    "args",
    [["--runs", "2"], ["--runs"], ["--runs=1", "--episodes", "40", "--json"], ["--episodes", "40"]],
)
def test_the_pure_simulation_comparison_is_refused_and_named(
    args: list[str], cli_env: dict[str, str]
) -> None:
    # CRPI against RPI on the pendulum in pure simulation is benchmarks.pendulum's job.
    proc = run_hil(["demo", *args], cli_env)
    assert proc.returncode == 2, proc.stderr
    assert "python -m benchmarks.pendulum" in proc.stderr and proc.stdout == ""
    assert "Traceback" not in proc.stderr


def test_help_explains_demo(cli_env: dict[str, str]) -> None:
    proc = run_hil(["demo", "--help"], cli_env)
    assert proc.returncode == 0
    for words in ("firmware-sim serve", "--lockstep", "P3-AT", "exit codes", "inverted pendulum",
                  "python -m benchmarks.pendulum"):  # fmt: skip
        assert words in proc.stdout, words
    assert "--runs" not in proc.stdout


def rrd_state_rows(path: Path, task: str) -> dict[str, int]:
    rows: Counter[str] = Counter()
    for chunk in RrdReader(path).stream():
        if not chunk.is_static and chunk.entity_path.startswith(f"/{task}/state/"):
            rows[chunk.entity_path] += chunk.num_rows
    return dict(rows)


def test_demo_lockstep_balances_2000_cycles_and_reaches_the_path(
    tmp_path: Path, cli_env: dict[str, str]
) -> None:
    """The README's main job, cross-process over the SLCAN pty, with the shipped policies:
    2,000 lockstep cycles of cart-pole inside the paper's reward region, then the P3-AT
    from (0, 0, 0) to the path. Both runs are recorded and read back."""
    out = tmp_path / "demo"
    args = ["demo", "--lockstep", "--cartpole-seconds", "100", "--json", "--out", str(out)]
    proc = run_hil(args, cli_env)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["ok"] is True and res["mode"] == "lockstep"
    cp, p3 = res["runs"]["cartpole"], res["runs"]["p3at"]
    assert cp["cycles"] == 2000 and cp["exit_code"] == 0 and cp["state"] == "stopped"
    assert cp["outcome"]["cycles_balanced"] == cp["active_cycles"] >= 1990
    assert cp["stale_cycles"] == 0 and cp["crc_errors"] == 0
    assert "cycles_to_path" in p3["outcome"] and p3["exit_code"] == 0
    # It ran on past the path for the documented 3 s, and stayed on it.
    assert p3["active_cycles"] - p3["outcome"]["cycles_to_path"] == 60
    codec = Codec()
    for task, summary in res["runs"].items():
        folder = out / task
        assert json.loads((folder / "summary.json").read_text())["cycles"] == summary["cycles"]
        frames = list(can.LogReader(str(folder / "can.log")))
        syncs = [m for m in frames if m.arbitration_id == codec.frame_id("Sync")]
        assert len(syncs) == summary["cycles"]
        rows = rrd_state_rows(folder / "run.rrd", task)
        assert rows and set(rows.values()) == {summary["cycles"]}, rows


def test_demo_prints_a_human_summary_and_where_the_recordings_are(
    tmp_path: Path, cli_env: dict[str, str]
) -> None:
    out = tmp_path / "demo"
    proc = run_hil(["demo", "--lockstep", "--cartpole-seconds", "5", "--out", str(out)], cli_env)
    assert proc.returncode == 0, proc.stderr
    assert "balanced 98 of 98 acted cycles" in proc.stdout
    assert "reached the path y = 1 m from (0, 0, 0)" in proc.stdout
    assert f"rerun {out}/cartpole/run.rrd {out}/p3at/run.rrd" in proc.stdout
    assert "firmware-sim serve on /dev/pts/" in proc.stderr  # progress goes to stderr


def test_demo_train_learns_policies_that_do_the_job(
    tmp_path: Path, cli_env: dict[str, str]
) -> None:
    out = tmp_path / "demo"
    args = ["demo", "--lockstep", "--train", "--cartpole-seconds", "25", "--json"]
    proc = run_hil([*args, "--out", str(out)], cli_env)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["ok"] is True
    assert proc.stderr.count("hil demo: hil learn for") == 2
    for task in ("cartpole", "p3at"):  # each learning run is recorded beside its demo run
        doc = json.loads((out / f"{task}-learn" / "learn.json").read_text())
        assert doc["task"] == task and doc["episodes"]


@pytest.mark.parametrize(
    "args",
    [["--cartpole-seconds", "0"], ["--p3at-seconds", "-1"], ["--pendulum", "--episodes", "0"]],
)
def test_demo_bad_run_lengths_exit_2(args: list[str], cli_env: dict[str, str]) -> None:
    proc = run_hil(["demo", *args], cli_env)
    assert proc.returncode == 2 and proc.stderr.startswith("error:")
    assert "Traceback" not in proc.stderr


def test_sigint_stops_the_demo_after_sending_the_stop_command(
    tmp_path: Path, cli_env: dict[str, str]
) -> None:
    out = tmp_path / "demo"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "demo", "--json", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=cli_env,
    )
    assert proc.stderr is not None
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # the first progress line: the cart-pole is running
        if (
            select.select([proc.stderr], [], [], 1.0)[0]
            and "cartpole active" in proc.stderr.readline()
        ):
            break
    proc.send_signal(signal.SIGINT)
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130
    res = json.loads(stdout)
    assert list(res["runs"]) == ["cartpole"]  # the P3-AT run never started
    assert res["runs"]["cartpole"]["exit_code"] == 130
    codec = Codec()
    commands = [
        codec.decode(m)[1]
        for m in can.LogReader(str(out / "cartpole" / "can.log"))
        if not m.is_rx and m.arbitration_id == codec.frame_id("CartPoleCommand")
    ]
    assert commands[-1]["enable"] == 0 and commands[-1]["force"] == 0.0
    assert any(c["enable"] == 1 for c in commands)


def test_demo_over_a_given_bus_runs_against_the_nodes_already_there(tmp_path: Path) -> None:
    """``hil demo --interface I --channel C`` starts no emulator: each run goes to the node
    serving on that bus, its plant first staged at rest at the origin (both nodes share the
    bus, as two ECUs do). In-process on ``virtual`` here; over socketcan vcan0 in the VM
    (scripts/vcan_demo.sh)."""
    import threading

    import numpy as np

    from firmware_sim.node import NodeFirmware
    from hil.demo import demo_ok, demo_tasks, run_demo

    channel = f"demo-bus-{id(tmp_path)}"
    nodes = [
        NodeFirmware(can.Bus(interface="virtual", channel=channel), t.name, seed=1)
        for t in demo_tasks()
    ]
    for fw in nodes:  # a plant far from where the demo starts: the staging must move it
        fw.adapter.reset(np.full(len(fw.task.plant_state_names), 0.2))
    threads = [threading.Thread(target=fw.serve, kwargs={"max_seconds": 120}) for fw in nodes]
    for t in threads:
        t.start()
    try:
        res = run_demo(
            lockstep=True,
            out=tmp_path / "demo",
            seconds={"cartpole": 5.0},  # the P3-AT runs until 3 s after the path
            log=lambda text: None,
            interface="virtual",
            channel=channel,
        )
    finally:
        for fw in nodes:
            fw.stop()
        for t in threads:
            t.join(10)
        for fw in nodes:
            fw.bus.shutdown()
    assert demo_ok(res), res
    for fw, (task, summary) in zip(nodes, res["runs"].items(), strict=True):
        assert fw.task.name == task and summary["emulator"]["channel"] == channel
        assert summary["stale_cycles"] == 0 and summary["state"] == "stopped"
        assert fw.stats.resets >= 1 and fw.stats.commands_ok >= summary["active_cycles"]


@pytest.mark.parametrize(
    "args, says",
    [
        (["--channel", "vcan0"], "--channel needs --interface"),
        (["--interface", "virtual", "--pendulum"], "starts its own emulators"),
    ],
)
def test_demo_bus_options_refuse_what_they_cannot_do(
    args: list[str], says: str, cli_env: dict[str, str]
) -> None:
    proc = run_hil(["demo", *args], cli_env)
    assert proc.returncode == 2 and proc.stderr.startswith("error:") and says in proc.stderr
    assert "Traceback" not in proc.stderr
