"""The device backend the plant side talks to: a small ROS-free interface, one class per device kind
(the seam ros2_control draws with its hardware components' read() and write()).

plant_node (pam_plant) drives a :class:`pam_hardware.plant_side.PlantSide`, which owns every
plant-side duty (stamp grid, stale-command watchdog, refusals, clamping, reset answer, preload on
any error and at shutdown, loop figures) and calls one backend.  A backend describes itself: its
``parameters`` (a table of pam_core.params.ParamSpec, which plant_node declares beside its own),
:meth:`DeviceBackend.from_parameters` (it builds itself from their values) and its
:class:`Capabilities`.  A rig owner with another device (a DAQ card library, EtherCAT, CAN) writes
one subclass of :class:`DeviceBackend` in a package of their own and registers it by entry point
(group ``pam_ws.backends``: pam_hardware.backends); nothing else changes (docs/extending.md shows
a whole one, docs/hardware-contract.md the serial one).

The backends here: ``sim`` (pam_hardware.sim_backend, the core plant; capabilities ``lockstep``
and ``reconfigure``; an arm through ``for_arm``: ArmSimBackend, pam_core.arm's plant, capabilities
``lockstep`` and ``joints`` = N), ``serial_line`` (pam_hardware.serial_line, the rig template; an arm
through ``for_arm`` too, ``joints`` = N), and the fault injector wrapping either (pam_hardware.faults).  This module imports none of
them.  An arm's backend implements the array form (read_joints, write_joints, home_joints: every
joint in one call); a one-joint backend inherits it over read_state, write_valves and home, and
refuses an arm in :meth:`DeviceBackend.for_arm`.
"""
from __future__ import annotations

from dataclasses import dataclass


class DeviceError(RuntimeError):
    """The device did not answer in time, answered nonsense, or reported an error."""


@dataclass(frozen=True)
class Capabilities:
    """What a backend can do beyond the interface.  ``lockstep``: the backend owns the clock and
    advances exactly the periods it is asked to in read_state (a simulator); a real joint cannot
    wait, so a rig backend has it False and runs in realtime only.  ``reconfigure``: its parameters
    may be set while it is open (:meth:`DeviceBackend.reconfigure`); without it they are fixed once
    the device is open (a rig's port, its preload).  ``joints``: how many joints this backend drives
    (1: the one-joint interface; more: an arm, through the array form read_joints / write_joints /
    home_joints, every joint in one call)."""
    lockstep: bool = False
    reconfigure: bool = False
    joints: int = 1


class DeviceBackend:
    """open -> (read_state | write_valves | preload | home)* -> close.

    Every method may raise :class:`DeviceError` (and nothing else for a device fault); none may
    block longer than the time-out it is given (or the backend's own I/O time-out).  The plant side
    puts the valves at preload at once after any DeviceError and counts it."""

    capabilities = Capabilities()
    parameters: tuple = ()      # pam_core.params.ParamSpec entries: what from_parameters reads
    # plant_node declares each entry of ``parameters`` as <parameter_prefix><name> (one the node has
    # too, such as u_o, under its own name); from_parameters gets the values under the plain names
    parameter_prefix = "backend."

    @classmethod
    def from_parameters(cls, values: dict, dt: float, seed: int = 0, first_reset: int = 0) -> "DeviceBackend":
        """A new backend from ``values`` (name -> value, at least every name of ``parameters``), the
        control period ``dt`` (s), the seed of any draws and the index of the first reset."""
        raise NotImplementedError

    def reconfigure(self, values: dict) -> None:
        """New values of ``parameters`` while open (capability ``reconfigure``); ValueError refuses them."""
        raise ValueError(f"{type(self).__name__}: its parameters are fixed while the device is open")

    def open(self) -> None:
        """Connect, check the device is the expected one, valves to preload."""
        raise NotImplementedError

    def read_state(self, periods: int = 1) -> tuple[float, float]:
        """(x1 rad, x2 rad/s) sampled now, or None when the device has no new sample this period
        (the plant side skips that period's state; never repeat an old reading).  ``periods``: control periods since the previous read on
        the plant side's stamp grid (1 normally, more after a late tick, 0 for the same stamp
        again); a device that samples in real time ignores it, a simulator integrates that many."""
        raise NotImplementedError

    def write_valves(self, u_l: float, u_r: float) -> None:
        """Apply both valve voltages (V, already inside the valve range) until the next write."""
        raise NotImplementedError

    def preload(self) -> None:
        """Both valves to the preload voltage u_o (the safe output: u = 0 in (1))."""
        raise NotImplementedError

    def home(self, x1_target: float, timeout_s: float) -> tuple[float, float]:
        """Drive to the start pose, hold it until the next write; (x1, x2) when there."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    # -- an arm: every joint in one call (capability ``joints`` > 1) -------------------------------
    @classmethod
    def for_arm(cls, joints, coupling, values: dict, dt: float, seed: int = 0,
                first_reset: int = 0) -> "DeviceBackend":
        """A new backend driving the arm ``joints`` (pam_core.arm.Joint, in order) with ``coupling``
        (pam_core.arm.Coupling), ``values`` its own parameters as in from_parameters.  A backend that
        drives one joint refuses an arm (ValueError, one line)."""
        raise ValueError(f"{cls.__name__} drives one joint: an arm of {len(joints)} joints needs a backend with "
                         f"the joints capability (sim, serial_line, modbus_tcp)")

    def read_joints(self, periods: int = 1):
        """([x1_j], [x2_j]) of every joint, sampled together now, or None (read_state's rules); the
        one-joint form: read_state as lists."""
        meas = self.read_state(periods)
        return None if meas is None else ([meas[0]], [meas[1]])

    def write_joints(self, u_l, u_r) -> None:
        """Every joint's valve voltages ([u_l_j], [u_r_j]) applied together; the one-joint form: write_valves."""
        self.write_valves(u_l[0], u_r[0])

    def home_joints(self, x1_targets, timeout_s: float):
        """Every joint to its start pose x1_targets[j] (one homing for all): ([x1_j], [x2_j]) when there."""
        x1, x2 = self.home(x1_targets[0], timeout_s)
        return [x1], [x2]
