"""Every controller-side duty of the topic contract, written once, over the TrialRunner (no ROS).

ilc_node (pam_ilc) is the ROS shell around one :class:`ControllerSide`: it declares the
parameters, decodes the messages, calls the methods below, and publishes what they return (an
:class:`Output`).  Everything between a measured state and the valve command is
pam_core.ilc.trial_runner.TrialRunner, the very object pam_offline.runner.run_trial drives; the
duties around it:

* **the store of what was learned** (pam_core.ilc.weights_store): on start the side becomes the
  one owner of ``weights_dir`` (its lock, released by :meth:`ControllerSide.close`, which
  :meth:`ControllerSide.shutdown` calls, or by the process's end; a directory another owner holds
  stops the start, naming the holder), then the newest weights in it are loaded and learning
  resumes at the next trial; ``fresh_start`` begins a new
  run, refused on a directory holding weights unless ``archive_weights`` moves them aside; a
  corrupt or mismatched file stops the start (ValueError).  At each trial's end the memory is saved.
  A trial whose learning could not be stored (``durable.WriteFailed`` naming the file: a full disk, an
  I/O error; or a ``WeightsError``) is not ok: its status is ``not_stored``, its reason ``weights not
  stored: <why>``, its summary goes out without ``weights``, no next trial is requested, and the
  controller goes back to the memory the store holds (the last trial stored, or none): what a
  restart loads, so the lost trial is run again and nothing unrecorded ever teaches a later one.
* **arming**: a trial runs once its status says ``running`` and its reference is here; a trial
  finished here (the done set) or already learned (k below the next trial, a restart while its
  status is latched) is never armed again.  The trial's shared facts (dt, T, samples, u_o, valve
  range: pam_core.ilc.safety.trial_facts_mismatch) are checked first: a mismatch is refused
  (``reference_grid``) and the trial ends aborted with the reason, never begun.
* **stamp -> sample index**: i = round((stamp - start) / dt); sample 0 is the first state at or
  after the trial's start stamp (the plant holds the start pose from the reset on); a stamp older
  than the last answered one is refused (``stamp_backwards``); a state answered already (a re-sent
  state) is answered again with the same command; a state before the start is ignored.
* **late join**: a controller that comes up while a trial runs (its status latched before this
  object existed) takes it over only at the held start pose (pam_core.ilc.safety.late_join_refusal),
  else the trial ends aborted.
* **the trial identity**: a trial is armed only when its running status and its reference carry
  the same ``trial_id`` (the plant's, issued at the trial's reset); the armed trial's id is the one
  its valve commands carry (:attr:`ControllerSide.trial_id`).  A status or reference of the running
  trial's k with another id is refused (``foreign_trial``) and changes nothing.  The node takes
  them only from the stack's reference node (:func:`source_refusal`, ``foreign_source``).
* **the status rules**: a running status of another trial supersedes the running one (aborted,
  "superseded by trial k") once that trial's reference of the same id is here (a status alone, a
  stray's, ends nothing); an ended or aborted status of the running trial (its k and id: a trial
  reset during it) ends it now, before the plant's reset pose is taken for a sample of it.
* **the stale-sensor watchdog** (pam_core.ilc.safety.SensorWatchdog) on a monotonic clock.
* **refusals**: one pam_core.refusals.RefusalLog for the object's own refusals and the node's
  decode refusals (joint states, references, trial statuses its decoder refused).
* **observability**: every computed sample's signals in blocks of ``signals_block`` samples, a
  decimated live record every ``state_every`` samples, the running smallest barrier margin over
  the blocks sent and the samples since, the loop figures of pam_core.ilc.controller_loop.
* **the trial's end**: the summary entry (TrialRunner's, with the loop figures), counters by
  status (``SUMMARY_STATUSES``), the collector paused for the trial (``gc``: disabled at arming,
  enabled and run at the end), and whether to request the next trial (``auto_advance`` up to
  ``last_trial``, never after a ``not_stored`` trial).

``engine`` picks the object a trial runs on: None, TrialRunner (the exact path, each law's own
code); or a module-like object whose ``lone_runner(ctrl, valves, spec, limits, frozen_limit)`` (and,
for an arm, ``arm_runner(names, ctrls, valves, spec, limits, frozen_limit)``) builds a runner of the
same interface, e.g. pam_offline.compiled_step (the ILC node's ``engine=compiled``: one compiled
call per period for every joint); it refuses a law it does not run (ValueError, one line).

``settings`` is a mapping read when a value is used (the node's parameters that may change at
runtime: ``sensor_timeout_s``, ``auto_advance``, ``last_trial``); ``clock()`` is monotonic s (the
watchdog, the loop window of /diagnostics, log throttling), ``perf()`` perf-counter ns (the loop
figures of each trial).
"""
from __future__ import annotations

