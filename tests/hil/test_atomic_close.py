"""What a run's close leaves on disk when the process dies in it, and what reaches the disk
before a file is renamed into place (docs/safety.md, "Crash safety").

- ``summary.json`` is written atomically on every path that writes it: a run's recorder
  closed with a summary (``RunRecorder.close``, as ``hil run``, ``hil collect`` and each
  ``hil learn`` episode do), or left on an exception (``RunRecorder.__exit__``). A child
  process closes a real recorder and is killed with SIGKILL in the middle of each write (half
  of the data written and flushed) and before each rename that the close makes, one kill
  point per run: after every kill ``summary.json`` is absent or the complete summary, and
  ``run.json`` is the old or the new one, whole.
- Atomic writes survive a power cut: the data is fsynced before the rename and the folder
  after it, for every writer (summary.json and run.json, a policy, a samples file,
  ``learn.json``): the order of the ``os.fsync`` and ``os.replace`` calls is recorded.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from crpi import Samples, load_policy
from hil.policies import shipped_policy_path
from hil.recording import RunRecorder, write_json_atomic
from hil.tasks import get_task

TASK = get_task("cartpole")
SUMMARY = {"state": "stopped", "cycles": 3, "exit_code": 0, "note": "x" * 4000}

# The child: a real recorder of a few cycles, then the close with a kill at point KILL_AT
# (0: no kill; it prints what the close did). A kill point is a write call to a file that is
# opened for writing in the run folder during the close (killed after half of the data is
# written and flushed), or a call of os.replace (killed before it).
CHILD = r"""
import builtins, io, json, os, signal, sys
from pathlib import Path

