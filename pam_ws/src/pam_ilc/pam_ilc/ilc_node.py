"""ilc_node: the learning controller closing the loop over the topic contract (a thin shell).

Every controller-side duty is pam_core.ilc.controller_side.ControllerSide: arming, the state's
sample index, the state and status rules, late join, refusals, margins, the trial's end with its
summary entry, and the store of what was learned (resume, fresh start, archive), over the
TrialRunner that pam_offline.runner.run_trial drives too.  This node declares the parameters,
decodes the contract's messages, hands them to the controller side, publishes what it returns
(the command with the state's stamp, the signals blocks, the live state record, the trace and
the summary), runs the stale-sensor timer and, with auto_advance, requests the next trial.
An arm (parameter ``joints``): pam_ilc.arm_wire's messages and controller side, per joint.
"""
from __future__ import annotations

import time
from dataclasses import replace

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from pam_interfaces.msg import TrialStatus

from pam_core import sections
from pam_core.arm import joint_names
from pam_core.ilc.controller_side import ControllerConfig, source_refusal
from pam_core.ilc.controllers import REGISTRY, controller_names
from pam_core.params import ParamSpec
from pam_core.plugins import PluginError
from pam_contract import contract, records
from pam_ilc import arm_wire
from pam_ros import diagnostics
from pam_ros.params import REALTIME_PRIORITY, ParameterTable, apply_realtime_priority, node_log, run_node

# the trial, plant and valve facts are the entries of the configuration sections (pam_core.sections:
# the same entries the plant and reference nodes and pam_offline's YAML use), read-only here
NODE_PARAMS = (
    ParamSpec("controller", "barrier", "control law (entry points pam_ws.controllers)",
              choices=tuple(controller_names()), read_only=True),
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
    REALTIME_PRIORITY, arm_wire.ENGINE,
    ParamSpec("joints", "", "an arm: its joints' names, comma-separated, in order (docs/arm.md), each joint's "
              "valves, limits and gains then joints.<name>.*; empty: one joint", read_only=True),
)

ILC_THRESHOLDS = diagnostics.LOOP_THRESHOLDS + (
    diagnostics.Threshold("margin_min", 0.03, 0.0, "smallest barrier margin b_eps - |eps1| of the running (or last) "
                          "trial, rad", below=True, low=-1e3, high=1e3),
    diagnostics.Threshold("saturated_pct", 10.0, 50.0, "share of the trial's samples with a clipped valve voltage, %",
                          high=100.0),
    diagnostics.Threshold("filled_samples_window", 10, 100, "samples whose joint state never arrived, in the window"),
    diagnostics.Threshold("state_age_ms", 100.0, 1000.0, "time since the last joint state while a trial runs, ms"),
)


# on SIGINT/SIGTERM mid-trial: the preload command this many times over this long (s)
SHUTDOWN_RESENDS, SHUTDOWN_RESEND_S = 5, 0.05


def controller_param_table(name: str):
    """The controller's ParamSpec table as node parameters ``<controller>.<name>`` (read-only:
    the learned memory depends on them)."""
    return tuple(replace(s, name=f"{name}.{s.name}", read_only=True) for s in REGISTRY[name].PARAMS)