import collections
import gc as _gc
import time
from dataclasses import dataclass

import numpy as np

from pam_core import sections
from pam_core.actuation import ValveLimits, ValveStage
from pam_core.ilc.controller_loop import ControllerLoopFigures
from pam_core.ilc.controllers import REGISTRY, TrialSpec, make_controller
from pam_core.ilc.safety import SensorWatchdog, StateLimits, late_join_refusal, trial_facts_mismatch
from pam_core.ilc.trial import trial_size_check
from pam_core.ilc.trial_runner import TrialRunner
from pam_core.ilc.weights_store import WeightsError, WeightsInUse, WeightStore, expected_shapes
from pam_core.loop_stats import LoopStats
from pam_core.refusals import RefusalLog, quiet
from pam_core.trial_lifecycle import NOT_STORED, SUMMARY_STATUSES   # the one vocabulary of a summary's status
from pam_core.trial_lifecycle import is_trial_id

STATUS_FIELDS = ("k", "phase")              # what a trial status needs to be read at all
RUNNING_FIELDS = ("start_ns", "T", "dt")     # and a running one, to be armed
REFERENCE_NODE = "reference_node"            # the node whose statuses and references the controller takes
UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"         # rmw's name of an endpoint whose node is not discovered yet


def source_refusal(publishers, namespace: str):
    """Why a status or reference cannot come from the stack's reference node (``namespace`` +
    REFERENCE_NODE), given the (node_name, node_namespace) of the topic's publishers; None when it
    may (the reference node is among them, or the graph does not tell yet: none listed, or one
    whose node is not discovered yet, is taken by the trial rules alone)."""
    publishers = list(publishers)
    if not publishers or any(name == UNKNOWN_NODE for name, _ in publishers):
        return None
    if (REFERENCE_NODE, namespace) in publishers:
        return None
    found = ", ".join(f"{ns.rstrip('/')}/{name}" for name, ns in publishers)
    return f"not from the stack's reference node {namespace.rstrip('/')}/{REFERENCE_NODE} (publishers: {found})"


RUNNING_KEPT = 8           # trials whose running status is kept while their reference may still come


