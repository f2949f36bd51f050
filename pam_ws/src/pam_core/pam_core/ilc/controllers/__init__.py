"""Controllers behind one interface (:class:`pam_core.ilc.controllers.base.Controller`), by name."""
from __future__ import annotations

from pam_core.ilc.controllers.barrier import BarrierController
from pam_core.ilc.controllers.barrier_rim import ReferenceIndexedBarrierController
from pam_core.ilc.controllers.base import Controller, ParamSpec, TrialSpec, resolve_params
from pam_core.ilc.controllers.pd_ilc import PdIlcController, PdIlcFeedbackController
from pam_core.ilc.controllers.pid import PidController
from pam_core.params import quote

REGISTRY = {cls.name: cls for cls in (BarrierController, ReferenceIndexedBarrierController, PdIlcController,
                                      PdIlcFeedbackController, PidController)}


def controller_names() -> list[str]:
    return sorted(REGISTRY)


def make_controller(name: str, params: dict | None = None, spec: TrialSpec | None = None,
                    lanes: int | None = None) -> Controller:
    """The controller called ``name`` with ``params`` over the trial ``spec``."""
    if name not in REGISTRY:
        raise ValueError(f"unknown controller {quote(name)}; known: {controller_names()}")
    return REGISTRY[name](params, spec or TrialSpec(), lanes)


__all__ = ["Controller", "ParamSpec", "TrialSpec", "REGISTRY", "controller_names", "make_controller",
           "resolve_params"]
