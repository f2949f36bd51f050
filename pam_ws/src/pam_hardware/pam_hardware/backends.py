"""The device backends by name: what plant_node's ``backend`` parameter chooses (the factory).

``BACKENDS`` holds every installed backend by name: the entry points of group ``pam_ws.backends``
(pam_core.plugins), the built-in ``sim`` and ``serial_line`` (pam_hardware's setup.py) and any
other package's (docs/extending.md).  The class describes itself (its ``parameters``,
``from_parameters``, its ``capabilities``: pam_hardware.backend), so plant_node needs nothing else.

A backend's own parameters are plant_node's ``<parameter_prefix><key>`` (``backend.<key>`` unless
the class says otherwise; the built-in ones keep their plain names); an entry the node declares too
(such as u_o) is the node's, declared once under its own name.  from_parameters and reconfigure get
the values under the backend's own keys.
"""
from __future__ import annotations

from dataclasses import replace

from pam_core import sections
from pam_core.params import ParamSpec
from pam_core.plugins import BACKENDS_GROUP, PluginGroup
from pam_hardware.backend import DeviceBackend


def backend_problem(name: str, cls) -> str | None:
    """What keeps ``cls`` from being a device backend (None: nothing)."""
    if not (isinstance(cls, type) and issubclass(cls, DeviceBackend)):
        return "is not a subclass of pam_hardware.backend.DeviceBackend"
    if not (isinstance(cls.parameters, tuple) and all(isinstance(s, ParamSpec) for s in cls.parameters)):
        return "has a parameters table that is not a tuple of pam_core.params.ParamSpec"
    if getattr(cls.from_parameters, "__func__", None) is DeviceBackend.from_parameters.__func__:
        return "does not define from_parameters"
    return None


BACKENDS = PluginGroup(BACKENDS_GROUP, "device backend", backend_problem)


def __getattr__(name):
    if name == "BACKEND_KINDS":       # the installed names, read when first asked for
        return BACKENDS.names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def backend_class(kind: str) -> type[DeviceBackend]:
    """The backend class named ``kind``; a PluginError (ValueError) naming the installed ones otherwise."""
    return BACKENDS[kind]


def make_backend(kind: str, values: dict | None = None, dt: float = 1e-3, seed: int = 0,
                 first_reset: int = 0) -> DeviceBackend:
    """A new backend of ``kind`` from ``values`` (its own keys) over the defaults of its parameter table."""
    cls = backend_class(kind)
    return cls.from_parameters({**sections.defaults(cls.parameters), **(values or {})}, dt, seed, first_reset)


def node_names(common: tuple, backend_cls) -> dict:
    """The backend's keys by the node parameter that carries each: ``<prefix><key>``, or the key
    itself for an entry ``common`` declares (which must then be the same entry)."""
    shared = {s.name: s for s in common}
    out = {}
    for s in backend_cls.parameters:
        if s.name in shared and shared[s.name] != s:
            raise ValueError(f"{backend_cls.__name__} declares {s.name} unlike the node: {s} != {shared[s.name]}")
        out[s.name if s.name in shared else backend_cls.parameter_prefix + s.name] = s.name
    return out


def with_backend(common: tuple, backend_cls) -> tuple:
    """A node's parameter table over ``backend_cls``: ``common``, then the backend's own entries under
    their node names (node_names; one both declare, such as u_o, is declared once)."""
    shared = {s.name for s in common}
    own = {s.name: s for s in backend_cls.parameters}
    return tuple(common) + tuple(replace(own[key], name=name)
                                 for name, key in node_names(common, backend_cls).items() if name not in shared)


def backend_values(common: tuple, backend_cls, values: dict) -> dict:
    """The node's ``values`` (node parameter names) as the backend's own keys, for from_parameters
    and reconfigure; names the values do not hold are left out."""
    return {key: values[name] for name, key in node_names(common, backend_cls).items() if name in values}