@dataclass(frozen=True)
class ControllerConfig:
    """The fixed facts of a controller side, read from the ILC node's parameter values (the same
    names: ``controller``, ``rate_hz``, ``T``, ``t_delta``, ``b_eps``, ``u_o``, ``delta_u``, the
    valve range and slew limit, the state limits, ``frozen_sensor_s``, the weights policy,
    ``state_every``, ``signals_block`` and the controller's gains ``<controller>.<name>``)."""

    controller: str
    gains: dict
    spec: TrialSpec
    u_o: float
    delta_u: float
    valve_limits: ValveLimits
    state_limits: StateLimits
    frozen_sensor_s: float
    weights_dir: str
    fresh_start: bool
    archive_weights: bool
    state_every: int
    signals_block: int

    @classmethod
    def from_values(cls, v) -> ControllerConfig:
        """The config of the values ``v`` (a mapping of parameter names), checked across them:
        ValueError unless the valve range is ordered and holds u_o, a trial fits the memory budget
        (pam_core.ilc.trial.trial_size_check) and the trial spec holds (TrialSpec: t_delta in
        (0, T), b_eps > 0)."""
        if not v["valve_v_min"] < v["valve_v_max"]:
            raise ValueError(f"valve_v_min={v['valve_v_min']} must be below valve_v_max={v['valve_v_max']}")
        if not v["valve_v_min"] <= v["u_o"] <= v["valve_v_max"]:
            raise ValueError(f"u_o={v['u_o']} outside the valve range [{v['valve_v_min']}, {v['valve_v_max']}]")
        name = v["controller"]
        dt = 1.0 / v["rate_hz"]
        gains = {s.name: v[f"{name}.{s.name}"] for s in REGISTRY[name].PARAMS if f"{name}.{s.name}" in v}
        trial_size_check(v["T"], dt, name, gains)      # before the spec allocates the trial's time grid
        return cls(name, gains, sections.trial_spec(v), v["u_o"], v["delta_u"], sections.valve_limits(v),
                   sections.state_limits(v), v["frozen_sensor_s"],
                   v["weights_dir"], v["fresh_start"], v["archive_weights"], v["state_every"], v["signals_block"])


@dataclass
class Finished:
    """A trial that ended here: what the node publishes (trace ``columns``, summary ``entry``,
    the last block of signals) and whether it asks for the next trial."""

    k: int
    status: str
    reason: str
    J: float
    columns: dict
    entry: dict
    signals: np.ndarray
    request_next: bool


@dataclass
class Output:
    """Something the node publishes, in this order: a block of pam/ilc/signals rows of trial ``k``
    (``field_names`` columns), a live pam/ilc/state record (stamp, row), a trial that ended.
    Every method that takes an input returns a tuple of them, in the order to publish (a status
    may end the running trial and arm one whose facts do not match, which ends it too)."""

    k: int | None = None
    signals: np.ndarray | None = None
    state: tuple | None = None
    finished: Finished | None = None


class _LiveTrial:
    """What the controller side keeps of the running trial (the rest is the TrialRunner's)."""

    __slots__ = ("k", "trial_id", "start", "last_stamp", "last_cmd", "watchdog", "margin_min", "joined_late",
                 "x1_0_announced")

    def __init__(self, k, trial_id, start, watchdog, joined_late, x1_0_announced):
        self.k, self.trial_id, self.start, self.watchdog = k, trial_id, start, watchdog
        self.last_stamp = self.last_cmd = None
        self.margin_min = float("inf")
        self.joined_late, self.x1_0_announced = joined_late, x1_0_announced


