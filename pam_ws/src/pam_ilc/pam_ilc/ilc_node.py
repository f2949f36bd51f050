"""ilc_node: the learning controller closing the loop over the topic contract (a thin shell).

Everything between a measured state and the valve command is pam_core.ilc.trial_runner.TrialRunner,
the very object pam_offline.runner.run_trial drives: state limits, the frozen-sensor rule, the law,
guard faults, the valve stage (1), the record, the summary entry and what is learned.  This node
decodes the contract's messages, maps a state's stamp to its sample index i = (stamp - trial
start) / dt, applies the node-level rules of pam_core.ilc.safety (late join, stale sensor, the
trial's shared facts), publishes the command with the state's stamp, and at the trial's end stores
the learned memory (pam_core.ilc.weights_store), then publishes the trace and the summary.

A sample whose state never arrived (realtime: a dropped message, a late tick) is computed when the
next state arrives, before it, with the state interpolated between the last measured one and that
one (TrialRunner.sample), so that the controller sees every index in order; the
summary counts them (``filled_samples``) with the controller side's loop figures
(pam_core.ilc.controller_loop).

On start the node loads the newest weights in ``weights_dir`` and resumes at the next trial;
``fresh_start: true`` ignores them (explicitly).  A corrupt or mismatched file stops the start.
"""
from __future__ import annotations

import collections
import gc
import time
from dataclasses import replace

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from pam_core.actuation import ValveLimits, ValveStage
from pam_core.ilc.controller_loop import ControllerLoopFigures
from pam_core.loop_stats import LoopStats
from pam_core import sections
from pam_core.params import ParamSpec
from pam_contract import contract as C
from pam_ros import diagnostics as D
from pam_ros.params import REALTIME_PRIORITY, ParameterTable, apply_realtime_priority, run_node
from pam_core.ilc.controllers import REGISTRY, TrialSpec, controller_names, make_controller
from pam_core.ilc.safety import SensorWatchdog, StateLimits, late_join_refusal, trial_facts_mismatch
from pam_core.ilc.trial import trial_size_check
from pam_core.ilc.trial_runner import TrialRunner
from pam_core.ilc.weights_store import WeightsError, WeightStore, expected_shapes
from pam_core.reference.trajectories import ReferenceSamples

# the trial, plant and valve facts are the entries of the configuration sections (pam_core.sections:
# the same entries the plant and reference nodes and pam_offline's YAML use), read-only here
NODE_PARAMS = (
    ParamSpec("controller", "barrier", "control law", choices=tuple(controller_names()), read_only=True),
    *sections.read_only(sections.TRIAL + sections.pick(sections.PLANT, "u_o", "delta_u") + sections.VALVES
                        + sections.LIMITS),
    ParamSpec("weights_dir", "", "directory of the learned weights ('' = not persisted)", read_only=True),
    ParamSpec("fresh_start", False, "start learning from zero; refused when weights_dir holds weights, "
              "unless archive_weights", read_only=True),
    ParamSpec("archive_weights", False, "with fresh_start: first move the weights files in weights_dir to "
              "weights_dir/archive-<run>/ (never deleted)", read_only=True),
    ParamSpec("state_every", 10, "publish pam/ilc/state (the controller's signals, for a live view) every this many "
              "samples; 1 = every sample (costs loop time)", 1, 100000, read_only=True),
    ParamSpec("signals_block", 100, "samples per pam/ilc/signals message: every sample's signals, sent in blocks "
              "after the commands (the complete record, off the per-period path)", 1, 100000, read_only=True),
    ParamSpec("auto_advance", False, "request the next trial at the end of each trial"),
    ParamSpec("last_trial", -1, "with auto_advance: no request after this trial (-1: never stop)", -1, 10**9),
    ParamSpec("sensor_timeout_s", 0.5, "abort a running trial after this long without a joint state (s)",
              1e-3, 600.0),
    ParamSpec("frozen_sensor_s", 0.25, "abort a running trial when the joint state (angle and velocity) stays "
              "exactly the same for this long (s); 0 disables the check", 0.0, 600.0),
    REALTIME_PRIORITY,
)

