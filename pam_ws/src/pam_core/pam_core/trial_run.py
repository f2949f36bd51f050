"""A run of trials, ROS-free: the logic of the reference node's action ``pam/run_trials``
(pam_reference.run_trials is its ROS shell, over the node's one TrialLifecycle).

A goal asks for ``trials`` trials from trial ``first_k`` (-1: the lifecycle's next trial).  The
rules (docs/tools.md, "A run of trials as an action"):

* **one goal at a time** (:func:`goal_refusal`): a goal is rejected, with the reason, while a run
  is under way, while a trial runs or is being reset outside a run (a pam/trial/reset call), when
  ``trials`` < 1 or > MAX_TRIALS, ``first_k`` beyond MAX_K, and when it names a trial this lifecycle ran already
  (the controller never arms a trial it finished or learned: it would sit out the supervision).
* **a pam/trial/reset call during a run is refused** (:func:`reset_refusal`), naming the run.
* **the run** (:class:`TrialRun`): one trial after another, each by the lifecycle's own trial
  reset; a trial is over once its end (the lifecycle's ``ended`` / ``aborted`` status) and the
  controller's summary are both here, and in realtime the plant's loop figures of it (``loop_due``),
  or SUMMARY_WAIT_S after its end without them (a trial the controller never armed has no
  summary).  Its entry is the controller's summary with the one verdict of
  pam_core.trial_lifecycle.trial_verdict over it and that end, as pam_experiment writes it.  A
  refused trial reset is asked again every RESET_RETRY_EVERY_S for up to RESET_RETRY_S (the graph
  of a stack just started), then the run ends with the refusal.  After a ``not_stored`` trial the
  run ends (no trial is taught from unrecorded learning), as the controller's auto_advance does.
* **cancel**: the running trial (or the one being reset) ends ``aborted`` with reason CANCELLED
  (the shell calls TrialLifecycle.cancel): the plant puts the valves at preload on that status,
  the controller ends the trial unlearned and stores what it learned before it; the run ends once
  that trial's entry is made (its summary holds the trial as aborted).
* **feedback** (:meth:`TrialRun.feedback`): k, phase (pam_interfaces/TrialStatus codes), the
  latest sample the controller answered, N, the trial's running J and smallest barrier margin
  (from the controller's pam/ilc/signals blocks: :class:`TrialFigures`), the plant's on-time of
  the run's trials so far (pam/plant/loop), the trials done.  Due at every change of phase and at
  the plant's loop figures of a trial, and at a new signals block at most every FEEDBACK_EVERY_S.

``wall`` is monotonic seconds (the waits); nothing here reads a clock of its own.
"""
from __future__ import annotations

import math

import numpy as np

from pam_core.ilc.error_tracking import shapes
from pam_core.loop_stats import SUMMARY_LOOP_KEYS
from pam_core.strict_json import number
from pam_core.trial_lifecycle import END_PHASES, NOT_STORED, PHASES, trial_verdict

CANCELLED = "cancelled"         # the reason of a cancelled run's trial, and of the run's end
MAX_TRIALS = 100000
MAX_K = 10 ** 9                 # the largest first_k (the reference node's first_trial has the same bound)
FEEDBACK_EVERY_S = 0.1          # block-driven feedback at most this often (a change of phase always)
SUMMARY_WAIT_S = 2.0            # after a trial's end: how long its summary and loop figures are waited for
RESET_RETRY_S = 10.0            # a refused trial reset of the run is asked again for this long
RESET_RETRY_EVERY_S = 0.5
PHASE_CODE = {phase: code for code, phase in enumerate(PHASES)}    # TrialStatus.IDLE .. ABORTED
NAN = math.nan

# the figures of a trial whose controller said nothing (it never armed it): none, nothing computed
# (its status and reason are the verdict's)
NO_SUMMARY = {"x1_0": None, "J": None, "max_e1": None, "rms_e1": None, "max_e2": None, "max_u": None, "tv_u": None,
              "constraint_ok": False, "saturated": 0, "filled_samples": 0}

