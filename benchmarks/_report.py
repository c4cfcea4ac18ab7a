"""Shared plumbing for benchmarks: machine facts, JSON output, and docs/RESULTS.md sections."""

from __future__ import annotations

import functools
import json
import os
import platform
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS_MD = ROOT / "docs" / "RESULTS.md"
RESULTS_DIR = ROOT / "benchmarks" / "results"


def machine() -> dict[str, Any]:
    import numpy as np
    import scipy
    import sklearn

    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "sklearn": sklearn.__version__,
    }


def revision() -> dict[str, Any]:
    """The commit the code ran at (``git rev-parse HEAD``) and whether the work tree had
    changes to tracked files; ``None`` for each outside a git checkout. Read once per
    process and checkout (this module reads it on import): a long run's results name the
    commit it started at, not one made while it ran."""
    return dict(_revision(str(ROOT)))


@functools.cache
def _revision(root: str) -> tuple[tuple[str, Any], ...]:
    import subprocess

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(
                ["git", "-C", root, *args], capture_output=True, text=True, timeout=30
            )
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    head = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return (("commit", head), ("dirty", None if status is None else bool(status)))


revision()


def stamped(payload: dict[str, Any]) -> dict[str, Any]:
    """``payload`` with :func:`revision`'s ``commit`` and ``dirty`` (this run's) beside its
    command and seconds."""
    return {**payload, **revision()}


def parse_ranges(text: str) -> list[int]:
    """``"1-10"``, ``"1,4,7"`` or ``"1-3,11"`` -> the integers they name, in order."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def write_json(name: str, payload: dict[str, Any]) -> Path:
    """Write ``benchmarks/results/<name>.json`` atomically (:func:`stamped`: with the commit
    it ran at) and return its path."""
    payload = stamped(payload)
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    target = RESULTS_DIR / f"{name}.json"
    fd, tmp = tempfile.mkstemp(dir=RESULTS_DIR, prefix=f".{name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(payload, fh, indent=1, sort_keys=True)
        fh.write("\n")
    os.replace(tmp, target)
    return target


def update_section(name: str, markdown: str) -> None:
    """Replace the text between ``<!-- BEGIN name -->`` and ``<!-- END name -->`` in
    docs/RESULTS.md (appending the section when it is not there yet)."""
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    text = RESULTS_MD.read_text() if RESULTS_MD.exists() else "# Results\n"
    block = f"{begin}\n{markdown.rstrip()}\n{end}"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    RESULTS_MD.parent.mkdir(parents=True, exist_ok=True)
    RESULTS_MD.write_text(text)


def emit(payload: dict[str, Any]) -> None:
    json.dump(payload, sys.stdout, sort_keys=True)
    sys.stdout.write("\n")
    sys.stdout.flush()


def rows_result(
    name: str, argv: list[str] | None, started: float, rows: list[Any], save: str | None,
    **extra: Any,
) -> dict[str, Any]:  # fmt: skip
    """The JSON of a benchmark that prints a row per case (``python -m benchmarks.NAME``): its
    command, its seconds since ``started`` (``time.perf_counter()``), its rows and ``extra``;
    with ``save``, also written as ``results/NAME-SAVE.json``, stamped with the commit and
    the machine."""
    import time

    out = {
        "command": f"python -m benchmarks.{name} " + " ".join(argv or sys.argv[1:]),
        "seconds": round(time.perf_counter() - started, 1),
        "rows": rows,
        **extra,
    }
    if save:
        write_json(f"{name}-{save}", {**stamped(out), "machine": machine()})
    return out
