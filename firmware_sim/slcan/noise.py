"""Line noise on purpose: frame lines garbled in one of :data:`GARBLE_KINDS` ways, for
:meth:`firmware_sim.slcan.SlcanPtyBus.set_line_noise` (the fault injection of SimControl 8)."""

from __future__ import annotations

import random

from firmware_sim.slcan.lines import CR

#: How set_line_noise() garbles a frame line, one picked at random per garbled frame.
GARBLE_KINDS = (
    "digit",  # one data digit changed to another hex digit: parses, the crc must catch it
    "non_hex",  # an id digit replaced by "G"
    "truncated",  # the line cut after 3 characters
    "odd",  # one data digit missing
    "binary",  # one data digit replaced by the byte 0xFF (not ASCII)
    "noise_line",  # a line of noise ("x1Z") before the frame, which itself is intact
    "lost_cr",  # the terminator lost: the frame runs into the next line
)


def garble_line(line: bytes, kind: str, rng: random.Random) -> bytes:
    """``line`` (a frame line with its CR) garbled as ``kind`` (one of GARBLE_KINDS)."""
    body = bytearray(line[:-1])
    data_at = 5 if body[:1] in (b"t", b"r") else 10
    pos = rng.randrange(data_at, len(body)) if len(body) > data_at else len(body) - 1
    if kind == "digit":
        old = chr(body[pos])
        body[pos] = ord(rng.choice([c for c in "0123456789ABCDEF" if c != old.upper()]))
    elif kind == "non_hex":
        body[1] = ord("G")
    elif kind == "truncated":
        del body[3:]
    elif kind == "odd":
        del body[pos]
    elif kind == "binary":
        body[pos] = 0xFF
    elif kind == "noise_line":
        return b"x1Z" + CR + line
    elif kind == "lost_cr":
        return bytes(body)
    else:
        raise ValueError(f"unknown garble kind {kind!r}; one of {', '.join(GARBLE_KINDS)}")
    return bytes(body) + CR
