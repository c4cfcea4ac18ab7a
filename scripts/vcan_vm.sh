#!/usr/bin/env bash
# Inside the VM of scripts/vm (a real kernel, vcan0 up, can-utils), for scripts/vcan_ci.sh:
# 1. every test marked vcan (those that skip on a host without CAN) with CRPI_REQUIRE_VCAN=1,
#    so that a missing vcan0 is a failure, not a skip; pytest's JUnit XML to $CRPI_VM_OUT;
# 2. scripts/vcan_runs.py: the realtime and lockstep runs of firmware-sim serve and hil run
#    over vcan0 with candump, cangen and cansend, their folders to $CRPI_VM_OUT/runs (the
#    host checks them with tests/test_vcan.py).
# Exits non-zero when either failed.
set -uo pipefail
cd "$(dirname "$0")/.."
out="${CRPI_VM_OUT:?run this inside scripts/vm}"
mapfile -t files < <(grep -rl --include='test_*.py' "pytest.mark.vcan" tests | sort)
echo "scripts/vcan_vm.sh: the tests marked vcan, in ${files[*]}"
t0=$SECONDS
CRPI_REQUIRE_VCAN=1 python -m pytest -m vcan -p no:cacheprovider -q -rA \
  --junitxml="$out/junit-vm.xml" "${files[@]}"
tests_rc=$?
echo "scripts/vcan_vm.sh: pytest exited $tests_rc after $(( SECONDS - t0 )) s"
python scripts/vcan_runs.py "$out/runs"
runs_rc=$?
echo "scripts/vcan_vm.sh: the runs exited $runs_rc after $(( SECONDS - t0 )) s"
[ "$tests_rc" -eq 0 ] && [ "$runs_rc" -eq 0 ]
