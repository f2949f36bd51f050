"""Rate, period jitter and overruns of a periodic loop over a sliding window (no ROS).

The loop calls :meth:`LoopStats.tick` once per iteration (one deque append: cheap enough for a
1 kHz callback); a slow reader (the 1 Hz diagnostics timer) calls :meth:`LoopStats.window`,
which does the arithmetic over the iterations of the last ``window_s`` seconds:

* ``rate_hz``: iterations per second over the window (periods / time they span);
* ``jitter_p99_ms``: the 99th percentile (nearest rank) of |period - nominal period| (without
  a nominal period, e.g. lockstep, of |period - mean period|);
* ``overruns``: periods longer than ``overrun_factor`` nominal periods (a tick at least half a
  period late with the default 1.5), in the window; ``overruns_total`` since the start;
* ``age_ms``: time since the last iteration (a loop that stopped shows here, not in the rate).

A loop that runs in segments (a controller computes only while a trial runs) gives
``break_after_s``: a pause longer than that separates two segments and is not a period (no
overrun, not in the rate).

Times are ``time.monotonic_ns()`` unless the caller passes its own (same clock throughout).
The totals are exact while fewer than ``capacity`` iterations happen between two reads (the
default 2048 holds a 1 s window up to 2 kHz; at a higher rate the window is the last 2048).
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import asdict, dataclass

import numpy as np


def p99(values: np.ndarray) -> float:
    """99th percentile by the nearest-rank method (np.partition: a twentieth of np.percentile's
    time, which matters in a callback sharing the thread with a 1 kHz loop)."""
    rank = max(int(math.ceil(0.99 * len(values))) - 1, 0)
    return float(np.partition(values, rank)[rank])


@dataclass(frozen=True)
class LoopWindow:
    iterations: int           # iterations in the window
    rate_hz: float            # nan with fewer than 2 iterations
    period_mean_ms: float
    period_max_ms: float
    jitter_p99_ms: float
    overruns: int             # in the window
    overruns_total: int       # since the start
    iterations_total: int
    age_ms: float             # since the last iteration (nan before the first)

    def as_dict(self) -> dict:
        return asdict(self)


class LoopStats:
    def __init__(self, period_s: float | None = None, capacity: int = 2048, overrun_factor: float = 1.5,
                 break_after_s: float | None = None, clock=time.monotonic_ns):
        if period_s is not None and period_s <= 0.0:
            raise ValueError(f"period_s={period_s} must be positive")
        if overrun_factor <= 1.0:
            raise ValueError(f"overrun_factor={overrun_factor} must exceed 1")
        self.period_ns = None if period_s is None else period_s * 1e9
        self.overrun_factor = overrun_factor
        self.break_ns = None if break_after_s is None else break_after_s * 1e9
        self.clock = clock
        self._t = collections.deque(maxlen=capacity)
        self._append = self._t.append
        self.iterations_total = 0
        self.overruns_total = 0
        self._counted_until = None        # stamp of the last iteration whose period is in the totals

    def tick(self, t_ns: int | None = None) -> None:
        """One loop iteration (at ``t_ns``, default now)."""
        self._append(self.clock() if t_ns is None else t_ns)
        self.iterations_total += 1

    def window(self, window_s: float = 1.0, now_ns: int | None = None) -> LoopWindow:
        now = self.clock() if now_ns is None else now_ns
        t = np.fromiter(self._t, dtype=np.int64, count=len(self._t))
        periods = np.diff(t).astype(float)
        if self.break_ns is not None:
            keep = periods <= self.break_ns       # pauses between segments are not periods
            periods, t_end = periods[keep], t[1:][keep]
        else:
            t_end = t[1:]
        limit = None if self.period_ns is None else self.overrun_factor * self.period_ns
        if limit is not None and len(periods):
            fresh = periods if self._counted_until is None else periods[t_end > self._counted_until]
            self.overruns_total += int(np.count_nonzero(fresh > limit))
        if len(t):
            self._counted_until = int(t[-1])
        in_window = t >= now - int(window_s * 1e9)
        tw = t[in_window]
        pw = periods[t_end >= now - int(window_s * 1e9)]
        nan = float("nan")
        if len(pw):
            span = float(np.sum(pw))
            rate = len(pw) / span * 1e9 if span > 0 else nan
            ref = self.period_ns if self.period_ns is not None else float(np.mean(pw))
            jitter = p99(np.abs(pw - ref)) * 1e-6
            overruns = int(np.count_nonzero(pw > limit)) if limit is not None else 0
            mean_ms, max_ms = float(np.mean(pw)) * 1e-6, float(np.max(pw)) * 1e-6
        else:
            rate = jitter = mean_ms = max_ms = nan
            overruns = 0
        age = (now - int(t[-1])) * 1e-6 if len(t) else nan
        return LoopWindow(iterations=int(len(tw)), rate_hz=rate, period_mean_ms=mean_ms, period_max_ms=max_ms,
                          jitter_p99_ms=jitter, overruns=overruns, overruns_total=self.overruns_total,
                          iterations_total=self.iterations_total, age_ms=age)