RESET = "reset"                 # TrialRun.next: call the lifecycle's trial reset
ABORT = "abort"                 # TrialRun.next: end the running trial (TrialLifecycle.cancel)


def goal_refusal(trials, first_k, lifecycle, run) -> str | None:
    """Why a goal (``trials`` from ``first_k``) cannot start now over ``lifecycle`` while ``run``
    (the TrialRun under way, or None) runs; None when it may."""
    if run is not None and not run.finished:
        return f"a run of trials is under way ({run.describe()}): one goal at a time; cancel it first"
    if isinstance(trials, bool) or not isinstance(trials, int) or not 1 <= trials <= MAX_TRIALS:
        return f"trials={trials!r}: a run has 1 to {MAX_TRIALS} trials"
    if isinstance(first_k, bool) or not isinstance(first_k, int) or not -1 <= first_k <= MAX_K:
        return f"first_k={first_k!r}: -1 (the next trial) or a trial index 0 <= k <= {MAX_K}"
    if lifecycle.pending is not None:
        return f"trial {lifecycle.pending.k} is being reset (a pam/trial/reset call): a run starts between trials"
    if lifecycle.status["phase"] == "running":
        return (f"trial {lifecycle.status['k']} is running (started by pam/trial/reset): a run starts between "
                "trials; wait for its end")
    if 0 <= first_k <= lifecycle.k:
        return (f"first_k={first_k}: trial {first_k} ran already here (the next is {lifecycle.k + 1}); the "
                "controller never runs a trial again")
    return None


def reset_refusal(run) -> str | None:
    """Why a pam/trial/reset call is refused while ``run`` (or None) is under way."""
    if run is None or run.finished:
        return None
    return f"refused: a run of trials (pam/run_trials) is under way ({run.describe()}); cancel its goal first"


class TrialFigures:
    """The running figures of one trial from the controller's signals blocks (pam/ilc/signals:
    every computed sample, in order): the latest sample, J = max |eps1| with eps1 = e1 - e1(0) h1
    as pam_core.ilc.trial.make_trace computes it for every controller (e1 = x1 - x1d; e1(0) of
    sample 0's row; (29)), and the smallest barrier margin (the ``margin`` column; NaN without one)."""

    def __init__(self, k: int, dt: float, t_delta: float):
        self.k, self.dt, self.t_delta = int(k), float(dt), float(t_delta)
        self.sample = -1
        self.j = self.margin = NAN
        self._e1_0 = None

    def block(self, cols: dict) -> None:
        """One signals block of this trial: {field: values over its rows}."""
        i = np.asarray(cols["i"], dtype=float)
        if not len(i):
            return
        e1 = np.asarray(cols["x1"], dtype=float) - np.asarray(cols["x1d"], dtype=float)
        if self._e1_0 is None and i[0] == 0:
            self._e1_0 = float(e1[0])
        if self._e1_0 is not None:
            h1, _, _ = shapes(i * self.dt, self.t_delta)
            peak = float(np.max(np.abs(e1 - self._e1_0 * h1)))                  # (29)
            self.j = peak if math.isnan(self.j) else max(self.j, peak)
        if "margin" in cols:
            low = float(np.min(cols["margin"]))
            self.margin = low if math.isnan(self.margin) else min(self.margin, low)
        self.sample = max(self.sample, int(i[-1]))


