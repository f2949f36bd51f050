"""Every plant-side duty of docs/hardware-contract.md, written once, over any device backend (no ROS).

plant_node (pam_plant) is the ROS shell around one :class:`PlantSide`: it decodes messages, calls
the methods below, and publishes what they return.  The duties, the same for the simulator, the
serial template and any rig backend:

* **stamp grid** (realtime): state n is stamped ``origin + n dt``, whatever the moment it is read;
  a late tick reads once for every grid period that passed (``read_state(periods)``) and counts
  the skipped ones as overruns; the first state at the reset's answered start_ns carries it (with
  ``start_hold_s`` > 0 start_ns is that long after the device is home, and the states of the hold
  before it carry their own grid stamps, before start_ns).  Lockstep (a backend with that capability): the stamp advances by
  dt when the command answering the current stamp arrives, and only then.
* **trial identity**: each reset issues a new trial id (pam_core.trial_lifecycle.new_trial_id,
  in the answer as ``trial_id``); a command is applied only when it carries the current trial's
  id (``foreign_trial``; the trial just ended: ``previous_trial``), is stamped inside the current
  trial's window, from its start_ns to its sample N (N = T / dt of the running trial status with
  this id, counted from the trial's first command; ``outside_window``, and a command of the trial
  after its last sample puts the valves at preload), not older than the last
  accepted command of this trial (``stamp_backwards``: the rule starts afresh at each reset) and not
  ahead of the plant's clock by more than a period (``ahead_of_clock``).
* **refusals**: a malformed command (the node passes the BadMessage kind of
  pam_contract.contract.valve_command_from) or one the identity rules refuse is refused as a
  whole, counted by kind, logged at most once a second per kind with the count.
* **clamping** of each accepted voltage to [valve_v_min, valve_v_max].
* **hold after a reset**: commands answering states before the reset's ``start_ns`` are not
  written (refused: ``previous_trial`` or ``outside_window``); the device holds the start pose
  until the trial's first command.
* **stale-command watchdog** (realtime): once a command was written after the reset, no valid
  command for ``command_timeout_s`` puts both valves at the preload voltage u_o (logged once per
  episode, counted) until the next valid one.
* **device errors**: a DeviceError from any backend call puts the valves at preload at once
  (the period's state is skipped), is counted by operation and logged; the next valid command
  writes again.
* **reset**: home to ``start_pose_rad`` within ``reset_timeout_s``; the answer carries x1_0, x2_0,
  start_ns, reset_index, trial_id and the plant's facts dt, u_o, valve_v_min, valve_v_max.
* **one owner of the lifecycle**: while a trial runs (:meth:`PlantSide.running_trial`: the trial
  status the reference node latched as ``running`` for this plant's last reset, its end not heard,
  the plant's clock before its sample N) a reset is refused (:class:`ResetRefused`: nothing moves,
  no reset index is spent) and so is a change of the parameters the trial is made of
  (:meth:`PlantSide.parameter_refusal`, ``TRIAL_FIXED``).
* **loop figures** per trial (realtime, pam_core.loop_stats.TrialLoop) and the sliding window
  of /diagnostics (pam_core.loop_stats.LoopStats).
* **shutdown**: valves to preload, then the device closed.

**An arm** (PlantConfig.joints: a :class:`JointSettings` per joint, a backend with the capability
``joints`` = N): every duty above is the same, written once, over the array form of the backend
(read_joints, write_joints, home_joints: every joint in one call).  A state is (stamp, x1 per
joint, x2 per joint), a command gives u_l and u_r per joint (each clamped to its joint's valve
range), the preload puts every valve at its joint's u_o, one reset homes every joint to its start
pose and answers x1_0 and x2_0 per joint with the one start_ns and trial id.  One joint (no
``joints``) is the scalar form above, unchanged.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from pam_core import sections
from pam_core.loop_stats import LoopStats, TrialLoop
from pam_core.params import quote
from pam_core.refusals import RefusalLog, quiet
from pam_core.trial_lifecycle import END_PHASES, new_trial_id
from pam_hardware.backend import DeviceBackend, DeviceError

LOOP_SETTLE = 20          # loop figures go out this many ticks after the first tick past a trial's sample N
_NO_END = 2 ** 63         # the window's end while the trial's N is not known (the clock rule bounds it)
DEVICE_OPS = ("read", "write", "preload", "home", "close")
# the plant parameters a running trial is made of: its physics (the plant and disturbance sections,
# the simulator's substeps and draw), the valve limits, the state limits and the stale-command
# watchdog; read-only while a trial runs (PlantSide.parameter_refusal), settable between trials
TRIAL_FIXED = frozenset(s.name for s in sections.PLANT + sections.DISTURBANCE + sections.VALVES + sections.LIMITS) | {
    "substeps", "x1_0_spread", "command_timeout_s"}
# the PlantConfig fields plant_node's parameters set (at start, and at runtime)
CONFIG_KEYS = ("valve_v_min", "valve_v_max", "command_timeout_s", "start_pose_rad", "reset_timeout_s", "u_o",
               "start_hold_s")


@dataclass(frozen=True)
class JointSettings:
    """One joint of an arm on the plant side: its name, preload voltage, valve range and start pose."""
    name: str
    u_o: float
    valve_v_min: float
    valve_v_max: float
    start_pose_rad: float

    def check(self) -> None:
        if not self.valve_v_min < self.valve_v_max:
            raise ValueError(f"joint {self.name}: valve_v_min={self.valve_v_min} must be below "
                             f"valve_v_max={self.valve_v_max}")
        if not self.valve_v_min <= self.u_o <= self.valve_v_max:
            raise ValueError(f"joint {self.name}: u_o={self.u_o} (the preload voltage) outside [valve_v_min, "
                             f"valve_v_max] = [{self.valve_v_min}, {self.valve_v_max}]")


def _clamp(u, lo, hi):
    """min(max(u, lo), hi) by the same comparisons (max keeps u unless lo > u, min keeps that unless
    hi < it: the same result for every value, NaN included), without the builtins' call cost."""
    m = lo if lo > u else u
    return hi if hi < m else m


