"""The reference node's rules for a trial's life, ROS-free (the node is a shell over them).

- :class:`TrialSupervisor`: a trial that outlives T by a margin without the controller's summary is
  ended as ``aborted`` (the controller is silent: killed, hung, or its summary lost).  The trial's
  age runs on the node's clock (``/clock`` in lockstep, wall time in realtime); while that clock
  stands still (in lockstep the plant steps only on commands, so a dead controller stops
  ``/clock`` too) the age runs on wall time, so a dead controller is found in either mode.
- :func:`plant_facts`: the facts the plant's reset answer states (``dt``, ``u_o``,
  ``valve_v_min``, ``valve_v_max``): a plant whose period disagrees with the reference's is refused
  (the reference node owns ``dt`` and ``T``); the others go into the trial status so that the
  controller can check them.
"""
from __future__ import annotations

import math

PLANT_FACTS = ("dt", "u_o", "valve_v_min", "valve_v_max")   # of the plant's reset answer, when present
DT_TOLERANCE_S = 1e-12


class TrialSupervisor:
    """Watches one trial at a time: ``start`` it, ``check`` it periodically, ``stop`` it when the
    controller's summary ends it.  ``check`` returns the reason once, when the trial has outlived
    ``T + margin_s`` without being stopped."""

    def __init__(self, T: float, margin_s: float):
        if not (T > 0.0 and margin_s > 0.0):
            raise ValueError(f"T={T} s and margin_s={margin_s} s must both be > 0")
        self.T, self.margin_s = float(T), float(margin_s)
        self.k = None
        self.age_s = 0.0
        self._last = None          # (clock_ns, wall_s) of the previous observation

    @property
    def limit_s(self) -> float:
        return self.T + self.margin_s

    def start(self, k: int, clock_ns: int, wall_s: float) -> None:
        self.k, self.age_s, self._last = int(k), 0.0, (int(clock_ns), float(wall_s))

    def stop(self) -> None:
        self.k, self._last = None, None

    def observe(self, clock_ns: int, wall_s: float) -> float:
        """Advance the trial's age to now: by the clock when it moved forward, else by wall time."""
        if self._last is not None:
            d_clock = (int(clock_ns) - self._last[0]) * 1e-9
            d_wall = float(wall_s) - self._last[1]
            self.age_s += d_clock if d_clock > 0.0 else max(d_wall, 0.0)
        self._last = (int(clock_ns), float(wall_s))
        return self.age_s

    def check(self, clock_ns: int, wall_s: float) -> str | None:
        """None while the trial may still be running; the reason (once) when it outlived T + margin."""
        if self.k is None:
            return None
        age = self.observe(clock_ns, wall_s)
        if age <= self.limit_s:
            return None
        k = self.k
        self.stop()
        return (f"controller silent: no summary of trial {k} {age:.1f} s after its start "
                f"(T = {self.T:g} s + supervision margin {self.margin_s:g} s)")


def plant_facts(answer: dict, dt: float) -> tuple[dict, str | None]:
    """(facts, refusal) from the plant's reset answer: ``facts`` holds those of PLANT_FACTS the
    plant stated (a plant that states none is taken as it is); ``refusal`` is the reason to refuse
    the trial when the plant's dt disagrees with the reference's ``dt``, else None."""
    facts = {}
    for name in PLANT_FACTS:
        if answer.get(name) is not None:
            try:
                facts[name] = float(answer[name])
            except (TypeError, ValueError):
                return facts, f"the plant's reset answer has {name}={answer[name]!r}, not a number"
            if not math.isfinite(facts[name]):
                return facts, f"the plant's reset answer has {name}={answer[name]!r}, not finite"
    if "dt" in facts and facts["dt"] <= 0.0:
        return facts, f"the plant's reset answer has dt={facts['dt']:g} s, not a period"
    if "dt" in facts and abs(facts["dt"] - dt) > DT_TOLERANCE_S:
        return facts, (f"the plant runs dt={facts['dt']:g} s ({1.0 / facts['dt']:g} Hz) but the trials have "
                       f"dt={dt:g} s ({1.0 / dt:g} Hz): start the plant with rate_hz={1.0 / dt:g}")
    if "valve_v_min" in facts and "valve_v_max" in facts and not facts["valve_v_min"] < facts["valve_v_max"]:
        return facts, f"the plant's valve range [{facts['valve_v_min']:g}, {facts['valve_v_max']:g}] V is empty"
    return facts, None