class ArmFigures:
    """The running figures of an arm's trial: TrialFigures per joint, fed the
    joint's columns of each block; J the largest of the joints', the margin the smallest, the
    sample the one every joint has reached (the arm's J is the worst joint's, as its summary's)."""

    def __init__(self, joints, k: int, dt: float, t_delta: float):
        self.joints = {name: TrialFigures(k, dt, t_delta) for name in joints}

    def block(self, cols: dict) -> None:
        for name, figures in self.joints.items():
            prefix = name + "."
            figures.block({"i": cols["i"], **{f[len(prefix):]: v for f, v in cols.items() if f.startswith(prefix)}})

    def _each(self, what: str) -> list:
        return [getattr(f, what) for f in self.joints.values()]

    @property
    def j(self) -> float:
        values = self._each("j")
        return float("nan") if any(v != v for v in values) else max(values)

    @property
    def margin(self) -> float:
        values = [v for v in self._each("margin") if v == v]
        return min(values) if values else float("nan")

    @property
    def sample(self) -> int:
        return min(self._each("sample"))


class _Trial:
    """One trial of a run: its k, what was heard of it and when its end came."""

    def __init__(self, k: int, figures: TrialFigures):
        self.k, self.figures = k, figures
        self.phase = "idle"
        self.end = self.summary = self.loop = None
        self.ended_s = None


