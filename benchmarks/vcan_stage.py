"""CI's vcan stage (``scripts/vcan_ci.sh``) run back to back beside a busy process, timed.

    python -m benchmarks.vcan_stage [--runs 3] [--hogs 1] [--budget 900] [--out DIR] [--no-write]

Each run starts ``--hogs`` CPU hogs (a Python process spinning on one core each, as other
work on a shared machine), then ``bash scripts/vcan_ci.sh DIR/run-N`` with this venv's
``bin`` first on PATH, under the same 15-minute limit as ``.ci/run`` (``timeout 900``: exit
124 past it; ``--budget`` sets another, for a machine busier than one hog, and hands it to the
stage as ``CRPI_VCAN_BUDGET``), and stops the hogs when the stage returns. ``within_ci_budget``
says whether a run would have passed under ``.ci/run``'s limit. Recorded per run: the
load average at its start, its wall seconds, its exit code, the counts of its JUnit XMLs
(the VM's and the host's: passed, expected failures, skipped, failed), each candump's end
marker and how long it took to be read, and the runs' one-line figures as the stage printed
them. Stops at the first run that fails (the point is the runs in a row that pass). Prints
one JSON object and writes ``benchmarks/results/vcan-stage-hog.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from benchmarks._report import ROOT, emit, machine, write_json

BIN = Path(sys.executable).parent
HOG = "while True: pass"
CI_BUDGET = 900  # seconds: .ci/run stops the stage then (timeout exits 124)


def junit_counts(path: Path) -> dict[str, int]:
    """passed, xfailed, skipped, failed (failures and errors) of a pytest JUnit XML."""
    counts = {"passed": 0, "xfailed": 0, "skipped": 0, "failed": 0}
    for case in ET.parse(path).getroot().iter("testcase"):
        if case.find("failure") is not None or case.find("error") is not None:
            counts["failed"] += 1
        elif (s := case.find("skipped")) is not None:
            counts["xfailed" if s.get("type") == "pytest.xfail" else "skipped"] += 1
        else:
            counts["passed"] += 1
    return counts


def one_run(n: int, out: Path, hogs: int, log: Path, budget: int) -> dict[str, Any]:
    load = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    hog_procs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hogs)]
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
           "CRPI_VCAN_BUDGET": str(budget)}  # fmt: skip
    t0 = time.monotonic()
    try:
        with log.open("w") as fh:
            rc = subprocess.run(
                ["timeout", "--kill-after=30", str(budget), "bash", "scripts/vcan_ci.sh", str(out)],
                cwd=ROOT, env=env, stdout=fh,
                stderr=subprocess.STDOUT,
            ).returncode  # fmt: skip
    finally:
        took = time.monotonic() - t0
        for p in hog_procs:
            p.kill()
            p.wait()
    row: dict[str, Any] = {"run": n, "started": started, "load_at_start": [round(x, 2)
                           for x in load], "seconds": round(took, 1), "exit_code": rc,
                           "passed": rc == 0, "within_ci_budget": rc == 0 and took <= CI_BUDGET,
                           "out": str(out), "log": str(log)}  # fmt: skip
    for name in ("junit-vm.xml", "junit-host.xml"):
        if (out / name).is_file():
            row[name.removesuffix(".xml").replace("-", "_")] = junit_counts(out / name)
    both = [row[k] for k in ("junit_vm", "junit_host") if k in row]
    row["counts"] = {k: sum(c[k] for c in both) for k in ("passed", "xfailed", "skipped",
                     "failed")}  # fmt: skip
    row["candumps"] = {}
    for path in sorted((out / "runs").glob("*/vcan-run.json")):
        kept = json.loads(path.read_text())
        row["candumps"][path.parent.name] = [
            {k: d.get(k) for k in ("log", "marker", "read", "waited_s")}
            for d in kept.get("drained", [])
        ]
    text = log.read_text(errors="replace").splitlines()
    row["figures"] = [ln.strip() for ln in text if ln.startswith(("vcan stage:", "  realtime-",
                      "  lockstep-", "    cangen", "  XFAIL", "  FAILED", "  FELL"))]  # fmt: skip
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.vcan_stage", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--runs", type=int, default=3, help="stage runs in a row [3]")
    ap.add_argument("--hogs", type=int, default=1, help="one-core CPU hogs beside each [1]")
    ap.add_argument("--budget", type=int, default=CI_BUDGET,
                    help="seconds a run may take (CRPI_VCAN_BUDGET) [900, as .ci/run]")  # fmt: skip
    ap.add_argument("--out", type=Path, help="keep each run's folder here [a temporary one]")
    ap.add_argument("--no-write", action="store_true", help="do not write the results JSON")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.hogs < 0 or args.budget < 120:
        print("error: --runs must be at least 1, --hogs at least 0, --budget at least 120",
              file=sys.stderr)  # fmt: skip
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="crpi-vcan-stage."))
    out.mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()  # fmt: skip
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()  # fmt: skip
    command = "python -m benchmarks.vcan_stage " + " ".join(argv or sys.argv[1:])
    t0 = time.monotonic()
    runs = []
    for n in range(1, args.runs + 1):
        print(f"vcan_stage: run {n} of {args.runs} beside {args.hogs} hog(s), load "
              f"{os.getloadavg()[0]:.2f} ...", file=sys.stderr, flush=True)  # fmt: skip
        row = one_run(n, out / f"run-{n}", args.hogs, out / f"run-{n}.log", args.budget)
        runs.append(row)
        c = row["counts"]
        print(f"vcan_stage: run {n}: exit {row['exit_code']} after {row['seconds']:.0f} s "
              f"(load {row['load_at_start'][0]:.1f} at its start); "
              f"{c['passed']} passed, {c['xfailed']} xfailed, {c['skipped']} skipped, "
              f"{c['failed']} failed", file=sys.stderr, flush=True)  # fmt: skip
        if not row["passed"]:
            break
    payload = {
        "benchmark": "vcan_stage", "command": command.strip(), "commit": commit,
        "dirty": bool(dirty), "seconds": round(time.monotonic() - t0, 1),
        "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": machine(),
        "params": {"runs": args.runs, "hogs": args.hogs, "hog": f"{sys.executable} -c "
                   f"'{HOG}'", "budget_s": args.budget},
        "in_a_row": _in_a_row(runs),
        "runs": runs,
    }  # fmt: skip
    emit(payload)
    if not args.no_write:
        write_json("vcan-stage-hog", payload)
    return 0 if all(r["passed"] for r in runs) and len(runs) == args.runs else 1


def _in_a_row(runs: list[dict[str, Any]]) -> int:
    n = 0
    for r in runs:
        if not r["passed"]:
            break
        n += 1
    return n


if __name__ == "__main__":
    sys.exit(main())
