"""``benchmarks._report``: a results JSON records the commit it ran at and whether the work
tree was dirty, beside its command and seconds."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from benchmarks import _report as report


def _git(root: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(root), *args], check=True, capture_output=True, text=True
    ).stdout.strip()


def test_a_written_result_names_its_commit_and_a_dirty_tree(tmp_path, monkeypatch) -> None:
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.txt").write_text("one\n")
    _git(repo, "add", "a.txt")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "a")
    monkeypatch.setattr(report, "ROOT", repo)
    monkeypatch.setattr(report, "RESULTS_DIR", tmp_path / "results")
    head = _git(repo, "rev-parse", "HEAD")

    path = report.write_json("x", {"command": "python -m benchmarks.x", "seconds": 1.5})
    doc = json.loads(path.read_text())
    assert doc == {"command": "python -m benchmarks.x", "seconds": 1.5, "commit": head,
                   "dirty": False}  # fmt: skip

    (repo / "a.txt").write_text("two\n")
    # Read once: the commit the run started at, not the tree as it is when it writes ...
    doc = json.loads(report.write_json("x", {"commit": "0" * 40}).read_text())
    assert doc == {"commit": head, "dirty": False}  # ... and not an older run's commit
    report._revision.cache_clear()  # a new process sees the changed tree
    assert report.revision() == {"commit": head, "dirty": True}


def test_outside_a_checkout_the_commit_is_unknown(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(report, "ROOT", tmp_path)
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path.parent))
    if subprocess.run(["git", "--version"], capture_output=True).returncode != 0:
        pytest.skip("no git on this machine")
    assert report.revision() == {"commit": None, "dirty": None}
