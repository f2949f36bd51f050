"""The line protocol between the rig driver and a device (DAQ / microcontroller) on a serial port.

ASCII, one message per line, ``\\n``-terminated, fields separated by single spaces, numbers in any
form Python's ``float()`` reads (the host writes ``%.9g``).  Angles in rad, velocities in rad/s,
voltages in V.  The host speaks first; the device answers only the requests that have an answer:

    host -> device            device -> host
    ? (identify)              I <name> <protocol version> <preload voltage>
    R <seq> (read)            S <seq> <x1> <x2>           the angle and velocity sampled now
    T <seq> <n> (step)        S <seq> <x1> <x2>           a simulated device only (lockstep): the state
                                                          after exactly n more control periods (n >= 0)
                                                          on the held voltages; a rig answers E
    U <u_l> <u_r> (valves)    (no answer)                 both voltages, applied until the next U/P/H
    P (preload)               (no answer)                 both valves to the device's preload voltage
    H <x1> (home)             H <x1> <x2>                 at the start pose (holding it until the next
                                                          U), or  E <reason>  when it cannot get there
    anything else             E <reason>

**An arm of N joints** speaks the same requests, every joint in one line (a rig reads its encoders
and writes its valves together), the joints in the plant node's order:

    ?                         I <name> <version> <preload_0>,<preload_1>,...   one preload per joint:
                                                          their number is the device's joint count
    R <seq>                   S <seq> <x1_0> <x2_0> <x1_1> <x2_1> ...          2N numbers
    U <u_l_0> <u_r_0> <u_l_1> <u_r_1> ...                 2N voltages, all applied together
    P                                                     every valve to its joint's preload
    H <x1_0> <x1_1> ...       H <x1_0> <x2_0> <x1_1> <x2_1> ...               N targets, 2N numbers

A one-joint device is N = 1: exactly the lines above (its identity has one preload, no comma).
The host writes ``%.9g`` whatever N (an arm's lines grow with N; a rig's link carries them every
period); a device answers in the precision it measures, and the fake device's arm in full precision
(:func:`exact`: the shortest form that reads back as the same double), so that its states are
pam_core.arm's ArmPlant's bit for bit through the line.  A line of the wrong count (a short or long
frame, a frame of another joint count) or with a non-finite number is refused whole (the device
answers ``E``, applies nothing; the host raises a DeviceError naming it).

No rclpy here: the fake device (pam_hardware.fake_device) and the serial backend share it.
"""
from __future__ import annotations

import math

PROTOCOL_VERSION = 1


def _num(x: float) -> str:
    return f"{float(x):.9g}"


def exact(x: float) -> str:
    """``x`` in full precision: the shortest decimal that float() reads back as the same double."""
    return repr(float(x))


def encode(kind: str, *fields, full: bool = False) -> bytes:
    """One line; numbers as ``%.9g``, or with ``full`` (the fake device's arm) as :func:`exact`."""
    num = exact if full else _num
    parts = [kind] + [f if isinstance(f, str) else (str(f) if isinstance(f, int) else num(f)) for f in fields]
    return (" ".join(parts) + "\n").encode("ascii")


def pairs(u_a, u_b) -> list:
    """Per-joint values as a frame's fields: a_0 b_0 a_1 b_1 ... (an S, U or H answer)."""
    return [v for ab in zip(u_a, u_b) for v in ab]


def unpair(fields, joints: int, what: str) -> tuple[list, list]:
    """The 2N finite numbers of a frame as ([a_j], [b_j]); ValueError naming ``what`` otherwise."""
    values = finite_floats(fields, 2 * joints, what)
    return values[0::2], values[1::2]


def preloads_field(preloads) -> str:
    """The identity's preload field: one voltage per joint, comma-separated (one joint: today's)."""
    return ",".join(_num(v) for v in preloads)


def preloads_of(field: str) -> list:
    """The preload voltages of an identity's preload field (their number: the joint count);
    ValueError for an empty or non-finite one."""
    return finite_floats(field.split(","), len(field.split(",")), "identity preload")


def decode(line: bytes | str):
    """(kind, fields as strings); ValueError for an empty or non-ASCII line."""
    text = line.decode("ascii") if isinstance(line, (bytes, bytearray)) else line
    parts = text.strip().split()
    if not parts:
        raise ValueError("empty line")
    return parts[0], parts[1:]


def step_periods(fields, most: int) -> int:
    """The period count of a step request ``T <seq> <n>``: an integer 0 <= n <= ``most``;
    ValueError otherwise."""
    if len(fields) != 2:
        raise ValueError("T takes a sequence number and a period count")
    try:
        n = int(fields[1])
    except ValueError:
        raise ValueError(f"T: period count {fields[1]!r} is not an integer") from None
    if not 0 <= n <= most:
        raise ValueError(f"T: period count {n} outside 0..{most}")
    return n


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