class ResetRefused(Exception):
    """A plant reset refused before anything moved (a trial runs): the text is the reason."""


@dataclass
class PlantConfig:
    dt: float
    u_o: float
    valve_v_min: float
    valve_v_max: float
    command_timeout_s: float = 0.1
    start_pose_rad: float = 0.7
    reset_timeout_s: float = 5.0
    first_reset: int = 0
    lockstep: bool = False
    start_hold_s: float = 0.0   # realtime: start_ns at least this long after the device is home (0: the next period)
    joints: tuple = ()          # an arm: JointSettings per joint (empty: one joint, the fields above)

    def check(self) -> None:
        for joint in self.joints:
            joint.check()
        if not self.valve_v_min < self.valve_v_max:
            raise ValueError(f"valve_v_min={self.valve_v_min} must be below valve_v_max={self.valve_v_max}")
        if not self.valve_v_min <= self.u_o <= self.valve_v_max:
            raise ValueError(f"u_o={self.u_o} (the preload voltage) outside [valve_v_min, valve_v_max] = "
                             f"[{self.valve_v_min}, {self.valve_v_max}]")

    @classmethod
    def from_values(cls, values) -> PlantConfig:
        """The config of plant_node's parameter values (rate_hz, mode, first_reset, CONFIG_KEYS)."""
        return cls(dt=1.0 / values["rate_hz"], lockstep=values["mode"] == "lockstep",
                   first_reset=values["first_reset"], **{k: values[k] for k in CONFIG_KEYS})


