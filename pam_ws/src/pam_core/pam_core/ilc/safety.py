"""State limits: where a trial stops because the joint left its safe envelope.

The default angle limit is where the model (3) itself stops making sense: one muscle's
contraction eps_0 -/+ (r / l0) theta leaves [0, 1], i.e. |theta| = 2.5 rad for Section VI.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StateLimits:
    angle: float = 2.5        # rad
    velocity: float = 20.0    # rad/s

    def validate(self) -> None:
        if not (self.angle > 0.0 and self.velocity > 0.0):
            raise ValueError(f"state limits must be > 0, got angle={self.angle}, velocity={self.velocity}")

    def violation(self, x1: float, x2: float) -> str | None:
        """The reason a single-lane state is unsafe, or None."""
        if not (math.isfinite(x1) and math.isfinite(x2)):
            return f"non-finite state x1={x1}, x2={x2}"
        if abs(x1) > self.angle:
            return f"angle |x1|={abs(x1):.3f} rad beyond the limit {self.angle} rad"
        if abs(x2) > self.velocity:
            return f"velocity |x2|={abs(x2):.3f} rad/s beyond the limit {self.velocity} rad/s"
        return None

    def violations(self, x1, x2):
        """Per-lane mask of unsafe states (many lanes)."""
        # a NaN compares false, so "not within" also catches non-finite states
        with np.errstate(invalid="ignore"):
            return ~((np.abs(x1) <= self.angle) & (np.abs(x2) <= self.velocity))


class FrozenSensor:
    """A sensor that keeps publishing one value: ``limit`` new samples in a row with the very same
    (x1, x2) (bit for bit) while a trial runs.  A joint driven through a trial never holds both its
    angle and its velocity exactly for long, even with a quantised encoder at a reversal (tens of
    milliseconds at the paper's references); a driver that lost its encoder and repeats its last
    reading does.  ``limit = 0`` disables the check."""

    def __init__(self, limit: int):
        if limit < 0:
            raise ValueError(f"frozen-sensor limit must be >= 0 samples, got {limit}")
        self.limit = int(limit)
        self.value = None
        self.run = 0            # new samples so far with self.value

    def update(self, x1: float, x2: float, samples: int = 1) -> bool:
        """A reading (x1, x2) that ends ``samples`` samples (the samples of a gap before it, and its
        own); True when the run of identical values reaches the limit.  Equal to the last reading, it
        counts for every sample of the gap (the gap held that reading); a new value starts a run of 1,
        however long the gap before it: samples that never arrived are no evidence of a sensor that
        repeats itself (the stale-sensor watchdog answers for states that stop coming)."""
        if (x1, x2) == self.value:
            self.run += samples
        else:
            self.value, self.run = (x1, x2), 1
        return self.limit > 0 and self.run >= self.limit


# a controller that comes up while a trial runs joins it only at the held start pose (a sensor's noise)
HELD_ANGLE, HELD_VELOCITY = 1e-3, 1e-2      # rad, rad/s


def late_join_refusal(x1: float, x2: float, x1_0_announced: float | None) -> str | None:
    """The late-join rule.  A controller that starts while trial k is already running (its status was
    latched before this process came up, e.g. a restart after kill -9) may take it over only while
    the plant still holds the start pose, i.e. nobody answered sample 0 yet: the first state must be
    at rest and at the announced x1(0) (when one was announced).  The reason to refuse, or None."""
    at_rest = abs(x2) <= HELD_VELOCITY
    at_start = x1_0_announced is None or abs(x1 - x1_0_announced) <= HELD_ANGLE
    if at_rest and at_start:
        return None
    return f"already under way when this controller started (x1={x1:.6f}, x2={x2:.6f} is not the held start pose)"


class SensorWatchdog:
    """The stale-sensor rule: a running trial with no joint state for ``timeout_s`` is aborted.
    Times are seconds of one monotonic clock, given by the caller."""

    def __init__(self, timeout_s: float):
        if not timeout_s > 0.0:
            raise ValueError(f"sensor timeout must be > 0 s, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self.last_seen = None

    def seen(self, t: float) -> None:
        self.last_seen = t

    def age(self, t: float) -> float | None:
        return None if self.last_seen is None else t - self.last_seen

    def expired(self, t: float) -> str | None:
        """The reason to abort at time t, or None (also None before the first arm with seen())."""
        age = self.age(t)
        if age is not None and age > self.timeout_s:
            return f"stale sensor: no joint state for {self.timeout_s} s"
        return None


def trial_facts_mismatch(status: dict, dt: float, T: float, samples: int, reference_samples: int,
                         u_o: float, valve_v_min: float, valve_v_max: float) -> str | None:
    """The shared facts of a trial, checked by the controller before it runs it.  dt and T are the
    reference node's (it owns the trial), u_o and the valve range the plant side's (it reports them
    at the reset; the status carries them when it did): a controller that disagrees on any of them
    runs a different experiment, so the trial is refused with the reason.  None when they agree."""
    k = status.get("k")
    if (abs(status["dt"] - dt) > 1e-12 or abs(status["T"] - T) > 1e-9 or reference_samples != samples):
        return (f"trial k={k} has T={status['T']} s, dt={status['dt']} s, {reference_samples} samples; this "
                f"controller runs T={T} s, dt={dt} s, {samples} samples")
    plant = {"u_o": u_o, "valve_v_min": valve_v_min, "valve_v_max": valve_v_max}
    differ = [f"{name}={status[name]} (plant) vs {mine} (controller)" for name, mine in plant.items()
              if status.get(name) is not None and abs(float(status[name]) - mine) > 1e-9]
    if differ:
        return f"trial k={k}: the plant side and this controller disagree: " + ", ".join(differ)
    return None
