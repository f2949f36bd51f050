"""The action ``pam/run_trials`` (pam_interfaces/action/RunTrials) of the reference node: the ROS
shell of pam_core.trial_run (the run's rules, its feedback figures and cancel are there).

The node hands this object every trial status it publishes (:meth:`RunTrialsServer.status`)
and every controller summary it hears (:meth:`RunTrialsServer.summary`), asks it whether a
pam/trial/reset call is refused (:meth:`RunTrialsServer.reset_refusal`) and calls
:meth:`RunTrialsServer.advance` from its 10 Hz timer.  The object itself reads the controller's
pam/ilc/signals blocks (the running J, sample and barrier margin of the feedback) and the plant's
pam/plant/loop figures (its on-time) only while a run is under way: the subscriptions are made at
the goal's start and dropped at its end, so the node stays off the controller's per-sample records
otherwise (an arm's blocks name every joint's columns ``<joint>.<field>``: the feedback's J and
margin are then the worst joint's, pam_core.trial_run.ArmFigures).  It does the run's trial resets through
the node's own reset (``reset()``, the same path as the service: the graph guard, the reach) and
publishes what that returns (``do(step)``).

A goal that cannot start (pam_core.trial_run.goal_refusal) is rejected: an action's goal
response carries no text, so the reason goes to the node's log (/rosout, warning) and to its
/diagnostics (``run_rejected``, with the count ``run_goals_rejected``).  The goal's execution is a
coroutine the executor resumes whenever the run may move on (an rclpy Future set by the events
above): rclpy 7.1.6's EventsExecutor runs an action server's coroutines as tasks (goal, cancel,
feedback and result across processes, spun with a timeout as every node here is), while it awaits
no coroutine callback of a subscription or a service, so every callback here but the goal's
execution is a plain function.
"""
from __future__ import annotations

import json
import time

from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.serialization import deserialize_message
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray

from pam_contract import contract, records
from pam_core.trial_run import ABORT, CANCELLED, RESET, TrialRun, goal_refusal, reset_refusal
from pam_interfaces.action import RunTrials
from pam_interfaces.msg import PlantLoop

RUN_TRIALS = "pam/run_trials"