ILC_THRESHOLDS = D.LOOP_THRESHOLDS + (
    D.Threshold("margin_min", 0.03, 0.0, "smallest barrier margin b_eps - |eps1| of the running (or last) trial, rad",
                below=True, low=-1e3, high=1e3),
    D.Threshold("saturated_pct", 10.0, 50.0, "share of the trial's samples with a clipped valve voltage, %",
                high=100.0),
    D.Threshold("filled_samples_window", 10, 100, "samples whose joint state never arrived, in the window"),
    D.Threshold("state_age_ms", 100.0, 1000.0, "time since the last joint state while a trial runs, ms"),
)


# on SIGINT/SIGTERM mid-trial: the preload command this many times over this long (s)
SHUTDOWN_RESENDS, SHUTDOWN_RESEND_S = 5, 0.05


def controller_param_table(name: str):
    """The controller's ParamSpec table as node parameters ``<controller>.<name>`` (read-only:
    the learned memory depends on them)."""
    return tuple(replace(s, name=f"{name}.{s.name}", read_only=True) for s in REGISTRY[name].PARAMS)


class _LiveTrial:
    """What the node itself keeps of the running trial (the rest is the TrialRunner's)."""

    __slots__ = ("k", "start", "last_stamp", "last_cmd", "watchdog", "margin_min", "joined_late", "x1_0_announced")

    def __init__(self, k, start, sensor_timeout_s, joined_late, x1_0_announced):
        self.k, self.start = k, start
        self.last_stamp = self.last_cmd = None
        self.watchdog = SensorWatchdog(sensor_timeout_s)
        self.watchdog.seen(time.monotonic())
        self.margin_min = float("inf")
        self.joined_late, self.x1_0_announced = joined_late, x1_0_announced


