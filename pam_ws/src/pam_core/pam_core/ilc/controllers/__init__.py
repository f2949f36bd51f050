"""Controllers behind one interface (:class:`pam_core.ilc.controllers.base.Controller`), by name.

``REGISTRY`` holds every installed law by name: the entry points of group ``pam_ws.controllers``
(pam_core.plugins), the built-in ones (barrier, barrier_rim, pd_ilc, pd_ilc_fb, pid: pam_core's
setup.py) and any other package's.  A law's class is a Controller subclass whose ``name`` is its
entry's name and whose ``PARAMS`` is a table of ParamSpec (docs/extending.md)."""
from __future__ import annotations

from pam_core.ilc.controllers.base import Controller, ParamSpec, TrialSpec, resolve_params
from pam_core.plugins import CONTROLLERS_GROUP, PluginGroup


def law_problem(name: str, cls) -> str | None:
    """What keeps ``cls`` from being the law ``name`` (None: nothing)."""
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        return "is not a subclass of pam_core.ilc.controllers.base.Controller"
    if cls.name != name:
        return f"is named {cls.name!r} (its name attribute must be the entry point's name)"
    if not (isinstance(cls.PARAMS, tuple) and all(isinstance(s, ParamSpec) for s in cls.PARAMS)):
        return "has a PARAMS that is not a tuple of pam_core.params.ParamSpec"
    return None


REGISTRY = PluginGroup(CONTROLLERS_GROUP, "controller", law_problem)


def controller_names() -> list[str]:
    return list(REGISTRY.names())


def make_controller(name: str, params: dict | None = None, spec: TrialSpec | None = None,
                    lanes: int | None = None) -> Controller:
    """The controller called ``name`` with ``params`` over the trial ``spec``."""
    return REGISTRY[name](params, spec or TrialSpec(), lanes)


__all__ = ["Controller", "ParamSpec", "TrialSpec", "REGISTRY", "controller_names", "make_controller",
           "resolve_params"]
