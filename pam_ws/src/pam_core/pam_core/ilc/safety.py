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
        """``samples`` new samples (a state that stands for several missed ones counts for each)
        carrying (x1, x2); True when the run of identical values reaches the limit."""
        if (x1, x2) == self.value:
            self.run += samples
        else:
            self.value, self.run = (x1, x2), samples
        return self.limit > 0 and self.run >= self.limit
