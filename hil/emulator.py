"""The emulator as a process: ``firmware-sim serve`` started by its command line, and its
JSON ready line read back. This is how ``hil demo``, ``python -m hil.policies.build``, the
benchmarks and the tests start the emulator. The controller knows the emulator's command line
and its ready line, the same contract a person at a terminal has, and imports none of its
code (``tests/test_layout.py``)."""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any

__all__ = ["EmulatorError", "ServeProcess", "plant_args"]


class EmulatorError(RuntimeError):
    """The emulator did not start, or did not stop when asked."""


def plant_args(variant: int | str | None, plant_params: Mapping[str, object] | None) -> list[str]:
    """The ``--variant`` and ``--plant-param`` flags for ``variant`` (a number, or a rig-like
    variant's name "rN") and ``plant_params``. Floats are written with ``repr``, so the
    emulator gets exactly the value given."""
    out: list[str] = []
    if variant is not None:
        out += ["--variant", variant if isinstance(variant, str) else str(int(variant))]
    for name, value in (plant_params or {}).items():
        if isinstance(value, str | int):  # a bool becomes "True", which the emulator refuses
            text = str(value)
        else:
            text = repr(float(value))  # type: ignore[arg-type]
        out += ["--plant-param", f"{name}={text}"]
    return out


class ServeProcess:
    """Start ``firmware-sim serve ARGS`` and wait (bounded) for its JSON ready line.

    ``ready`` is that line, parsed; ``channel`` the channel it names (the pty path for
    ``--slcan-pty``). ``stop()`` sends SIGTERM and returns the exit code and the statistics
    the emulator prints on stderr at exit. Usable as a context manager.

    ``variant`` and ``plant_params`` ({name: value}) add ``--variant N`` and one
    ``--plant-param NAME=VALUE`` each; the ready line's ``variant`` and ``plant_params`` say
    what the emulator runs.
    """

    def __init__(
        self,
        args: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        ready_timeout: float = 20.0,
        variant: int | str | None = None,
        plant_params: Mapping[str, object] | None = None,
    ) -> None:
        args = [*args, *plant_args(variant, plant_params)]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_sim.cli", "serve", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=None if env is None else dict(env),
        )
        assert self.proc.stdout is not None
        if not select.select([self.proc.stdout], [], [], ready_timeout)[0]:
            self.proc.kill()
            self.proc.communicate()
            raise EmulatorError(f"firmware-sim serve printed no ready line in {ready_timeout} s")
        line = self.proc.stdout.readline()
        if not line:
            _, err = self.proc.communicate(timeout=5)
            raise EmulatorError(f"firmware-sim serve exited ({self.proc.returncode}): {err}")
        self.ready: dict[str, Any] = json.loads(line)
        self._stopped: tuple[int, dict[str, Any]] | None = None

    @classmethod
    def slcan(
        cls,
        plant: str,
        *,
        mode: str = "lockstep",
        seed: int = 0,
        bus_load: float | None = None,
        variant: int | str | None = None,
        plant_params: Mapping[str, object] | None = None,
        noise: bool = True,
        hands: bool = False,
        **kw: Any,
    ) -> ServeProcess:
        """The usual case: one node behind an emulated SLCAN adapter on a pty; ``bus_load``
        adds that many frames/s of unrelated traffic (``--bus-load``); ``variant`` and
        ``plant_params`` choose the plant (``--variant``, ``--plant-param``); ``noise=False``
        is ``--no-noise``; ``hands=True`` is ``--hands`` (the person at the rig)."""
        args = ["--plant", plant, "--slcan-pty", "--mode", mode, "--seed", str(seed)]
        if not noise:
            args.append("--no-noise")
        if hands:
            args.append("--hands")
        if bus_load is not None:
            args += ["--bus-load", f"{bus_load:g}"]
        return cls(args, variant=variant, plant_params=plant_params, **kw)

    @property
    def channel(self) -> str:
        return str(self.ready["channel"])

    def stop(self, timeout: float = 10.0) -> tuple[int, dict[str, Any]]:
        """SIGTERM, then (exit code, the stats line from stderr); safe to call twice."""
        if self._stopped is not None:
            return self._stopped
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            _, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            raise EmulatorError(f"firmware-sim serve did not stop within {timeout} s") from None
        last = [ln for ln in err.splitlines() if ln.startswith("{")]
        self._stopped = (self.proc.returncode, json.loads(last[-1]) if last else {})
        return self._stopped

    def __enter__(self) -> ServeProcess:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self.stop()
        except EmulatorError:
            if exc is None:
                raise
