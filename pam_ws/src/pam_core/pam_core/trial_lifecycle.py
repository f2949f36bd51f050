"""The trial lifecycle of the reference node, ROS-free: reference_node is a shell around one
:class:`TrialLifecycle` (it decodes, calls the plant reset, publishes what the object returns).

The rules (docs/interfaces.md, "The trial protocol"; docs/safety.md):

* **phases**: ``idle`` before the first trial; a trial reset advances k (the first one starts trial
  ``first_trial``) and asks the plant to reset (the reset is *pending*: :class:`PendingReset`);
  the plant's answer (x1(0), the stamp of sample 0 and the trial id the plant issued) makes the
  trial ``running`` and its reference is published stamped with that start_ns and trial id; the
  status carries the id too (``trial_id``); the controller's summary of trial k ends it
  ``ended`` (status ok) or ``aborted`` (any other status, with its reason).
* **trial reset answers**: refused while a reset is pending, while the plant's reset service is not
  there, while a plant is refused, and when the next trial's reference leaves the joint's reach
  (``reach``, pam_core.reference.reach: the line names the sample, the quantity, the value and the
  limit; nothing changes, a running trial runs on); otherwise success with ``{"k", "reference"}``
  at once.  A reference of trial ``first_trial`` outside the reach is refused at construction.
* **the graph guard** (``guard``, pam_core.graph_guard): a trial reset is refused while the
  graph the shell saw is not the stack's (the guard's line names the topics and nodes); while a
  trial runs, a publisher on a loop topic that was not there at its reset aborts it at once
  (:meth:`TrialLifecycle.graph_check`, the reason names it); the shell's periodic look
  (:meth:`TrialLifecycle.graph_tick`) reads the loop topics' publisher counts and the full view
  when pam_core.graph_guard.FullViewSchedule says it is due (a count changed, or the bound).
* **superseding reset**: a reset during a running trial aborts it, naming the trial's sample by
  the clock, ``(now - start_ns) // dt`` from -1 to N.
* **a run of trials** (pam_core.trial_run, the action pam/run_trials): :meth:`TrialLifecycle.advance_to`
  makes a run's first trial the next; :meth:`TrialLifecycle.cancel` ends the trial under way
  ``aborted`` with the run's reason (a pending reset dropped).
* **the plant's facts** (:func:`plant_facts`): a plant whose reset answer states another dt is
  refused (that trial aborted, every later reset refused with the reason) until that plant's
  reset service goes away; its u_o and valve range go into the trial status.
* **plant reset failures**: an answer with success=False, a failed call, a record that is not
  strict JSON or lacks start_ns, x1_0 or a trial_id aborts the trial ("plant reset failed: ..."); a bad record
  is also counted as a refusal of kind ``record``; no answer within ``plant_reset_timeout_s``
  (wall time) aborts it ("plant reset timed out").
* **supervision** (:class:`TrialSupervisor`): a trial still without a summary T +
  ``supervision_margin_s`` after its start is aborted ("controller silent: ...").
* **refusals**: a summary the shell's decoder refused is counted (pam_core.refusals.RefusalLog,
  kind ``record``) and logged, never dropped silently.
* **one truth per trial** (:func:`trial_verdict`): a trial is ``ok`` only when the controller's
  summary says ok and the lifecycle ended it ``ended``; where they disagree the stricter verdict
  holds and the record keeps both (``controller_status``/``lifecycle_status`` with their reasons).
  pam_experiment builds each summary.json entry with it (:func:`end_of` finds the lifecycle's end
  among the statuses heard); the lifecycle keeps the same record of its recent trials
  (``verdicts``).  Supervision does not wait for a summary: a summary of a trial the lifecycle
  already aborted (it came after T + margin, or after a trial reset) is logged and recorded
  (``late_summaries``) and leaves the trial aborted.

Every status the node publishes is built by :func:`status_record`.  The clocks are injected:
``clock()`` is the node's clock in ns (the plant's time base: system time, or /clock in lockstep),
``wall()`` monotonic seconds (the plant reset time-out, supervision while the clock stands still).
"""
from __future__ import annotations

