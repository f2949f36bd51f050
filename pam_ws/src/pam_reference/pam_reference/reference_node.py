"""reference_node: the ROS shell of the trial lifecycle (pam_core.trial_lifecycle.TrialLifecycle).

On a trial reset (service pam/trial/reset) the lifecycle ends the current trial, advances k (the
first reset starts trial ``first_trial``) and this node resets the plant through pam/plant/reset,
once the status readers have acknowledged that end (the plant refuses a reset during a trial);
once the plant answers with x1(0) and the stamp of the trial's sample 0, the node publishes the
whole reference of trial k (latched, stamped with that start_ns) and the trial status ``running``
(latched).  The answer to the trial reset says k at once; the trial starts when the status says
so.  The ILC node's summary of trial k marks it ``ended`` / ``aborted``.  The node is off the
per-period path: it neither reads nor publishes anything per sample (the setpoint of each computed
sample travels in the ILC node's pam/ilc/state and pam/ilc/signals, fields x1d and x2d); the
running trial's sample, for /diagnostics and a superseding reset, is read off the clock.

The lifecycle's rules (supervision of a silent controller, the plant's facts and the refusal of a
plant with another dt, the plant reset time-out, refused records, a reference outside the joint's
reach: the first trial's refused at start, each later one at its reset) are in pam_core.trial_lifecycle;
this node decodes, calls the plant reset, publishes what the lifecycle returns, runs its timer
and declares the parameters.

A run of trials (the action pam/run_trials, pam_reference.run_trials over pam_core.trial_run):
a goal runs its trials one after another through the same trial reset; while it lasts a
pam/trial/reset call is refused with the reason, and a second goal is rejected.  Its feedback
reads the controller's pam/ilc/signals blocks and the plant's pam/plant/loop while a run is under
way (never a per-period topic).

The graph guard (pam_core.graph_guard; docs/safety.md, "The graph guard"): at each trial reset the
node reads the graph (pam_ros.graph.view) and the lifecycle refuses the reset unless each loop
topic has exactly its one publisher and each trial service its one server, from the expected
nodes: ``expected_plant_node`` (pam/joint_state, pam/plant/reset), ``expected_ilc_node``
(pam/valve_command) and this node itself (pam/reference, pam/trial/status, pam/trial/reset).
While a trial runs the same 10 Hz timer reads the loop topics' publisher counts
(pam_ros.graph.LoopGraph), and their full view when a count changed or at least once a second (the
lifecycle's graph_tick); a publisher that appeared on a loop topic aborts the trial (the ILC stops
answering it; the plant's stale-command duty then puts the valves at preload).

An arm (parameter ``joints``: its names; pam_core.reference.arm_references): each joint's references
and reach from ``joints.<name>.trajectories`` and ``joints.<name>.<limits key>``, one lifecycle for
all joints (one trial reset, one status and trial id, the plant's one reset of every joint, its
facts checked per joint), the reference of trial k of every joint in one pam/reference message
(pam_contract.contract.ArmContract.reference_cdr: the plant's facts per joint in its header).
``joints`` empty is exactly the node without an arm.
"""
from __future__ import annotations

import time

from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from pam_interfaces.msg import TrialStatus, TrialSummary

from pam_contract import contract, records
from pam_core import graph_guard, sections
from pam_core.arm import joint_names
from pam_core.params import ParamSpec
from pam_core.reference.arm_references import arm_reference_params, arm_references_of
from pam_core.reference.trajectories import load_set
from pam_core.trial_lifecycle import Step, TrialLifecycle
from pam_ros import diagnostics, graph
from pam_ros.params import ParameterTable, node_log, run_node
from pam_reference.run_trials import RunTrialsServer