class RunTrialsServer:
    """The action server of ``node`` over its ``lifecycle``; ``reset()`` does the node's trial
    reset and returns its Step, ``do(step)`` publishes a Step; ``t_delta`` of (29); ``joints``
    an arm's names (its signals blocks' columns are ``<joint>.<field>``)."""

    def __init__(self, node, lifecycle, reset, do, t_delta: float, joints=()):
        self.node, self.lifecycle, self.reset, self.do, self.t_delta = node, lifecycle, reset, do, float(t_delta)
        self.joints = tuple(joints)     # an arm's joint names (empty: one joint)
        self.run = None                 # the TrialRun of the goal under way (or the last one)
        self.rejected, self.last_rejection = 0, None
        self._goal = self._wake = None
        self._readers = []              # the run's subscriptions, only while a goal runs
        self._server = ActionServer(node, RunTrials, RUN_TRIALS, execute_callback=self._execute,
                                    goal_callback=self._on_goal, cancel_callback=self._on_cancel)

    def _read_run_topics(self, reading: bool) -> None:
        """Subscribe to the controller's signals and the plant's loop figures for a run (their
        history of earlier trials is told apart by k), or drop those subscriptions after it."""
        node = self.node
        if reading and not self._readers:
            self._readers = [node.create_subscription(Float64MultiArray, contract.ILC_SIGNALS, self._on_signals,
                                                      contract.RECORD_QOS, raw=True),
                             node.create_subscription(PlantLoop, contract.PLANT_LOOP, self._on_loop,
                                                      contract.RECORD_QOS)]
        elif not reading:
            for sub in self._readers:
                node.destroy_subscription(sub)
            self._readers = []

    @property
    def active(self) -> bool:
        return self.run is not None and not self.run.finished

    # -- the goal's life --------------------------------------------------------------------------
    def _on_goal(self, goal) -> GoalResponse:
        why = goal_refusal(goal.trials, goal.first_k, self.lifecycle, self.run)
        if why is not None:
            self.rejected += 1
            self.last_rejection = why
            self.node.get_logger().warning(f"{RUN_TRIALS}: goal of {goal.trials} trials from k={goal.first_k} "
                                           f"rejected: {why}")
            return GoalResponse.REJECT
        life = self.lifecycle
        first = life.k + 1 if goal.first_k < 0 else goal.first_k
        if goal.first_k >= 0:
            life.advance_to(goal.first_k)
        realtime = not self.node.get_parameter("use_sim_time").value
        loop_due = realtime and self.node.count_publishers(contract.PLANT_LOOP) > 0
        self.run = TrialRun(goal.trials, first, life.N, life.dt, self.t_delta, loop_due, self.joints)
        self.node.get_logger().info(f"{RUN_TRIALS}: goal accepted: {goal.trials} trials from k={first}")
        return GoalResponse.ACCEPT

    def _on_cancel(self, goal_handle) -> CancelResponse:
        if goal_handle is not self._goal or not self.active:
            return CancelResponse.REJECT
        self.node.get_logger().info(f"{RUN_TRIALS}: cancel requested ({self.run.describe()})")
        self.run.cancel()
        self.advance()
        return CancelResponse.ACCEPT

    async def _execute(self, goal_handle):
        run, self._goal = self.run, goal_handle
        self._read_run_topics(True)
        self.advance()
        while not run.finished:
            self._wake = Future()
            await self._wake
        self._read_run_topics(False)
        result = RunTrials.Result(summaries=[records.summary_msg(e) for e in run.entries], reason=run.reason)
        if run.reason == CANCELLED and goal_handle.is_cancel_requested:
            goal_handle.canceled()
        elif run.reason:
            goal_handle.abort()
        else:
            goal_handle.succeed()
        self._goal = None
        self.node.get_logger().info(f"{RUN_TRIALS}: goal done: {len(run.entries)} trials"
                                    + (f"; {run.reason}" if run.reason else ""))
        return result

    def advance(self) -> None:
        """The run's next steps now (feedback, a trial reset, the abort of a cancelled trial), then
        the execution resumed once the run is over."""
        run = self.run
        if run is None or self._goal is None:
            return
        while True:
            now = time.monotonic()
            if run.feedback_due(now):
                self._goal.publish_feedback(RunTrials.Feedback(**run.feedback(now)))
            action = run.next(now)
            if action == RESET:
                step = self.reset()
                ok, message = step.answer
                run.reset_answered(ok, message, json.loads(message)["k"] if ok else None, now)
            elif action == ABORT:
                self.do(self.lifecycle.cancel(CANCELLED))
            else:
                break
        if run.finished and self._wake is not None and not self._wake.done():
            self._wake.set_result(True)

    # -- what the node and the topics hand over ---------------------------------------------------
    def status(self, status: dict) -> None:
        if self.active:
            self.run.status(status, time.monotonic())

    def summary(self, record: dict) -> None:
        if self.active:
            self.run.summary(record)
            self.advance()

    def reset_refusal(self) -> str | None:
        return reset_refusal(self.run)

    def _on_signals(self, data: bytes) -> None:
        if not self.active or self.run.trial is None:
            return                      # decoded only while a run's trial is under way
        try:
            k, cols = contract.signals_block_from(deserialize_message(data, Float64MultiArray))
            need = {"i"} | ({f"{n}.{f}" for n in self.joints for f in ("x1", "x1d")} if self.joints else {"x1", "x1d"})
            if not need <= set(cols):
                raise ValueError(f"fields {sorted(cols)} lack {', '.join(sorted(need - set(cols)))}")
        except (ValueError, IndexError, TypeError) as exc:
            self.lifecycle.refuse("signals block", "record", f"{type(exc).__name__}: {exc}")
            return
        self.run.signals(k, cols, time.monotonic())
        self.advance()

    def _on_loop(self, msg: PlantLoop) -> None:
        if not self.active:
            return
        try:
            record = records.plant_loop_from(msg)
        except contract.BadMessage as exc:
            self.lifecycle.refuse("plant loop record", exc.kind, str(exc))
            return
        self.run.loop(record)
        self.advance()

    def diagnostic_values(self) -> dict:
        """/diagnostics: the run under way (or none), the goals rejected and the last reason."""
        return {"run": self.run.describe() if self.active else "none", "run_goals_rejected": self.rejected,
                "run_rejected": self.last_rejection or "none"}