import collections
import math
import re
import secrets
import time
from dataclasses import dataclass, field

from pam_core import graph_guard, strict_json
from pam_core.reference.reach import named_trial
from pam_core.refusals import RefusalLog, quiet

PHASES = ("idle", "running", "ended", "aborted")             # of the trial status
PLANT_FACTS = ("dt", "u_o", "valve_v_min", "valve_v_max")   # of the plant's reset answer, when present
STATUS_FACTS = ("u_o", "valve_v_min", "valve_v_max")        # of those, what the trial status carries
DT_TOLERANCE_S = 1e-12
REFUSAL_KINDS = ("record",)
# the statuses of the controller's trial summary (pam/trial/summary, summary.json's "status"): ok, its
# own ends (diverged, aborted) and a trial whose learning could not be stored (not_stored)
NOT_STORED = "not_stored"
SUMMARY_STATUSES = ("ok", "aborted", "diverged", NOT_STORED)
END_PHASES = ("ended", "aborted")                            # the phases that end a trial
VERDICTS_KEPT = 100                                          # the lifecycle's record of its recent trials
NOT_HEARD = "not heard"                                      # end_of: a later trial came, this one's end did not

# -- trial identity: every trial has an identifier the plant issues at its reset (PlantSide.reset),
# TRIAL_ID_LEN lowercase hex characters, carried by the reset answer, the trial status and the
# reference ("trial_id") and by every valve command (its header.frame_id, the same characters; of
# one length, so that the valve command's wire layout is the same for every trial)
TRIAL_ID_LEN = 16
NO_TRIAL = "0" * TRIAL_ID_LEN           # never issued: what a message built before any trial carries
_TRIAL_ID = re.compile(f"[0-9a-f]{{{TRIAL_ID_LEN}}}")