class TrialRun:
    """The run of one goal: ``trials`` trials from ``first_k`` (resolved: a trial index), trials of
    N = ``samples`` samples every ``dt`` s (t_delta of (29)); ``loop_due``: the plant's loop figures
    belong to each trial's entry (realtime, with a plant that publishes them); ``joints``: an arm's
    names, whose signals blocks name every joint's columns ``<joint>.<field>`` (ArmFigures)."""

    def __init__(self, trials: int, first_k: int, samples: int, dt: float, t_delta: float,
                 loop_due: bool = False, joints=()):
        self.trials, self.first_k, self.N = int(trials), int(first_k), int(samples)
        self.dt, self.t_delta, self.loop_due = float(dt), float(t_delta), bool(loop_due)
        self.joints = tuple(joints)
        self.entries = []               # the summary entries of the trials over, in order
        self.trial = None               # the trial under way (_Trial), None between trials
        self.cancel_requested = self.abort_sent = False
        self.finished, self.reason = False, ""
        self._retry_since = self._retry_at = None
        self._loops = []                # (on_time, samples) of the run's trials' loop figures
        self._phase_told = None         # (k, phase) of the last feedback
        self._block_s = self._feedback_s = None
        self._loop_news = False         # loop figures came since the last feedback

    def describe(self) -> str:
        k = self.trial.k if self.trial is not None else None
        at = f"trial {k}, " if k is not None else ""
        return f"{at}{len(self.entries)} of {self.trials} trials done from k={self.first_k}"

    # -- what the shell does next -------------------------------------------------------------------
    def next(self, now_s: float):
        """RESET, ABORT or None: what the shell does now; the run may finish here (``finished``)."""
        if self.finished:
            return None
        tr = self.trial
        if tr is not None and tr.end is None:
            if self.cancel_requested and not self.abort_sent:
                self.abort_sent = True
                return ABORT
            return None
        if tr is not None:
            if not self._trial_over(tr, now_s):
                return None
            self._close(tr)
        if self.finished:
            return None
        if self.cancel_requested:
            return self._finish(CANCELLED)
        if len(self.entries) >= self.trials:
            return self._finish("")
        if self._retry_at is not None and now_s < self._retry_at:
            return None
        return RESET

    def _trial_over(self, tr: _Trial, now_s: float) -> bool:
        heard = tr.summary is not None and (tr.loop is not None or not self.loop_due)
        return heard or now_s - tr.ended_s >= SUMMARY_WAIT_S

    def _close(self, tr: _Trial) -> None:
        """The entry of a trial that is over: the summary (or what the status says of the trial)
        with the one verdict over it and its end, the plant's loop figures when due."""
        entry = dict(tr.summary) if tr.summary is not None else {
            "k": tr.k, **NO_SUMMARY, "x1_0": tr.end.get("x1_0"), "reference": tr.end.get("reference", "")}
        entry.update(trial_verdict(tr.summary, tr.end))
        if self.loop_due:
            entry["loop"] = {key: tr.loop.get(key) for key in SUMMARY_LOOP_KEYS} if tr.loop is not None else None
        self.entries.append(entry)
        self.trial = None
        if entry["status"] == NOT_STORED:
            self._finish(f"trial {tr.k}: {entry.get('reason', '')}; the run stops here")

    def _finish(self, reason: str):
        self.finished, self.reason = True, reason
        return None

    # -- events -----------------------------------------------------------------------------------
    def reset_answered(self, success: bool, message: str, k, now_s: float) -> None:
        """The lifecycle's answer to the run's trial reset (trial ``k`` when it succeeded)."""
        if success:
            self._retry_since = self._retry_at = None
            figures = (ArmFigures(self.joints, k, self.dt, self.t_delta) if self.joints
                       else TrialFigures(k, self.dt, self.t_delta))
            self.trial = _Trial(int(k), figures)
            self.abort_sent = False
            return
        if self._retry_since is None:
            self._retry_since = now_s
        if now_s - self._retry_since >= RESET_RETRY_S:
            self._finish(f"trial reset refused: {message}")
        self._retry_at = now_s + RESET_RETRY_EVERY_S

    def status(self, status: dict, now_s: float) -> None:
        """A trial status the lifecycle published (of any trial: those of the run's count)."""
        tr = self.trial
        if tr is None or status.get("k") != tr.k or tr.end is not None:
            return
        tr.phase = status.get("phase", tr.phase)
        if tr.phase in END_PHASES:
            tr.end, tr.ended_s = status, now_s

    def summary(self, record: dict) -> None:
        """The controller's summary of a trial (pam/trial/summary)."""
        tr = self.trial
        if tr is not None and record.get("k") == tr.k and tr.summary is None:
            tr.summary = record

    def signals(self, k: int, cols: dict, now_s: float) -> None:
        """A block of the controller's signals (pam/ilc/signals) of trial k."""
        tr = self.trial
        if tr is not None and k == tr.k and tr.summary is None:
            tr.figures.block(cols)
            self._block_s = now_s

    def loop(self, record: dict) -> None:
        """The plant's loop figures of a trial (pam/plant/loop)."""
        tr = self.trial
        if tr is not None and record.get("k") == tr.k and tr.loop is None:
            tr.loop = record
            on_time, samples = number(record.get("on_time")), number(record.get("samples"))
            if math.isfinite(on_time) and math.isfinite(samples) and samples > 0:
                self._loops.append((on_time, samples))
                self._loop_news = True

    def cancel(self) -> None:
        """The goal's cancel: the trial under way ends aborted CANCELLED, no trial after it."""
        self.cancel_requested = True

    # -- feedback ----------------------------------------------------------------------------------
    def feedback_due(self, now_s: float) -> bool:
        """A change of phase since the last feedback, or a signals block FEEDBACK_EVERY_S after it."""
        tr = self.trial
        if tr is None or self.finished:
            return False
        if (tr.k, tr.phase) != self._phase_told or self._feedback_s is None or self._loop_news:
            return True
        return (self._block_s is not None and self._block_s > self._feedback_s
                and now_s - self._feedback_s >= FEEDBACK_EVERY_S)

    def feedback(self, now_s: float) -> dict:
        """The RunTrials feedback's fields now (marks it told)."""
        tr = self.trial
        self._phase_told, self._feedback_s, self._loop_news = (tr.k, tr.phase), now_s, False
        j = tr.figures.j
        if tr.summary is not None:
            j = number(tr.summary.get("J"))         # the trial's own figure once its summary came
        weight = sum(n for _, n in self._loops)
        on_time = sum(t * n for t, n in self._loops) / weight if weight else NAN
        return {"k": tr.k, "phase": PHASE_CODE.get(tr.phase, 0), "sample": tr.figures.sample, "samples": self.N,
                "j": j, "margin": tr.figures.margin, "on_time": on_time, "trials_done": len(self.entries)}