class IlcNode(Node):
    def __init__(self):
        super().__init__("ilc_node")
        choice = self.declare_parameter("controller", "barrier").value
        try:
            REGISTRY[choice]          # not installed, installed twice, fails to import: refused, one line
        except PluginError as exc:
            raise ValueError(f"controller={choice!r}: {exc.detail}") from exc
        names = joint_names(self.declare_parameter("joints", "").value, "the ILC node's")
        self.undeclare_parameter("controller")
        self.undeclare_parameter("joints")
        table = NODE_PARAMS + controller_param_table(choice) + arm_wire.arm_params(names, choice)
        self.params = p = ParameterTable(self, table, cross_check=ControllerConfig.from_values)
        values, kw = {s.name: p[s.name] for s in table}, {"log": node_log(self), "bad_kinds": contract.BAD_KINDS}
        # ValueError (weights that stop the start, a law the engine does not run): refused, exit 2
        self.side = side = arm_wire.controller_side(names, values, p, **kw)
        self.wire = arm_wire.ArmWire(names) if names else arm_wire.JointWire()
        self._closing = False
        self.diagnostics = diagnostics.NodeDiagnostics(self, "controller", self._diagnostics, ILC_THRESHOLDS)
        self._quiet_moment = self.diagnostics.loop_slot
        self.cmd_pub = self.create_publisher(JointState, contract.VALVE_COMMAND, contract.LOOP_QOS)
        self.state_pub = self.create_publisher(JointState, contract.ILC_STATE, contract.LOOP_QOS)
        self.record_pubs = self.wire.publishers(self)        # the trial's end: trace(s) and summary
        self.signals_pub = self.create_publisher(Float64MultiArray, contract.ILC_SIGNALS, contract.RECORD_QOS)
        self._command = self.wire.command                     # the serialized command, filled again every period
        self._command_trial = None                            # the trial id it carries
        self._state_record = contract.NamedValuesCdr(side.field_names)     # pam/ilc/state, filled again
        self.create_subscription(TrialStatus, contract.TRIAL_STATUS, self._on_status, contract.LATCHED_QOS)
        # the serialized reference (7001 points at 1 kHz: read at once, pam_contract.contract.reference_from_cdr)
        self.create_subscription(JointTrajectory, contract.REFERENCE, self._on_reference, contract.LATCHED_QOS,
                                 raw=True)
        # the serialized state (pam_contract.cdr): no message object per period
        self._state_sub = self.create_subscription(JointState, contract.JOINT_STATE, self._on_state,
                                                   contract.LOOP_QOS, raw=True)
        self.trial_reset = self.create_client(Trigger, contract.TRIAL_RESET)
        self.create_timer(0.05, self._watchdog, clock=Clock(clock_type=ClockType.STEADY_TIME))
        apply_realtime_priority(self, p["realtime_priority"])
        self.get_logger().info(f"ilc up: {side.describe_start()}")

    # -- inputs: decoded here, handed to the controller side --------------------------------------
    def _on_reference(self, data: bytes) -> None:
        try:
            k, ref, trial_id = self.wire.reference(data)
        except contract.BadMessage as exc:
            self.side.refuse("reference", exc.kind, str(exc))
            return
        if not self._foreign("reference", contract.REFERENCE):
            self._publish(self.side.reference(k, ref, trial_id))

    def _on_status(self, msg: TrialStatus) -> None:
        try:
            status = records.status_from(msg)
        except contract.BadMessage as exc:
            self.side.refuse("trial status", exc.kind, str(exc))
            return
        if not self._foreign("trial status", contract.TRIAL_STATUS):
            self._publish(self.side.trial_status(status))

    def _foreign(self, what: str, topic: str) -> bool:
        """Whether the graph says a message on ``topic`` cannot be the stack's reference node's
        (refused, foreign_source); rclpy's message info names no publisher, so the topic's are asked."""
        found = [(p.node_name, p.node_namespace) for p in self.get_publishers_info_by_topic(topic)]
        why = source_refusal(found, self.get_namespace())
        if why is not None:
            self.side.refuse(what, "foreign_source", why)
        return why is not None

    def _on_state(self, data: bytes) -> None:
        arrived = time.perf_counter_ns()
        try:
            stamp, x1, x2 = self.wire.state(data)
        except contract.BadMessage as exc:
            self.side.refuse("joint state", exc.kind, str(exc))   # never reaches the law, nor the watchdog
            return
        outputs = self.side.state(stamp, x1, x2, self._send, arrived)
        if outputs:                        # most periods: nothing but the command, already sent
            self._publish(outputs)
        self._quiet_moment()               # a due /diagnostics status, right after the command

    def _send(self, stamp: int, u_l: float, u_r: float) -> None:
        if not self._closing:
            trial_id = self.side.trial.trial_id
            if trial_id is not self._command_trial:        # a new trial: its id on every command from now
                self._command.trial(trial_id or contract.NO_TRIAL)
                self._command_trial = trial_id
            contract.publish(self, self.cmd_pub, self._command.fill(stamp, u_l, u_r))

    def _watchdog(self) -> None:
        self._publish(self.side.watchdog())

    # -- outputs ----------------------------------------------------------------------------------
    def _publish(self, outputs) -> None:
        """What the controller side returned, in its order (pam_core.ilc.controller_side.Output)."""
        for out in outputs:
            if self._closing:
                return
            self._publish_signals(out.k, out.signals)
            if out.state is not None:
                contract.publish(self, self.state_pub, self._state_record.fill(*out.state))
            if out.finished is not None:
                self._publish_finished(out.finished)

    def _publish_signals(self, k, rows) -> None:
        if rows is not None and len(rows):
            contract.publish(self, self.signals_pub, contract.signals_block_cdr(k, self.side.field_names, rows))

    def _publish_finished(self, f) -> None:
        """A trial's end: its last signals, trace and summary, its log line; with auto_advance the
        next trial (never after a trial whose learning could not be stored)."""
        self._publish_signals(f.k, f.signals)
        for topic, msg in self.wire.finished(f):         # the trace (per joint of an arm) and the summary
            contract.publish(self, self.record_pubs[topic], msg)
        self.side.log(*self.side.end_line(f))      # an error for a trial whose learning could not be stored
        if f.request_next:
            if self.trial_reset.service_is_ready():
                self.trial_reset.call_async(Trigger.Request())
            else:
                self.get_logger().error("auto_advance: trial reset service not available")

    def _diagnostics(self):
        """/diagnostics (1 Hz, in the loop's quiet moments): loop rate and jitter, trial phase and k,
        barrier margin, saturation, stale input (state age, samples filled), refused messages; in two
        steps (the loop window, then the rest: pam_ros.diagnostics), the Report its return value."""
        realtime = not self.get_parameter("use_sim_time").value
        loop = diagnostics.loop_values(self.side.loop_stats.window(), self.params["rate_hz"] if realtime else None)
        yield
        values, counters, problems = self.side.diagnostics(self._state_sub.get_publisher_count(), loop)
        refused, bad = diagnostics.refused_counts(self.side.refusals.counts)
        values.update(refused)
        return diagnostics.Report(values, {**bad, **counters}, [(diagnostics.WARN, text) for text in problems])

    def shutdown(self) -> None:
        """On SIGINT/SIGTERM (run_node calls this while the context is still valid): a running
        trial is dropped unlearned and unstored (a restart runs it again) and the last command is
        the preload voltage on both valves, answering the newest sample."""
        self._closing = True
        dropped = self.side.shutdown()
        if dropped is None:
            return
        k, stamp, sample = dropped
        u_l, u_r = self.wire.preload(self.side)
        msg = self._command.fill(stamp, u_l, u_r)          # of the dropped trial's id (its last command's)
        # best effort, and this process is about to go: the preload command is sent a few times over
        # SHUTDOWN_RESEND_S, so that one lost message, or a reader that takes it only after this
        # process (and its shared-memory segment) is gone, does not leave the valves pushed until
        # the plant's stale-command duty acts
        sent = False
        for n in range(SHUTDOWN_RESENDS):
            if n:
                time.sleep(SHUTDOWN_RESEND_S / (SHUTDOWN_RESENDS - 1))
            sent = contract.publish(self, self.cmd_pub, msg) or sent
        self.get_logger().warning(f"stopping during trial {k} (sample {sample}): aborted, nothing "
                                  f"learned or stored; {'sent' if sent else 'could not send'} the preload command "
                                  f"{u_l} V ({SHUTDOWN_RESENDS} times over {SHUTDOWN_RESEND_S * 1e3:.0f} ms)")


def main(args=None):
    return run_node(IlcNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
