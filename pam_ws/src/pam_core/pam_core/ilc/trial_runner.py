"""One trial, sample by sample, ROS-free: the object both the offline runner and the ILC node drive.

Sample convention (docs/interfaces.md): at t_i the state (x1, x2) is measured, the controller
returns u, (1) with the valve limits gives (u_l, u_r), and the plant holds them over [t_i, t_{i+1}].
A trial has N + 1 samples (t_0 = 0 ... t_N = T).  :class:`TrialRunner` owns everything between a
measured state and the valve voltages, and the record of the trial:

    runner = TrialRunner(ctrl, valves, spec, limits, frozen_limit)
    runner.begin(k, reference, x1_0)             # or prepare() before sample 0 arrives, see below
    u_l, u_r = runner.sample(i, x1, x2)          # i >= next_i; the samples i0 .. i-1 never measured
                                                 # are computed with states interpolated linearly
                                                 # from the last measured one (gap filling)
    ... until runner.outcome is not None          # ("ok", ""), ("diverged", why) or ("aborted", why)
    record = runner.finish()                      # or finish("aborted", why) for an outside reason
                                                  # (stop(status, why) first: ends it at this sample
                                                  # even when this sample ended it ok, pam_core.arm)

Rules it applies, in this order, at each sample (the same for one lane offline and for the node):
1. the state limits (from sample 1): beyond them, or not finite -> ``diverged`` (the state is not
   recorded, nothing is computed);
2. the frozen-sensor rule (pam_core.ilc.safety.FrozenSensor): ``frozen_limit`` samples in a row with
   the very same (x1, x2) -> ``aborted``, never computed (a law fed one repeated reading would learn
   from a sensor that is not there);
3. the controller's step; a guard fault it raises (e.g. the barrier margin) -> ``aborted``, the
   valves at the preload voltage u_o;
4. the valve stage (1) with the valve limits; a clipped voltage is counted (``saturated``).
Sample N ends the trial ``ok``.  Once a trial is over, the command is the preload voltage on both
valves.  :meth:`finish` resets the valve stage, ends the controller's trial (learning only from a
trial that may teach: pam_core.ilc.trial.learns_from), and gives the summary entry, the trace and
whether anything was learned.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pam_core.ilc.safety import FrozenSensor
from pam_core.ilc.trial import learns_from, make_trace, single_trial_metrics
from pam_core.mathops import SCALAR

NAN = float("nan")


@dataclass
class TrialRecord:
    """A finished trial: its summary entry (the summary.json format), the per-sample trace, the
    arrays the node publishes and pam_core.ilc.replay needs (``columns``), and what it taught."""

    k: int
    status: str
    reason: str
    entry: dict          # k, x1_0, metrics, status, reason, saturated, reference, filled_samples
    metrics: dict        # pam_core.ilc.metrics.trial_metrics of the trial
    trace: dict          # make_trace(...) of the computed samples
    columns: dict        # x1, x2, u, u_l, u_r, x1d, x2d, dx2d of the computed samples
    begun: bool          # sample 0 was computed: the controller's trial began
    taught: bool         # the controller kept this trial's learning
    samples: int         # computed samples


def arrival_span(runner, i: int) -> tuple[int, int]:
    """(last, start): the samples start .. last a state arriving as sample i makes ``runner`` compute
    (i beyond N counts as N), its gap (the samples never measured) counted in ``filled`` and
    ``longest_gap``.  The rule of every runner of TrialRunner's interface (pam_offline.compiled_step)."""
    last = i if i < runner.N else runner.N
    start = runner.next_i
    if last > start:
        runner.filled += last - start
        runner.longest_gap = max(runner.longest_gap, last - start)
    return last, start


def signal_columns(start: int, end: int, k: int, names, column) -> np.ndarray:
    """The rows of samples start .. end-1 with the columns ``names`` (TrialRunner.signal_rows'):
    "i" the sample index, "k" the trial, any other name ``column(name)`` (end - start values, or a
    number); as floats, in one array filled column by column (np.column_stack of the same columns
    took 0.4 ms for a 4-joint arm's block of 100 samples, on the ILC node's loop thread)."""
    rows = np.empty((max(end - start, 0), len(names)))
    for c, name in enumerate(names):
        rows[:, c] = np.arange(start, end) if name == "i" else float(k) if name == "k" else column(name)
    return rows


