"""Transports and servers that could reach a network: refused unless asked for, or bound to
loopback. (The refusals through the CLIs are rows of tests/test_bad_input.py; the
udp_multicast run inside a loopback-only namespace is tests/hil/test_logs.py.)"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

import firmware_sim.cli
import hil.cli
from hil.bus import (
    NETWORK_INTERFACES,
    TransportError,
    check_transport,
    configured_interface,
    non_loopback_interfaces,
)
from hil.replay import viewer_argv


def test_network_interfaces_need_consent_or_a_loopback_only_namespace() -> None:
    lan = lambda: ["eth0"]  # noqa: E731
    alone = lambda: []  # noqa: E731
    for name in sorted(NETWORK_INTERFACES):
        with pytest.raises(TransportError, match="--allow-network"):
            check_transport(name, allow_network=False, interfaces=lan)
        check_transport(name, allow_network=True, interfaces=lan)
        check_transport(name, allow_network=False, interfaces=alone)
    for name in (None, "slcan", "virtual", "socketcan"):
        check_transport(name, allow_network=False, interfaces=lan)


def test_loopback_is_never_counted_as_a_network() -> None:
    found = non_loopback_interfaces()
    assert "lo" not in found
    assert set(found) <= {name for _, name in socket.if_nameindex()}


def test_the_configured_interface_is_the_one_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    assert configured_interface(None, None) == "udp_multicast"
    assert configured_interface("virtual", None) == "virtual"  # the option wins


def test_allow_network_is_an_option_of_every_command_that_opens_a_bus() -> None:
    hil_parser = hil.cli.build_parser()
    for argv in (
        ["run", "--task", "cartpole", "--policy", "p.npz", "--allow-network"],
        ["collect", "--task", "cartpole", "--episodes", "1", "--allow-network"],
    ):
        assert hil_parser.parse_args(argv).allow_network is True
        assert hil_parser.parse_args(argv[:-1]).allow_network is False
    fw = firmware_sim.cli.build_parser()
    assert fw.parse_args(["serve", "--plant", "p3at", "--allow-network"]).allow_network is True


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp writes them) listening on ``port``."""
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            addr, hex_port = fields[1].rsplit(":", 1)
            if int(hex_port, 16) == port and fields[3] == "0A":  # 0A = LISTEN
                out.append(addr)
    return out


def test_the_rerun_viewer_server_listens_on_loopback_only(tmp_path: Path) -> None:
    """``hil replay --spawn`` runs ``viewer_argv``; with the same bind arguments rerun's gRPC
    server (which the viewer starts) listens on 127.0.0.1 only. The viewer window itself
    needs a display, so the headless ``--serve-grpc`` stands in for it here."""
    argv = viewer_argv(tmp_path / "x.rrd")
    assert argv[argv.index("--bind") + 1] == "127.0.0.1"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [*argv[:-1], "--serve-grpc", "--port", str(port)]
    # ``python -m rerun`` runs the viewer binary as its child: terminating the wrapper alone
    # left ``rerun --serve-grpc`` running. It gets a process group of its own, and the whole
    # group is ended, also when the test run is interrupted (KeyboardInterrupt runs finally).
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "CI": "true"},
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 20
        found: list[str] = []
        while not found and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
            found = _listening(port)
        assert found == ["0100007F"], found  # 127.0.0.1, and nothing else
    finally:
        end_process_group(proc)
    left = _serving(port)
    assert not left, f"the viewer outlived the test: {left}"


def end_process_group(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM to ``proc``'s process group (it leads one: ``start_new_session``), then SIGKILL
    to what is left after 10 s."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(10)
    finally:
        deadline = time.monotonic() + 10
        while _group_alive(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        if _group_alive(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)


def _serving(port: int) -> list[str]:
    """The command lines of live processes started with ``--port <port>``."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().split(b"\0")
            state = (cmdline.parent / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if b"--port" in args and str(port).encode() in args and state != "Z":
            found.append(b" ".join(args).decode(errors="replace"))
    return found


def _group_alive(pgid: int) -> bool:
    """Whether any process of group ``pgid`` is still there (zombies do not count)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":  # state, ppid, pgrp
            return True
    return False
