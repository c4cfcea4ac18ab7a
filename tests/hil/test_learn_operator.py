"""``hil learn --manual-reset`` with an operator at the rig, over the SLCAN pty.

- A scripted operator who first leaves the pole tilted: the node serves in a thread of this
  process behind the emulated SLCAN adapter (``SlcanPtyBus``), ``hil learn`` runs as a
  subprocess on the pty's slave, and the operator sets the plant by hand
  (``NodeFirmware.set_by_hand``: no frame on the bus, as a person's hands) when a prompt shows
  on ``hil learn``'s stderr, then presses Enter. The start check must refuse the tilted pole,
  send nothing enabled, ask again, and count neither a reset nor rig time.
- Only Enter pressed, against ``firmware-sim serve --hands`` (the emulator plays the person):
  a small budget runs to its end without a fault, every episode from a person-like start; the
  prompts stand on lines of their own beside the progress bar, and ``--resume`` says what it
  replays.

The plain strategy and tiny budgets: these check the operator's protocol, not the learning."""

from __future__ import annotations

import json
import os
import re
import select
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_sim.node import NodeFirmware
from firmware_sim.slcan import SlcanPtyBus
from hil.emulator import ServeProcess
from hil.logs import extract, replay_frames
from hil.protocol import Codec, signal_scale
from hil.recording import read_can_log
from hil.tasks import get_task

CODEC = Codec()
TASK = get_task("cartpole")
TILTED = [0.0, 0.0, 0.21, 0.0]  # the pole left leaning: outside |theta| <= 0.05 rad
GOOD = [[0.03, 0.0, -0.02, 0.0], [-0.04, 0.0, 0.015, 0.0]]


def hil_learn(channel: str, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "hil.cli", "learn", "--task", "cartpole", "--interface", "slcan",
        "--channel", channel, "--mode", "lockstep", "--strategy", "plain", "--manual-reset",
        *extra,
    ]  # fmt: skip


@pytest.fixture
def env(cli_env: dict[str, str]) -> dict[str, str]:
    return {**cli_env, "CI": "true"}


@pytest.fixture
def node_in_thread() -> Iterator[NodeFirmware]:
    """A cart-pole node serving in a thread behind the emulated SLCAN adapter."""
    adapter = SlcanPtyBus(io_thread=False)
    node = NodeFirmware(adapter, "cartpole", mode="lockstep", seed=3)
    thread = threading.Thread(target=node.serve, kwargs={"max_seconds": 600}, daemon=True)
    thread.start()
    try:
        yield node
    finally:
        node.stop()
        thread.join(timeout=10)
        adapter.shutdown()


def _operate(
    proc: subprocess.Popen[bytes], act: Callable[[int, str], None], timeout: float = 300
) -> tuple[list[str], bytes]:
    """Read ``proc``'s stderr (raw bytes) until it exits; at each prompt (a line ending in
    "press Enter") call ``act(n, line)`` (n from 1), then press Enter. Returns the prompts and
    all of stderr."""
    assert proc.stderr is not None and proc.stdin is not None
    fd = proc.stderr.fileno()
    raw = b""
    pending = b""
    prompts: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 1.0)
        if not ready:
            if proc.poll() is not None:
                break
            continue
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        raw += chunk
        pending += chunk
        *lines, pending = re.split(rb"[\r\n]", pending)
        for line in lines:
            text = line.decode(errors="replace")
            if text.rstrip().endswith("press Enter"):
                prompts.append(text)
                act(len(prompts), text)
                proc.stdin.write(b"\n")
                proc.stdin.flush()
    return prompts, raw


def _commands(frames: list[Any]) -> list[tuple[int, int, bool]]:
    """(index in the log, sync_counter, enable) of every command frame."""
    cmd_id = CODEC.frame_id(TASK.command_message)
    out = []
    for i, m in enumerate(frames):
        if m.arbitration_id == cmd_id:
            v = CODEC.decode(m)[1]
            out.append((i, int(v["sync_counter"]), bool(v["enable"])))
    return out


def _angles(frames: list[Any]) -> list[tuple[int, float]]:
    meas_id = CODEC.frame_id(TASK.measurement_message)
    return [
        (i, float(CODEC.decode(m)[1]["pole_angle"]))
        for i, m in enumerate(frames)
        if m.arbitration_id == meas_id
    ]


