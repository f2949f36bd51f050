"""From the control input u to the two valve voltages, eq. (1), with the valve limits.

    u_l = u_o + delta_u * u,    u_r = u_o - delta_u * u                         (1)

Both the ILC node (which commands the valves) and the plant model (whose lumped form (6)
is written in u) use this one definition.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ValveLimits:
    """Voltage range of each proportional pressure valve, and an optional slew limit.

    The defaults reproduce the paper, whose simulation applies no valve limit (its inputs reach
    |u| of about 9, i.e. u_r < 0 V): [-20, 25] V leaves |u| <= 22.5 unclipped around u_o = 2.5 V.
    A rig sets its real range (e.g. 0-10 V; see docs/paper-notes.md).
    """

    v_min: float = -20.0
    v_max: float = 25.0
    rate_limit: float = 0.0  # V/s per channel; 0 disables it

    def validate(self) -> None:
        if not (self.v_min < self.v_max):
            raise ValueError(f"valve range needs v_min < v_max, got [{self.v_min}, {self.v_max}]")
        if self.rate_limit < 0.0:
            raise ValueError(f"valve rate_limit must be >= 0, got {self.rate_limit}")


def valve_voltages(u, u_o: float, delta_u: float):
    """(1) without limits: the voltages that realise u exactly."""
    return u_o + delta_u * u, u_o - delta_u * u


class ValveStage:
    """(1) followed by per-channel saturation to the valve range and an optional slew limit.

    ``apply(u, xp)`` returns ``(u_l, u_r, saturated)`` where ``saturated`` is true when a
    channel was clipped.  Works on floats or arrays through ``xp``
    (see :mod:`pam_core.mathops`).
    """

    def __init__(self, u_o: float, delta_u: float, limits: ValveLimits, dt: float):
        limits.validate()
        if not (limits.v_min <= u_o <= limits.v_max):
            raise ValueError(f"preload voltage u_o={u_o} outside the valve range "
                             f"[{limits.v_min}, {limits.v_max}]")
        self.u_o = float(u_o)
        self.delta_u = float(delta_u)
        self.limits = limits
        self.max_step = limits.rate_limit * dt if limits.rate_limit > 0.0 else 0.0
        self.reset()

    def reset(self) -> None:
        """Both channels at the preload voltage (the safe output u = 0)."""
        self.last_l = self.u_o
        self.last_r = self.u_o

    def apply(self, u, xp):
        lo, hi = self.limits.v_min, self.limits.v_max
        want_l, want_r = valve_voltages(u, self.u_o, self.delta_u)
        u_l = xp.clip(want_l, lo, hi)
        u_r = xp.clip(want_r, lo, hi)
        if self.max_step:
            u_l = xp.clip(u_l, self.last_l - self.max_step, self.last_l + self.max_step)
            u_r = xp.clip(u_r, self.last_r - self.max_step, self.last_r + self.max_step)
        saturated = (u_l != want_l) | (u_r != want_r)
        self.last_l, self.last_r = u_l, u_r
        return u_l, u_r, saturated
