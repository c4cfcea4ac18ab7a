"""``hil run`` against ``firmware-sim serve --slcan-pty``: two processes over the pty."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import crpi
from firmware_sim.envs import random_episodes
from hil.emulator import ServeProcess


def p3at_policy(path: Path) -> Path:
    s = crpi.Samples(**random_episodes("crpi-hil/P3at-v0", 150), n_actions=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        policy, _ = crpi.train(s, "crpi-kmeans", seed=0, n_subset=60, task="p3at")
    policy.save(path)
    return path


def hil_run(policy: Path, channel: str, mode: str, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "hil.cli",
        "run",
        "--task",
        "p3at",
        "--policy",
        str(policy),
        "--interface",
        "slcan",
        "--channel",
        channel,
        "--mode",
        mode,
        *extra,
    ]


def test_hil_run_lockstep_over_slcan_records_everything(tmp_path, cli_env):
    policy = p3at_policy(tmp_path / "p3at.npz")
    env = {**cli_env, "CI": "true"}
    with ServeProcess.slcan("p3at", env=env) as node:
        out = tmp_path / "run"
        proc = subprocess.run(
            hil_run(policy, node.channel, "lockstep", "--cycles", "200", "--record", str(out)),
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
        )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["cycles"] == 200 and summary["stale_cycles"] == 0
    assert summary["crc_errors"] == 0 and summary["state"] == "stopped"
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["cycles"] == 200
    assert any(p.suffix == ".rrd" for p in out.iterdir())


def test_hil_run_refuses_a_policy_for_another_task(tmp_path, cli_env):
    policy = p3at_policy(tmp_path / "p3at.npz")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "run",
            "--task",
            "cartpole",
            "--policy",
            str(policy),
            "--interface",
            "virtual",
            "--channel",
            "x",
            "--no-record",
            "--cycles",
            "5",
        ],
        capture_output=True,
        text=True,
        env=cli_env,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("error:") and "Traceback" not in proc.stderr
    assert "p3at" in proc.stderr or "2-D" in proc.stderr
    assert not os.path.exists(tmp_path / "run")


def test_hil_run_realtime_10_s_over_slcan_without_overruns(tmp_path, cli_env):
    policy = p3at_policy(tmp_path / "p3at.npz")
    env = {**cli_env, "CI": "true"}
    with ServeProcess.slcan("p3at", mode="realtime", env=env) as node:
        run = subprocess.run(
            hil_run(
                policy,
                node.channel,
                "realtime",
                "--duration",
                "10",
                "--record",
                str(tmp_path / "run"),
            ),
            capture_output=True,
            text=True,
            env=env,
            timeout=60,
        )
    assert run.returncode == 0, run.stderr
    s = json.loads(run.stdout.strip().splitlines()[-1])
    assert s["cycles"] == 200 and s["overruns"] == 0
    # A scheduling stall of this shared machine can delay one answer past the 30 ms
    # deadline: it is counted as stale and never used. More than that would fault the run.
    assert s["stale_cycles"] <= 2 and s["state"] == "stopped"
    assert s["period_error_ms"]["max"] < 50.0  # never a whole period late
    print(
        f"realtime 10 s: period error p99 {s['period_error_ms']['p99']:.3f} ms, "
        f"Sync->command latency p99 {s['latency_ms']['p99']:.2f} ms"
    )


def test_sigterm_sends_the_stop_command_and_exits_143(tmp_path, cli_env):
    from hil.protocol import Codec
    from hil.recording import read_can_log

    policy = p3at_policy(tmp_path / "p3at.npz")
    env = {**cli_env, "CI": "true"}
    out = tmp_path / "run"
    with ServeProcess.slcan("p3at", mode="realtime", env=env) as node:
        run = subprocess.Popen(
            hil_run(policy, node.channel, "realtime", "--record", str(out)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert run.stderr is not None
        # Wait until the loop is running (its start line), then a second of cycles.
        assert select.select([run.stderr], [], [], 30)[0]
        assert "hil run:" in run.stderr.readline()
        time.sleep(1.0)
        run.send_signal(signal.SIGTERM)
        stdout, _ = run.communicate(timeout=30)
    assert run.returncode == 143
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["exit_code"] == 143 and summary["cycles"] >= 10
    frames, report = read_can_log(next(out.glob("*.log")))
    assert report["frames"] == len(frames)
    codec = Codec()
    commands = [
        codec.decode(m)[1]
        for m in frames
        if not m.is_rx and m.arbitration_id == codec.frame_id("P3atCommand")
    ]
    assert commands[-1]["enable"] == 0 and commands[-1]["v"] == 0.0
    assert any(c["enable"] == 1 for c in commands)
