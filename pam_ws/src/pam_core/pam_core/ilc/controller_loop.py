"""The loop as the controller side sees it, per trial (no ROS): what a rig's controller can measure
when the plant side reports no loop figures of its own (``pam_experiment --plant external``).

For every computed state: when it arrived and when its command was sent.  From these, at the
trial's end (:meth:`ControllerLoopFigures.figures`):

* ``ilc_state_period_jitter_p99_ms``: the period jitter of :mod:`pam_core.loop_stats` (the one
  definition: p99 of |interval - nominal|) of the state arrivals, the nominal interval between two
  computed states being (their sample indices apart) x dt;
* ``ilc_state_period_max_ms``: the longest time between two states;
* ``ilc_compute_p50_ms`` / ``_p99_ms`` / ``_max_ms``: state arrival -> command sent;
* ``ilc_longest_gap``: the most samples in a row whose state never arrived (computed with the
  state interpolated across the gap, see pam_core.ilc.trial_runner; the summary entry counts them
  all as ``filled_samples``).
"""
from __future__ import annotations

import numpy as np

from pam_core.loop_stats import p99, period_jitter_ms


class ControllerLoopFigures:
    def __init__(self, dt: float):
        self.dt_ns = dt * 1e9
        self.begin()

    def begin(self) -> None:
        self._arrived, self._sent, self._index = [], [], []

    def record(self, arrived_ns: int, sent_ns: int, i: int) -> None:
        """The state of sample ``i`` arrived at ``arrived_ns``, its command went out at ``sent_ns``."""
        self._arrived.append(arrived_ns)
        self._sent.append(sent_ns)
        self._index.append(i)

    def figures(self, longest_gap: int = 0) -> dict:
        nan = float("nan")
        a = np.asarray(self._arrived, dtype=float)
        compute = (np.asarray(self._sent, dtype=float) - a) * 1e-6
        periods = np.diff(a)
        out = {"ilc_states": int(len(a)), "ilc_longest_gap": int(longest_gap),
               "ilc_state_period_jitter_p99_ms": period_jitter_ms(periods, np.diff(self._index) * self.dt_ns),
               "ilc_state_period_max_ms": float(periods.max()) * 1e-6 if len(periods) else nan,
               "ilc_compute_p50_ms": float(np.median(compute)) if len(compute) else nan,
               "ilc_compute_p99_ms": p99(compute) if len(compute) else nan,
               "ilc_compute_max_ms": float(compute.max()) if len(compute) else nan}
        return out
