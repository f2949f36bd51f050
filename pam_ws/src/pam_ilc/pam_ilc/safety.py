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