REFERENCE_PARAMS = (
    # the entries the other nodes declare (t_delta: the running J of a run's feedback, (29))
    *sections.read_only(sections.pick(sections.TRIAL, "rate_hz", "T", "t_delta")),
    *sections.read_only(sections.SECTIONS["limits"]),       # the reach every trial's reference must stay in
    ParamSpec("trajectories", "paper", "'paper' for (74)-(75), or the path of a trajectory-set YAML file",
              read_only=True),
    ParamSpec("first_trial", 0, "trial index k of the first trial reset", 0, 10**9, read_only=True),
    ParamSpec("plant_reset_timeout_s", 5.0, "how long to wait for the plant reset answer (s)", 0.01, 600.0),
    ParamSpec("expected_plant_node", "/plant_node", "the node that must be the one publisher of pam/joint_state and "
              "server of pam/plant/reset at a trial reset (a rig's driver may have another name; no leading '/': "
              "the root namespace)", read_only=True),
    ParamSpec("expected_ilc_node", "/ilc_node", "the node that must be the one publisher of pam/valve_command at a "
              "trial reset", read_only=True),
    ParamSpec("graph_guard", True, "refuse a trial reset unless the graph is the stack's, abort a trial when a "
              "publisher appears on a loop topic (false: the plant's trial identity and the ILC's source rules "
              "alone keep strays out)", read_only=True),
    ParamSpec("joints", "", "an arm: its joints' names, comma-separated, in order (docs/arm.md), each joint's "
              "references and reach then joints.<name>.*; empty: one joint", read_only=True),
    ParamSpec("supervision_margin_s", 5.0, "a trial still without a summary T + this long after its start is "
              "aborted (controller silent); /clock time in lockstep (wall time while it stands still), wall time "
              "in realtime", 0.1, 3600.0),
)


LEVELS = {"error": diagnostics.ERROR, "warning": diagnostics.WARN}
STATUS_ACK_TIMEOUT = Duration(seconds=0.5)