class TrialRunner:
    """One lane's trial: limits, frozen-sensor rule, controller, guard faults, valve stage, record."""

    def __init__(self, ctrl, valves, spec, limits, frozen_limit: int = 0):
        self.ctrl, self.valves, self.spec, self.limits = ctrl, valves, spec, limits
        self.frozen_limit = int(frozen_limit)
        self.N = spec.samples - 1
        self.k = None
        self.outcome = None
        self._prepared = None

    # -- trial start ------------------------------------------------------------------------------
    def prepare(self, k: int, reference, x1_0_hint: float | None = None) -> None:
        """Set up trial k before its first state arrives.  With the x1(0) the plant announced,
        the controller's trial begins now, so that sample 0 is answered at once; :meth:`sample`
        begins it again at sample 0 should the measured angle differ (e.g. a sensor offset)."""
        self.k, self.reference = int(k), reference
        self.outcome = None
        self.begun = False
        self.x1_0 = None
        self.next_i = 0
        self.saturated = 0
        self.filled = 0
        self.longest_gap = 0         # most samples filled at once
        self.X1, self.X2, self.U, self.UL, self.UR = [], [], [], [], []
        self.frozen = FrozenSensor(self.frozen_limit)
        self.valves.reset()
        self._prepared = None
        if x1_0_hint is not None:
            self.ctrl.begin_trial(self.k, reference, float(x1_0_hint))
            self._prepared = float(x1_0_hint)

    def begin(self, k: int, reference, x1_0: float) -> None:
        """Trial k with the measured x1(0) known (the offline runner)."""
        self.prepare(k, reference, x1_0)

    # -- one sample -------------------------------------------------------------------------------
    def sample(self, i: int, x1: float, x2: float):
        """Sample i with the measured state (x1, x2): the valve voltages (u_l, u_r) to hold until the
        next sample.  Samples next_i .. i-1 that were never measured are computed first (``filled``),
        with the state interpolated linearly between the last measured state and this one, so that
        the controller sees every index in order and each with a state of its own time; i beyond N
        counts as N.
        Once the trial is over (``outcome`` set) the answer is the preload voltage on both valves."""
        if self.outcome is not None:
            return self._preload()
        if not self.begun:
            self.x1_0 = x1
            if self._prepared != x1:
                self.ctrl.begin_trial(self.k, self.reference, x1)
            self.begun = True
        last, start = arrival_span(self, i)
        if self.frozen_limit and self.frozen.update(x1, x2, last + 1 - start):
            self.outcome = ("aborted", f"frozen sensor: the same joint state x1={x1!r}, x2={x2!r} for "
                                       f"{self.frozen.run} samples (limit {self.frozen_limit} samples)")
        elif last == start:             # no gap (every period): this sample alone, on its state
            self._compute(last, x1, x2)
        else:
            # unmeasured samples start .. last-1: the state interpolated linearly between the last
            # measured one (sample start-1) and this one; a gap at the very start has no anchor
            # and takes this state.  (Feeding this state to the earlier indices instead would show
            # the law an error x2 dt per sample of the gap -- 0.6 mrad/ms at the references' speed
            # -- and teach it to the memory of those indices.)
            X1, X2 = self.X1, self.X2
            anchored = start > 0 and len(X1) == start
            a1, a2 = (X1[-1], X2[-1]) if anchored else (x1, x2)
            span = last - start + 1
            for j in range(start, last + 1):
                if j < last and anchored:
                    w = (j - start + 1) / span
                    s1, s2 = a1 + w * (x1 - a1), a2 + w * (x2 - a2)
                else:
                    s1, s2 = x1, x2
                if self._compute(j, s1, s2):
                    break
        self.next_i = last + 1
        if self.outcome is not None:
            return self._preload()
        return self.UL[-1], self.UR[-1]

    def _compute(self, i: int, x1: float, x2: float) -> bool:
        """Rules 1, 3, 4 of the module docstring at sample i; True when the trial is over."""
        if i > 0:
            bad = self.limits.violation(x1, x2)
            if bad is not None:
                self.outcome = ("diverged", bad)
                return True
        self.X1.append(x1)
        self.X2.append(x2)
        ctrl = self.ctrl
        u = ctrl.step(i, x1, x2)
        if ctrl.fault is not None:
            u_o = self.valves.u_o
            self.U.append(0.0), self.UL.append(u_o), self.UR.append(u_o)
            self.outcome = ("aborted", ctrl.fault)
            return True
        u_l, u_r, clipped = self.valves.apply(u, SCALAR)
        self.saturated += clipped
        self.U.append(u), self.UL.append(u_l), self.UR.append(u_r)
        if i == self.N:
            self.outcome = ("ok", "")
            return True
        return False

    # -- the per-sample record, for observers ---------------------------------------------------------
    def last_signals(self) -> dict:
        """The controller's signals at the last computed sample (NaN before one)."""
        return self.ctrl.last()

    def signal_rows(self, start: int, names) -> tuple[int, np.ndarray]:
        """The samples computed from ``start`` on, as (end, rows): one row per sample ``start`` ..
        end-1, with the columns ``names`` (the ILC node's pam/ilc/signals fields): "i", "k", "x1",
        "x2" (the state each sample was computed with), "x1d", "x2d" (the reference at the sample),
        the controller's SIGNALS, "valve_left" and
        "valve_right" (the voltages commanded for that sample: the preload u_o at the sample that
        ended the trial, as :meth:`sample` answers).  Read from the record both the runner and the
        controller keep anyway, so an observer costs nothing per sample."""
        rec = self.ctrl.recorded()
        cols = {"x1": self.X1, "x2": self.X2, "valve_left": self.UL, "valve_right": self.UR}
        cols.update((n, rec[n]) for n in names if n in rec)
        end = min(len(c) for c in cols.values())
        cols["x1d"], cols["x2d"] = self.reference.x1d, self.reference.x2d      # N + 1 long: not a bound
        if end <= start:
            return start, np.empty((0, len(names)))
        rows = signal_columns(start, end, self.k, names, lambda n: cols[n][start:end])
        if self.outcome is not None and end == len(self.UL):
            u_l, u_r = self._preload()
            for j, n in enumerate(names):
                if n in ("valve_left", "valve_right"):
                    rows[-1, j] = u_l if n == "valve_left" else u_r
        return end, rows

    def _preload(self) -> tuple[float, float]:
        """The answer once the trial is over, from the sample that ended it on: u_o on both valves."""
        u_o = self.valves.u_o
        return u_o, u_o

    # -- trial end ----------------------------------------------------------------------------------
    def stop(self, status: str, reason: str) -> None:
        """End the trial from outside at the sample it has reached (an arm whose other joint
        stopped the trial there): ``status``/``reason`` replace no outcome, or an ``ok`` reached at
        that same sample, so that nothing of the trial is taught; a stop of its own stays.  From
        here the answer is the preload voltage on both valves; :meth:`finish` ends the record."""
        if self.outcome is None or self.outcome[0] == "ok":
            self.outcome = (status, reason)

    def finish(self, status: str | None = None, reason: str = "") -> TrialRecord:
        """End the trial: with its own outcome, or with ``status``/``reason`` from outside (a stale
        sensor, a superseded trial, a shutdown) when it has none yet."""
        if self.outcome is None:
            if status is None:
                raise ValueError(f"trial {self.k} is not over: finish it with a status and a reason")
            self.outcome = (status, reason)
        status, reason = self.outcome
        self.valves.reset()
        taught = False
        if self.begun:
            taught = bool(learns_from(self.ctrl, status))
            self.ctrl.end_trial(learn=taught)
        x1_0 = self.x1_0 if self.x1_0 is not None else NAN
        ref = self.reference
        trace = make_trace(self.spec, ref, x1_0, self.X1, self.X2, self.U, self.UL, self.UR)
        metrics = single_trial_metrics(self.spec, trace, status)
        n = len(self.X1)
        entry = {"k": self.k, "x1_0": float(x1_0), **metrics, "status": status, "reason": reason,
                 "saturated": int(self.saturated), "reference": ref.name, "filled_samples": int(self.filled)}
        columns = {"x1": self.X1, "x2": self.X2, "u": self.U, "u_l": self.UL, "u_r": self.UR,
                   "x1d": ref.x1d[:n], "x2d": ref.x2d[:n], "dx2d": ref.dx2d[:n]}
        return TrialRecord(self.k, status, reason, entry, metrics, trace, columns, self.begun, taught, n)
