"""Modbus TCP as a device backend: the valve set-points and the joint's state in the registers of
pam_modbus.register_map, through pymodbus's synchronous client (docs/modbus.md).

* read_state: one read of the input registers ANGLE .. SAMPLE (function code 4).  The device samples
  on its own; a SAMPLE counter unchanged since the previous read means no new sample (None: the
  plant side skips that period's state, never repeats one).  A FAULT status or an ERROR code, an
  angle or velocity beyond ``angle_range_rad`` / ``velocity_range_rad_s`` (a register out of range)
  is a device error.
* write_valves / preload: one write of VALVE_LEFT and VALVE_RIGHT (function code 16), in valve
  counts; preload writes u_o.
* home: HOME_TARGET and a new HOME_REQUEST number in one write, then HOME_DONE polled until it shows
  that number (within the time-out), then the state.
* open: connect, check MAP_ID, MAP_VERSION and the device's PRELOAD (= u_o), valves to preload.

Every failure is a :class:`pam_hardware.backend.DeviceError` naming the device: no connection, no
answer within ``timeout_s``, a Modbus exception response (its code and name), a value out of range.
After a time-out or a broken connection the socket is dropped (a late answer can never be taken for
the next request's) and the next call connects again, at most once every ``reconnect_s``; the plant
side puts the valves at preload after each error.

An arm (``for_arm``: capability ``joints`` = N) speaks the arm's map (MAP_VERSION 2,
pam_modbus.register_map): read_joints is one read of every joint's ANGLE and VELOCITY with the
device's STATUS, ERROR and SAMPLE; write_joints and preload one write of every joint's two valves;
home_joints one write of every joint's HOME_TARGET with ARM_HOME_REQUEST.  open checks JOINTS (a
device of another joint count is refused, naming both) and each joint's PRELOAD (= its u_o).
"""
from __future__ import annotations

import logging
import socket
import time

from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ModbusException

from pam_core import sections
from pam_core.params import ParamSpec
from pam_hardware.backend import Capabilities, DeviceBackend, DeviceError
from pam_modbus import register_map as rm

# pymodbus logs each failed connect and lost answer itself; this backend reports them as DeviceErrors
logging.getLogger("pymodbus").addHandler(logging.NullHandler())
HOME_POLL_S = 0.005


def _spec(name, default, meaning, low=None, high=None, choices=()):
    return ParamSpec(name, default, f"modbus_tcp: {meaning}", low, high, choices=choices, read_only=True)


