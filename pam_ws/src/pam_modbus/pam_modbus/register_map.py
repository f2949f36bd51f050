"""The register map the Modbus TCP backend and the simulated device share (docs/modbus.md).

Addresses are offsets from the backend's ``input_address`` (input registers, function code 4) and
``holding_address`` (holding registers, function codes 3 and 16).  32-bit values take two
registers, in the map's ``word_order`` ("big": the high word first); each register's two bytes go
in ``byte_order`` ("big" is Modbus's own; "little" swaps them, as some devices do).

Input registers (the device -> the host)

    0-1   ANGLE         x1, int32 counts (``angle_counts_per_rad``)
    2-3   VELOCITY      x2, int32 counts (``velocity_counts_per_rad_s``)
    4     STATUS        bit 0 READY, bit 1 HOLDING (at the start pose, valves at preload), bit 2 FAULT
    5     ERROR         the device's error code, 0 = none (``ERROR_CODES``)
    6     SAMPLE        sample counter, uint16, +1 for every new sample (wraps)
    7     HOME_DONE     the number of the last homing request the device completed
    8     MAP_ID        0x504D ("PM"): the device serves this map
    9     MAP_VERSION   1
    10    PRELOAD       the device's own preload set-point, int16 valve counts

Holding registers (the host -> the device)

    0     VALVE_LEFT    u_l set-point, int16 valve counts (``valve_counts_per_volt``)
    1     VALVE_RIGHT   u_r set-point
    2-3   HOME_TARGET   start pose x1, int32 angle counts
    4     HOME_REQUEST  a new number here starts homing to HOME_TARGET; HOME_DONE shows it when there

An arm of N joints (2 to MAX_ARM_JOINTS; MAP_VERSION 2) keeps the input registers above (ANGLE,
VELOCITY and PRELOAD are joint 0's; STATUS, ERROR, SAMPLE and HOME_DONE the device's, for every
joint) and adds, every joint read in one read of :func:`arm_input_count` registers from ANGLE:

    11    JOINTS        N, the joints the device drives
    12 + 5 (j - 1)      joint j >= 1: ANGLE (2), VELOCITY (2), PRELOAD (1), as joint 0's

Its holding registers are its own (every valve in one write, the homing in another):

    2 j, 2 j + 1          joint j's VALVE_LEFT, VALVE_RIGHT (joint 0's at the one-joint map's offsets)
    32 + 2 j              joint j's HOME_TARGET, int32 angle counts
    64    ARM_HOME_REQUEST  a new number homes every joint to its HOME_TARGET; HOME_DONE shows it

No I/O here: the encoding of values into registers and back, and the constants.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

# input registers
ANGLE, VELOCITY, STATUS, ERROR, SAMPLE, HOME_DONE, MAP_ID, MAP_VERSION, PRELOAD = 0, 2, 4, 5, 6, 7, 8, 9, 10
STATE_BLOCK = 7             # ANGLE .. SAMPLE: what the host reads every period
INPUT_COUNT = 11
# holding registers
VALVE_LEFT, VALVE_RIGHT, HOME_TARGET, HOME_REQUEST = 0, 1, 2, 4
HOLDING_COUNT = 5

# an arm (MAP_VERSION 2)
ARM_MAP_VERSION, MAX_ARM_JOINTS = 2, 16
JOINTS = 11                               # input: the joint count
ARM_JOINT_BASE, ARM_JOINT_STRIDE = 12, 5  # input: joint j >= 1's ANGLE, VELOCITY, PRELOAD at 12 + 5 (j - 1)
ARM_HOME_TARGETS, ARM_HOME_REQUEST = 32, 64   # holding: joint j's valves at 2 j, its HOME_TARGET at 32 + 2 j
ARM_HOLDING_COUNT = ARM_HOME_REQUEST + 1


def arm_input_count(joints: int) -> int:
    """The input registers of an arm of ``joints`` joints (ANGLE .. the last joint's PRELOAD): one read."""
    return ARM_JOINT_BASE + ARM_JOINT_STRIDE * (joints - 1)


def joint_offsets(j: int) -> tuple[int, int, int]:
    """(ANGLE, VELOCITY, PRELOAD) input offsets of joint j of an arm (joint 0's: the one-joint map's)."""
    if j == 0:
        return ANGLE, VELOCITY, PRELOAD
    base = ARM_JOINT_BASE + ARM_JOINT_STRIDE * (j - 1)
    return base, base + 2, base + 4


READY, HOLDING, FAULT = 1, 2, 4
MAP_ID_VALUE, MAP_VERSION_VALUE = 0x504D, 1
ERROR_CODES = {0: "none", 1: "valve supply pressure lost", 2: "angle sensor fault", 3: "valve driver fault"}
ORDERS = ("big", "little")
UINT16_MAX, INT16_MIN, INT16_MAX, INT32_MIN, INT32_MAX = 0xFFFF, -2**15, 2**15 - 1, -2**31, 2**31 - 1


@dataclass(frozen=True)
class Scaling:
    """Volts, radians and rad/s to register counts and back, and the register layout of 32-bit values."""
    valve_counts_per_volt: float = 1000.0       # 1 mV a count, +-32.767 V
    angle_counts_per_rad: float = 1e6
    velocity_counts_per_rad_s: float = 1e5
    byte_order: str = "big"
    word_order: str = "big"

    def __post_init__(self):
        for name in ("byte_order", "word_order"):
            if getattr(self, name) not in ORDERS:
                raise ValueError(f"{name}={getattr(self, name)!r}: must be one of {list(ORDERS)}")
        for name in ("valve_counts_per_volt", "angle_counts_per_rad", "velocity_counts_per_rad_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name}={getattr(self, name)}: must be above 0")

    # -- registers <-> integers ------------------------------------------------------------------
    def _swap(self, reg: int) -> int:
        return ((reg & 0xFF) << 8) | (reg >> 8) if self.byte_order == "little" else reg

    def uint16_registers(self, value: int) -> list[int]:
        return [self._swap(value)]

    def uint16(self, regs) -> int:
        return self._swap(regs[0])

    def int16_registers(self, value: int) -> list[int]:
        return [self._swap(value & 0xFFFF)]

    def int16(self, regs) -> int:
        value = self._swap(regs[0])
        return value - 0x10000 if value & 0x8000 else value

    def int32_registers(self, value: int) -> list[int]:
        hi, lo = struct.unpack(">HH", struct.pack(">i", value))
        words = [hi, lo] if self.word_order == "big" else [lo, hi]
        return [self._swap(w) for w in words]

    def int32(self, regs) -> int:
        a, b = (self._swap(r) for r in regs[:2])
        hi, lo = (a, b) if self.word_order == "big" else (b, a)
        return struct.unpack(">i", struct.pack(">HH", hi, lo))[0]

    # -- physical values <-> counts (ValueError: beyond the register) -----------------------------
    def valve_counts(self, volts: float) -> int:
        counts = round(volts * self.valve_counts_per_volt)
        if not INT16_MIN <= counts <= INT16_MAX:
            raise ValueError(f"valve set-point {volts} V is {counts} counts, beyond int16")
        return counts

    def volts(self, counts: int) -> float:
        return counts / self.valve_counts_per_volt

    def _int32_counts(self, value: float, scale: float, what: str) -> int:
        counts = round(value * scale)
        if not INT32_MIN <= counts <= INT32_MAX:
            raise ValueError(f"{what} {value} is {counts} counts, beyond int32")
        return counts

    def angle_registers(self, rad: float) -> list[int]:
        return self.int32_registers(self._int32_counts(rad, self.angle_counts_per_rad, "angle"))

    def velocity_registers(self, rad_s: float) -> list[int]:
        return self.int32_registers(self._int32_counts(rad_s, self.velocity_counts_per_rad_s, "velocity"))

    def angle(self, regs) -> float:
        return self.int32(regs) / self.angle_counts_per_rad

    def velocity(self, regs) -> float:
        return self.int32(regs) / self.velocity_counts_per_rad_s