class ControllerSide:
    """See the module docstring.  ``log(level, text)``; ``bad_kinds``: the refusal kinds counted
    from 0; ``collector``: what pauses the garbage collector (``disable``, ``enable``, ``collect``)."""

    def __init__(self, config: ControllerConfig, settings, log=quiet, clock=time.monotonic,
                 perf=time.perf_counter_ns, bad_kinds=(), collector=_gc, engine=None):
        self.config, self.settings, self.log, self.clock, self.perf = config, settings, log, clock, perf
        self.collector, self.engine = collector, engine
        self.name, self.spec = config.controller, config.spec
        self.dt = self.spec.dt
        self.dt_ns = int(round(self.dt * 1e9))
        self.N = self.spec.samples - 1
        self.ctrl, self.valves, self.runner = self._build_runner()
        self.refusals = RefusalLog(bad_kinds, log, clock=lambda: round(self.clock() * 1e9))
        self.next_k = 0
        self.resumed_from = self.archived_to = None
        self.stored = None              # (k, memory) of the newest trial in the store: what a restart loads
        self.store = self._open_store()
        self.status = None
        self.running = {}               # k -> its newest running status (RUNNING_KEPT trials: a stray's hides none)
        self.references = {}            # k -> (trial id, ReferenceSamples) (the newest only)
        self.trial = None               # the running trial (_LiveTrial), see _maybe_arm
        self.done = set()               # trials already finished here
        self.closing = False
        self.joined_late = None         # k of a trial already running when this object came up
        self.loop_figures = ControllerLoopFigures(self.dt)
        # one tick per computed sample, on the monotonic clock
        self.loop_stats = LoopStats(self.dt, break_after_s=0.05, clock=lambda: round(self.clock() * 1e9))
        self.trial_counts = collections.Counter()         # finished trials by status
        self.sample_counts = collections.Counter()        # samples, saturated, filled of the finished trials
        self.last_summary = None
        self.has_margin = self._has_margin()
        # "i" first (a reader finds the sample index there); k and the measured state make each record
        # self-contained for a live view; the setpoint (x1d, x2d) rides with the state it was computed
        # from, so that the reference node stays off the per-period path
        self.field_names = self._field_names()
        self._margin_col = self.field_names.index("margin") if self.has_margin else None
        self._signals_sent = 0          # samples of the running trial already given out as signals

    # -- what one trial is made of (an arm's side builds its joints instead: arm_controller_side) --
    def _build_runner(self) -> tuple:
        """(controller, valve stage, TrialRunner) of the config."""
        c = self.config
        ctrl = make_controller(self.name, c.gains, self.spec)
        valves = ValveStage(c.u_o, c.delta_u, c.valve_limits, self.dt)
        make = TrialRunner if self.engine is None else self.engine.lone_runner
        return ctrl, valves, make(ctrl, valves, self.spec, c.state_limits, frozen_limit=round(c.frozen_sensor_s / self.dt))

    def _has_margin(self) -> bool:
        return "margin" in self.ctrl.SIGNALS

    def _field_names(self) -> tuple:
        return (("i", "k", "x1", "x2", "x1d", "x2d") + tuple(self.ctrl.SIGNALS) + ("valve_left", "valve_right"))

    def _facts_mismatch(self, status: dict, ref) -> str | None:
        """The trial's shared facts against this controller's (pam_core.ilc.safety.trial_facts_mismatch)."""
        c = self.config
        return trial_facts_mismatch(status, self.dt, self.spec.T, self.spec.samples, len(ref), c.u_o,
                                    c.valve_limits.v_min, c.valve_limits.v_max)

    def _x1_0_of(self, status: dict, ref):
        """The plant's x1(0) of the trial (the status's), or None."""
        return None if status.get("x1_0") is None else float(status["x1_0"])

    def _late_join_refusal(self, x1, x2, announced) -> str | None:
        return late_join_refusal(x1, x2, announced)

    def _state_row(self, i: int, k: int, x1, x2, u_l, u_r) -> list:
        """The live record of sample i (``field_names``)."""
        sig, ref = self.runner.last_signals(), self.runner.reference
        return [i, k, x1, x2, ref.x1d[i], ref.x2d[i]] + [sig[n] for n in self.ctrl.SIGNALS] + [u_l, u_r]

    @staticmethod
    def _record_figures(rec) -> tuple:
        """(entry, J) of a finished trial's record."""
        return rec.entry, rec.metrics["J"]

    # -- the store of what was learned ------------------------------------------------------------
    def _open_store(self):
        """The weights policy: own the directory, then resume from the newest weights, or a fresh
        start (archiving the earlier weights when asked); ValueError names the directory and what
        stops the start (the lock is released then)."""
        c = self.config
        if not c.weights_dir:
            return None
        store = None
        try:                            # a folder that takes no file, is owned, or holds another run stops the start
            store = WeightStore(c.weights_dir).acquire()     # before anything in it is read or moved
            if c.fresh_start:
                self.archived_to = store.start_fresh(archive=c.archive_weights)
                if self.archived_to:
                    self.log("warning", f"fresh start: the earlier weights moved to {self.archived_to}")
                return store
            rec = store.load_latest(controller=self.name, params=self.ctrl.learning_params(),
                                    shapes=expected_shapes(self.ctrl))
        except WeightsError as exc:
            if store is not None:
                store.close()
            fresh = c.fresh_start and not isinstance(exc, WeightsInUse)
            hint = " (fresh_start with archive_weights:=true moves them aside)" if fresh else ""
            raise ValueError(f"weights_dir={c.weights_dir!r}: {exc}{hint}") from exc
        if rec is not None:
            self.ctrl.load_memory(rec.memory, rec.k)
            self.next_k = rec.k + 1
            self.resumed_from = rec.path
            self.stored = (rec.k, rec.memory)
        return store

    def describe_start(self) -> str:
        """The start line: the controller, the trial, and where its learning starts."""
        how = (f"resumed from {self.resumed_from} (next trial {self.next_k})" if self.resumed_from else
               "fresh start" + (" (explicit)" if self.config.fresh_start else ""))
        return f"{self.name}, T={self.spec.T} s, dt={self.dt} s; {how}"

    def _store(self, k: int, status: str, J: float) -> tuple:
        """Save what trial k taught: (its path, None); (None, None) for a controller that learns
        nothing; (None, why) when it could not be stored (``why``: "cannot write <path>: <cause>")."""
        memory = self.ctrl.memory()
        if not memory:
            return None, None
        try:
            path = self.store.save(k=k, controller=self.name, params=self.ctrl.learning_params(),
                                   memory=memory, meta={"status": status, "J": J})
        except (WeightsError, OSError) as exc:
            return None, str(exc)
        self.stored = (k, memory)
        return path, None

    def _back_to_stored(self) -> int:
        """The controller back to the memory the store holds (the newest trial stored, or a fresh
        memory), as a restart would load it; the k of the next trial to learn."""
        self.ctrl = self.runner.ctrl = make_controller(self.name, self.config.gains, self.spec)
        if self.stored is None:
            return 0
        k, memory = self.stored
        self.ctrl.load_memory(memory, k)
        return k + 1

    # -- inputs: refusals, reference, status ------------------------------------------------------
    def refuse(self, what: str, kind: str, reason: str) -> None:
        """A refused input (the node's decode refusals, and this object's own): counted by kind,
        logged at most once a second per kind."""
        self.refusals.refuse(what, kind, reason)

    @property
    def trial_id(self):
        """The running trial's id (what its valve commands carry), None between trials."""
        return None if self.trial is None else self.trial.trial_id

    def reference(self, k: int, samples, trial_id: str = "") -> tuple:
        """Trial k's reference (pam_core.reference.trajectories.ReferenceSamples) of trial id
        ``trial_id`` arrived ("": of a stack without trial ids, armed only with a status without one)."""
        if self.closing:
            return ()
        tr = self.trial
        if trial_id and not is_trial_id(trial_id):
            self.refuse("reference", "foreign_trial", f"reference of trial {k} with trial id {trial_id!r}, "
                                                      f"which the plant never issues")
            return ()
        if tr is not None and tr.k == k and tr.trial_id != trial_id:
            self.refuse("reference", "foreign_trial", f"reference of trial {k} with trial id {trial_id!r}; "
                                                      f"trial {k} runs with {tr.trial_id!r}")
            return ()
        self.references = {k: (trial_id, samples)}
        return self._supersede() + self._maybe_arm()

    def trial_status(self, status: dict) -> tuple:
        """A decoded trial status: the status rules, then arming."""
        need = STATUS_FIELDS + (RUNNING_FIELDS if status.get("phase") == "running" else ())
        missing = [f for f in need if f not in status]
        if missing:
            self.refuse("trial status", "record", f"trial status lacks {missing}")
            return ()
        tr = self.trial
        if tr is not None and status["k"] == tr.k and status.get("trial_id", "") != tr.trial_id:
            self.refuse("trial status", "foreign_trial", f"status of trial {tr.k} with trial id "
                                                         f"{status.get('trial_id')!r}; it runs with {tr.trial_id!r}")
            return ()
        first = self.status is None
        self.status = status
        self._keep_running(status)
        if self.closing:
            return ()
        if first and status["phase"] == "running":
            # latched from before this object existed (a restart, e.g. after kill -9): joined only if
            # the plant still holds the start pose (nobody answered yet), see state()
            self.joined_late = status["k"]
        out = ()
        if tr is not None and status["k"] == tr.k and status["phase"] in ("ended", "aborted"):
            # the reference node ended this trial before it finished here (a trial reset during it):
            # stop answering now, before the plant's reset pose is taken for a sample of this trial
            out = self._finish("aborted", f"trial reset during the trial: {status.get('reason', '')}")
        return out + self._supersede() + self._maybe_arm()

    def _keep_running(self, status: dict) -> None:
        """The running statuses heard, by trial: a later status of another trial (a stray's latched
        one) does not hide the one of the trial whose reference is here; its end (same id) drops it."""
        k = status["k"]
        if status["phase"] == "running":
            self.running.pop(k, None)
            self.running[k] = status
            while len(self.running) > RUNNING_KEPT:
                self.running.pop(next(iter(self.running)))
        elif k in self.running and self.running[k].get("trial_id") == status.get("trial_id"):
            del self.running[k]

    def _ready(self):
        """The running status and reference of one trial (same k, same trial id), or None."""
        if not self.references:
            return None
        k, (trial_id, _) = next(iter(self.references.items()))
        s = self.running.get(k)
        if s is None or s.get("trial_id", "") != trial_id:
            return None
        return s

    def _supersede(self) -> tuple:
        """A running trial ends once another trial's status and reference are both here."""
        tr, s = self.trial, self._ready()
        if tr is None or s is None or s["k"] == tr.k:
            return ()
        return self._finish("aborted", f"superseded by trial {s['k']}")

    def _maybe_arm(self) -> tuple:
        s = self._ready()
        if s is None:
            return ()
        if self.trial is not None and self.trial.k == s["k"]:
            return ()
        if self.trial is None and (s["k"] in self.done or s["k"] < self.next_k):
            return ()     # finished here, or already learned (a restart while its status is latched)
        k = s["k"]
        trial_id, ref = self.references[k]
        mismatch = self._facts_mismatch(s, ref)
        if mismatch:
            self.refuse("reference", "reference_grid", mismatch)
        if k != self.next_k:
            self.log("warning", f"trial {k} starts; the learned memory expects trial {self.next_k}")
        x1_0 = self._x1_0_of(s, ref)
        watchdog = SensorWatchdog(self.settings["sensor_timeout_s"])
        watchdog.seen(self.clock())
        self.trial = _LiveTrial(k, trial_id, int(s["start_ns"]), watchdog, k == self.joined_late, x1_0)
        # with the x1(0) the plant reported, the controller's trial begins now: sample 0 is answered at once
        self.runner.prepare(k, ref, None if mismatch else x1_0)
        self._signals_sent = 0
        self.loop_figures.begin()
        if mismatch:
            return self._finish("aborted", mismatch)
        self.collector.disable()        # no collector pause inside the trial; collected at its end
        return ()

    # -- per period -------------------------------------------------------------------------------
    def state(self, stamp: int, x1: float, x2: float, send, arrived_ns: int | None = None) -> tuple:
        """A decoded joint state: ``send(stamp, u_l, u_r)`` is called with the command answering it
        (at once, before anything else), and the rest to publish is returned.  ``arrived_ns``:
        perf-counter ns of its arrival (now, when not given)."""
        arrived = self.perf() if arrived_ns is None else arrived_ns
        tr = self.trial
        if tr is None:
            return ()
        if tr.last_stamp is not None and stamp < tr.last_stamp:
            self.refuse("joint state", "stamp_backwards",
                        f"stamp {stamp} ns is older than the last sample's {tr.last_stamp} ns")
            return ()
        runner = self.runner
        if not runner.begun and stamp >= tr.start:
            tr.start = stamp      # sample 0: the first state at or after the reset (the plant holds it)
        i = int(round((stamp - tr.start) / self.dt_ns))
        now = self.clock()
        tr.watchdog.seen(now)            # the sensor is heard: the plant's hold before sample 0 included
        if i < 0:
            return ()
        if i < runner.next_i:
            if stamp == tr.last_stamp and tr.last_cmd is not None:
                send(stamp, *tr.last_cmd)           # a re-sent state: the same answer again
            return ()
        self.loop_stats.tick(round(now * 1e9))      # its clock's reading (monotonic ns), read once
        if not runner.begun and tr.joined_late:
            refusal = self._late_join_refusal(x1, x2, tr.x1_0_announced)
            if refusal is not None:       # the trial ran before this object came up: sample 0 is gone
                return self._finish("aborted", f"trial {tr.k} was {refusal}")
        u_l, u_r = runner.sample(i, x1, x2)
        tr.last_stamp, tr.last_cmd = stamp, (u_l, u_r)
        send(stamp, u_l, u_r)
        i = runner.next_i - 1            # the sample just computed (the last of those filled)
        self.loop_figures.record(arrived, self.perf(), i)
        # observability after the command, and off the per-period path: every computed sample's
        # signals go out in blocks read from the record the runner keeps anyway; a decimated live view
        block_due = runner.next_i - self._signals_sent >= self.config.signals_block
        state_due = i % self.config.state_every == 0
        if not (block_due or state_due or runner.outcome is not None):
            return ()                    # most periods: nothing more to publish, nothing built
        out = Output(k=tr.k)
        if block_due:
            out.signals = self._signal_block()
        if state_due:
            out.state = (stamp, self._state_row(i, tr.k, x1, x2, u_l, u_r))
        if runner.outcome is not None:
            out.finished = self._finish(*runner.outcome)[0].finished
        return (out,)

    def _signal_block(self) -> np.ndarray:
        """The samples computed since the last block (rows of ``field_names``); the running trial's
        smallest barrier margin follows them."""
        end, rows = self.runner.signal_rows(self._signals_sent, self.field_names)
        self._signals_sent = end
        tr = self.trial
        if self.has_margin and tr is not None and len(rows):
            tr.margin_min = min(tr.margin_min, float(rows[:, self._margin_col].min()))
        return rows

    def watchdog(self) -> tuple:
        """The stale-sensor rule, on the monotonic clock: the running trial's end, or None."""
        tr = self.trial
        if tr is not None:
            reason = tr.watchdog.expired(self.clock())
            if reason is not None:
                return self._finish("aborted", reason)
        return ()

    # -- trial end --------------------------------------------------------------------------------
    def _finish(self, status: str, reason: str) -> tuple:
        """End the running trial (its own outcome, or an outside reason), store what it taught;
        the trace, the summary and whether to request the next trial go to the node."""
        signals = self._signal_block()
        tr = self.trial
        self.trial = None
        k = tr.k
        self.done.add(k)
        rec = self.runner.finish(status, reason)
        status, reason = rec.status, rec.reason
        run = self.runner
        figures, J = self._record_figures(rec)
        entry = {**figures, **self.loop_figures.figures(run.longest_gap)}
        path = why = None
        if self.store is not None and rec.begun:
            path, why = self._store(k, status, J)
        if path is not None:
            entry["weights"] = path
        self.next_k = k + 1
        if why is not None:             # not stored: not ok, and never taught on from
            reason = f"weights not stored: {why}" + (f" (the trial itself: {status}{': ' + reason if reason else ''})"
                                                     if status != "ok" else "")
            status = entry["status"] = NOT_STORED
            entry["reason"] = reason
            self.next_k = self._back_to_stored()
        self.trial_counts[status] += 1
        self.sample_counts.update(samples=rec.samples, saturated=run.saturated, filled=run.filled)
        self.last_summary = {**entry, "samples": rec.samples}
        self.collector.enable()
        self.collector.collect()
        last = self.settings["last_trial"]
        request_next = bool(self.settings["auto_advance"]) and (last < 0 or k < last) and status != NOT_STORED
        return (Output(k=k, finished=Finished(k, status, reason, J, rec.columns, entry, signals, request_next)),)

    def end_line(self, f: Finished) -> tuple:
        """(level, text): the one log line of a trial's end; an error for a trial not stored,
        saying where the learning stands."""
        text = f"trial {f.k} {f.status}{': ' + f.reason if f.reason else ''}; J = {f.J:.6f} rad"
        if f.status != NOT_STORED:
            return "info", text
        back = f"trial {self.stored[0]}'s stored weights" if self.stored else "no stored weights (a fresh memory)"
        return "error", (f"{text}; no next trial requested: the learning is back to {back}, and a restart "
                         f"resumes at trial {self.next_k}")

    def close(self) -> None:
        """Release the weights directory (its lock): another controller may own it from now."""
        if self.store is not None:
            self.store.close()

    def shutdown(self):
        """Stop: a running trial is dropped unlearned and unstored (a restart runs it again),
        nothing is armed from now on and the weights directory is released (:meth:`close`).
        (k, stamp of the newest sample or the trial's start, sample index reached) of the dropped
        trial, or None; the node sends the preload u_o for it."""
        self.closing = True
        self.close()
        tr, self.trial = self.trial, None
        if tr is None:
            return None
        return tr.k, tr.last_stamp if tr.last_stamp is not None else tr.start, self.runner.next_i

    # -- diagnostics ------------------------------------------------------------------------------
    def margin_min(self) -> float | None:
        """The smallest barrier margin b_eps - |eps1| of the running trial (the blocks given out
        and the samples since), or of the last one (b_eps - J); None without a barrier."""
        tr, run, last = self.trial, self.runner, self.last_summary
        if not self.has_margin:
            return None
        if tr is not None and run.begun:
            _, tail = run.signal_rows(self._signals_sent, ("margin",))
            low = min([tr.margin_min, *tail[:, 0].tolist()])
            return low if low < float("inf") else None
        if last is not None and last["J"] is not None and last["J"] == last["J"]:
            return self.spec.b_eps - last["J"]
        return None

    def diagnostics(self, joint_state_publishers: int, loop_values: dict):
        """(values, counters, problems) of /diagnostics: the trial, its margin, saturation, stale
        input, the finished trials; ``problems`` the texts of warnings."""
        tr, st, last, run = self.trial, self.status or {}, self.last_summary, self.runner
        running = tr is not None and run.begun
        sig = self.runner.last_signals() if running and self.has_margin else {}
        if running:
            samples, saturated, filled = len(run.X1), run.saturated, run.filled
        elif last is not None:
            samples, saturated, filled = last["samples"], last["saturated"], last["filled_samples"]
        else:
            samples = saturated = filled = None
        values = {"controller": self.name, "phase": "running" if tr is not None else st.get("phase", "idle"),
                  "k": tr.k if tr is not None else st.get("k"), "sample": run.next_i - 1 if tr is not None else None,
                  "N": self.N, "next_k": self.next_k, "b_eps": self.spec.b_eps,
                  "margin": sig.get("margin"), "margin_min": self.margin_min(),
                  "saturated_trial": saturated,
                  "saturated_pct": 100.0 * saturated / samples if samples else None,
                  "filled_samples_trial": filled,
                  "state_age_ms": tr.watchdog.age(self.clock()) * 1e3 if tr is not None else None,
                  # matched joint-state publishers (the plant or a rig's driver): 0 = this side hears no sensor
                  "joint_state_publishers": joint_state_publishers,
                  "last_trial": last["k"] if last else None, "last_status": last["status"] if last else None,
                  "last_J": last["J"] if last else None,
                  **{f"trials_{s}": self.trial_counts[s] for s in SUMMARY_STATUSES},
                  **loop_values}
        current = (len(run.X1), run.saturated, run.filled) if tr is not None else (0, 0, 0)
        counters = {key: self.sample_counts[key.replace("_samples", "")] + now
                    for key, now in zip(("samples", "saturated", "filled_samples"), current)}
        problems = []
        if last is not None and last["status"] != "ok":
            problems.append(f"trial {last['k']} {last['status']}: {last['reason']}")
        return values, counters, problems

