"""The device backend a rig driver talks to: a small ROS-free interface, one class per device kind.

A rig owner with another device (a DAQ card library, EtherCAT, CAN) writes one more subclass of
:class:`DeviceBackend` and adds it to the table in :func:`make_backend` (and its name to BACKEND_KINDS); the node (driver_node) is unchanged.
"""
from __future__ import annotations


class DeviceError(RuntimeError):
    """The device did not answer in time, answered nonsense, or reported an error."""


class DeviceBackend:
    """open -> (read_state | write_valves | preload | home)* -> close.  All methods may raise
    DeviceError; none may block longer than the time-out it is given (or ``io_timeout_s``)."""

    def open(self) -> None:
        raise NotImplementedError

    def read_state(self) -> tuple[float, float]:
        """(x1 rad, x2 rad/s) sampled now."""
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


def make_backend(kind: str, **settings) -> DeviceBackend:
    from pam_hardware.serial_line import SerialLineBackend

    backends = {"serial_line": SerialLineBackend}
    if kind not in backends:
        raise ValueError(f"unknown device backend {kind!r}; known: {sorted(backends)}")
    return backends[kind](**settings)


BACKEND_KINDS = ("serial_line",)