class ModbusTcpBackend(DeviceBackend):
    parameters = (
        _spec("host", "127.0.0.1", "the device's IP address or host name"),
        _spec("port", 502, "the device's Modbus TCP port", 1, 65535),
        _spec("unit_id", 1, "the Modbus unit (device) id of the joint's registers", 0, 255),
        _spec("timeout_s", 0.005, "longest wait for an answer (s); a late one is a device error (valves at "
              "preload, that period's state skipped)", 1e-4, 5.0),
        _spec("reconnect_s", 0.1, "after a failed connect, the next attempt no sooner than this (s)", 0.0, 60.0),
        _spec("input_address", 0, "address of input register ANGLE (the map's first)", 0, 65535 - rm.INPUT_COUNT),
        _spec("holding_address", 0, "address of holding register VALVE_LEFT (the map's first)", 0,
              65535 - rm.HOLDING_COUNT),
        _spec("byte_order", "big", "byte order within a register (big: Modbus's own)", choices=rm.ORDERS),
        _spec("word_order", "big", "register order of a 32-bit value (big: high word first)", choices=rm.ORDERS),
        _spec("valve_counts_per_volt", 1000.0, "valve set-point counts per volt (int16 registers; 1000: 1 mV a "
              "count, +-32.767 V)", 1e-6, 1e9),
        _spec("angle_counts_per_rad", 1e6, "ANGLE counts per rad", 1e-6, 1e12),
        _spec("velocity_counts_per_rad_s", 1e5, "VELOCITY counts per rad/s", 1e-6, 1e12),
        _spec("angle_range_rad", 3.0, "an ANGLE reading beyond +-this is a device error (rad)", 1e-3, 1e3),
        _spec("velocity_range_rad_s", 50.0, "a VELOCITY reading beyond +-this is a device error (rad/s)", 1e-3, 1e5),
        *sections.pick(sections.PLANT, "u_o"),      # the preload voltage: must equal the device's (checked at open)
    )

    @classmethod
    def from_parameters(cls, values: dict, dt: float, seed: int = 0, first_reset: int = 0) -> "ModbusTcpBackend":
        return cls._of(values, values["u_o"])

    @classmethod
    def for_arm(cls, joints, coupling, values: dict, dt: float, seed: int = 0,
                first_reset: int = 0) -> "ModbusTcpBackend":
        """The device of the arm ``joints`` (the arm's map): each joint's preload its plant's u_o."""
        return cls._of(values, tuple(j.plant.u_o for j in joints))

    @classmethod
    def _of(cls, values: dict, preload_v) -> "ModbusTcpBackend":
        scaling = rm.Scaling(values["valve_counts_per_volt"], values["angle_counts_per_rad"],
                             values["velocity_counts_per_rad_s"], values["byte_order"], values["word_order"])
        return cls(values["host"], values["port"], values["unit_id"], values["timeout_s"], scaling,
                   preload_v=preload_v, input_address=values["input_address"],
                   holding_address=values["holding_address"], angle_range_rad=values["angle_range_rad"],
                   velocity_range_rad_s=values["velocity_range_rad_s"], reconnect_s=values["reconnect_s"])

    def __init__(self, host: str, port: int = 502, unit_id: int = 1, timeout_s: float = 0.005,
                 scaling: rm.Scaling | None = None, preload_v=2.5, input_address: int = 0,
                 holding_address: int = 0, angle_range_rad: float = 3.0, velocity_range_rad_s: float = 50.0,
                 reconnect_s: float = 0.1):
        """``preload_v``: the preload voltage (one joint), or a tuple of one per joint (an arm)."""
        self.host, self.port, self.unit_id, self.timeout_s = host, int(port), int(unit_id), float(timeout_s)
        self.scaling = scaling or rm.Scaling()
        self.joints = len(preload_v) if isinstance(preload_v, tuple) else 1
        if self.joints > 1:
            self.capabilities = Capabilities(joints=self.joints)
            self.preload_v = tuple(float(v) for v in preload_v)
            self.joint_preload_counts = tuple(self.scaling.valve_counts(v) for v in self.preload_v)   # ValueError
            self.preload_counts = self.joint_preload_counts[0]
        else:
            self.preload_v = float(preload_v)
            self.preload_counts = self.scaling.valve_counts(self.preload_v)      # ValueError: refused at start
        self.reconnect_s = float(reconnect_s)
        self.ir, self.hr = int(input_address), int(holding_address)
        self.angle_range, self.velocity_range = float(angle_range_rad), float(velocity_range_rad_s)
        self.where = f"modbus://{host}:{self.port}/{self.unit_id}"
        self.client = ModbusTcpClient(host, port=self.port, timeout=self.timeout_s, retries=0)
        self.identity = None
        self._last_sample, self._home_request, self._next_connect = None, 0, 0.0
        # an arm's map, computed once: its input block's length and each joint's input offsets
        self._arm_count = rm.arm_input_count(self.joints)
        self._arm_offsets = tuple(rm.joint_offsets(j) for j in range(self.joints))

    # -- the interface ---------------------------------------------------------------------------
    def open(self) -> None:
        regs = self._read(rm.MAP_ID, rm.PRELOAD + 1 - rm.MAP_ID, "identify", timeout_s=max(self.timeout_s, 1.0))
        s = self.scaling
        map_id, version, preload = s.uint16(regs), s.uint16(regs[1:]), s.int16(regs[2:])
        if map_id != rm.MAP_ID_VALUE or version not in (rm.MAP_VERSION_VALUE, rm.ARM_MAP_VERSION):
            expected = rm.MAP_VERSION_VALUE if self.joints == 1 else rm.ARM_MAP_VERSION
            raise DeviceError(f"{self.where}: MAP_ID, MAP_VERSION = {map_id:#06x}, {version}; expected "
                              f"{rm.MAP_ID_VALUE:#06x}, {expected} (not this register map, or another byte_order)")
        joints = 1 if version == rm.MAP_VERSION_VALUE else s.uint16(self._read(rm.JOINTS, 1, "identify"))
        if joints != self.joints:
            raise DeviceError(f"{self.where}: the device drives {joints} joint(s), the plant node is configured "
                              f"for {self.joints} (its parameter joints)")
        if self.joints == 1:
            self._check_preload(0, preload, self.preload_counts, self.preload_v)
            self.identity = {"map_version": version, "preload_v": self.scaling.volts(preload)}
        else:
            regs = self._read(rm.ANGLE, self._arm_count, "identify")
            preloads = [s.int16(regs[preload:]) for _, _, preload in self._arm_offsets]
            for j, (theirs, ours, volts) in enumerate(zip(preloads, self.joint_preload_counts, self.preload_v)):
                self._check_preload(j, theirs, ours, volts)
            self.identity = {"map_version": version, "joints": joints,
                             "preload_v": tuple(self.scaling.volts(c) for c in preloads)}
        self.preload()

    def _check_preload(self, j: int, theirs: int, ours: int, volts: float) -> None:
        if theirs != ours:
            which = f"joint {j}'s " if self.joints > 1 else ""
            raise DeviceError(f"{self.where}: device {which}preload {self.scaling.volts(theirs):.6g} V ({theirs} "
                              f"counts), plant side configured for {volts} V ({ours} counts)")

    def read_state(self, periods: int = 1):
        return self._state(self._read(rm.ANGLE, rm.STATE_BLOCK, "read"))

    def write_valves(self, u_l: float, u_r: float) -> None:
        s = self.scaling
        try:
            regs = s.int16_registers(s.valve_counts(u_l)) + s.int16_registers(s.valve_counts(u_r))
        except ValueError as exc:
            raise DeviceError(f"{self.where}: {exc}") from None
        self._write(rm.VALVE_LEFT, regs, "write")

    def preload(self) -> None:
        if self.joints > 1:
            return self._write(rm.VALVE_LEFT, self._valve_registers(self.joint_preload_counts), "preload")
        c = self.scaling.int16_registers(self.preload_counts)
        self._write(rm.VALVE_LEFT, c + c, "preload")

    def home(self, x1_target: float, timeout_s: float):
        s = self.scaling
        self._home_request = self._home_request % rm.UINT16_MAX + 1
        try:
            target = s.angle_registers(x1_target)
        except ValueError as exc:
            raise DeviceError(f"{self.where}: home target {exc}") from None
        self._write(rm.HOME_TARGET, target + s.uint16_registers(self._home_request), "home")
        self._await_home(timeout_s)
        state = self._state(self._read(rm.ANGLE, rm.STATE_BLOCK, "home"))
        if state is None:
            raise DeviceError(f"{self.where}: no sample after homing")
        return state

    def _await_home(self, timeout_s: float) -> None:
        """HOME_DONE polled until it shows the last request (DeviceError after ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while self.scaling.uint16(self._read(rm.HOME_DONE, 1, "home")) != self._home_request:
            if time.monotonic() > deadline:
                raise DeviceError(f"{self.where}: not at the start pose within {timeout_s} s (HOME_DONE never "
                                  f"showed request {self._home_request})")
            time.sleep(HOME_POLL_S)
        self._last_sample = None

    # -- an arm: every joint in one request (the arm's map; one joint: the calls above) -----------
    def read_joints(self, periods: int = 1):
        if self.joints == 1:
            return super().read_joints(periods)
        return self._arm_state(self._read(rm.ANGLE, self._arm_count, "read"))

    def write_joints(self, u_l, u_r) -> None:
        if self.joints == 1:
            return super().write_joints(u_l, u_r)
        s = self.scaling
        try:
            counts = [s.valve_counts(v) for v in u_l], [s.valve_counts(v) for v in u_r]
        except ValueError as exc:
            raise DeviceError(f"{self.where}: {exc}") from None
        self._write(rm.VALVE_LEFT, self._valve_registers(*counts), "write")

    def home_joints(self, x1_targets, timeout_s: float):
        if self.joints == 1:
            return super().home_joints(x1_targets, timeout_s)
        s = self.scaling
        self._home_request = self._home_request % rm.UINT16_MAX + 1
        try:
            targets = [r for x in x1_targets for r in s.angle_registers(x)]
        except ValueError as exc:
            raise DeviceError(f"{self.where}: home target {exc}") from None
        unused = [0] * (rm.ARM_HOME_REQUEST - rm.ARM_HOME_TARGETS - len(targets))    # targets of joints it has not
        self._write(rm.ARM_HOME_TARGETS, targets + unused + s.uint16_registers(self._home_request), "home")
        self._await_home(timeout_s)
        state = self._arm_state(self._read(rm.ANGLE, self._arm_count, "home"))
        if state is None:
            raise DeviceError(f"{self.where}: no sample after homing")
        return state

    def _valve_registers(self, left, right=None) -> list[int]:
        """Every joint's VALVE_LEFT, VALVE_RIGHT registers of the valve counts ``left``, ``right`` (default: ``left``)."""
        reg = self.scaling.int16_registers
        return [r for a, b in zip(left, left if right is None else right) for r in reg(a) + reg(b)]

    def close(self) -> None:
        self.client.close()

    # -- registers -------------------------------------------------------------------------------
    def _sample(self, regs) -> int:
        """The SAMPLE of a state block; DeviceError for a FAULT status or an ERROR code."""
        s = self.scaling
        status, error, sample = s.uint16(regs[rm.STATUS:]), s.uint16(regs[rm.ERROR:]), s.uint16(regs[rm.SAMPLE:])
        if status & rm.FAULT or error:
            raise DeviceError(f"{self.where}: device reports error {error} "
                              f"({rm.ERROR_CODES.get(error, 'unknown code')}), status {status:#06x}")
        return sample

    def _in_range(self, x1: float, x2: float, which: str = "") -> None:
        if not (abs(x1) <= self.angle_range and abs(x2) <= self.velocity_range):
            raise DeviceError(f"{self.where}: register out of range: {which}angle {x1:.6g} rad (range "
                              f"+-{self.angle_range}), velocity {x2:.6g} rad/s (range +-{self.velocity_range})")

    def _state(self, regs):
        s = self.scaling
        sample = self._sample(regs)
        x1, x2 = s.angle(regs[rm.ANGLE:]), s.velocity(regs[rm.VELOCITY:])
        self._in_range(x1, x2)
        if sample == self._last_sample:
            return None                         # no new sample since the previous read
        self._last_sample = sample
        return x1, x2

    def _arm_state(self, regs):
        """([x1_j], [x2_j]) of an arm's input registers, or None (no new sample)."""
        s = self.scaling
        sample = self._sample(regs)
        x1, x2 = [], []
        for j, (angle, velocity, _) in enumerate(self._arm_offsets):
            x1.append(s.angle(regs[angle:]))
            x2.append(s.velocity(regs[velocity:]))
            self._in_range(x1[-1], x2[-1], f"joint {j}: ")
        if sample == self._last_sample:
            return None
        self._last_sample = sample
        return x1, x2

    def _read(self, offset: int, count: int, op: str, timeout_s: float | None = None) -> list[int]:
        return self._call(op, timeout_s, lambda: self.client.read_input_registers(
            self.ir + offset, count=count, device_id=self.unit_id)).registers

    def _write(self, offset: int, regs: list[int], op: str) -> None:
        self._call(op, None, lambda: self.client.write_registers(self.hr + offset, regs, device_id=self.unit_id))

    def _connect(self, timeout_s: float) -> None:
        now = time.monotonic()
        if now < self._next_connect:
            raise DeviceError(f"{self.where}: not connected (next attempt in {self._next_connect - now:.3f} s)")
        try:
            sock = socket.create_connection((self.host, self.port), timeout=timeout_s)
        except OSError as exc:
            self._next_connect = now + self.reconnect_s
            raise DeviceError(f"{self.where}: cannot connect: {exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client.socket = sock

    def _call(self, op: str, timeout_s, request):
        """One request; its answer, or DeviceError (the connection dropped after a lost answer)."""
        timeout_s = timeout_s or self.timeout_s
        if self.client.socket is None:
            self._connect(timeout_s)
        self.client.comm_params.timeout_connect = timeout_s
        try:
            answer = request()
        except (ModbusException, OSError) as exc:
            self.client.close()                 # a late answer must never pass for the next request's
            if "No response received" in str(exc):
                raise DeviceError(f"{self.where}: {op}: no answer within {timeout_s} s") from None
            raise DeviceError(f"{self.where}: {op}: {exc}") from None
        finally:
            self.client.comm_params.timeout_connect = self.timeout_s
        if answer.isError():
            code = getattr(answer, "exception_code", None)
            name = ExcCodes(code).name if code in ExcCodes._value2member_map_ else "unknown"
            raise DeviceError(f"{self.where}: {op}: Modbus exception response {code} ({name})")
        return answer