class ReferenceNode(Node):
    def __init__(self):
        super().__init__("reference_node")
        joints = self.joints = joint_names(self.declare_parameter("joints", "").value, "the reference node's")
        self.undeclare_parameter("joints")
        self.params = ParameterTable(self, REFERENCE_PARAMS + arm_reference_params(joints))
        p = self.params
        dt = 1.0 / p["rate_hz"]
        self.plant_reset = self.create_client(Trigger, contract.PLANT_RESET)
        self.arm = contract.ArmContract(joints) if joints else None     # one joint: today's reference
        try:
            references, reach = (arm_references_of(joints, p.values) if joints
                                 else (load_set(p["trajectories"]), sections.reach(p)))
            self.lifecycle = TrialLifecycle(
                references, p["T"], dt, p["first_trial"], p["supervision_margin_s"],
                plant_service=self.plant_reset.srv_name, encode_reference=self._encode_reference,
                clock=lambda: self.get_clock().now().nanoseconds, wall=time.monotonic, log=node_log(self),
                reach=reach, guard=self._expected_graph() if p["graph_guard"] else None, joints=joints)
        except (OSError, KeyError, TypeError) as exc:
            raise ValueError(f"trajectories={p['trajectories']!r}: {exc}") from exc
        self._closing = False
        self.diagnostics = diagnostics.NodeDiagnostics(self, "trials", self._diagnostics)   # no loop thresholds
        self.ref_pub = self.create_publisher(JointTrajectory, contract.REFERENCE, contract.LATCHED_QOS)
        self.status_pub = self.create_publisher(TrialStatus, contract.TRIAL_STATUS, contract.LATCHED_QOS)
        self.create_subscription(TrialSummary, contract.TRIAL_SUMMARY, self._on_summary, contract.RECORD_QOS)
        self.create_service(Trigger, contract.TRIAL_RESET, self._on_trial_reset)
        self.runs = RunTrialsServer(self, self.lifecycle, self._reset_step, self._do, p["t_delta"], joints)
        # steady time: in lockstep a restarted plant's /clock starts again at 0 (or stops), and a
        # sim-time timer would never fire to time out a reset sent to the plant that died
        self.loop_graph = graph.LoopGraph(self)
        self.create_timer(graph_guard.CHECK_PERIOD_S, self._check, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._publish_status(self.lifecycle.status)
        refs = f"joints {','.join(joints)}" if joints else p["trajectories"]
        self.get_logger().info(f"reference up: {refs} T={self.lifecycle.T} s dt={dt} s, first trial {p['first_trial']}")

    def _expected_graph(self):
        """The stack's graph: the expected plant and ILC nodes (full names), this node itself."""
        def full(name: str) -> str:
            return name if name.startswith("/") else "/" + name
        p = self.params
        return graph_guard.expected(full(p["expected_plant_node"]), full(p["expected_ilc_node"]),
                                    self.get_fully_qualified_name())

    def _encode_reference(self, k: int, ref):
        """The reference of trial k as the bytes on the wire, stamped once the trial starts; an
        arm's, ``(start_ns, trial_id, facts) -> bytes``: encoded once the plant's facts are known."""
        dt = self.lifecycle.dt
        if self.arm is None:
            return contract.reference_cdr(k, ref.name, 0, dt, ref.x1d, ref.x2d, ref.dx2d)
        return lambda start_ns, trial_id, facts: self.arm.reference_cdr(
            k, ref.reference_names, start_ns, dt, *ref.columns(), trial_id, facts)

    def _stamped_reference(self, step: Step) -> bytes:
        if self.arm is None:
            return contract.stamp_reference(step.reference, step.start_ns, step.trial_id)
        return step.reference(step.start_ns, step.trial_id, step.facts)

    def _publish_status(self, status: dict) -> None:
        if not self._closing:
            contract.publish(self, self.status_pub, records.status_msg(status))

    def _do(self, step: Step) -> None:
        """What the lifecycle returned: the reference, the statuses, the plant reset call."""
        if step.reference is not None and not self._closing:
            contract.publish(self, self.ref_pub, self._stamped_reference(step))
        for status in step.statuses:
            self._publish_status(status)
            self.runs.status(status)
        if step.reset_plant is not None:
            # the plant refuses a reset until it has heard the end of its running trial: the statuses
            # published so far are acknowledged by their readers first (bounded: a reader that never
            # acknowledges delays the reset by at most this much), then the reset goes out
            if not self._closing:
                self.status_pub.wait_for_all_acked(STATUS_ACK_TIMEOUT)
            k = step.reset_plant
            future = self.plant_reset.call_async(Trigger.Request())
            future.add_done_callback(lambda fut, k=k: self._on_plant_reset(k, fut))

    # -- callbacks ------------------------------------------------------------------------------
    def _reset_step(self) -> Step:
        """A trial reset (the service's, or a run's), done: the lifecycle's Step."""
        guarded = self.lifecycle.guard is not None
        step = self.lifecycle.trial_reset(self.plant_reset.service_is_ready(), graph.view(self) if guarded else None)
        self._do(step)
        return step

    def _on_trial_reset(self, request, response):
        refusal = self.runs.reset_refusal()          # a run of trials owns the resets while it lasts
        if refusal is not None:
            self.get_logger().warning(f"trial reset {refusal}")
            response.success, response.message = False, refusal
            return response
        response.success, response.message = self._reset_step().answer
        return response

    def _on_plant_reset(self, k: int, future) -> None:
        try:
            answer = future.result()
            if not answer.success:
                raise RuntimeError(answer.message)
            record = contract.json_from(answer.message)
        except Exception as exc:  # the plant's answer is outside this process: the lifecycle reports it
            record = exc
        self._do(self.lifecycle.plant_reset_answered(k, record))

    def _on_summary(self, msg: TrialSummary) -> None:
        try:
            record = records.summary_from(msg)
        except contract.BadMessage as exc:
            self.lifecycle.refuse("trial summary", exc.kind, str(exc))
            return
        self._do(self.lifecycle.summary(record))
        self.runs.summary(record)

    def _check(self) -> None:
        p = self.params
        self._do(self.lifecycle.graph_tick(self.loop_graph.counts, self.loop_graph.view))   # the guard, off the loop
        self._do(self.lifecycle.tick(self.plant_reset.service_is_ready(), p["plant_reset_timeout_s"],
                                     p["supervision_margin_s"]))
        self.runs.advance()

    def _diagnostics(self) -> diagnostics.Report:
        """/diagnostics (1 Hz): trial phase and k, progress (by the clock), refusals."""
        values = self.lifecycle.diagnostic_values()
        refused, counters = diagnostics.refused_counts(self.lifecycle.refusals.counts)
        values.update(refused)
        values.update(self.runs.diagnostic_values())
        problems = [(LEVELS[level], text) for level, text in self.lifecycle.problems()]
        return diagnostics.Report(values, counters, problems)

    def shutdown(self) -> None:
        self._closing = True


def main(args=None):
    return run_node(ReferenceNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