root, path_kind, summary = Path(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
from hil.recording import RunRecorder
from hil.tasks import get_task

task = get_task("cartpole")
names = list(task.make_estimator(task.period).state_names)
real_open, real_replace = io.open, os.replace


def close_run(folder, kill_at, report):
    rec = RunRecorder(folder, task.name, names, list(task.measured_signals))
    for k in range(3):
        rec.cycle(k, 0.05 * k, [0.0] * len(names), {}, 0)
    points, opened = [], []

    def point(what):
        points.append(what)
        if len(points) == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

    class Killing:
        def __init__(self, f, name):
            self._f, self._name = f, name

        def write(self, data):
            points.append(("write", self._name))
            if len(points) == kill_at:
                self._f.write(data[: len(data) // 2])
                self._f.flush()
                os.kill(os.getpid(), signal.SIGKILL)
            return self._f.write(data)

        def __getattr__(self, name):
            return getattr(self._f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._f.close()

    def opening(file, mode="r", *args, **kwargs):
        f = real_open(file, mode, *args, **kwargs)
        path = Path(os.readlink(f"/proc/self/fd/{f.fileno()}"))
        if any(c in mode for c in "wax+") and path.parent == folder.resolve():
            opened.append(path.name)
            return Killing(f, path.name)
        return f

    def replacing(src, dst, *args, **kwargs):
        point(("replace", Path(dst).name))
        return real_replace(src, dst, *args, **kwargs)

    io.open = builtins.open = opening
    os.replace = replacing
    try:
        if path_kind == "close":
            rec.close(summary)
        else:
            try:
                with rec:
                    raise RuntimeError("the run failed")
            except RuntimeError:
                pass
    finally:
        io.open = builtins.open = real_open
        os.replace = real_replace
    report.write_text(json.dumps({"points": points, "opened": opened}))


def in_a_fork(folder, kill_at):
    # One process per kill point, forked before anything of the recorder exists.
    pid = os.fork()
    if pid == 0:
        try:
            close_run(folder, kill_at, root / f"{folder.name}.json")
        finally:
            os._exit(0)
    return os.waitpid(pid, 0)[1]


status = {"dry": in_a_fork(root / "dry", 0)}
points = json.loads((root / "dry.json").read_text())["points"]
for k in range(1, len(points) + 1):
    status[f"kill-{k}"] = in_a_fork(root / f"kill-{k}", k)
print(json.dumps(status))
"""


def _close_in_children(root: Path, path_kind: str) -> dict[str, int]:
    """Run the child; returns each forked run's wait status by its folder's name."""
    root.mkdir(exist_ok=True)
    run = subprocess.run(
        [sys.executable, "-c", CHILD, str(root), path_kind, json.dumps(SUMMARY)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    status: dict[str, int] = json.loads(run.stdout.strip().splitlines()[-1])
    return status


def _expected_summary(path_kind: str) -> dict[str, Any]:
    if path_kind == "close":
        return SUMMARY
    return {"aborted": True, "error": "RuntimeError: the run failed"}


@pytest.mark.parametrize("path_kind", ["close", "exit-on-exception"])
def test_a_kill_anywhere_in_close_leaves_summary_json_absent_or_whole(tmp_path, path_kind):
    status = _close_in_children(tmp_path, path_kind)
    assert status.pop("dry") == 0
    done = json.loads((tmp_path / "dry.json").read_text())
    assert "summary.json" not in done["opened"], "summary.json was written in place"
    points = done["points"]
    assert ["replace", "summary.json"] in points and ["replace", "run.json"] in points, points
    expected = _expected_summary(path_kind)
    assert json.loads((tmp_path / "dry" / "summary.json").read_text()) == expected
    assert len(status) == len(points)
    for k in range(1, len(points) + 1):
        folder = tmp_path / f"kill-{k}"
        assert os.WIFSIGNALED(status[folder.name]), (k, points[k - 1])
        assert os.WTERMSIG(status[folder.name]) == signal.SIGKILL
        summary = folder / "summary.json"
        if summary.exists():
            assert json.loads(summary.read_text()) == expected, (k, points[k - 1])
        meta = json.loads((folder / "run.json").read_text())  # the old one or the new one
        assert meta["task"] == "cartpole", (k, points[k - 1])
    # The kill before summary.json's rename leaves no summary: the point lies inside the write.
    last = points.index(["replace", "summary.json"]) + 1
    assert not (tmp_path / f"kill-{last}" / "summary.json").exists()


class _DiskOrder:
    """Records ("fsync", path) and ("replace", src, dst) in the order they happen."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.events: list[tuple[str, ...]] = []
        real_fsync, real_replace = os.fsync, os.replace

        def fsync(fd: int) -> None:
            self.events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
            real_fsync(fd)

        def replace(src: Any, dst: Any, *args: Any, **kwargs: Any) -> None:
            self.events.append(("replace", os.path.abspath(src), os.path.abspath(dst)))
            real_replace(src, dst, *args, **kwargs)

        monkeypatch.setattr(os, "fsync", fsync)
        monkeypatch.setattr(os, "replace", replace)

    def check(self, target: Path) -> None:
        """``target`` came into place by a rename whose source was fsynced before it, and its
        folder was fsynced after it."""
        target = target.resolve()
        renames = [
            i for i, e in enumerate(self.events) if e[0] == "replace" and e[2] == str(target)
        ]
        assert renames, f"{target.name} was not renamed into place: {self.events}"
        i = renames[-1]
        src = self.events[i][1]
        synced = [e for e in self.events[:i] if e == ("fsync", src)]
        assert synced, f"{target.name}: its data was not fsynced before the rename: {self.events}"
        after = [e for e in self.events[i + 1 :] if e == ("fsync", str(target.parent))]
        assert after, f"{target.name}: the folder was not fsynced after the rename: {self.events}"


def test_every_atomic_writer_fsyncs_the_data_before_the_rename_and_the_folder_after(
    tmp_path, monkeypatch
):
    order = _DiskOrder(monkeypatch)
    est = TASK.make_estimator(TASK.period)
    names = list(est.state_names)
    rec = RunRecorder(tmp_path / "run", TASK.name, names, list(TASK.measured_signals))
    rec.cycle(0, 0.0, [0.0] * len(est.state_names), {}, 0)
    rec.close(SUMMARY)
    order.check(tmp_path / "run" / "summary.json")
    order.check(tmp_path / "run" / "run.json")
    load_policy(shipped_policy_path("cartpole")).save(tmp_path / "policy.npz")
    order.check(tmp_path / "policy.npz")
    rng = np.random.default_rng(0)
    Samples(
        states=rng.normal(size=(5, 2)),
        actions=np.zeros(5, dtype=np.int64),
        rewards=np.zeros(5),
        next_states=rng.normal(size=(5, 2)),
        absorbing=np.zeros(5, dtype=bool),
    ).save(tmp_path / "samples.npz")
    order.check(tmp_path / "samples.npz")
    write_json_atomic(tmp_path / "learn.json", {"status": "goal"})  # learn.json's writer
    order.check(tmp_path / "learn.json")
