"""The line protocol between the rig driver and a device (DAQ / microcontroller) on a serial port.

ASCII, one message per line, ``\\n``-terminated, fields separated by single spaces, numbers in any
form Python's ``float()`` reads (the host writes ``%.9g``).  Angles in rad, velocities in rad/s,
voltages in V.  The host speaks first; the device answers only the requests that have an answer:

    host -> device            device -> host
    ? (identify)              I <name> <protocol version> <preload voltage>
    R <seq> (read)            S <seq> <x1> <x2>           the angle and velocity sampled now
    U <u_l> <u_r> (valves)    (no answer)                 both voltages, applied until the next U/P/H
    P (preload)               (no answer)                 both valves to the device's preload voltage
    H <x1> (home)             H <x1> <x2>                 at the start pose (holding it until the next
                                                          U), or  E <reason>  when it cannot get there
    anything else             E <reason>

No rclpy here: the fake device (pam_hardware.fake_device) and the serial backend share it.
"""
from __future__ import annotations

import math

PROTOCOL_VERSION = 1


def _num(x: float) -> str:
    return f"{float(x):.9g}"


def encode(kind: str, *fields) -> bytes:
    parts = [kind] + [f if isinstance(f, str) else (str(f) if isinstance(f, int) else _num(f)) for f in fields]
    return (" ".join(parts) + "\n").encode("ascii")


def decode(line: bytes | str):
    """(kind, fields as strings); ValueError for an empty or non-ASCII line."""
    text = line.decode("ascii") if isinstance(line, (bytes, bytearray)) else line
    parts = text.strip().split()
    if not parts:
        raise ValueError("empty line")
    return parts[0], parts[1:]


def finite_floats(fields, count: int, what: str):
    """``count`` finite floats from ``fields``; ValueError naming ``what`` otherwise."""
    if len(fields) != count:
        raise ValueError(f"{what}: expected {count} numbers, got {len(fields)}")
    values = [float(f) for f in fields]
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what}: non-finite value in {fields}")
    return values


class LineBuffer:
    """Splits a byte stream into lines (a read may end mid-line)."""

    def __init__(self, limit: int = 4096):
        self._buf = bytearray()
        self.limit = limit

    def feed(self, data: bytes):
        self._buf += data
        lines = []
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                break
            lines.append(bytes(self._buf[:i]))
            del self._buf[:i + 1]
        if len(self._buf) > self.limit:       # garbage without a newline: drop it
            self._buf.clear()
        return lines
