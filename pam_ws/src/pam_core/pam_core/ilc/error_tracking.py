"""Desired error trajectories of Section IV-A, eqs. (29)-(30).

With tau = (t_delta - t) / t_delta, for 0 <= t <= t_delta:
    e1*(t) = e1(0) (10 tau^3 - 15 tau^4 + 6 tau^5)                                  (29)
    e2*(t) = e1(0) (-30 tau^2 + 60 tau^3 - 30 tau^4) / t_delta      (= d e1*/dt)     (30)
and e1* = e2* = 0 for t > t_delta.  Hence e1*(0) = e1(0), e2*(0) = 0 (31), so
eps1(0) = eps2(0) = 0 (32).  The derivative d e2*/dt (which (33)-(37) contain) is
    e1(0) (60 tau - 180 tau^2 + 120 tau^3) / t_delta^2.
The shapes do not depend on the trial, so they are computed once per grid and scaled by
e1(0) at each trial start.
"""
from __future__ import annotations

import numpy as np


def shapes(t: np.ndarray, t_delta: float):
    """(h1, h2, h3) with e1* = e1(0) h1, e2* = e1(0) h2, d e2*/dt = e1(0) h3, on the grid t."""
    if not t_delta > 0.0:
        raise ValueError(f"t_delta must be > 0, got {t_delta}")
    t = np.asarray(t, dtype=float)
    tau = np.clip((t_delta - t) / t_delta, 0.0, None)
    h1 = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5                      # (29)
    h2 = (-30 * tau ** 2 + 60 * tau ** 3 - 30 * tau ** 4) / t_delta         # (30)
    h3 = (60 * tau - 180 * tau ** 2 + 120 * tau ** 3) / t_delta ** 2        # d/dt of (30)
    after = t > t_delta
    h1[after] = 0.0
    h2[after] = 0.0
    h3[after] = 0.0
    return h1, h2, h3


def desired_errors(t: np.ndarray, e1_0: float, t_delta: float):
    """(29)-(30) and d e2*/dt for one trial whose initial angle error is e1_0."""
    h1, h2, h3 = shapes(t, t_delta)
    return e1_0 * h1, e1_0 * h2, e1_0 * h3
