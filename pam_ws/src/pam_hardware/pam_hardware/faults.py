"""A fault-injecting backend around any backend (as ros2_control's mock hardware offers faults):
the sensor and valve faults a rig can have, switched at runtime, so that every plant-side and
controller-side safety duty can be tested against the simulator or the serial template alike.

Faults (:class:`Faults`, each off at its default; plant_node exposes them as ``fault.<name>``):

| name | what the plant side gets |
|---|---|
| ``stale_sensor`` | no state at all (read_state returns None: that period's state is skipped) |
| ``freeze_sensor`` | the last reading again, bit for bit, every period (a driver that lost its encoder) |
| ``sensor_offset`` | rad added to the measured angle |
| ``drop_states`` | this fraction of the readings lost (None) |
| ``delay_states`` | the reading of this many reads ago (a slow sensor; None until there is one) |
| ``drop_commands`` | this fraction of the valve writes lost (the valves keep the previous voltages) |
| ``delay_commands`` | each valve write applied this many reads (periods) later |
| ``read_errors`` | this fraction of the reads raise DeviceError |
| ``write_errors`` | this fraction of the valve writes raise DeviceError |
| ``joint`` | in an arm, the joint that ``freeze_sensor``, ``sensor_offset`` and ``drop_commands`` hit (its index; 0: the one joint) |

An arm's backend (capability ``joints`` > 1) is wrapped the same way through the array form
(read_joints, write_joints, home_joints): a lost, stale, delayed or failing reading or write is
every joint's (the rig reads its encoders and writes its valves together), a frozen or offset
angle is joint ``joint``'s only, and a dropped write leaves joint ``joint``'s valves at their previous
voltages while the others get theirs.

The device behind keeps running under every fault (a simulator integrates, a rig moves): only what
crosses the wrapper changes.  preload() and home() always pass at once (a delayed write queued
before them is dropped): the faults model a sensor and a command path, not a broken safety output.
Random draws come from ``seed`` only, and only while a rate is above 0.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, fields

import numpy as np

from pam_core.params import ParamSpec
from pam_hardware.backend import DeviceBackend, DeviceError


@dataclass
class Faults:
    stale_sensor: bool = False
    freeze_sensor: bool = False
    sensor_offset: float = 0.0
    drop_states: float = 0.0
    delay_states: int = 0
    drop_commands: float = 0.0
    delay_commands: int = 0
    read_errors: float = 0.0
    write_errors: float = 0.0
    joint: int = 0

    def active(self) -> dict:
        """The faults not at their default: {name: value}."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) != f.default}


FAULT_RANGES = {"sensor_offset": (-10.0, 10.0), "drop_states": (0.0, 1.0), "delay_states": (0, 10000),
                "drop_commands": (0.0, 1.0), "delay_commands": (0, 10000), "read_errors": (0.0, 1.0),
                "write_errors": (0.0, 1.0), "joint": (0, 15)}
FAULT_MEANINGS = {
    "stale_sensor": "no state at all (that period's state is skipped)",
    "freeze_sensor": "the last reading again, bit for bit, every period",
    "sensor_offset": "added to the measured angle (rad)",
    "drop_states": "fraction of the readings lost",
    "delay_states": "each reading delivered this many periods late",
    "drop_commands": "fraction of the valve writes lost (the valves keep the previous voltages)",
    "delay_commands": "each valve write applied this many periods late",
    "read_errors": "fraction of the reads failing with a device error",
    "write_errors": "fraction of the valve writes failing with a device error",
    "joint": "in an arm: the joint (index) that freeze_sensor, sensor_offset and drop_commands hit",
}


# the faults as parameters ``fault.<name>`` (plant_node declares them, settable at runtime)
FAULT_PARAMS = tuple(
    ParamSpec(f"fault.{f.name}", f.default, f"fault injection: {FAULT_MEANINGS[f.name]}",
              *FAULT_RANGES.get(f.name, (None, None)))
    for f in fields(Faults))


def fault_values(values: dict) -> dict:
    """{fault name: value} of the ``fault.<name>`` entries in ``values`` (the others left out)."""
    return {name[len("fault."):]: v for name, v in values.items() if name.startswith("fault.")}


class _OneJoint:
    """The one-joint reading (x1, x2): the sensor faults' view of it."""

    @staticmethod
    def offset(meas, rad):
        return (meas[0] + rad, meas[1])

    @staticmethod
    def pick(meas):
        return meas

    @staticmethod
    def put(meas, frozen):
        return frozen


_ONE = _OneJoint()


class _ArmForm:
    """An arm's reading ([x1_j], [x2_j]): the angle faults hit joint ``joint`` only."""

    def __init__(self, joint: int):
        self.joint = joint

    def offset(self, meas, rad):
        x1 = list(meas[0])
        x1[self.joint] += rad
        return (x1, meas[1])

    def pick(self, meas):
        return (meas[0][self.joint], meas[1][self.joint])

    def put(self, meas, frozen):
        x1, x2 = list(meas[0]), list(meas[1])
        x1[self.joint], x2[self.joint] = frozen
        return (x1, x2)


