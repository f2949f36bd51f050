"""The joint's reach: the references a trial may ask the joint to follow (no ROS).

A reference is inside the reach when, at every sample of the trial's grid,

    |x1d| <= angle_limit - margin,   |x2d| <= velocity_limit,   |dx2d/dt| <= acceleration_limit.

angle_limit and velocity_limit are the state limits beyond which a trial stops (diverged,
pam_core.ilc.safety.StateLimits); the margin leaves the tracking error room inside the angle
limit, and the acceleration limit bounds what the muscles can be asked for.  All four are the
``limits`` section of pam_core.sections.  A reference outside the reach is refused before its
trial, in one line naming the sample (index and time), the quantity, its value and the limit;
the check is numpy over the sampled grid and changes nothing of what is simulated.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pam_core.ilc.safety import StateLimits
from pam_core.params import quote

# where the margin and the acceleration limit come from when nobody gives them
DEFAULT_MARGIN = 0.05                  # rad
DEFAULT_ACCELERATION_LIMIT = 20.0      # rad/s^2


def _digits(value: float, limit: float) -> int:
    """The fewest significant digits (from 4) that print |value| and limit apart."""
    for digits in (4, 6, 9, 12, 17):
        if f"{abs(value):.{digits}g}" != f"{limit:.{digits}g}":
            return digits
    return 17


@dataclass(frozen=True)
class Reach:
    """The bounds of a reference (rad, rad/s, rad/s^2); ``angle`` is angle_limit - margin."""

    angle_limit: float = StateLimits.angle
    velocity_limit: float = StateLimits.velocity
    margin: float = DEFAULT_MARGIN
    acceleration_limit: float = DEFAULT_ACCELERATION_LIMIT

    @property
    def angle(self) -> float:
        return self.angle_limit - self.margin

    def validate(self) -> None:
        """ValueError unless every bound is > 0 and the margin leaves some angle (0 <= margin < angle_limit)."""
        if not (self.angle_limit > 0.0 and self.velocity_limit > 0.0 and self.acceleration_limit > 0.0):
            raise ValueError(f"limits must be > 0, got angle_limit={self.angle_limit}, velocity_limit="
                             f"{self.velocity_limit}, acceleration_limit={self.acceleration_limit}")
        if not 0.0 <= self.margin < self.angle_limit:
            raise ValueError(f"limits.reach_margin={self.margin} must be in [0, angle_limit={self.angle_limit})")

    def refusal(self, samples, k: int | None = None) -> str | None:
        """Why ``samples`` (a ReferenceSamples) leave the reach, in one line, or None.  The line names
        the first sample outside and, there, the first quantity outside (position, velocity,
        acceleration); ``k`` (trial k) when the reference depends on the trial."""
        bounds = (("position", samples.x1d, self.angle, "rad"),
                  ("velocity", samples.x2d, self.velocity_limit, "rad/s"),
                  ("acceleration", samples.dx2d, self.acceleration_limit, "rad/s^2"))
        first = None            # (sample index, order of the quantity)
        with np.errstate(invalid="ignore"):
            for order, (_, values, limit, _) in enumerate(bounds):
                outside = ~(np.abs(values) <= limit)          # a NaN is outside too
                if outside.any():
                    i = int(np.argmax(outside))
                    if first is None or i < first[0]:
                        first = (i, order)
        if first is None:
            return None
        i, order = first
        quantity, values, limit, unit = bounds[order]
        value = float(values[i])
        d = _digits(value, limit)
        where = f"reference {quote(samples.name)}" + (f" trial {k}" if k is not None else "")
        what = (f"beyond the reach {limit:.{d}g} rad (angle_limit {self.angle_limit:.12g} - margin {self.margin:.12g})"
                if quantity == "position" else f"beyond the {quantity}_limit {limit:.{d}g} {unit}")
        return f"{where} at sample {i} (t={float(samples.t[i]):.6g} s): {quantity} {value:.{d}g} {unit} {what}"


def named_trial(trajectories, k: int) -> int | None:
    """k, the trial a refusal names, when ``trajectories`` (a TrajectorySet) runs more than one
    trajectory (the reference depends on the trial); else None."""
    return k if len(set(trajectories.schedule)) > 1 else None


def trial_references(trajectories, T: float, dt: float, first_trial: int = 0, trials: int = 1) -> list:
    """[(k, samples)]: the references of trials first_trial .. first_trial + trials - 1 of
    ``trajectories`` (a TrajectorySet), each trajectory sampled once, at the first of those trials
    that runs it (the schedule repeats: at most one schedule's length of trials is looked at).  k is
    None when the set's schedule runs a single trajectory (the reference does not depend on the trial)."""
    seen, out = set(), []
    for k in range(first_trial, first_trial + min(trials, len(trajectories.schedule))):
        index = trajectories.index_for_trial(k)
        if index not in seen:
            seen.add(index)
            out.append((named_trial(trajectories, k), trajectories.samples(k, T, dt)))
    return out


def first_refusal(references, reach: Reach) -> str | None:
    """The line of the first of ``references`` ([(k, samples)], :func:`trial_references`) that leaves
    ``reach``, or None."""
    for k, samples in references:
        why = reach.refusal(samples, k)
        if why is not None:
            return why
    return None
