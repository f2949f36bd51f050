"""The device backends by name: what plant_node's ``backend`` parameter chooses (the factory).

A rig owner adds a backend by naming its class here; the class describes itself (its
``parameters``, ``from_parameters``, its ``capabilities``: pam_hardware.backend), so plant_node
needs nothing else.  This module imports the backends; pam_hardware.backend imports none.
"""
from __future__ import annotations

from pam_core import sections
from pam_hardware.backend import DeviceBackend
from pam_hardware.serial_line import SerialLineBackend
from pam_hardware.sim_backend import SimBackend

BACKENDS = {"sim": SimBackend, "serial_line": SerialLineBackend}
BACKEND_KINDS = tuple(BACKENDS)


def backend_class(kind: str) -> type[DeviceBackend]:
    """The backend class named ``kind``; ValueError naming the known ones otherwise."""
    if kind not in BACKENDS:
        raise ValueError(f"unknown device backend {kind!r}; known: {', '.join(BACKEND_KINDS)}")
    return BACKENDS[kind]


def make_backend(kind: str, values: dict | None = None, dt: float = 1e-3, seed: int = 0,
                 first_reset: int = 0) -> DeviceBackend:
    """A new backend of ``kind`` from ``values`` over the defaults of its parameter table."""
    cls = backend_class(kind)
    return cls.from_parameters({**sections.defaults(cls.parameters), **(values or {})}, dt, seed, first_reset)


def with_backend(common: tuple, backend_cls) -> tuple:
    """A node's parameter table over ``backend_cls``: ``common``, then the backend's own entries (one
    both declare, such as u_o, must be the same entry and is declared once)."""
    shared = {s.name: s for s in common}
    for s in backend_cls.parameters:
        if s.name in shared and shared[s.name] != s:
            raise ValueError(f"{backend_cls.__name__} declares {s.name} unlike the node: {s} != {shared[s.name]}")
    return tuple(common) + tuple(s for s in backend_cls.parameters if s.name not in shared)
