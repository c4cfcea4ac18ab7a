"""``firmware-sim serve`` in a subprocess, driven over its SLCAN pty by python-can's own
``slcan`` interface in this process: the cross-process transport of this machine."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator

import can
import pytest

from hil.emulator import ServeProcess
from hil.protocol import Codec, E2EReceiver, E2ESender, E2EStatus

CODEC = Codec()


@pytest.fixture
def served(cli_env: dict[str, str]) -> Iterator[ServeProcess]:
    with ServeProcess.slcan("cartpole", env=cli_env) as node:
        yield node


def test_ready_line_names_the_pty(served):
    ready = served.ready
    assert ready["ready"] is True and ready["interface"] == "slcan"
    assert ready["plant"] == "cartpole" and ready["mode"] == "lockstep"
    assert os.path.exists(ready["channel"]) and ready["channel"].startswith("/dev/pts/")


def test_1000_lockstep_cycles_over_slcan_every_frame_answers_its_sync(served):
    bus = can.Bus(interface="slcan", channel=served.channel, sleep_after_open=0)
    tx = E2ESender(CODEC, "CartPoleCommand")
    rx = E2EReceiver(CODEC, "CartPoleEncoders")
    try:
        t0 = time.monotonic()
        for i in range(1000):
            c = i % 256
            bus.send(CODEC.encode("Sync", {"counter": c}))
            deadline = time.monotonic() + 2.0
            answer = None
            while answer is None and time.monotonic() < deadline:
                msg = bus.recv(timeout=0.5)
                if msg is not None and msg.arbitration_id == CODEC.frame_id("CartPoleEncoders"):
                    answer = msg
            assert answer is not None, f"no answer to Sync {i}"
            status, _ = rx.check(answer, expected_sync=c)
            assert status is E2EStatus.OK, f"cycle {i}: {status}"
            bus.send(tx.frame({"force": 0.0, "enable": 1}, c))
        elapsed = time.monotonic() - t0
    finally:
        bus.shutdown()
    assert rx.lost == 0
    code, stopped = served.stop()
    assert code == 0
    stats = stopped["stats"]
    assert stats["syncs"] == 1000 and stats["answers"] == 1000
    assert stats["commands_ok"] == 1000 and stats["bad_crc"] == 0
    print(f"1000 lockstep cycles over SLCAN in {elapsed:.2f} s")


def test_sigterm_stops_cleanly(served):
    code, stopped = served.stop()
    assert code == 0 and stopped["stopped"] is True


@pytest.mark.parametrize(
    "args, message",
    [
        (["--plant", "nope"], "invalid choice"),
        (["--plant", "cartpole", "--channel", "x"], "--channel needs --interface"),
        (["--plant", "cartpole", "--mode", "fast"], "invalid choice"),
        (["--plant", "cartpole", "--interface", "no-such-interface"], "cannot open"),
    ],
    ids=["bad-plant", "channel-without-interface", "bad-mode", "bad-interface"],
)
def test_bad_arguments_exit_2_with_one_line(args, message, cli_env):
    proc = subprocess.run(
        [sys.executable, "-m", "firmware_sim.cli", "serve", *args],
        capture_output=True,
        text=True,
        env=cli_env,
        timeout=30,
    )
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr
