"""Loop figures of a periodic loop (no ROS): the one definition of period jitter, the sliding
window a node's /diagnostics reads (:class:`LoopStats`), and the per-trial figures of the plant
side (:class:`TrialLoop`).

**Period jitter** (the one definition in pam_ws, :func:`period_jitter_ms`): the 99th percentile
(nearest rank) of |interval - nominal interval| in ms, over the intervals between consecutive
events of a loop (ticks of a timer, arrivals of states).  The nominal interval is the period dt,
or k dt for an interval that spans k grid periods (a state skipped on a stamp grid); where no
clock is held (lockstep) it is the mean interval.  It is what /diagnostics (``jitter_p99_ms``),
the plant's per-trial figures (``period_jitter_p99_ms``) and pam_conformance's ``period_jitter``
row report.

The loop calls :meth:`LoopStats.tick` once per iteration (one deque append: cheap enough for a
1 kHz callback); a slow reader (the 1 Hz diagnostics timer) calls :meth:`LoopStats.window`,
which does the arithmetic over the iterations of the last ``window_s`` seconds:

* ``rate_hz``: iterations per second over the window (periods / time they span);
* ``jitter_p99_ms``: the period jitter (above) of the periods in the window (without a nominal
  period, e.g. lockstep, against the mean period);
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
import itertools
import math
import time
from dataclasses import asdict, dataclass

import numpy as np

# summary.json's "loop" of a realtime trial: these of the plant's loop figures (TrialLoop.figures and
# the plant node's warning), then e1_at_missed_run; pam_experiment's entries and pam/run_trials' result
SUMMARY_LOOP_KEYS = ("on_time", "latency_p50_ms", "latency_p99_ms", "latency_max_ms", "overruns", "missed",
                     "missed_run_max", "missed_run_start", "period_jitter_p99_ms", "samples", "warning",
                     "device_io_p50_ms", "device_io_p99_ms", "device_io_max_ms")


def period_jitter_ms(intervals_ns, nominal_ns=None) -> float:
    """Period jitter (module docstring): p99 (nearest rank) of |interval - nominal| in ms.
    ``nominal_ns``: a number (dt), an array (one nominal per interval, e.g. k dt), or None for
    the mean interval.  nan without intervals."""
    iv = np.asarray(intervals_ns, dtype=float)
    if not iv.size:
        return float("nan")
    ref = float(np.mean(iv)) if nominal_ns is None else np.asarray(nominal_ns, dtype=float)
    return p99(np.abs(iv - ref)) * 1e-6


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
        self._stamps = np.zeros(0, dtype=np.int64)     # the deque as window() last read it
        self._stamped_total = 0                        # iterations_total then

    def tick(self, t_ns: int | None = None) -> None:
        """One loop iteration (at ``t_ns``, default now)."""
        self._append(self.clock() if t_ns is None else t_ns)
        self.iterations_total += 1

    def _stamps_now(self) -> np.ndarray:
        """The deque's stamps as an int64 array, of which only the ticks since the previous read
        are converted (the deque holds Python ints: converting them is the largest part of a
        window's cost)."""
        n, fresh = len(self._t), self.iterations_total - self._stamped_total
        kept = n - fresh if 0 <= fresh <= n else 0
        if kept > len(self._stamps) or (kept and self._stamps[-1] != self._t[kept - 1]):
            kept = 0                      # not what the previous read left: all of it again
        new = np.fromiter(itertools.islice(self._t, kept, None), dtype=np.int64, count=n - kept)
        self._stamps = np.concatenate((self._stamps[len(self._stamps) - kept:], new))
        self._stamped_total = self.iterations_total
        return self._stamps

    def window(self, window_s: float = 1.0, now_ns: int | None = None) -> LoopWindow:
        now = self.clock() if now_ns is None else now_ns
        t = self._stamps_now()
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
        since = now - int(window_s * 1e9)
        pw = periods[t_end >= since]
        nan = float("nan")
        if len(pw):
            span = float(pw.sum())
            mean = span / len(pw)                 # what np.mean gives: the same sum over n
            rate = len(pw) / span * 1e9 if span > 0 else nan
            jitter = period_jitter_ms(pw, mean if self.period_ns is None else self.period_ns)
            overruns = int(np.count_nonzero(pw > limit)) if limit is not None else 0
            mean_ms, max_ms = mean * 1e-6, float(pw.max()) * 1e-6
        else:
            rate = jitter = mean_ms = max_ms = nan
            overruns = 0
        age = (now - int(t[-1])) * 1e-6 if len(t) else nan
        return LoopWindow(iterations=int(np.count_nonzero(t >= since)), rate_hz=rate, period_mean_ms=mean_ms,
                          period_max_ms=max_ms, jitter_p99_ms=jitter, overruns=overruns,
                          overruns_total=self.overruns_total, iterations_total=self.iterations_total, age_ms=age)


def _percentile_ms(values_ns, q) -> float:
    return float(np.percentile(np.asarray(values_ns, dtype=float), q) * 1e-6) if len(values_ns) else float("nan")


class TrialLoop:
    """The plant side's loop figures of one trial (realtime), from what it saw: when each period
    ticked (its state went out) and when the command answering that state arrived.

    ``tick(stamp, t, lateness)`` once a period, ``device(stamp, ns)`` for the time the device's
    read of that period took, ``answer(stamp, t, write_ns)`` when a command for ``stamp`` arrived
    (the first counts, with the time its write to the device took), ``overrun(periods)`` for grid periods a late tick skipped,
    ``restart()`` at a reset; ``figures(k, start, n_last)`` then gives the record of samples
    0 .. the last answered one (at most ``n_last``; with ``complete``, 0 .. ``n_last`` whatever was
    answered) of the trial whose sample 0 is ``start``:

    * ``on_time``: share of samples whose command arrived before the next tick (``missed`` the
      others: periods the valves ran on the previous command), ``missed_run_max`` the longest
      run of consecutive missed samples and ``missed_run_start`` its first sample (None: no miss);
    * ``latency_p50/p99/max_ms``: tick -> command arrival;
    * ``overruns``: grid periods skipped by late ticks since the reset;
    * ``period_jitter_p99_ms``: period jitter (module docstring) of the tick intervals, nominal dt;
    * ``tick_lateness_p99_ms``: p99 of |tick time - stamp| (the timer's lateness on the grid);
    * ``device_io_p50/p99/max_ms``: the device's own time per period, its read of the state plus
      the write of the answering command (a fieldbus's round trips; about zero for the simulator).
    """

    def __init__(self, dt_ns: int):
        self.dt_ns = int(dt_ns)
        self.restart()

    def restart(self) -> None:
        self._seg = {}          # stamp -> [tick_t, answer_t or None, lateness_ns, device_ns]
        self.overruns = 0

    def tick(self, stamp: int, t_ns: int, lateness_ns: int = 0) -> None:
        self._seg[stamp] = [t_ns, None, lateness_ns, 0]

    def device(self, stamp: int, ns: int) -> None:
        rec = self._seg.get(stamp)
        if rec is not None:
            rec[3] += ns

    def answer(self, stamp: int, t_ns: int, write_ns: int = 0) -> None:
        rec = self._seg.get(stamp)
        if rec is not None and rec[1] is None:
            rec[1] = t_ns
            rec[3] += write_ns

    def overrun(self, periods: int) -> None:
        self.overruns += periods

    def figures(self, k: int, start: int, n_last: int, complete: bool = False) -> dict | None:
        stamps = sorted(s for s in self._seg if s >= start)
        idx = [int(round((s - start) / self.dt_ns)) for s in stamps]
        answered = [i for i, s in zip(idx, stamps) if self._seg[s][1] is not None]
        if not answered:
            return None
        # a trial that reached its end (or is known to be ``complete``) spans samples 0..N
        last = n_last if complete else min(max(answered), n_last)
        on_time, run, run_max, run_start, latencies, lateness, ticks, io = 0, 0, 0, None, [], [], [], []
        for j, (i, s) in enumerate(zip(idx, stamps)):
            if i > last:
                break
            tick_t, ans_t, late_ns, io_ns = self._seg[s]
            nxt = self._seg[stamps[j + 1]][0] if j + 1 < len(stamps) else None
            if ans_t is not None:
                latencies.append(ans_t - tick_t)
            if ans_t is not None and (nxt is None or ans_t < nxt):
                on_time += 1
                run = 0
            else:
                run += 1
                if run > run_max:
                    run_max, run_start = run, i - run + 1
            lateness.append(abs(late_ns))
            ticks.append(tick_t)
            io.append(io_ns)
        samples = last + 1
        return {"k": int(k), "samples": samples, "on_time": on_time / samples,
                "latency_p50_ms": _percentile_ms(latencies, 50), "latency_p99_ms": _percentile_ms(latencies, 99),
                "latency_max_ms": _percentile_ms(latencies, 100), "overruns": int(self.overruns),
                "missed": samples - on_time, "missed_run_max": run_max, "missed_run_start": run_start,
                "period_jitter_p99_ms": period_jitter_ms(np.diff(np.asarray(ticks, dtype=np.int64)), self.dt_ns),
                "tick_lateness_p99_ms": _percentile_ms(lateness, 99),
                "device_io_p50_ms": _percentile_ms(io, 50), "device_io_p99_ms": _percentile_ms(io, 99),
                "device_io_max_ms": _percentile_ms(io, 100)}


def miss_burst(record: dict, threshold: int) -> str | None:
    """The warning for a trial whose valves ran on a stale command for ``threshold`` periods or more
    in a row (a burst of missed deadlines, ``missed_run_max`` of :meth:`TrialLoop.figures`), or None.
    ``threshold`` 0 turns the warning off."""
    run = record.get("missed_run_max") or 0
    if threshold <= 0 or run < threshold:
        return None
    return (f"trial {record.get('k')}: {run} periods in a row on the previous command from sample "
            f"{record.get('missed_run_start')} ({record.get('missed')} missed in all; warning threshold {threshold})")