def new_trial_id() -> str:
    """A fresh trial identifier (TRIAL_ID_LEN hex characters from ``secrets``), never NO_TRIAL."""
    while True:
        trial_id = secrets.token_hex(TRIAL_ID_LEN // 2)
        if trial_id != NO_TRIAL:
            return trial_id


def is_trial_id(value) -> bool:
    """Whether ``value`` is a trial identifier as the plant issues them (NO_TRIAL is not)."""
    return isinstance(value, str) and value != NO_TRIAL and _TRIAL_ID.fullmatch(value) is not None


def _word(v) -> str | None:
    """A status word of a record, as a short string (None stays None)."""
    return None if v is None else str(v)[:40]


def trial_verdict(summary: dict | None, end: dict | None) -> dict:
    """The one verdict on a trial from the controller's ``summary`` (its record: ``status``,
    ``reason``; None when none came) and the lifecycle's ``end`` (the trial status that ended it:
    ``phase`` ended or aborted, ``reason``; None when it was not heard).  The rule: ``ok`` only when
    the summary says ok and the lifecycle ``ended`` the trial; a summary that is not ok holds as it
    is (its own status and reason: the lifecycle's abort then follows from it); an ok summary of a
    trial the lifecycle aborted, or whose end was not heard, is ``aborted`` with the lifecycle's
    reason; with no summary the trial is ``aborted``.  Returns ``status``, ``reason`` and both
    sides: ``controller_status``, ``controller_reason``, ``lifecycle_status``, ``lifecycle_reason``
    (None where that side said nothing)."""
    c_status = _word(summary.get("status")) if summary is not None else None
    c_reason = str(summary.get("reason") or "") if summary is not None else "no summary of this trial"
    l_status = _word(end.get("phase")) if end is not None else None
    l_reason = str(end.get("reason") or "") if end is not None else "no end of this trial heard"
    if c_status is not None and c_status != "ok":
        status, reason = c_status, c_reason
    elif c_status is None:
        status, reason = "aborted", f"controller: no summary of this trial; lifecycle: {l_status}: {l_reason}"
    elif l_status == "ended":
        status, reason = "ok", c_reason
    elif l_status is None or l_status == "aborted":
        status, reason = "aborted", f"lifecycle: {l_reason}"
    else:
        status, reason = "aborted", f"lifecycle: phase {l_status!r} is not the end of a trial"
    return {"status": status, "reason": reason, "controller_status": c_status, "controller_reason": c_reason,
            "lifecycle_status": l_status, "lifecycle_reason": l_reason}


def end_of(statuses, k: int):
    """The lifecycle's end of trial k among the trial statuses heard, in order: the last status of
    k whose phase ends a trial (END_PHASES); NOT_HEARD when a status of a later trial came without
    one; None while neither (the end may still come)."""
    end, later = None, False
    for s in statuses:
        sk = s.get("k")
        if sk == k and s.get("phase") in END_PHASES:
            end = s
        elif isinstance(sk, int) and not isinstance(sk, bool) and sk > k:
            later = True
    if end is not None:
        return end
    return NOT_HEARD if later else None


def status_record(k: int, phase: str, reason: str = "", start_ns: int = 0, T: float = 0.0,
                  dt: float = 0.0, reference: str = "", x1_0: float | None = None, facts=None,
                  trial_id: str = "") -> dict:
    """The trial status (pam/trial/status): k, phase, reason, start_ns, T, dt, reference, x1_0,
    trial_id (the plant's, "" before the plant answered), then the plant's facts of STATUS_FACTS
    that ``facts`` holds."""
    if phase not in PHASES:
        raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
    record = {"k": int(k), "phase": phase, "reason": reason, "start_ns": int(start_ns), "T": float(T),
              "dt": float(dt), "reference": reference, "x1_0": x1_0, "trial_id": trial_id}
    record.update((name, facts[name]) for name in STATUS_FACTS if facts and name in facts)
    return record


def plant_facts(answer: dict, dt: float) -> tuple[dict, str | None]:
    """(facts, refusal) from the plant's reset answer: ``facts`` holds those of PLANT_FACTS the
    plant stated (a plant that states none is taken as it is); ``refusal`` is the reason to refuse
    the trial when the plant's dt disagrees with the reference's ``dt``, else None."""
    facts = {}
    for name in PLANT_FACTS:
        if answer.get(name) is not None:
            try:
                facts[name] = float(answer[name])
            except (TypeError, ValueError):
                return facts, f"the plant's reset answer has {name}={answer[name]!r}, not a number"
            if not math.isfinite(facts[name]):
                return facts, f"the plant's reset answer has {name}={answer[name]!r}, not finite"
    if "dt" in facts and facts["dt"] <= 0.0:
        return facts, f"the plant's reset answer has dt={facts['dt']:g} s, not a period"
    if "dt" in facts and abs(facts["dt"] - dt) > DT_TOLERANCE_S:
        return facts, (f"the plant runs dt={facts['dt']:g} s ({1.0 / facts['dt']:g} Hz) but the trials have "
                       f"dt={dt:g} s ({1.0 / dt:g} Hz): start the plant with rate_hz={1.0 / dt:g}")
    if "valve_v_min" in facts and "valve_v_max" in facts and not facts["valve_v_min"] < facts["valve_v_max"]:
        return facts, f"the plant's valve range [{facts['valve_v_min']:g}, {facts['valve_v_max']:g}] V is empty"
    return facts, None


ARM_FACTS = ("x1_0", "u_o", "valve_v_min", "valve_v_max")     # per joint, in an arm's reset answer


def arm_plant_facts(answer: dict, dt: float, joints) -> tuple[dict, str | None]:
    """(facts, refusal) from an arm's reset answer (pam_hardware.plant_side's: ``joints``, and per
    joint ``x1_0`` and the plant's facts): ``facts`` {name: [a number per joint]} of ARM_FACTS;
    ``refusal`` the reason to refuse the trial (its joints are not ``joints``, a fact missing, not
    a number per joint or not finite, a joint's valve range empty, the arm's dt not the trials'),
    naming the joint, else None."""
    joints = list(joints)
    if answer.get("joints") != joints:
        return {}, f"the plant's reset answer has joints={answer.get('joints')!r}; the trials run {joints}"
    facts = {}
    for name in ARM_FACTS:
        values = answer.get(name)
        if not isinstance(values, list) or len(values) != len(joints):
            return facts, f"the plant's reset answer has {name}={values!r}, not a number per joint ({len(joints)})"
        for j, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                return facts, f"the plant's reset answer has {name}={v!r} for joint {j} ({joints[j]}), not a finite number"
        facts[name] = [float(v) for v in values]
    for j, (lo, hi) in enumerate(zip(facts["valve_v_min"], facts["valve_v_max"])):
        if not lo < hi:
            return facts, f"the plant's reset answer has joint {j} ({joints[j]})'s valve range [{lo:g}, {hi:g}] V empty"
    _, refusal = plant_facts({"dt": answer.get("dt")}, dt)
    return facts, refusal


class TrialSupervisor:
    """Watches one trial at a time: ``start`` it, ``check`` it periodically, ``stop`` it when the
    controller's summary ends it.  ``check`` returns the reason once, when the trial has outlived
    ``T + margin_s`` without being stopped.  The trial's age runs on the node's clock (/clock in
    lockstep, wall time in realtime); while that clock stands still (in lockstep the plant steps
    only on commands, so a dead controller stops /clock too) it runs on wall time, so a dead
    controller is found in either mode."""

    def __init__(self, T: float, margin_s: float):
        if not (T > 0.0 and margin_s > 0.0):
            raise ValueError(f"T={T} s and margin_s={margin_s} s must both be > 0")
        self.T, self.margin_s = float(T), float(margin_s)
        self.k = None
        self.age_s = 0.0
        self._last = None          # (clock_ns, wall_s) of the previous observation

    @property
    def limit_s(self) -> float:
        return self.T + self.margin_s

    def start(self, k: int, clock_ns: int, wall_s: float) -> None:
        self.k, self.age_s, self._last = int(k), 0.0, (int(clock_ns), float(wall_s))

    def stop(self) -> None:
        self.k, self._last = None, None

    def observe(self, clock_ns: int, wall_s: float) -> float:
        """Advance the trial's age to now: by the clock when it moved forward, else by wall time."""
        if self._last is not None:
            d_clock = (int(clock_ns) - self._last[0]) * 1e-9
            d_wall = float(wall_s) - self._last[1]
            self.age_s += d_clock if d_clock > 0.0 else max(d_wall, 0.0)
        self._last = (int(clock_ns), float(wall_s))
        return self.age_s

    def check(self, clock_ns: int, wall_s: float) -> str | None:
        """None while the trial may still be running; the reason (once) when it outlived T + margin."""
        if self.k is None:
            return None
        age = self.observe(clock_ns, wall_s)
        if age <= self.limit_s:
            return None
        k = self.k
        self.stop()
        return (f"controller silent: no summary of trial {k} {age:.1f} s after its start "
                f"(T = {self.T:g} s + supervision margin {self.margin_s:g} s)")


@dataclass(frozen=True)
class PendingReset:
    """A trial reset waiting for the plant's answer: trial ``k``, its reference samples, the
    shell's encoding of them (published once the trial starts) and the wall time of the request."""
    k: int
    reference: object               # pam_core.reference.trajectories.ReferenceSamples
    message: object
    requested_s: float


@dataclass
class Step:
    """What the shell does after one event, in this order: publish ``reference`` (the encoded
    reference) stamped with ``start_ns`` and ``trial_id``, publish each of ``statuses``, call the plant reset for
    trial ``reset_plant`` (its k), answer the trial reset with ``answer`` = (success, message)."""
    statuses: list = field(default_factory=list)
    reference: object = None
    start_ns: int = 0
    trial_id: str = ""
    reset_plant: int | None = None
    answer: tuple | None = None
    facts: dict | None = None       # an arm's: the plant's facts per joint (arm_plant_facts), for its reference


class TrialLifecycle:
    """The trials of one reference node over ``trajectories`` (a pam_core.reference.trajectories
    TrajectorySet; a set that cannot sample trial ``first_trial`` is refused here).
    ``plant_service``: the plant reset service's name (for the answers);
    ``encode_reference(k, samples)``: the shell's message of a trial's reference;
    ``reach``: a pam_core.reference.reach.Reach every trial's reference must stay inside (None: unchecked);
    ``guard``: the pam_core.graph_guard.Expected graph a trial starts in (None: unchecked);
    ``log(level, text)``, level "info" | "warning" | "error";
    ``joints``: an arm's joint names (``trajectories`` and ``reach`` then pam_core.reference.arm_references'
    ArmReferences and ArmReach): the plant's reset answer is an arm's, its facts checked per joint
    (arm_plant_facts) and handed to the shell in the Step that starts the trial (``facts``, for the
    arm's reference); the status then carries no x1_0 nor plant facts (one value each).  () is one joint."""

    def __init__(self, trajectories, T: float, dt: float, first_trial: int, supervision_margin_s: float, *,
                 plant_service: str, encode_reference=lambda k, samples: samples, clock=time.time_ns,
                 wall=time.monotonic, log=quiet, reach=None, guard=None, joints=()):
        self.joints = tuple(joints)
        first = trajectories.samples(first_trial, T, dt)    # refuses a bad set now
        if reach is not None:
            reach.validate()
            why = reach.refusal(first, named_trial(trajectories, first_trial))
            if why is not None:
                raise ValueError(why)
        self.reach = reach
        self.trajectories, self.T, self.dt = trajectories, float(T), float(dt)
        self.dt_ns = int(round(self.dt * 1e9))
        self.N = int(round(self.T / self.dt))
        self.plant_service, self.encode_reference = plant_service, encode_reference
        self.clock, self.wall, self.log = clock, wall, log
        self.k = int(first_trial) - 1
        self.status = status_record(self.k, "idle", T=self.T, dt=self.dt)
        self.pending: PendingReset | None = None
        self.supervisor = TrialSupervisor(self.T, supervision_margin_s)
        self.supervised_aborts = 0
        self.plant_refusal = None       # why the plant's last reset answer was refused, if it was
        self.verdicts = collections.OrderedDict()     # k -> trial_verdict of its end, the recent trials
        self.late_summaries = 0         # summaries of trials already aborted for want of one
        self.refusals = RefusalLog(REFUSAL_KINDS, log, clock=lambda: int(self.wall() * 1e9))
        self.guard = guard
        self.graph_at_reset = None      # the GraphView the running trial was reset in
        self.graph_views = graph_guard.FullViewSchedule()     # when the check while it runs reads the full view
        self.graph_problem = None       # the guard's last line (a refused reset, an aborted trial), or None
        self.graph_refusals = self.graph_aborts = 0

    @property
    def phase(self) -> str:
        """The status phase, or "resetting" while the plant reset is pending."""
        return "resetting" if self.pending is not None else self.status["phase"]

    def _status(self, k: int, phase: str, reason: str = "", **fields) -> dict:
        self.status = status_record(k, phase, reason, T=self.T, dt=self.dt, **fields)
        if phase in END_PHASES:
            self._record_verdict(k, None, self.status)
        return self.status

    def _record_verdict(self, k: int, summary: dict | None, end: dict) -> None:
        """Trial k's verdict (trial_verdict) into the record of the recent trials."""
        self.verdicts[k] = trial_verdict(summary, end)
        self.verdicts.move_to_end(k)
        while len(self.verdicts) > VERDICTS_KEPT:
            self.verdicts.popitem(last=False)

    def _end(self, phase: str, reason: str = "") -> dict:
        """The current trial's status with a new phase and reason (the rest of it kept)."""
        s = self.status
        return self._status(s["k"], phase, reason, start_ns=s["start_ns"], reference=s["reference"],
                            x1_0=s["x1_0"], facts=s, trial_id=s["trial_id"])

    def sample_now(self) -> int:
        """The running trial's sample by the clock: (now - start_ns) // dt, from -1 to N."""
        elapsed = int(self.clock()) - int(self.status["start_ns"])
        return max(-1, min(self.N, elapsed // self.dt_ns))

    # -- events ------------------------------------------------------------------------------
    def trial_reset(self, plant_ready: bool, graph=None) -> Step:
        """A trial reset request; ``plant_ready``: the plant's reset service is there; ``graph``:
        the pam_core.graph_guard.GraphView the shell reads now (judged when there is a ``guard``)."""
        if self.pending is not None:
            return Step(answer=(False, f"trial {self.pending.k} is still being reset; try again"))
        if not plant_ready:
            return Step(answer=(False, f"plant reset service {self.plant_service} is not available"))
        if self.plant_refusal is not None:
            return Step(answer=(False, f"trial refused: {self.plant_refusal}"))
        if self.guard is not None and (why := self._graph_refusal(graph)):
            return Step(answer=(False, f"trial refused: {why}"))
        k = self.k + 1
        ref = self.trajectories.samples(k, self.T, self.dt)
        if self.reach is not None and (why := self.reach.refusal(ref, named_trial(self.trajectories, k))):
            self.log("error", f"trial {k} refused: {why}")
            return Step(answer=(False, f"trial refused: {why}"))
        step = Step(reset_plant=k)
        if self.status["phase"] == "running":
            self.supervisor.stop()
            i = self.sample_now()
            if i >= self.N:
                reason = "superseded by a trial reset after its last sample, before the controller's summary"
            else:
                reason = f"superseded by a trial reset at sample {i}/{self.N}"
            step.statuses.append(self._end("aborted", reason))
        self.pending = PendingReset(k, ref, self.encode_reference(k, ref), self.wall())
        self.graph_at_reset = graph
        if graph is not None:
            self.graph_views.viewed(graph, self.wall())
        step.answer = (True, strict_json.dumps({"k": k, "reference": ref.name}))
        return step

    def advance_to(self, k: int) -> None:
        """The next trial reset starts trial ``k`` (a run's first trial: pam_core.trial_run);
        ValueError unless it is after every trial of this lifecycle and none is running or pending."""
        if self.pending is not None or self.status["phase"] == "running" or not int(k) > self.k:
            raise ValueError(f"trial {k} cannot be next: the lifecycle is at trial {self.k} ({self.phase})")
        self.k = int(k) - 1

    def cancel(self, reason: str) -> Step:
        """End the trial under way with ``reason`` (a cancelled run): a running trial ends
        ``aborted``; a pending reset is dropped and its trial ends ``aborted`` (the plant's answer,
        when it comes, is ignored); between trials nothing changes."""
        if self.pending is not None:
            self.k, self.pending = self.pending.k, None
            self.log("info", f"trial {self.k} aborted while being reset: {reason}")
            return Step([self._status(self.k, "aborted", reason)])
        if self.status["phase"] != "running":
            return Step()
        self.supervisor.stop()
        self.log("info", f"trial {self.status['k']} aborted at sample {self.sample_now()}/{self.N}: {reason}")
        return Step([self._end("aborted", reason)])

    def _graph_refusal(self, graph) -> str | None:
        """The guard's line on the graph at a reset (None: it is the stack's); a refusal is counted,
        and logged unless it repeats the previous one (a caller asking again while a node is gone)."""
        why = graph_guard.refusal(graph, self.guard) if graph is not None else "graph not read"
        previous, self.graph_problem = self.graph_problem, why
        if why is not None:
            self.graph_refusals += 1
            if why != previous:
                self.log("error", f"trial {self.k + 1} refused: {why}")
        return why

    def _guarding(self) -> bool:
        """A trial runs under the guard (it was reset in a graph the guard read)."""
        return self.guard is not None and self.status["phase"] == "running" and self.graph_at_reset is not None

    def graph_tick(self, read_counts, read_view) -> Step:
        """The shell's periodic look at the graph while a trial runs: ``read_counts()`` (the loop
        topics' publisher counts, topic -> count) each time, ``read_view()`` (the full GraphView of
        the loop topics' publishers) when ``graph_views`` says it is due, judged by
        :meth:`graph_check`.  Nothing is read while no trial runs under the guard."""
        if not self._guarding() or not self.graph_views.due(read_counts(), self.wall()):
            return Step()
        return self.graph_check(read_view())

    def graph_check(self, graph) -> Step:
        """The full view of the graph while a trial runs: a publisher on a loop topic that was not
        there at the trial's reset aborts it at once, the reason naming it."""
        if not self._guarding():
            return Step()
        self.graph_views.viewed(graph, self.wall())
        why = graph_guard.appeared(self.graph_at_reset, graph)
        if why is None:
            return Step()
        self.supervisor.stop()
        self.graph_problem = why
        self.graph_aborts += 1
        self.log("error", f"trial {self.status['k']} aborted: {why}")
        return Step([self._end("aborted", why)])

    def plant_reset_answered(self, k: int, answer) -> Step:
        """The plant's answer to the reset of trial k: its decoded record (a dict), or the
        exception that stands for a failure (the call failed, success=False with its message as
        the exception's text, or a record refused by its decoder, whose ``kind`` is counted)."""
        if self.pending is None or self.pending.k != k:
            return Step()           # timed out meanwhile
        pending, self.pending = self.pending, None
        self.k = k
        name = pending.reference.name
        start = self._start_of(answer)
        if isinstance(start, Exception):    # the plant's answer is outside this process: report, don't crash
            return Step([self._status(k, "aborted", f"plant reset failed: {start}", reference=name)])
        if self.joints:
            facts, refusal = arm_plant_facts(answer, self.dt, self.joints)
        else:
            facts, refusal = plant_facts(answer, self.dt)
        if refusal is not None:
            self.plant_refusal = refusal
            self.log("error", f"trial {k} refused: {refusal}")
            return Step([self._status(k, "aborted", f"trial refused: {refusal}", reference=name)])
        start_ns, x1_0, trial_id = start
        arm = bool(self.joints)
        status = self._status(k, "running", start_ns=start_ns, reference=name, x1_0=None if arm else x1_0,
                              facts=None if arm else facts, trial_id=trial_id)
        self.supervisor.start(k, self.clock(), self.wall())
        at = ", ".join(f"{v:.6f}" for v in x1_0) if arm else f"{x1_0:.6f}"
        self.log("info", f"trial {k} running: {name}, x1(0) = {at} rad, trial id {trial_id}")
        return Step([status], reference=pending.message, start_ns=start_ns, trial_id=trial_id,
                    facts=facts if arm else None)

    def _start_of(self, answer):
        """(start_ns, x1_0, trial_id) of the plant's answer, or the exception that says why there
        are none (a record refused by its decoder or without those fields is counted as refused)."""
        if isinstance(answer, Exception):
            if getattr(answer, "kind", None) is not None:
                self.refusals.refuse("plant reset answer", answer.kind, str(answer))
            return answer
        try:
            start_ns = int(answer["start_ns"])
            x1_0 = [float(v) for v in answer["x1_0"]] if self.joints else float(answer["x1_0"])
            trial_id = answer["trial_id"]
            if not is_trial_id(trial_id):
                raise ValueError(f"trial_id {trial_id!r} is not {TRIAL_ID_LEN} lowercase hex characters")
            return start_ns, x1_0, trial_id
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            self.refusals.refuse("plant reset answer", "record", f"{type(exc).__name__}: {exc}")
            return exc

    def summary(self, record: dict) -> Step:
        """The controller's summary: of the running trial k, it ends the trial; of a trial already
        aborted for want of one, it is recorded beside that end (the trial stays aborted)."""
        if record.get("k") != self.k or self.status["phase"] != "running":
            self._late_summary(record)
            return Step()
        self.supervisor.stop()
        if record.get("status") == "ok":
            step = Step([self._end("ended")])
        else:
            step = Step([self._end("aborted", f"{record.get('status')}: {record.get('reason', '')}")])
        self._record_verdict(self.status["k"], record, self.status)
        return step

    def _late_summary(self, record: dict) -> None:
        """A summary of a trial this lifecycle ended without one: its verdict with both sides."""
        verdict = self.verdicts.get(record.get("k"))
        if verdict is None or verdict["controller_status"] is not None:
            return                                  # not a trial of this lifecycle, or settled already
        k = record["k"]
        end = {"phase": verdict["lifecycle_status"], "reason": verdict["lifecycle_reason"]}
        self._record_verdict(k, record, end)
        self.late_summaries += 1
        self.log("warning", f"trial {k}: the controller's summary ({_word(record.get('status'))}) came after the "
                            f"trial was {end['phase']} ({end['reason']}): it stays {self.verdicts[k]['status']}")

    def refuse(self, what: str, kind: str, reason: str) -> None:
        """An input the shell's decoder refused (e.g. a summary with an oversize text)."""
        self.refusals.refuse(what, kind, reason)

    def tick(self, plant_ready: bool, plant_reset_timeout_s: float, supervision_margin_s: float) -> Step:
        """The periodic check (wall time): supervision of the running trial, a refused plant
        forgotten once its reset service is gone, the plant reset time-out."""
        step = Step()
        reason = self._supervise(supervision_margin_s)
        if reason is not None:
            step.statuses.append(self._end("aborted", reason))
        if self.plant_refusal is not None and not plant_ready:
            self.plant_refusal = None   # that plant is gone; the next one's answer is judged afresh
        if self.pending is not None and self.wall() - self.pending.requested_s > plant_reset_timeout_s:
            self.k, self.pending = self.pending.k, None
            step.statuses.append(self._status(self.k, "aborted", "plant reset timed out"))
        return step

    def _supervise(self, margin_s: float) -> str | None:
        """The reason to abort the running trial once it outlived T + margin without a summary."""
        if self.status["phase"] != "running" or self.supervisor.k != self.status["k"]:
            return None
        self.supervisor.margin_s = float(margin_s)      # settable while running
        reason = self.supervisor.check(self.clock(), self.wall())
        if reason is not None:
            self.supervised_aborts += 1
            self.log("error", f"trial {self.status['k']} aborted: {reason}")
        return reason

    # -- /diagnostics ------------------------------------------------------------------------
    def diagnostic_values(self) -> dict:
        """Trial phase and k, progress (by the clock), supervision (the refusals: ``refusals``)."""
        s = self.status
        values = {"phase": s["phase"], "k": s["k"], "reason": s["reason"] or "none",
                  "reference": s.get("reference") or "none",
                  "sample": self.sample_now() if s["phase"] == "running" else None, "N": self.N,
                  "plant_reset_pending": self.pending is not None}
        values["supervised_aborts"] = self.supervised_aborts
        values["late_summaries"] = self.late_summaries
        values["trial_age_s"] = self.supervisor.age_s if self.supervisor.k is not None else None
        if self.guard is not None:
            values.update(graph=self.graph_problem or "as expected", graph_refusals=self.graph_refusals,
                          graph_aborts=self.graph_aborts)
        return values

    def problems(self) -> list:
        """(level, text), level "error" | "warning": a refused plant, a graph the guard refused, an
        aborted trial (a silent controller and a new publisher are errors)."""
        problems = []
        if self.plant_refusal is not None:
            problems.append(("error", f"trials refused: {self.plant_refusal}"))
        s = self.status
        if self.graph_problem is not None and self.graph_problem != s["reason"]:
            problems.append(("error", f"trial reset refused: {self.graph_problem}"))
        if s["phase"] == "aborted":
            severe = s["reason"].startswith(("controller silent", graph_guard.APPEARED))
            problems.append(("error" if severe else "warning", f"trial {s['k']} aborted: {s['reason']}"))
        return problems
