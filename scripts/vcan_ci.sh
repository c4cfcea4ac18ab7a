#!/usr/bin/env bash
# CI's vcan stage (.ci/run): the socketcan path under a real Linux kernel, in a VM.
#
#   scripts/vcan_ci.sh [OUT]
#
# Installs what the VM needs (scripts/vm --install: qemu, Debian's kernel, busybox, can-utils;
# virtme-ng in a venv of its own, not a project dependency), boots the kernel under TCG with
# vcan0 up and runs scripts/vcan_vm.sh inside: every test marked vcan, with no skip
# (CRPI_REQUIRE_VCAN=1), and the realtime and lockstep runs of firmware-sim serve
# and hil run over socketcan with candump, cangen and cansend as peers (scripts/vcan_runs.py),
# whose recordings tests/test_vcan.py then checks here, on the host, at native speed. Then it
# checks both JUnit XMLs (some tests ran; no failure, no error, no skip; an expected failure
# only where tests/test_vcan.py declares one: the realtime timing under TCG) and prints each
# run's figures, and each candump's end marker (a candump is stopped only once its log holds
# the marker sent after the run: scripts/vcan_peers.py). Fails when the VM cannot boot, when
# the guest's command does not finish in time, when any check fails, or when a candump was
# stopped before it had read the whole run: then it prints which logger fell behind and by
# how many frames. The Python that runs is the one on PATH (CI's
# venv); OUT (default: a temporary folder) keeps the runs' recordings.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-$(mktemp -d "${TMPDIR:-/tmp}/crpi-vcan.XXXXXX")}"
mkdir -p "$OUT"
PY="$(command -v python)"
t0=$(date +%s)
scripts/vm --install
echo "== vcan stage: installed in $(( $(date +%s) - t0 )) s; booting the VM"
# The stage's budget is 15 minutes (.ci/run kills it then); the VM gets what the install
# left, less a minute for the image and the checks.
left=$(( ${CRPI_VCAN_BUDGET:-900} - 60 - ($(date +%s) - t0) ))
rc=0
scripts/vm --python "$PY" --cpus "${CRPI_VM_CPUS:-4}" --memory 2G --timeout "$left" \
  --out "$OUT" -- bash scripts/vcan_vm.sh || rc=$?
echo "== vcan stage: the VM returned $rc after $(( $(date +%s) - t0 )) s; checking its runs here"
CRPI_REQUIRE_VCAN=1 CRPI_VCAN_RUNS="$OUT/runs" "$PY" -m pytest -p no:cacheprovider -q -rA \
  --junitxml="$OUT/junit-host.xml" tests/test_vcan.py || true
echo "== vcan stage: $(( $(date +%s) - t0 )) s in all"
"$PY" - "$OUT" <<'PYEOF'
import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

sys.path.insert(0, "scripts")
from vcan_runs import Run, lagging  # noqa: E402

out = Path(sys.argv[1])
bad, skipped, xfailed, passed, fell_behind = [], [], [], [], []
for junit in ("junit-vm.xml", "junit-host.xml"):
    if not (out / junit).is_file():
        sys.exit(f"error: no {junit}: the tests did not run")
    for case in ET.parse(out / junit).getroot().iter("testcase"):
        name = f"{case.get('classname')}::{case.get('name')}"
        if case.find("failure") is not None or case.find("error") is not None:
            bad.append(name)
        elif (s := case.find("skipped")) is not None:
            (xfailed if s.get("type") == "pytest.xfail" else skipped).append(name)
        else:
            passed.append(name)
print(f"vcan stage: {len(passed)} passed, {len(xfailed)} expected failures (realtime under "
      f"TCG), {len(skipped)} skipped, {len(bad)} failed or in error")
for name in xfailed:
    print(f"  XFAIL {name}")
for name in bad:
    print(f"  FAILED {name}")


def ms(v):
    return "n/a" if v is None else f"{v:.1f}"


for path in sorted((out / "runs").glob("*/vcan-run.json")):
    r = json.loads(path.read_text())
    s, n = r["summary"], r["node_stats"]
    lat, pe = s.get("latency_ms") or {}, s.get("period_error_ms") or {}
    why = f": {s['fault_reason']}" if s.get("fault_reason") else ""
    print(
        f"  {path.parent.name}: hil run exit {r['exit_code']}, {s.get('state')}{why}; "
        f"{s.get('cycles')} cycles, {s.get('overruns')} overruns, {s.get('stale_cycles')} "
        f"stale; Sync->command p50/p99 {ms(lat.get('p50'))}/{ms(lat.get('p99'))} ms, period "
        f"error p99 {ms(pe.get('p99'))} ms; node answer p50/p99 "
        f"{ms(n.get('answer_us_p50', 0) / 1e3)}/{ms(n.get('answer_us_p99', 0) / 1e3)} ms; "
        f"{r['seconds'].get('until_run_ended', 0):.0f} s"
    )
    if (path.parent / "cangen.json").is_file():
        g = json.loads((path.parent / "cangen.json").read_text())
        print(f"    cangen {' '.join(g['argv'][2:])}: {g['frames']} frames at {g['rate']:.0f}"
              f"/s, {g['during_the_run']} while the controller was on the bus, all recorded")
    for d in r.get("drained", []):
        state = f"read after {d['waited_s']:.1f} s" if d["read"] else "NOT READ"
        print(f"    {d['peer']} ({d['log']}): end marker {d['marker']} {state}")
    for line in lagging(Run.load_from(path.parent)):
        print(f"    ERROR {line}")
        fell_behind.append(f"{path.parent.name}: {line}")
for line in fell_behind:
    print(f"  FELL BEHIND {line}")
if bad or skipped or not passed or fell_behind:
    sys.exit("error: the vcan stage failed")
PYEOF
exit "$rc"
