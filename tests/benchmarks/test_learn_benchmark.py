"""``python -m benchmarks.learn``: each variant a task with its own emulator and pty, the same
JSON whether the tasks ran one after another in one process or on a local Dask cluster; the
realtime subset beside the lockstep rows."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

# Smoke-sized: 8 exploration episodes and one evaluation of 50 cycles, checks of 30 cycles.
TINY = [
    "--tasks", "cartpole", "--methods", "crpi-kmeans", "--check-cycles", "30", "--no-figures",
    "--hil-learn-args", "--max-resets 9 --goal-cycles 50",
]  # fmt: skip
#: What differs from run to run however the tasks ran: times, temporary folders, the command.
VOLATILE = {"wall_seconds", "train_seconds", "seconds", "policy", "record", "ran_in", "commit",
            "dirty"}  # fmt: skip


def _stable(doc: Any) -> Any:
    if isinstance(doc, dict):
        return {
            k: _stable(v)
            for k, v in doc.items()
            if k not in VOLATILE and not k.endswith(("_seconds", "_command", "_revision"))
            and k != "command"
        }  # fmt: skip
    if isinstance(doc, list):
        return [_stable(v) for v in doc]
    return doc


def _run(cli_env: dict[str, str], out: Path, *more: str) -> dict[str, Any]:
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.learn", *TINY, "--out", str(out), *more],
        capture_output=True, text=True, env=cli_env, timeout=3000,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dict(json.loads(out.read_text()))


@pytest.mark.slow
def test_the_json_is_the_same_in_one_process_and_on_a_local_dask_cluster(
    tmp_path: Path, cli_env: dict[str, str]
) -> None:
    pytest.importorskip("distributed", reason="dask.distributed is not installed")
    one = _run(cli_env, tmp_path / "one.json", "--variants", "1,2")
    many = _run(cli_env, tmp_path / "many.json", "--variants", "1,2", "--scheduler")
    assert one["ran_in"] == "one process"
    assert many["ran_in"] == "a local Dask cluster of 2 processes"
    assert [r["variant"] for r in many["cartpole"]] == [1, 2]
    assert all(r["methods"]["crpi-kmeans"]["learn"]["resets"] == 9 for r in one["cartpole"])
    assert _stable(many) == _stable(one)
    for doc in (one, many):
        assert doc["commit"] and doc["cartpole_revision"]["commit"] == doc["commit"]


@pytest.mark.slow
def test_a_realtime_variant_is_reported_beside_its_lockstep_run(
    tmp_path: Path, cli_env: dict[str, str]
) -> None:
    from benchmarks.learn import tables

    doc = _run(cli_env, tmp_path / "rt.json", "--variants", "1", "--realtime-variants", "1")
    (rt,) = doc["cartpole_realtime"]
    assert rt["mode"] == "realtime" and rt["variant"] == 1
    learn = rt["methods"]["crpi-kmeans"]["learn"]
    assert learn["resets"] == 9 and learn["rig_seconds"] > 0
    assert len(rt["methods"]["crpi-kmeans"]["check"]["runs"]) == 3
    text = tables(doc)
    assert "| 1 | lockstep | 9 |" in text and "| 1 | realtime | 9 |" in text
