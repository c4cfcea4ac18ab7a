"""Lockstep runs are deterministic, and a restructuring of the code must not change them.

For every task, one recorded lockstep run over python-can's ``virtual`` bus against the node
in this process (seeded plant noise on, the default plant), driven by the shipped policy (or,
for a task without one, by a policy that reads the filter's estimate): the digest of every
frame's direction, id and bytes in the CAN log, and of the filter's states that the log
replays into, must equal ``tests/golden/lockstep.json``. Those digests cover the node and its
plant, the codec and E2E, the loop, the Kalman filters, the policy's features and the log
reader: every figure of docs/RESULTS.md measured in lockstep goes through them.

When a change is meant to change these runs (a new plant constant, a rebuilt shipped policy),
write the file again and say so in the commit::

    python tests/test_golden.py --write
"""

from __future__ import annotations

import hashlib
import itertools
import json
import sys
import threading
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))

from firmware_sim.node import NodeFirmware  # noqa: E402
from hil.loop import LoopConfig  # noqa: E402
from hil.policies import SHIPPED, shipped_policy_path  # noqa: E402
from hil.recording import read_can_log  # noqa: E402
from hil.run import execute  # noqa: E402
from hil.tasks import TASKS, Task  # noqa: E402

GOLDEN = Path(__file__).with_name("golden") / "lockstep.json"
CYCLES = 200
_channels = itertools.count()


class SignOfEstimate:
    """The middle action nudged by the sign of the filter's angle plus 0.3 s of its rate
    (bang-bang balancing, for the pendulum): a policy of the filter's output for a task
    without a shipped policy."""

    def __init__(self, n_actions: int) -> None:
        self.n = n_actions

    def act(self, state: Any) -> int:
        s = np.asarray(state, dtype=float).ravel()
        lead = s[0] + 0.3 * s[1] if s.size > 1 else s[0]
        return self.n // 2 + (1 if lead > 0 else -1)


def policy_for(task: Task) -> Any:
    if task.name in SHIPPED:
        import crpi

        return crpi.load_policy(shipped_policy_path(task.name))
    return SignOfEstimate(task.n_actions)


def lockstep_run(task: Task, folder: Path) -> dict[str, Any]:
    """One recorded lockstep run of ``CYCLES`` cycles; the digests of its CAN log and of
    the states the log replays into."""
    from hil.logs import replay_frames

    channel = f"golden-{next(_channels)}"
    fw = NodeFirmware(can.Bus(interface="virtual", channel=channel), task.name, seed=0)
    thread = threading.Thread(target=fw.serve, kwargs={"max_seconds": 120})
    thread.start()
    try:
        summary = execute(
            task,
            policy_for(task),
            interface="virtual",
            channel=channel,
            config=LoopConfig(
                period=task.period,
                mode="lockstep",
                cycles=CYCLES,
                lockstep_timeout=5.0,
                status_interval=0,
            ),
            record=folder,
            signals=False,
            log=lambda _t: None,
            start=np.zeros(len(task.plant_state_names)),
        )
    finally:
        fw.stop()
        thread.join(10)
        fw.bus.shutdown()
    frames, _ = read_can_log(folder / "can.log")
    wire = hashlib.sha256()
    for msg in frames:
        wire.update(b"R" if msg.is_rx else b"T")
        wire.update(msg.arbitration_id.to_bytes(4, "big") + bytes(msg.data))
    states = hashlib.sha256()
    cycles = replay_frames(frames, task)
    for c in cycles:
        if c.state is not None:  # 12 significant digits: the filter's own arithmetic
            states.update(" ".join(f"{v:.12g}" for v in c.state).encode())
    return {
        "exit_code": summary["exit_code"],
        "cycles": summary["cycles"],
        "frames": len(frames),
        "wire_sha256": wire.hexdigest(),
        "replayed_cycles": len(cycles),
        "states_sha256": states.hexdigest(),
    }


@pytest.mark.parametrize("task_name", list(TASKS))
def test_a_lockstep_run_is_what_it_was(task_name: str, tmp_path: Path) -> None:
    golden = json.loads(GOLDEN.read_text())["runs"]
    assert task_name in golden, f"no golden run of {task_name}: python tests/test_golden.py --write"
    got = lockstep_run(TASKS[task_name], tmp_path / "run")
    assert got["exit_code"] == 0 and got["cycles"] == CYCLES, got
    assert got == golden[task_name], (
        f"the lockstep run of {task_name} changed; if that is meant, "
        "python tests/test_golden.py --write"
    )


def test_the_digest_sees_a_changed_plant(tmp_path: Path) -> None:
    """The digest is not blind: the same run with another noise seed gives other digests."""
    task = TASKS["cartpole"]
    golden = json.loads(GOLDEN.read_text())["runs"]["cartpole"]
    original = NodeFirmware.__init__

    def other_seed(self: Any, *args: Any, **kwargs: Any) -> None:
        kwargs["seed"] = 1
        original(self, *args, **kwargs)

    mp = pytest.MonkeyPatch()
    mp.setattr(NodeFirmware, "__init__", other_seed)
    try:
        got = lockstep_run(task, tmp_path / "run")
    finally:
        mp.undo()
    assert got["wire_sha256"] != golden["wire_sha256"]
    assert got["states_sha256"] != golden["states_sha256"]


def main(argv: list[str]) -> int:
    import tempfile
    import time

    if argv != ["--write"]:
        print("usage: python tests/test_golden.py --write", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, task in TASKS.items():
            runs[name] = lockstep_run(task, Path(tmp) / name)
            print(name, runs[name])
    doc = {
        "command": "python tests/test_golden.py --write",
        "seconds": round(time.perf_counter() - t0, 1),
        "cycles": CYCLES,
        "runs": runs,
    }
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
