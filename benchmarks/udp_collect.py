"""The emulator, python-can's can_logger and hil collect on one udp_multicast bus, inside a
loopback-only network namespace (``tests/hil/test_logs.py`` and ``benchmarks.learn
--from-logs`` run it so):

    unshare -n sh -c "ip link set lo up && ip route add 224.0.0.0/4 dev lo && \
        python benchmarks/udp_collect.py RESULT.json [EPISODES [VARIANT]]"

can_logger records the whole bus to ``logger.asc`` next to RESULT.json, hil collect records
its own run to ``run/``; RESULT.json says what happened."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from hil.emulator import ServeProcess

# can_logger stops on SIGINT (KeyboardInterrupt). A SIGINT that is ignored here, as it is in
# a job a shell started in the background, would be ignored by can_logger too (an ignored
# signal stays ignored across exec, and Python then installs no handler): it would never
# stop. Handle it here, so that the child starts with the default.
signal.signal(signal.SIGINT, signal.default_int_handler)

GROUP = "239.74.163.2"
out = Path(sys.argv[1])
episodes = sys.argv[2] if len(sys.argv) > 2 else "100"
variant = sys.argv[3] if len(sys.argv) > 3 else "0"
folder = out.parent
bus = ["--interface", "udp_multicast", "--channel", GROUP]
result: dict[str, object] = {}
serve = ["--plant", "cartpole", *bus, "--mode", "lockstep", "--seed", "1", "--variant", variant]
with ServeProcess(serve) as node:
    logger = subprocess.Popen(
        [sys.executable, "-u", "-m", "can.logger", "-i", "udp_multicast", "-c", GROUP,
         "-f", str(folder / "logger.asc")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, bufsize=0,
    )  # fmt: skip
    assert logger.stdout is not None
    # can_logger prints its bus and start lines once it listens (read unbuffered: a
    # buffered reader would hide the second line from select()).
    started = time.monotonic()
    seen = b""
    while b"Started" not in seen and time.monotonic() - started < 20:
        if select.select([logger.stdout], [], [], 1.0)[0]:
            seen += os.read(logger.stdout.fileno(), 4096)
    result["logger_started"] = b"Started" in seen
    time.sleep(0.5)
    run = subprocess.run(
        [sys.executable, "-m", "hil.cli", "collect", "--task", "cartpole", "--episodes",
         episodes, *bus, "--record", str(folder / "run"), "--seed", "1", "--quiet"],
        capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    result["collect_rc"] = run.returncode
    result["collect_stderr"] = run.stderr[-2000:]
    time.sleep(0.5)
    try:
        status = Path(f"/proc/{logger.pid}/status").read_text()
        result["logger_signals"] = [
            ln for ln in status.splitlines() if ln.startswith(("SigBlk", "SigIgn", "SigCgt"))
        ]
    except OSError:
        pass
    logger.send_signal(signal.SIGINT)
    try:
        tail, _ = logger.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        # Say why in the result instead of leaving the logger running: its signal masks, and
        # what it printed.
        logger.kill()
        tail, _ = logger.communicate()
        result["logger_hung"] = True
    result["logger_output"] = (seen + (tail or b"")).decode(errors="replace")[-2000:]
    result["logger_rc"] = logger.returncode
out.write_text(json.dumps(result))
