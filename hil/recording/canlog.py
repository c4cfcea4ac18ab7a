"""The CAN log of a run: its formats (:data:`CAN_FORMATS`), python-can's writer for each, and
:func:`read_can_log`, which reads a log up to where it is readable (a killed recorder leaves a
half-written last line) and checks every line of a canutils ``.log``."""

from __future__ import annotations

import io
import os
import re
from pathlib import Path
from typing import Any, Final

import can

CAN_FORMATS: Final = (".log", ".asc", ".trc")
"""The CAN log formats a run can be recorded in: python-can's text formats that keep the
direction and can be flushed line by line. ``.log`` (canutils) is the default and the one
:func:`read_can_log` checks line by line. ``.csv`` drops the direction and ``.blf`` buffers
128 KiB objects in memory (a kill lost 591 of 1,501 cycles), so neither is offered."""

_TEXT_READERS: Final[dict[str, type[can.CanutilsLogReader | can.ASCReader | can.TRCReader]]] = {
    ".log": can.CanutilsLogReader,
    ".asc": can.ASCReader,
    ".trc": can.TRCReader,
}

# One line of python-can's CanutilsLogWriter (candump -L plus a direction): timestamp,
# channel, id#data (or id#R[dlc] for remote frames, id##<flags><data> for CAN FD), R or T.
_CANUTILS_LINE = re.compile(
    r"\(\d+(?:\.\d+)?\) \S+ (?:[0-9A-F]{3}|[0-9A-F]{8})#"
    r"(?:R\d*|#[0-9A-F](?:[0-9A-F]{2})*|(?:[0-9A-F]{2})*)(?: [RT])?",
    re.IGNORECASE,
)


def can_format_suffix(can_format: str) -> str:
    """``can_format`` as one of :data:`CAN_FORMATS` (lower case, with the dot: ``"LOG"`` ->
    ``".log"``); ValueError for any other format."""
    fmt = can_format.lower() if can_format.startswith(".") else f".{can_format.lower()}"
    if fmt not in CAN_FORMATS:
        raise ValueError(
            f"can_format must be one of {', '.join(CAN_FORMATS)} (text formats that keep "
            f"the direction and flush per cycle), got {can_format!r}"
        )
    return fmt


def open_can_writer(
    can_file: io.TextIOWrapper, can_format: str
) -> can.io.generic.TextIOMessageWriter:
    """python-can's writer for ``can_format`` (one of :data:`CAN_FORMATS`) on an open text
    file; the canutils writer names the channel ``can0``."""
    if can_format == ".log":
        return can.CanutilsLogWriter(can_file, channel="can0")
    if can_format == ".asc":
        return can.ASCWriter(can_file)
    return can.TRCWriter(can_file)


def read_can_log(path: str | os.PathLike[str]) -> tuple[list[can.Message], dict[str, Any]]:
    """Read a CAN log up to where it is readable, and say what was wrong with it.

    python-can's readers misread or raise on a half-written last line (docs/recording.md),
    which is what a killed recorder leaves. Here an unterminated last line is dropped and
    reported as ``cut_off``; in a ``.log`` file every complete line is checked against the
    canutils syntax and lines that fail are skipped and counted in ``bad_lines``. For
    ``.asc`` and ``.trc`` the complete lines go through python-can's reader, and an error
    stops the reading there (counted as one bad line). Other formats are read with
    ``can.LogReader`` until an error (``cut_off``).

    Returns
    -------
    messages : list of can.Message
    report : dict
        ``path``, ``format``, ``frames``, ``rx``, ``tx``, ``cut_off`` (the file ends inside a
        record), ``cut_bytes`` (bytes of the dropped partial record), ``bad_lines``, and
        ``error`` (the first parse error, or None).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    report: dict[str, Any] = {
        "path": str(path),
        "format": suffix,
        "frames": 0,
        "rx": 0,
        "tx": 0,
        "cut_off": False,
        "cut_bytes": 0,
        "bad_lines": 0,
        "error": None,
    }
    messages: list[can.Message] = []
    if suffix in CAN_FORMATS:
        raw = path.read_bytes()
        end = raw.rfind(b"\n") + 1
        if end < len(raw):
            report["cut_off"] = True
            report["cut_bytes"] = len(raw) - end
        text = raw[:end].decode("utf-8", errors="replace")
        if suffix == ".log":
            good = []
            for line in text.splitlines():
                s = line.strip()
                if not s:
                    continue
                if _CANUTILS_LINE.fullmatch(s):
                    good.append(s)
                else:
                    report["bad_lines"] += 1
                    if report["error"] is None:
                        report["error"] = f"not a canutils line: {s[:80]!r}"
            text = "\n".join(good) + "\n"
        reader = _TEXT_READERS[suffix](io.StringIO(text))
        try:
            for msg in reader:
                messages.append(msg)
        except (ValueError, IndexError, TypeError, KeyError) as exc:
            report["bad_lines"] += 1
            report["error"] = report["error"] or f"{type(exc).__name__}: {exc}"
    else:
        try:
            with can.LogReader(path) as any_reader:
                for msg in any_reader:
                    messages.append(msg)
        except Exception as exc:  # any reader's error on a damaged file: report, not raise
            report["cut_off"] = True
            report["error"] = f"{type(exc).__name__}: {exc}"
    report["frames"] = len(messages)
    report["rx"] = sum(1 for m in messages if m.is_rx)
    report["tx"] = report["frames"] - report["rx"]
    return messages, report
