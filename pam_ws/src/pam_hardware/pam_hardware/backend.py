"""The device backend the plant side talks to: a small ROS-free interface, one class per device kind
(the seam ros2_control draws with its hardware components' read() and write()).

plant_node (pam_plant) drives a :class:`pam_hardware.plant_side.PlantSide`, which owns every
plant-side duty (stamp grid, stale-command watchdog, refusals, clamping, reset answer, preload on
any error and at shutdown, loop figures) and calls one backend.  A rig owner with another device (a
DAQ card library, EtherCAT, CAN) writes one subclass of :class:`DeviceBackend` and adds it to
``BACKENDS`` below; nothing else changes (docs/hardware-contract.md shows the serial one whole).

The backends here: ``sim`` (pam_hardware.sim_backend, the core plant; capability ``lockstep``),
``serial_line`` (pam_hardware.serial_line, the rig template), and the fault injector wrapping
either (pam_hardware.faults).
"""
from __future__ import annotations

from dataclasses import dataclass


class DeviceError(RuntimeError):
    """The device did not answer in time, answered nonsense, or reported an error."""


@dataclass(frozen=True)
class Capabilities:
    """What a backend can do beyond the interface.  ``lockstep``: the backend owns the clock and
    advances exactly the periods it is asked to in read_state (a simulator); a real joint cannot
    wait, so a rig backend has it False and runs in realtime only."""
    lockstep: bool = False


class DeviceBackend:
    """open -> (read_state | write_valves | preload | home)* -> close.

    Every method may raise :class:`DeviceError` (and nothing else for a device fault); none may
    block longer than the time-out it is given (or the backend's own I/O time-out).  The plant side
    puts the valves at preload at once after any DeviceError and counts it."""

    capabilities = Capabilities()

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


def _sim(**settings):
    from pam_hardware.sim_backend import SimBackend
    return SimBackend(**settings)


def _serial_line(**settings):
    from pam_hardware.serial_line import SerialLineBackend
    return SerialLineBackend(**settings)


BACKENDS = {"sim": _sim, "serial_line": _serial_line}
BACKEND_KINDS = tuple(BACKENDS)


def make_backend(kind: str, **settings) -> DeviceBackend:
    """A new backend of ``kind`` (one of BACKEND_KINDS) with its settings (keyword arguments)."""
    if kind not in BACKENDS:
        raise ValueError(f"unknown device backend {kind!r}; known: {sorted(BACKENDS)}")
    return BACKENDS[kind](**settings)