class IlcNode(Node):
    def __init__(self):
        super().__init__("ilc_node")
        choice = self.declare_parameter("controller", "barrier").value
        if choice not in REGISTRY:
            raise ValueError(f"controller={choice!r}: must be one of {controller_names()}")
        self.undeclare_parameter("controller")
        self.params = ParameterTable(self, NODE_PARAMS + controller_param_table(choice),
                                     cross_check=self._cross_check)
        p = self.params
        self.name_ = p["controller"]
        self.dt = 1.0 / p["rate_hz"]
        self.dt_ns = C.period_ns(self.dt)
        self.spec = TrialSpec(T=p["T"], dt=self.dt, t_delta=p["t_delta"], b_eps=p["b_eps"])
        self.N = self.spec.samples - 1
        gains = {s.name: p[f"{self.name_}.{s.name}"] for s in REGISTRY[self.name_].PARAMS}
        self.ctrl = make_controller(self.name_, gains, self.spec)
        self.valves = ValveStage(p["u_o"], p["delta_u"], ValveLimits(p["valve_v_min"], p["valve_v_max"],
                                                                     p["valve_rate_limit"]), self.dt)
        self.limits = StateLimits(p["angle_limit"], p["velocity_limit"])
        self.next_k = 0
        self.resumed_from = None
        self.archived_to = None
        try:                            # a folder that takes no file, or holds another run, stops the start
            self.store = WeightStore(p["weights_dir"]) if p["weights_dir"] else None
            if self.store is not None and p["fresh_start"]:
                self.archived_to = self.store.start_fresh(archive=p["archive_weights"])
                if self.archived_to:
                    self.get_logger().warning(f"fresh start: the earlier weights moved to {self.archived_to}")
            elif self.store is not None:
                rec = self.store.load_latest(controller=self.name_, params=self.ctrl.learning_params(),
                                             shapes=expected_shapes(self.ctrl))
                if rec is not None:
                    self.ctrl.load_memory(rec.memory, rec.k)
                    self.next_k = rec.k + 1
                    self.resumed_from = rec.path
        except WeightsError as exc:
            hint = " (fresh_start with archive_weights:=true moves them aside)" if p["fresh_start"] else ""
            raise ValueError(f"weights_dir={p['weights_dir']!r}: {exc}{hint}") from exc
        self.status = None
        self.references = {}            # k -> ReferenceSamples
        self.trial = None               # the running trial's node-side record (_LiveTrial, see _maybe_arm)
        self.runner = TrialRunner(self.ctrl, self.valves, self.spec, self.limits,
                                  frozen_limit=round(p["frozen_sensor_s"] / self.dt))
        self.loop_figures = ControllerLoopFigures(self.dt)
        self._done = set()              # trials already finished here
        self._closing = False
        self.bad_messages = dict.fromkeys(C.BAD_KINDS, 0)   # refused states and references, by kind
        self._joined_late = None        # k of a trial already running when this node came up
        self._refusal_logged = {}
        self.loop_stats = LoopStats(self.dt, break_after_s=0.05)   # one tick per computed sample; trials are segments
        self.trial_counts = collections.Counter()         # finished trials by status
        self.sample_counts = collections.Counter()        # samples, saturated, filled of the finished trials
        self.last_summary = None
        self._has_margin = "margin" in self.ctrl.SIGNALS
        self.diagnostics = D.NodeDiagnostics(self, "controller", self._diagnostics, ILC_THRESHOLDS)
        self.cmd_pub = self.create_publisher(JointState, C.VALVE_COMMAND, C.LOOP_QOS)
        self.state_pub = self.create_publisher(JointState, C.ILC_STATE, C.LOOP_QOS)
        self.summary_pub = self.create_publisher(String, C.TRIAL_SUMMARY, C.RECORD_QOS)
        self.trace_pub = self.create_publisher(Float64MultiArray, C.TRIAL_TRACE, C.TRACE_QOS)
        self.signals_pub = self.create_publisher(Float64MultiArray, C.ILC_SIGNALS, C.RECORD_QOS)
        self._command = C.PeriodCdr.valve_command()    # the serialized command, filled again every period
        self._signals_sent = 0          # samples of the running trial already out on pam/ilc/signals
        self.create_subscription(String, C.TRIAL_STATUS, self._on_status, C.LATCHED_QOS)
        # the serialized reference (7001 points at 1 kHz: read at once, pam_contract.contract.reference_from_cdr)
        self.create_subscription(JointTrajectory, C.REFERENCE, self._on_reference, C.LATCHED_QOS, raw=True)
        # the serialized state (pam_contract.cdr): no message object per period
        self._state_sub = self.create_subscription(JointState, C.JOINT_STATE, self._on_state, C.LOOP_QOS, raw=True)
        self.trial_reset = self.create_client(Trigger, C.TRIAL_RESET)
        self.create_timer(0.05, self._watchdog, clock=Clock(clock_type=ClockType.STEADY_TIME))
        # "i" first (a reader finds the sample index there); k and the measured state make each record
        # self-contained for a live view that may see it before the status or the joint state
        # the setpoint (x1d, x2d) of each sample rides with the state it was computed from: the
        # reference node stays off the per-period path
        self.field_names = (("i", "k", "x1", "x2", "x1d", "x2d") + tuple(self.ctrl.SIGNALS)
                            + ("valve_left", "valve_right"))
        self._state_every, self._block_size = p["state_every"], p["signals_block"]
        self._margin_col = self.field_names.index("margin") if self._has_margin else None
        self._state_record = C.NamedValuesCdr(self.field_names)     # pam/ilc/state, filled again
        apply_realtime_priority(self, p["realtime_priority"])
        how = (f"resumed from {self.resumed_from} (next trial {self.next_k})" if self.resumed_from else
               "fresh start" + (" (explicit)" if p["fresh_start"] else ""))
        self.get_logger().info(f"ilc up: {self.name_}, T={self.spec.T} s, dt={self.dt} s; {how}")

    @staticmethod
    def _cross_check(v):
        if not v["valve_v_min"] < v["valve_v_max"]:
            raise ValueError(f"valve_v_min={v['valve_v_min']} must be below valve_v_max={v['valve_v_max']}")
        if not v["valve_v_min"] <= v["u_o"] <= v["valve_v_max"]:
            raise ValueError(f"u_o={v['u_o']} outside the valve range [{v['valve_v_min']}, {v['valve_v_max']}]")
        if not 0.0 < v["t_delta"] < v["T"]:
            raise ValueError(f"t_delta={v['t_delta']} must lie in (0, T={v['T']})")
        name = v["controller"]
        trial_size_check(v["T"], 1.0 / v["rate_hz"], name,
                         {k.split(".", 1)[1]: x for k, x in v.items() if k.startswith(name + ".")})

    # -- trial set-up ---------------------------------------------------------------------------
    def _refuse(self, what: str, kind: str, reason: str) -> None:
        """Count a refused message by kind (``bad_messages``); log it, at most once a second per kind."""
        self.bad_messages[kind] += 1
        now = time.monotonic()
        if now - self._refusal_logged.get(kind, -1e9) >= 1.0:
            self._refusal_logged[kind] = now
            self.get_logger().warning(f"{what} refused [{kind}] ({self.bad_messages[kind]} so far): {reason}")

    def _on_reference(self, data: bytes) -> None:
        try:
            r = C.reference_from_cdr(data)
        except C.BadMessage as exc:
            self._refuse("reference", exc.kind, str(exc))
            return
        self.references = {r["k"]: ReferenceSamples(r["t"], r["x1d"], r["x2d"], r["dx2d"], r["reference"])}
        self._maybe_arm()

    def _on_status(self, msg: String) -> None:
        first = self.status is None
        try:
            self.status = C.json_from(msg)
        except ValueError:
            return
        if first and self.status["phase"] == "running":
            # latched from before this node started (a restart, e.g. after kill -9): joined only if the
            # plant still holds the start pose (nobody answered yet), see _on_state
            self._joined_late = self.status["k"]
        if self.trial is not None and self.status["k"] != self.trial.k and self.status["phase"] == "running":
            self._finish("aborted", f"superseded by trial {self.status['k']}")
        elif (self.trial is not None and self.status["k"] == self.trial.k
              and self.status["phase"] in ("ended", "aborted")):
            # the reference node ended this trial before it finished here (a trial reset during it):
            # stop answering now, before the plant's reset pose is taken for a sample of this trial
            self._finish("aborted", f"trial reset during the trial: {self.status.get('reason', '')}")
        self._maybe_arm()

    def _maybe_arm(self) -> None:
        s = self.status
        if s is None or s["phase"] != "running" or s["k"] not in self.references:
            return
        if self.trial is not None and self.trial.k == s["k"]:
            return
        if self.trial is None and (s["k"] in self._done or s["k"] < self.next_k):
            return      # finished here, or already learned (a restart while its status is latched)
        k = s["k"]
        ref = self.references[k]
        p = self.params
        mismatch = trial_facts_mismatch(s, self.dt, self.spec.T, self.spec.samples, len(ref), p["u_o"],
                                        p["valve_v_min"], p["valve_v_max"])
        if mismatch:
            self._refuse("reference", "reference_grid", mismatch)
        if k != self.next_k:
            self.get_logger().warning(f"trial {k} starts; the learned memory expects trial {self.next_k}")
        x1_0 = None if s.get("x1_0") is None else float(s["x1_0"])
        self.trial = _LiveTrial(k, int(s["start_ns"]), p["sensor_timeout_s"], k == self._joined_late, x1_0)
        # with the x1(0) the plant reported, the controller's trial begins now: sample 0 is answered at once
        self.runner.prepare(k, ref, None if mismatch else x1_0)
        self._signals_sent = 0
        self.loop_figures.begin()
        if mismatch:
            self._finish("aborted", mismatch)
            return
        gc.disable()       # no collector pause inside the trial; collected at its end

    # -- per period -------------------------------------------------------------------------------
    def _on_state(self, data: bytes) -> None:
        arrived = time.perf_counter_ns()
        try:
            stamp, x1, x2 = C.joint_state_from_cdr(data)
        except C.BadMessage as exc:
            self._refuse("joint state", exc.kind, str(exc))   # never reaches the law, nor the watchdog
            return
        tr = self.trial
        if tr is None:
            return
        if tr.last_stamp is not None and stamp < tr.last_stamp:
            self._refuse("joint state", "stamp_backwards",
                         f"stamp {stamp} ns is older than the last sample's {tr.last_stamp} ns")
            return
        runner = self.runner
        if not runner.begun and stamp >= tr.start:
            tr.start = stamp      # sample 0: the first state at or after the reset (the plant holds it)
        i = C.sample_index(stamp, tr.start, self.dt_ns)
        if i < 0:
            return
        tr.watchdog.seen(time.monotonic())
        if i < runner.next_i:
            if stamp == tr.last_stamp and tr.last_cmd is not None:
                C.publish(self, self.cmd_pub, tr.last_cmd)     # a re-sent state: the same answer again
            return
        self.loop_stats.tick()
        if not runner.begun and tr.joined_late:
            refusal = late_join_refusal(x1, x2, tr.x1_0_announced)
            if refusal is not None:       # the trial ran before this node came up: sample 0 is gone
                self._finish("aborted", f"trial {tr.k} was {refusal}")
                return
        u_l, u_r = runner.sample(i, x1, x2)
        cmd = self._command.fill(stamp, u_l, u_r)
        tr.last_stamp, tr.last_cmd = stamp, cmd
        if not self._closing:
            C.publish(self, self.cmd_pub, cmd)
            i = runner.next_i - 1            # the sample just computed (the last of those filled)
            self.loop_figures.record(arrived, time.perf_counter_ns(), i)
            # observability after the command, and off the per-period path: every computed sample's
            # signals go out in blocks (pam/ilc/signals) read from the record the runner keeps anyway;
            # a decimated live view on pam/ilc/state
            if runner.next_i - self._signals_sent >= self._block_size:
                self._flush_signals(tr.k)
            if i % self._state_every == 0:
                sig, ref = self.ctrl.last(), runner.reference
                row = ([i, tr.k, x1, x2, ref.x1d[i], ref.x2d[i]] + [sig[n] for n in self.ctrl.SIGNALS]
                       + [u_l, u_r])
                C.publish(self, self.state_pub, self._state_record.fill(stamp, row))
        if runner.outcome is not None:
            self._finish(*runner.outcome)

    def _diagnostics(self) -> D.Report:
        """/diagnostics (1 Hz, off the loop): loop rate and jitter, trial phase and k, barrier margin,
        saturation, stale input (state age, samples filled), refused messages."""
        tr, st, last = self.trial, self.status or {}, self.last_summary
        run = self.runner
        running = tr is not None and run.begun
        sig = self.ctrl.last() if running and self._has_margin else {}
        if running:
            samples, saturated, filled = len(run.X1), run.saturated, run.filled
            margin_min = None
            if self._has_margin:     # the blocks sent so far, and the samples since (at most a block)
                _, tail = run.signal_rows(self._signals_sent, ("margin",))
                margin_min = min([tr.margin_min, *tail[:, 0].tolist()])
                margin_min = margin_min if margin_min < float("inf") else None
        elif last is not None:
            samples, saturated, filled = last["samples"], last["saturated"], last["filled_samples"]
            margin_min = (self.spec.b_eps - last["J"] if self._has_margin and last["J"] is not None
                          and last["J"] == last["J"] else None)
        else:
            samples = saturated = filled = margin_min = None
        realtime = not self.get_parameter("use_sim_time").value
        values = {"controller": self.name_, "phase": "running" if tr is not None else st.get("phase", "idle"),
                  "k": tr.k if tr is not None else st.get("k"), "sample": run.next_i - 1 if tr is not None else None,
                  "N": self.N, "next_k": self.next_k, "b_eps": self.spec.b_eps,
                  "margin": sig.get("margin"),
                  "margin_min": margin_min,
                  "saturated_trial": saturated,
                  "saturated_pct": 100.0 * saturated / samples if samples else None,
                  "filled_samples_trial": filled,
                  "state_age_ms": tr.watchdog.age(time.monotonic()) * 1e3 if tr is not None else None,
                  # matched joint-state publishers (the plant or a rig's driver): 0 = this node hears no sensor
                  "joint_state_publishers": self._state_sub.get_publisher_count(),
                  "last_trial": last["k"] if last else None, "last_status": last["status"] if last else None,
                  "last_J": last["J"] if last else None,
                  **{f"trials_{s}": self.trial_counts[s] for s in ("ok", "aborted", "diverged")},
                  **D.loop_values(self.loop_stats.window(), self.params["rate_hz"] if realtime else None)}
        refused, counters = D.refused_counts(self.bad_messages)
        values.update(refused)
        current = (len(run.X1), run.saturated, run.filled) if tr is not None else (0, 0, 0)
        for key, now in zip(("samples", "saturated", "filled_samples"), current):
            counters[key] = self.sample_counts[key.replace("_samples", "")] + now
        problems = []
        if last is not None and last["status"] != "ok":
            problems.append((D.WARN, f"trial {last['k']} {last['status']}: {last['reason']}"))
        return D.Report(values, counters, problems)

    def _flush_signals(self, k: int) -> None:
        """The samples computed since the last block, as one pam/ilc/signals message; the running
        trial's smallest barrier margin follows them (read by the 1 Hz diagnostics)."""
        end, rows = self.runner.signal_rows(self._signals_sent, self.field_names)
        self._signals_sent = end
        if not len(rows):
            return
        tr = self.trial
        if self._has_margin and tr is not None:
            tr.margin_min = min(tr.margin_min, float(rows[:, self._margin_col].min()))
        if not self._closing:
            C.publish(self, self.signals_pub, C.signals_block_msg(k, self.field_names, rows))

    def _watchdog(self) -> None:
        tr = self.trial
        if tr is not None:
            reason = tr.watchdog.expired(time.monotonic())
            if reason is not None:
                self._finish("aborted", reason)

    # -- trial end --------------------------------------------------------------------------------
    def _finish(self, status: str, reason: str) -> None:
        """End the running trial (its own outcome, or an outside reason), store what it taught,
        publish its trace and summary, and with auto_advance request the next trial."""
        tr = self.trial
        self.trial = None
        k = tr.k
        self._done.add(k)
        self._flush_signals(k)
        rec = self.runner.finish(status, reason)
        status, reason = rec.status, rec.reason
        run = self.runner
        entry = {**rec.entry, **self.loop_figures.figures(run.filled, run.longest_gap)}
        self.trial_counts[status] += 1
        self.sample_counts.update(samples=rec.samples, saturated=run.saturated, filled=run.filled)
        self.last_summary = {**entry, "samples": rec.samples}
        if self.store is not None and rec.begun:
            memory = self.ctrl.memory()
            if memory:
                try:
                    entry["weights"] = self.store.save(k=k, controller=self.name_, params=self.ctrl.learning_params(),
                                                       memory=memory, meta={"status": status, "J": rec.metrics["J"]})
                except (WeightsError, OSError) as exc:
                    self.get_logger().error(f"trial {k}: weights not stored: {exc}")
        self.next_k = k + 1
        gc.enable()
        gc.collect()
        if self._closing:
            return
        C.publish(self, self.trace_pub, C.trace_msg(k, rec.columns))
        C.publish(self, self.summary_pub, C.json_msg(entry))
        self.get_logger().info(f"trial {k} {status}{': ' + reason if reason else ''}; J = {rec.metrics['J']:.6f} rad")
        last = self.params["last_trial"]
        if self.params["auto_advance"] and (last < 0 or k < last):
            if self.trial_reset.service_is_ready():
                self.trial_reset.call_async(Trigger.Request())
            else:
                self.get_logger().error("auto_advance: trial reset service not available")

    def shutdown(self) -> None:
        """On SIGINT/SIGTERM (run_node calls this while the context is still valid): a running
        trial is dropped unlearned and unstored (a restart runs it again) and the last command is
        the preload voltage on both valves, answering the newest sample."""
        self._closing = True
        tr = self.trial
        if tr is None:
            return
        self.trial = None
        stamp = tr.last_stamp if tr.last_stamp is not None else tr.start
        msg = C.valve_command_msg(stamp, self.valves.u_o, self.valves.u_o)
        # best effort, and this process is about to go: the preload command is sent a few times over
        # SHUTDOWN_RESEND_S, so that one lost message, or a reader that takes it only after this
        # process (and its shared-memory segment) is gone, does not leave the valves pushed until
        # the plant's stale-command duty acts
        sent = False
        for n in range(SHUTDOWN_RESENDS):
            if n:
                time.sleep(SHUTDOWN_RESEND_S / (SHUTDOWN_RESENDS - 1))
            sent = C.publish(self, self.cmd_pub, msg) or sent
        self.get_logger().warning(f"stopping during trial {tr.k} (sample {self.runner.next_i}): aborted, nothing "
                                  f"learned or stored; {'sent' if sent else 'could not send'} the preload command "
                                  f"{self.valves.u_o} V ({SHUTDOWN_RESENDS} times over {SHUTDOWN_RESEND_S * 1e3:.0f} ms)")


def main(args=None):
    return run_node(IlcNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
