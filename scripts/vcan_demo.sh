#!/usr/bin/env bash
# The main job over socketcan: one emulated node per demo task on a vcan bus, then hil demo
# against them (docs/demo.md).
#
#   scripts/vcan_demo.sh [--channel vcan0] [--lockstep] [HIL DEMO OPTIONS...]
#
# Needs the bus up (scripts/vcan_setup.sh on Linux; inside scripts/vm it is). Starts
# `firmware-sim serve --plant P --interface socketcan --channel C --mode M` for the cart-pole
# and the P3-AT (M is realtime, or lockstep with --lockstep), waits for their ready lines,
# runs `hil demo --interface socketcan --channel C [--lockstep] OPTIONS...`, stops the nodes
# and exits with the demo's exit code. Without CAN in the kernel:
#
#   scripts/vm -- scripts/vcan_demo.sh --lockstep
#
# (under the VM's TCG emulation the realtime demo cannot hold 20 Hz: docs/RESULTS.md).
set -euo pipefail
cd "$(dirname "$0")/.."
channel=vcan0
mode=realtime
demo_args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --channel) channel="$2"; shift 2 ;;
    --lockstep) mode=lockstep; demo_args+=(--lockstep); shift ;;
    *) demo_args+=("$1"); shift ;;
  esac
done
if [ ! -e "/sys/class/net/$channel" ]; then
  if [ -d /sys/module/vcan ] || modinfo vcan >/dev/null 2>&1; then
    echo "error: no $channel here: scripts/vcan_setup.sh $channel brings it up" >&2
  else
    cat >&2 <<EOF
error: no $channel here, and this machine's kernel has no vcan module to make one
(scripts/vcan_setup.sh cannot help). Two ways on:
  - a VM with a Linux kernel that has CAN: scripts/vm -- scripts/vcan_demo.sh --lockstep;
  - the emulator's SLCAN adapter on a pty, which needs no kernel CAN: hil demo (docs/demo.md).
EOF
  fi
  exit 2
fi
firmware_sim="$(command -v firmware-sim || true)"
hil="$(command -v hil || true)"
if [ -z "$firmware_sim" ] || [ -z "$hil" ]; then
  echo "error: firmware-sim and hil are not on PATH (activate the venv: . .venv/bin/activate)" >&2
  exit 2
fi
work="$(mktemp -d)"
pids=()
cleanup() {
  for pid in ${pids[@]+"${pids[@]}"}; do kill "$pid" 2>/dev/null || true; done
  for pid in ${pids[@]+"${pids[@]}"}; do wait "$pid" 2>/dev/null || true; done
  rm -rf "$work"
}
trap cleanup EXIT
for plant in cartpole p3at; do
  "$firmware_sim" serve --plant "$plant" --interface socketcan --channel "$channel" \
    --mode "$mode" --seed 0 >"$work/$plant.ready" 2>"$work/$plant.err" &
  pids+=($!)
done
for plant in cartpole p3at; do
  for _ in $(seq 1200); do [ -s "$work/$plant.ready" ] && break; sleep 0.25; done
  if [ ! -s "$work/$plant.ready" ]; then
    echo "error: firmware-sim serve --plant $plant did not start:" >&2
    cat "$work/$plant.err" >&2
    exit 1
  fi
  echo "scripts/vcan_demo.sh: $plant node on $channel: $(cat "$work/$plant.ready")" >&2
done
set +e
"$hil" demo --interface socketcan --channel "$channel" ${demo_args[@]+"${demo_args[@]}"}
rc=$?
set -e
exit "$rc"