class PlantSide:
    """``wall()``: the system clock in ns (the stamp grid, its origin is the time of construction);
    ``clock()``: monotonic ns (the watchdog, latencies, log throttling); ``log(level, text)`` with
    level "info" | "warning" | "error"; ``bad_kinds``: the refusal kinds counted from 0."""

    def __init__(self, backend: DeviceBackend, config: PlantConfig, wall=time.time_ns, log=quiet,
                 clock=time.perf_counter_ns, bad_kinds=()):
        config.check()
        if config.lockstep and not backend.capabilities.lockstep:
            raise ValueError(f"mode=lockstep needs a backend with the lockstep capability; "
                             f"{type(backend).__name__} has not (a real joint cannot wait)")
        joints = len(config.joints) or 1
        if backend.capabilities.joints != joints:
            raise ValueError(f"{type(backend).__name__} drives {backend.capabilities.joints} joint(s), the plant "
                             f"side is configured for {joints}")
        self.arm = bool(config.joints)
        # an arm's valve ranges per joint, once (the joints are fixed for the plant side's life)
        self._v_min = tuple(j.valve_v_min for j in config.joints)
        self._v_max = tuple(j.valve_v_max for j in config.joints)
        self.backend, self.config, self.log, self.clock = backend, config, log, clock
        self.dt_ns = int(round(config.dt * 1e9))
        self.wall = wall
        self.origin = int(wall())
        self.stamp = 0 if config.lockstep else None    # stamp of the last state read
        self._n = -1
        self.start_ns = None            # start_ns of the last reset
        self._start_n = None            # realtime: grid index promised as start_ns, until that tick
        self.reset_index = config.first_reset
        self.first_answer = None        # stamp of the trial's first written command (its sample 0)
        self.steps = 0                  # lockstep periods advanced
        self.refusals = RefusalLog(bad_kinds, log, clock)     # refused commands by kind (pam_core.refusals)
        self.device_errors = dict.fromkeys(DEVICE_OPS, 0)
        self.stale_commands = 0
        self._error_logged = -1e18
        # the trial identity (command): the current trial's id (trial_id) and the bytes a valve
        # command's header.frame_id must hold (command_trial), the previous trial's, and the window
        # of stamps a command may carry: from the trial's start (then the last accepted stamp: stamps
        # never go back) to its sample N, and at most a period past the current state's (_ahead)
        self.trial_id, self.command_trial, self._previous_trial = None, None, None
        self._lo, self._hi, self._ahead, self._window_n = _NO_END, -1, -1, None
        self._last_cmd_t = None         # clock of the last written command (None: none since the reset)
        self._stale = False
        self._u = self._preload_voltages()   # what the valves were last told
        self._closed = False
        self.loop = TrialLoop(self.dt_ns)
        self.stats = LoopStats(None if config.lockstep else config.dt, clock=clock)
        self._trial = None
        self._trial_end = None          # stamp of the running trial's sample N (None: none runs, or its end heard)
        self._ended = None              # the trial id whose end was heard (its running status is taken no more)
        self._emitted = set()
        self._settling, self._settled = None, 0     # the trial whose end is settling, ticks since
        self._quiet_until = None        # loop_figures: no record is due before the grid passes this stamp

    # -- the device, every call guarded --------------------------------------------------------
    def _device_error(self, op: str, exc: Exception) -> None:
        """Any DeviceError: valves at preload at once, counted by operation, logged (<= 1/s)."""
        self.device_errors[op] += 1
        if op not in ("preload", "close"):
            self._preload()
        now = self.clock()
        if now - self._error_logged >= 1e9:
            self._error_logged = now
            self.log("error", f"device error on {op} ({self.device_errors[op]} so far): {exc}; valves at the "
                              f"preload voltage {self._u_o_text()}")

    def _preload_voltages(self) -> tuple:
        """(u_l, u_r) at preload: (u_o, u_o), or per joint ((u_o_j), (u_o_j)) for an arm."""
        c = self.config
        if self.arm:
            u_o = tuple(j.u_o for j in c.joints)
            return (u_o, u_o)
        return (c.u_o, c.u_o)

    def _u_o_text(self) -> str:
        """The preload voltage as the logs give it: ``2.5 V``, or an arm's per joint."""
        if self.arm:
            return "(" + ", ".join(f"{j.name} {j.u_o} V" for j in self.config.joints) + ")"
        return f"{self.config.u_o} V"

    def _preload(self) -> None:
        self._u = self._preload_voltages()
        try:
            self.backend.preload()
        except DeviceError as exc:
            self._device_error("preload", exc)

    def _read(self, periods: int):
        """(stamp, x1, x2) of the current stamp, or None when no state was read."""
        try:
            if self.arm:
                meas = self.backend.read_joints(periods)
                return None if meas is None else (self.stamp, tuple(map(float, meas[0])), tuple(map(float, meas[1])))
            meas = self.backend.read_state(periods)
        except DeviceError as exc:
            self._device_error("read", exc)
            return None
        return None if meas is None else (self.stamp, float(meas[0]), float(meas[1]))

    # -- realtime --------------------------------------------------------------------------------
    def tick(self, wall_ns: int):
        """One realtime period at wall time ``wall_ns``: the watchdog, then the state of the grid
        stamp it belongs to (None when none was read)."""
        self._watch_command()
        t = self.clock()
        self.stats.tick(t)
        n = max(int(round((wall_ns - self.origin) / self.dt_ns)), self._n + 1)
        if self._start_n is not None and n >= self._start_n:
            # the first tick at or past the grid period answered as start_ns is stamped start_ns; the
            # ticks of the hold before it keep their own stamps, before start_ns
            n, self._start_n = self._start_n, None
        periods = n - self._n if self._n >= 0 else 1
        if periods > 1:
            self.loop.overrun(periods - 1)
        self._n = n
        self.stamp = self.origin + n * self.dt_ns
        self._ahead = self.stamp + self.dt_ns
        if self.start_ns is None:
            return self._read(periods)
        self.loop.tick(self.stamp, t, wall_ns - self.stamp)
        t = self.clock()
        state = self._read(periods)
        self.loop.device(self.stamp, self.clock() - t)      # the device's read of this period
        return state

    def _watch_command(self) -> None:
        if self._stale or self._last_cmd_t is None or self.config.lockstep:
            return
        timeout = self.config.command_timeout_s
        if (self.clock() - self._last_cmd_t) * 1e-9 > timeout:
            self._stale = True
            if self._u == self._preload_voltages():
                return          # already at preload (a trial's last answer, a device error): nothing to do
            self._preload()
            self.stale_commands += 1
            self.log("warning", f"stale command: no valid valve command for {timeout} s, valves at the "
                                f"preload voltage {self._u_o_text()} (episode {self.stale_commands})")

    # -- lockstep --------------------------------------------------------------------------------
    def read_again(self):
        """Lockstep: the current stamp's state once more (re-sent while waiting for its command)."""
        return self._read(0)

    # -- commands --------------------------------------------------------------------------------
    @property
    def refused(self) -> dict:
        """{kind: count} of the refused valve commands."""
        return self.refusals.counts

    def refuse(self, kind: str, reason: str, what: str = "valve command") -> None:
        """A refused input (a valve command, unless ``what`` says otherwise): counted by kind,
        logged at most once a second per kind."""
        self.refusals.refuse(what, kind, reason)

    def command(self, stamp: int, u_l, u_r, trial: bytes):
        """A decoded valve command of trial ``trial`` (its header.frame_id as bytes): applied only
        under the identity rules (module docstring), else refused by kind.  Lockstep: the next
        state when it answered the current stamp (the plant stepped), else None.  An arm's u_l and
        u_r hold a voltage per joint (pam_contract.contract.ArmContract.command_from_cdr)."""
        if trial != self.command_trial or not self._lo <= stamp <= self._hi or stamp > self._ahead:
            self._refuse_command(stamp, trial)
            return None
        self._lo = stamp
        if not self._closed:
            t = self.clock()
            self._last_cmd_t = t
            if self._stale:
                self._stale = False
                self.log("info", "valve commands back: stale-command preload ended")
            if self.arm:
                u = self._clamped(u_l, u_r)
            else:
                lo, hi = self.config.valve_v_min, self.config.valve_v_max
                u = (_clamp(u_l, lo, hi), _clamp(u_r, lo, hi))
            if self.first_answer is None:
                self.first_answer = stamp
                self._quiet_until = None        # the trial's window is known from now on
                self._close_command_window()
            try:
                if self.arm:
                    self.backend.write_joints(*u)
                else:
                    self.backend.write_valves(*u)
                self._u = u
            except DeviceError as exc:
                self._device_error("write", exc)
            if not self.config.lockstep:
                self.loop.answer(stamp, t, self.clock() - t)
        if self.config.lockstep and stamp == self.stamp:
            self.stamp += self.dt_ns
            self._ahead = self.stamp + self.dt_ns
            self.steps += 1
            self.stats.tick()
            return self._read(1)
        return None

    def _clamped(self, u_l, u_r) -> tuple:
        """An arm's voltages, each clamped to its joint's valve range (:func:`_clamp`, written in line)."""
        lo, hi = self._v_min, self._v_max
        return (tuple([h if h < (m := a if a > u else u) else m for u, a, h in zip(u_l, lo, hi)]),
                tuple([h if h < (m := a if a > u else u) else m for u, a, h in zip(u_r, lo, hi)]))

    def _refuse_command(self, stamp: int, trial) -> None:
        """Why a command is refused (off the per-period path): counted by kind, logged."""
        if trial != self.command_trial or self.command_trial is None:
            if trial == self._previous_trial and trial is not None:
                self.refuse("previous_trial", f"a late command of the trial before the current one {self.trial_id}")
            else:
                now = "no trial: the plant was not reset" if self.trial_id is None else \
                    f"the current is {self.trial_id}"
                shown = "none" if trial is None else repr(bytes(trial[:40]))
                self.refuse("foreign_trial", f"valve command of trial {shown}; {now}")
        elif stamp < self.start_ns:
            self.refuse("outside_window", f"valve command stamp {stamp} ns is before the trial's start "
                                          f"{self.start_ns} ns")
        elif stamp < self._lo:
            self.refuse("stamp_backwards", f"valve command stamp {stamp} ns is older than the last one {self._lo} ns")
        elif stamp > self._ahead:
            self.refuse("ahead_of_clock", f"valve command stamp {stamp} ns is more than a period ahead of the "
                                          f"plant's state {self._ahead - self.dt_ns} ns")
        else:
            self._after_end(stamp)

    def _after_end(self, stamp: int) -> None:
        """A command of the current trial answering a state after its last sample (a read that
        stalled past it): refused, and the trial is over: valves at preload, as its last answer
        puts them; its arrival still counts in the loop figures (realtime)."""
        self.refuse("outside_window", f"valve command stamp {stamp} ns is after the trial's end (its last sample "
                                      f"or its abort) {self._hi} ns; valves at the preload voltage {self._u_o_text()}")
        if not self.config.lockstep:
            self.loop.answer(stamp, self.clock())
        if self._u != self._preload_voltages() and not self._closed:
            self._preload()

    def _close_command_window(self) -> None:
        """The current trial's last sample: N (of its running status) periods after its first
        command, or after start_ns before that command; no end while N is not known."""
        if self._window_n is not None:
            first = self.first_answer if self.first_answer is not None else self.start_ns
            self._hi = first + self._window_n * self.dt_ns

    # -- reset -----------------------------------------------------------------------------------
    def reset(self):
        """Home to the start pose: (answer dict, state to publish now or None).  ResetRefused while
        a trial runs (nothing moved, the reset index not spent: later draws do not shift); DeviceError
        when the device is not there within reset_timeout_s (valves at preload, counted)."""
        c = self.config
        k = self.running_trial()
        if k is not None:
            why = (f"trial {k} is running (its end not heard from the reference node): a plant reset comes "
                   f"from the reference node, which ends the trial first (pam/trial/reset)")
            self.refuse("trial_running", why, what="plant reset")
            raise ResetRefused(f"plant reset refused: {why}")
        try:
            if self.arm:
                x1, x2 = self.backend.home_joints([j.start_pose_rad for j in c.joints], c.reset_timeout_s)
            else:
                x1, x2 = self.backend.home(c.start_pose_rad, c.reset_timeout_s)
        except DeviceError as exc:
            self._device_error("home", exc)
            raise
        index = self.reset_index
        self.reset_index += 1
        self._u = self._preload_voltages()      # home() leaves the valves at preload, holding the pose
        self.first_answer = None
        self._quiet_until = None
        self._last_cmd_t, self._stale = None, False     # the watchdog re-arms at the trial's first command
        state = None
        if c.lockstep:
            self.stamp += self.dt_ns
            self._ahead = self.stamp + self.dt_ns
            self.start_ns = self.stamp
            state = self._read(0)
        else:
            # the next grid period after the device is home (homing may take longer than a period),
            # or the first one start_hold_s after it: the hold, the pose held and the states stamped
            # before start_ns, while the trial's status and reference reach the controller and it arms
            self.loop.restart()
            hold = math.ceil(c.start_hold_s / c.dt - 1e-9)       # periods (1e-9: 0.05 / 1e-3 is 50, not 51)
            self._start_n = max(self._n + 1, (self.wall() - self.origin) // self.dt_ns + 1 + hold)
            self.start_ns = self.origin + self._start_n * self.dt_ns
        self._new_trial()
        if self.arm:
            return self._arm_answer(x1, x2, index), state
        answer = {"x1_0": float(x1), "x2_0": float(x2), "start_ns": int(self.start_ns), "reset_index": int(index),
                  "trial_id": self.trial_id,
                  "dt": c.dt, "u_o": c.u_o, "valve_v_min": c.valve_v_min, "valve_v_max": c.valve_v_max}
        return answer, state

    def _arm_answer(self, x1, x2, index: int) -> dict:
        """An arm's reset answer: the one answer's fields, x1_0, x2_0 and the plant's facts per joint."""
        joints = self.config.joints
        return {"joints": [j.name for j in joints], "x1_0": [float(v) for v in x1], "x2_0": [float(v) for v in x2],
                "start_ns": int(self.start_ns), "reset_index": int(index), "trial_id": self.trial_id,
                "dt": self.config.dt, "u_o": [j.u_o for j in joints], "valve_v_min": [j.valve_v_min for j in joints],
                "valve_v_max": [j.valve_v_max for j in joints]}

    def configure(self, values) -> None:
        """New values of the config fields settable at runtime (CONFIG_KEYS), from ``values``."""
        for key in CONFIG_KEYS:
            setattr(self.config, key, values[key])

    def _new_trial(self) -> None:
        """A new trial id; its window opens at start_ns, with no end until its status says N."""
        self._previous_trial = self.command_trial
        self.trial_id = new_trial_id()
        self.command_trial = self.trial_id.encode("ascii")
        self._lo, self._hi, self._window_n = self.start_ns, _NO_END, None

    # -- trial status, loop figures ----------------------------------------------------------------
    def trial_status(self, status: dict, sole_source: bool = True) -> bool:
        """The trial status the reference node latches; True when (lockstep) the state of the
        trial's sample 0 should go out again now (the ILC arms on this status).  Only a status of
        the current trial (its id) is taken: the running one (of this reset's start_ns) gives the
        command window's end and opens the lifecycle's hold; its end (ended/aborted) releases it for
        good (a running status of that trial heard after its end, a replay, arms nothing).  An aborted status while the trial runs closes its command window and puts the valves at
        preload at once (the reference node's abort: the graph guard, a cancel), not after the
        stale-command watchdog's time-out.  An idle status (a reference node that started afresh
        runs no trial) releases the hold only when ``sole_source``: the status topic has that one
        publisher (plant_node counts them), so that a stray's idle status ends nothing."""
        phase = status.get("phase")
        current = self.trial_id is not None and status.get("trial_id") == self.trial_id
        ends = (phase in END_PHASES and current and self._trial is not None
                and status.get("k") == self._trial.get("k"))
        if ends:
            if self._trial.get("start_ns") == self.start_ns:
                self._ended = self.trial_id     # its end heard: no running status of it arms the hold again
            if phase == "aborted" and self.running_trial() is not None:
                self._aborted(status)
            self._trial_end = None
        elif phase == "idle" and self._trial_end is not None:
            if sole_source:
                self._trial_end = None
            else:
                self.refuse("foreign_source", f"an idle status while trial {self._trial.get('k')} runs, with more "
                                              f"than one publisher on the status topic: ignored (the trial's end "
                                              f"comes from its own reference node)", what="trial status")
        if phase != "running" or not current or self.trial_id == self._ended:
            return False
        if status.get("start_ns") != self.start_ns:
            return False
        end = self._window_end(status)
        if end is not None and self._window_n is None:
            self._window_n = (end - self.start_ns) // self.dt_ns
            self._close_command_window()
        self._trial = status
        self._trial_end = end
        self._quiet_until = None
        return self.config.lockstep and status.get("start_ns") == self.stamp

    def _aborted(self, status: dict) -> None:
        """The running trial aborted by its reference node: no later command of it is written (the
        window ends at the last accepted one: outside_window), the valves at preload now, logged."""
        self._hi = (self._lo if self.first_answer is not None else self.start_ns) - 1    # an empty window
        self._trial_end = None
        if not self._closed:
            if self._u != self._preload_voltages():
                self._preload()
            self.log("warning", f"trial {status.get('k')} aborted by the reference node "
                                f"({quote(status.get('reason'))}): valves at the preload voltage "
                                f"{self._u_o_text()}, its later commands refused")

    def _window_end(self, status: dict):
        """The stamp of a running status's sample N (start_ns + round(T / dt) periods), None when
        its fields do not give one."""
        try:
            T, dt, start = float(status["T"]), float(status["dt"]), int(status["start_ns"])
            return start + int(round(T / dt)) * self.dt_ns if T > 0.0 and dt > 0.0 else None
        except (KeyError, TypeError, ValueError, OverflowError, ZeroDivisionError):
            return None

    # -- the lifecycle's owner: a running trial is left alone -------------------------------------
    def running_trial(self):
        """k of the trial that runs on this plant, else None.  A trial runs from the running status
        the reference node latched for this plant's last reset (its start_ns) until the first of:
        its end heard (an ended or aborted status of that k, or an idle status: a reference node
        that started afresh runs no trial), or the plant's clock at its sample N (every state of
        the trial read: nothing a reset or a parameter does after that changes them; in realtime
        at most T after its start, whoever is gone)."""
        s, end = self._trial, self._trial_end
        if s is None or end is None or self.start_ns is None or s.get("start_ns") != self.start_ns:
            return None
        if self.stamp is not None and self.stamp >= end:
            return None
        return s.get("k")

    def parameter_refusal(self, names, fixed=TRIAL_FIXED):
        """Why setting the parameters ``names`` is refused now, or None: any of ``fixed`` (the
        trial's physics, valve and state limits, watchdog; plant_node adds the backend's own table)
        while a trial runs.  Settable between trials (after its end, or once it no longer runs)."""
        frozen = sorted(set(names) & set(fixed))
        k = self.running_trial() if frozen else None
        if k is None:
            return None
        return (f"{', '.join(frozen)}: read-only while trial {k} runs (the trial's physics, valve and state "
                f"limits stay as it started); refused, nothing changed: set it between trials")

    def _trial_window(self):
        s = self._trial
        if (s is None or self.start_ns is None or s.get("start_ns") != self.start_ns or not s.get("dt", 0) > 0.0
                or self.first_answer is None):
            return None
        return s["k"], self.first_answer, int(round(s["T"] / s["dt"]))

    def loop_figures(self, final: bool = False):
        """Realtime, called once per tick: the running trial's loop figures once they are due
        (LOOP_SETTLE ticks after the first tick past its sample N, so that late answers count as
        late, and the answer to a state read after a stall that jumped past N arrives first), or at
        once with ``final`` (a reset); each trial's once.  None otherwise."""
        if not final and self._quiet_until is not None and self.stamp <= self._quiet_until:
            return None             # the running trial's end not reached yet (every tick of a trial)
        w = None if self.config.lockstep else self._trial_window()
        if w is None or w[0] in self._emitted:
            return None
        k, start, n = w
        if not final:
            end = start + n * self.dt_ns
            if not self.stamp > end:
                self._quiet_until = end
                return None
            if self._settling != (k, start):
                self._settling, self._settled = (k, start), 0
            self._settled += 1
            if self._settled <= LOOP_SETTLE:
                return None
        # a reset taken once the grid reached sample N (its state read) ends a trial that ran to its
        # end: its window is samples 0..N, even if the answer to the last ones is still in flight (the
        # reset service and the command topic are served in either order, and the reset can come
        # before the next tick; the unanswered ones count missed)
        record = self.loop.figures(k, start, n, complete=final and self.stamp >= start + n * self.dt_ns)
        if record is not None:
            self._emitted.add(k)
        return record

    # -- diagnostics, shutdown ---------------------------------------------------------------------
    @property
    def holding(self) -> bool:
        """After a reset, until the trial's first command: the start pose is held."""
        return self.first_answer is None

    def command_age_ms(self):
        return None if self._last_cmd_t is None else (self.clock() - self._last_cmd_t) * 1e-6

    def counters(self) -> dict:
        return {"stale_commands": self.stale_commands, "device_errors": sum(self.device_errors.values()),
                **{f"device_errors.{op}": n for op, n in self.device_errors.items()}}

    def shutdown(self) -> None:
        """Valves to preload, then the device closed (every exit); logged."""
        if self._closed:
            return
        self._closed = True
        self._preload()
        try:
            self.backend.close()
        except DeviceError as exc:
            self._device_error("close", exc)
        errors = {op: n for op, n in self.device_errors.items() if n}
        self.log("info", f"stopping: valves at the preload voltage {self._u_o_text()}; refused by kind "
                         f"{self.refusals.nonzero()}, device errors {errors}")