def test_a_tilted_start_is_refused_and_asked_again_not_an_episode(tmp_path, env, node_in_thread):
    node = node_in_thread
    root, out = tmp_path / "run", tmp_path / "policy.npz"
    goods = iter(GOOD)

    def act(n: int, line: str) -> None:
        state = TILTED if n == 1 else next(goods)
        done = node.stats.by_hand
        node.set_by_hand(state)
        deadline = time.monotonic() + 5
        while node.stats.by_hand == done and time.monotonic() < deadline:
            time.sleep(0.005)
        assert node.stats.by_hand == done + 1, "the node did not take the state set by hand"

    channel = node.bus.slave_path  # type: ignore[attr-defined]
    proc = subprocess.Popen(
        hil_learn(channel, "--max-resets", "2", "--record", str(root), "--out", str(out),
                  "--quiet"),
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    try:
        prompts, stderr = _operate(proc, act)
        stdout = proc.communicate(timeout=60)[0].decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode in (0, 1), stderr.decode(errors="replace")
    # Three prompts: episode 1, its re-prompt for the tilted pole, episode 2.
    assert len(prompts) == 3, prompts
    assert prompts[0].startswith("hil learn: episode 1 (") and "put the cart" in prompts[0]
    header = prompts[0][: prompts[0].index("): ") + 1]
    assert prompts[1] == (
        f"{header}: the pole is at 0.210 rad, more than 0.05 rad from upright: set it again, "
        "then press Enter"
    )
    assert prompts[2].startswith("hil learn: episode 2 ") and "put the cart" in prompts[2]

    # A re-prompt is neither an episode nor a reset, and not rig time.
    doc = json.loads((root / "learn.json").read_text())
    line = json.loads(stdout.strip().splitlines()[-1])
    assert doc["totals"]["resets"] == line["resets"] == len(doc["episodes"]) == 2
    first, second = doc["episodes"]
    assert (first["refused_starts"], second["refused_starts"]) == (1, 0)
    folder = root / first["folder"]
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["refused_starts"] == 1 and summary["exit_code"] == 0
    warm = 1 + 3  # the refused start's cycles: 3 frames at rest and the 4th, refused
    assert summary["cycles"] == first["cycles"] + warm
    assert first["rig_seconds"] == pytest.approx(first["cycles"] * TASK.period)
    assert doc["totals"]["rig_seconds"] == pytest.approx(
        (first["cycles"] + second["cycles"]) * TASK.period
    )
    assert node.stats.resets == 0  # nothing but the operator set the plant
    assert node.stats.by_hand == 3

    # The episode's CAN log: the tilted start's frames, then the stop command sent again
    # before the re-prompt, then the good start; nothing enabled before the good start.
    frames, _ = read_can_log(folder / "can.log")
    commands = _commands(frames)
    q = signal_scale(TASK.measurement_message, "pole_angle")
    angles = _angles(frames)
    n_tilted = next(k for k, (_, a) in enumerate(angles) if abs(a) < 0.1)
    tilted = angles[:n_tilted]
    assert len(tilted) == warm and all(a > 0.2 for _, a in tilted), tilted
    assert abs(tilted[0][1] - TILTED[2]) <= q  # as the operator left it
    # The stop command again: a second command for the Sync of the refused cycle.
    reprompt_stop = next(
        k
        for k, (i, sync, _) in enumerate(commands)
        if k and sync == commands[k - 1][1] and i > tilted[-1][0]
    )
    assert commands[reprompt_stop][0] < angles[n_tilted][0]  # before the good start's frames
    assert not any(en for _, _, en in commands[: reprompt_stop + 1]), "enabled at a bad start"
    first_enabled = next(k for k, (_, _, en) in enumerate(commands) if en)
    assert first_enabled == reprompt_stop + 1 + 3, commands[: first_enabled + 1]  # 3 at rest
    assert abs(angles[n_tilted][1] - GOOD[0][2]) <= q

    # The log's replay (what the learner trains on) starts its filter again at the re-prompt
    # as the loop did: every cycle's state equals the one the loop logged in run.rrd.
    online = _rrd_states(folder / "run.rrd")
    cycles = replay_frames(frames, TASK)
    assert len(cycles) == len(online) == summary["cycles"]
    diffs = [np.max(np.abs(c.state - online[k])) for k, c in enumerate(cycles)]
    assert max(diffs) <= 1e-9, f"the replay's filter ran on through the re-prompt: {diffs}"
    # Its samples: only the good start's acted cycles.
    samples, report = extract([folder], "cartpole")
    assert report["operator_resets"] == 1
    assert len(samples["actions"]) == first["samples"] == first["steps"] > 0
    assert abs(samples["states"][0][2] - GOOD[0][2]) < 0.03, samples["states"][0]


def _rendered(line: str) -> str:
    """What a terminal shows of one line of output: each carriage return starts writing over
    it from the left."""
    shown: list[str] = []
    for piece in line.split("\r"):
        shown[: len(piece)] = piece
    return "".join(shown).rstrip()


def _rrd_states(path: Path) -> dict[int, np.ndarray]:
    """Cycle -> the filtered state the loop logged in its rerun recording."""
    from rerun.chunk import RrdReader

    names = list(TASK.make_estimator().state_names)
    prefix = f"/{TASK.name}/state/"
    by_step: dict[int, dict[str, float]] = defaultdict(dict)
    for chunk in RrdReader(path).stream():
        if chunk.is_static or not chunk.entity_path.startswith(prefix):
            continue
        batch = chunk.to_record_batch()
        for step, value in zip(
            batch.column("step").to_pylist(), batch.column("Scalars:scalars").to_pylist(),
            strict=True,
        ):  # fmt: skip
            by_step[step][chunk.entity_path[len(prefix) :]] = value[0]
    return {k: np.array([v[n] for n in names]) for k, v in by_step.items() if len(v) == len(names)}


def _first_answer(folder: Path) -> dict[str, float]:
    frames, _ = read_can_log(folder / "can.log")
    meas_id = CODEC.frame_id(TASK.measurement_message)
    return CODEC.decode(next(m for m in frames if m.arbitration_id == meas_id))[1]


def test_only_enter_against_the_emulators_hands_runs_the_budget(tmp_path, env):
    root, out = tmp_path / "run", tmp_path / "policy.npz"
    with ServeProcess.slcan("cartpole", seed=1, hands=True, env=env) as node:
        proc = subprocess.Popen(
            hil_learn(node.channel, "--max-resets", "4", "--record", str(root), "--out",
                      str(out)),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
        )  # fmt: skip
        try:
            prompts, stderr = _operate(proc, lambda n, line: None)
            stdout = proc.communicate(timeout=60)[0].decode()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode in (0, 1), stderr.decode(errors="replace")
        doc = json.loads((root / "learn.json").read_text())
        line = json.loads(stdout.strip().splitlines()[-1])
        assert len(doc["episodes"]) == 4 == len(prompts) == line["resets"]
        assert line["exit_code"] == proc.returncode
        assert all(e["refused_starts"] == 0 for e in doc["episodes"])
        for e in doc["episodes"]:  # each from a person-like start, set by the hands
            summary = json.loads((root / e["folder"] / "summary.json").read_text())
            assert summary["exit_code"] == 0 and summary["fault_reason"] is None
            first = _first_answer(root / e["folder"])
            assert abs(first["cart_position"]) <= 0.1 + 1e-4
            assert abs(first["pole_angle"]) <= 0.05 + signal_scale(
                TASK.measurement_message, "pole_angle"
            )
        # Each prompt stands on a line of its own: the progress bar (on stderr as well) is
        # cleared for it, never left in front of it.
        lines = [_rendered(ln) for ln in stderr.decode(errors="replace").split("\n")]
        shown = [ln for ln in lines if "hil learn: episode" in ln]
        assert len(shown) == 4 and all(ln.startswith("hil learn: episode") for ln in shown), shown
        # --resume says what it replays, on one line.
        resumed = subprocess.run(
            hil_learn(node.channel, "--max-resets", "5", "--resume", str(root), "--out", str(out),
                      "--quiet"),
            input="\n" * 5, capture_output=True, text=True, env=env, timeout=300,
        )  # fmt: skip
        _, stopped = node.stop()
    assert resumed.returncode in (0, 1), resumed.stderr
    n_it = len([r for r in doc["iterations"] if r.get("evaluation") is not None])
    expected = (
        f"hil learn: resuming {root}: replaying 4 episode(s) from their CAN logs and the "
        f"learner's fits of {n_it} iteration(s)"
    )
    assert expected in resumed.stderr.splitlines(), resumed.stderr
    assert len(json.loads((root / "learn.json").read_text())["episodes"]) == 5
    assert stopped["stats"]["by_hand"] >= 5
    assert np.all(np.abs(np.asarray(stopped["stats"]["by_hand_starts"])[:, [1, 3]]) <= 0.02)


def test_the_start_check_gives_up_after_20_refusals_in_a_row(tmp_path, env, node_in_thread):
    """An operator who leaves the cart off the centre every time: 20 refusals, then hil learn
    stops with exit 3, says why, counts no episode, and the folder can be resumed."""
    node = node_in_thread
    root, out = tmp_path / "run", tmp_path / "policy.npz"

    def act(n: int, line: str) -> None:
        done = node.stats.by_hand
        node.set_by_hand([0.2, 0.0, 0.0, 0.0])
        deadline = time.monotonic() + 5
        while node.stats.by_hand == done and time.monotonic() < deadline:
            time.sleep(0.005)

    proc = subprocess.Popen(
        hil_learn(node.bus.slave_path, "--max-resets", "2", "--record", str(root),  # type: ignore[attr-defined]
                  "--out", str(out), "--quiet"),
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    try:
        prompts, stderr = _operate(proc, act)
        stdout = proc.communicate(timeout=60)[0].decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    text = stderr.decode(errors="replace")
    assert proc.returncode == 3, text
    assert len(prompts) == 20  # the first prompt and 19 re-prompts: the 20th refusal stops
    refusal = "the cart is at 0.200 m, more than 0.1 m from the centre"
    assert all(refusal in p for p in prompts[1:])
    assert f"the start was refused 20 times in a row (the last time: {refusal})" in text
    line = json.loads(stdout.strip().splitlines()[-1])
    assert line["resets"] == 0 and line["status"] == "stopped"
    assert json.loads((root / "learn.json").read_text())["episodes"] == []
    frames, _ = read_can_log(root / "episodes" / "0000-explore" / "can.log")
    assert not any(en for _, _, en in _commands(frames)), "an enabled command at a bad start"
