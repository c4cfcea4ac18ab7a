#!/usr/bin/env bash
# Bring up a virtual CAN interface on a Linux machine (docs/protocol.md, "socketcan"):
#
#   scripts/vcan_setup.sh [NAME]        # NAME defaults to vcan0
#
# Loads the kernel's vcan module and adds NAME as a vcan device, up; uses sudo unless run as
# root. Does nothing that is already done, so it can run again. Then, for example:
#
#   firmware-sim serve --plant cartpole --interface socketcan --channel vcan0 --mode realtime &
#   firmware-sim serve --plant p3at --interface socketcan --channel vcan0 --mode realtime &
#   hil demo --interface socketcan --channel vcan0
#
# (scripts/vcan_demo.sh does those three). Without a Linux kernel with CAN (this project's
# CI host, macOS, WSL1): scripts/vm -- scripts/vcan_demo.sh runs them in a VM.
set -euo pipefail
name="${1:-vcan0}"
as_root() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }
no_vcan() {
  cat >&2 <<EOF
error: this machine's kernel has no vcan module (modprobe vcan: $1), so no virtual CAN
bus can be made here. Two ways on:
  - a VM with a Linux kernel that has CAN: scripts/vm -- scripts/vcan_demo.sh --lockstep
    (docs/protocol.md, "socketcan");
  - no kernel CAN at all: the emulator's SLCAN adapter on a pty, e.g. hil demo, or
    firmware-sim serve --plant cartpole (it prints the pty) and
    hil run --task cartpole --interface slcan --channel /dev/pts/N (docs/slcan.md).
EOF
  exit 1
}
if [ ! -d /sys/module/vcan ]; then
  if ! out="$(as_root modprobe vcan 2>&1)"; then
    no_vcan "$(echo "$out" | tail -n 1)"
  fi
fi
if [ ! -e "/sys/class/net/$name" ]; then
  as_root ip link add dev "$name" type vcan
fi
as_root ip link set up "$name"
# hil run asks for a 4 MiB receive queue on its socketcan socket (about 5,000 frames: a
# second of a busy bus while the loop is not scheduled); without CAP_NET_ADMIN the kernel
# grants at most net.core.rmem_max, 208 KiB by default.
if [ "$(cat /proc/sys/net/core/rmem_max)" -lt 4194304 ]; then
  as_root sysctl -q -w net.core.rmem_max=4194304
fi
ip -details link show "$name"