class FaultInjector(DeviceBackend):
    def __init__(self, inner: DeviceBackend, faults: Faults | None = None, seed: int = 0):
        self.inner = inner
        self.capabilities = inner.capabilities
        self.faults = faults or Faults()
        self.set(joint=self.faults.joint)        # a joint the backend drives
        self._rng = np.random.default_rng([seed, 0xFA17])
        self._frozen = None
        self._states = collections.deque()
        self._writes = collections.deque()     # (read count at the write, the write call, u_l, u_r)
        self._reads = 0
        self._last = None                     # an arm's last voltages written (drop_commands keeps joint ``joint``'s)
        self.injected = dict.fromkeys(("states_lost", "commands_lost", "read_errors", "write_errors"), 0)

    def reconfigure(self, values: dict) -> None:
        """The wrapped backend's (its capabilities are the wrapped backend's)."""
        self.inner.reconfigure(values)

    def set(self, **values) -> None:
        """Change faults at runtime (names of :class:`Faults`); ValueError for a joint the backend has not."""
        joints = self.capabilities.joints
        if not 0 <= values.get("joint", 0) < joints:
            raise ValueError(f"fault.joint={values['joint']}: the backend drives {joints} joint(s) (0 to {joints - 1})")
        for name, value in values.items():
            setattr(self.faults, name, value)
        f = self.faults        # no sensor (valve) fault on: a read (a write) passes through, as the rules give
        self._reads_pass = not (f.stale_sensor or f.freeze_sensor or f.drop_states > 0.0 or f.delay_states
                                or f.read_errors > 0.0)
        self._writes_pass = not (f.write_errors > 0.0 or f.drop_commands > 0.0 or f.delay_commands)
        self._arm = _ArmForm(f.joint)           # an arm's reading as the sensor faults see it

    def _hit(self, rate: float) -> bool:
        return rate > 0.0 and self._rng.random() < rate

    def open(self) -> None:
        self.inner.open()

    def read_state(self, periods: int = 1):
        return self._read(self.inner.read_state, periods, _ONE)

    def read_joints(self, periods: int = 1):
        return self._read(self.inner.read_joints, periods, self._arm)

    def _read(self, read, periods: int, form):
        f = self.faults
        self._reads += periods
        if self._reads_pass and self._frozen is None and not self._states and not self._writes:
            return form.offset(read(periods), f.sensor_offset)      # what the rules below give then
        while self._writes and self._reads - self._writes[0][0] > f.delay_commands:
            _, write, u_l, u_r = self._writes.popleft()
            write(u_l, u_r)
        meas = read(periods)
        if self._hit(f.read_errors):
            self.injected["read_errors"] += 1
            raise DeviceError("injected read error (fault.read_errors)")
        meas = form.offset(meas, f.sensor_offset)
        if f.freeze_sensor:
            self._frozen = self._frozen or form.pick(meas)
            meas = form.put(meas, self._frozen)
        else:
            self._frozen = None
        if f.delay_states:
            self._states.append(meas)
            if len(self._states) <= f.delay_states:
                return None
            meas = self._states.popleft()
        else:
            self._states.clear()
        if f.stale_sensor or self._hit(f.drop_states):
            self.injected["states_lost"] += 1
            return None
        return meas

    def write_valves(self, u_l: float, u_r: float) -> None:
        self._write(self.inner.write_valves, u_l, u_r, None)

    def write_joints(self, u_l, u_r) -> None:
        self._write(self.inner.write_joints, u_l, u_r, self.faults.joint)

    def _write(self, write, u_l, u_r, joint) -> None:
        if self._writes_pass:                   # what the rules below give then
            if joint is not None:
                self._last = (tuple(u_l), tuple(u_r))
            self._writes.clear()
            write(u_l, u_r)
            return
        f = self.faults
        if self._hit(f.write_errors):
            self.injected["write_errors"] += 1
            raise DeviceError("injected write error (fault.write_errors)")
        if self._hit(f.drop_commands):
            self.injected["commands_lost"] += 1
            if joint is None or self._last is None:
                return
            u_l, u_r = list(u_l), list(u_r)             # joint ``joint`` keeps its previous voltages
            u_l[joint], u_r[joint] = self._last[0][joint], self._last[1][joint]
        if joint is not None:
            self._last = (tuple(u_l), tuple(u_r))
        if f.delay_commands:
            self._writes.append((self._reads, write, u_l, u_r))
        else:
            self._writes.clear()
            write(u_l, u_r)

    def preload(self) -> None:
        self._writes.clear()
        self.inner.preload()

    def home(self, x1_target: float, timeout_s: float):
        self._writes.clear()
        self._states.clear()          # a frozen sensor stays frozen: homing does not mend it
        return self.inner.home(x1_target, timeout_s)

    def home_joints(self, x1_targets, timeout_s: float):
        self._writes.clear()
        self._states.clear()
        self._last = None
        return self.inner.home_joints(x1_targets, timeout_s)

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name):        # the wrapped backend's own attributes (identity, u_o, ...)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)
