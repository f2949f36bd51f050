"""reference_node: owns the trial lifecycle and the iteration-dependent reference.

On a trial reset (service pam/trial/reset) it ends the current trial, advances k (the first
reset starts trial ``first_trial``), publishes the whole reference of trial k (latched), resets
the plant through pam/plant/reset and, once the plant answers with x1(0) and the stamp of the
trial's sample 0, publishes the trial status ``running`` (latched).  The answer to the trial
reset says k at once; the trial starts when the status says so.  It marks the trial ``ended`` /
``aborted`` when the ILC node's summary of trial k arrives.  It is off the per-period path: it
neither reads nor publishes anything per sample (the setpoint of each computed sample travels in
the ILC node's pam/ilc/state and pam/ilc/signals, fields x1d and x2d); the running trial's sample,
for /diagnostics and a superseding reset, is read off the clock from the trial's start stamp.

Supervision (pam_core.trial_supervisor): a trial that outlives T by ``supervision_margin_s``
without a summary (the controller is silent: killed, hung) is ended ``aborted`` with that reason,
said in /diagnostics (ERROR); the next reset starts the next trial.  The reference node owns dt
and T: a plant whose reset answer states another dt is refused (that trial aborted, every later
reset answered success=False with the reason, until the plant's reset service goes away), and the
plant's ``u_o`` and valve range, when its answer states them, go into the trial status.
"""
from __future__ import annotations

import time

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from pam_core.trial_supervisor import TrialSupervisor, plant_facts
from pam_contract import contract as C
from pam_ros import diagnostics as D
from pam_core import sections
from pam_core.params import ParamSpec
from pam_ros.params import ParameterTable, run_node
from pam_core.reference.trajectories import load_set

REFERENCE_PARAMS = (
    *sections.read_only(sections.pick(sections.TRIAL, "rate_hz", "T")),     # the entries the other nodes declare
    ParamSpec("trajectories", "paper", "'paper' for (74)-(75), or the path of a trajectory-set YAML file",
              read_only=True),
    ParamSpec("first_trial", 0, "trial index k of the first trial reset", 0, 10**9, read_only=True),
    ParamSpec("plant_reset_timeout_s", 5.0, "how long to wait for the plant reset answer (s)", 0.01, 600.0),
    ParamSpec("supervision_margin_s", 5.0, "a trial still without a summary T + this long after its start is "
              "aborted (controller silent); /clock time in lockstep (wall time while it stands still), wall time "
              "in realtime", 0.1, 3600.0),
)


class ReferenceNode(Node):
    def __init__(self):
        super().__init__("reference_node")
        self.params = ParameterTable(self, REFERENCE_PARAMS)
        p = self.params
        self.dt = 1.0 / p["rate_hz"]
        self.dt_ns = C.period_ns(self.dt)
        self.T = p["T"]
        self.N = int(round(self.T / self.dt))
        try:
            self.trajectories = load_set(p["trajectories"])
            self.trajectories.samples(p["first_trial"], self.T, self.dt)   # refuses a bad set now
        except (OSError, KeyError, TypeError) as exc:
            raise ValueError(f"trajectories={p['trajectories']!r}: {exc}") from exc
        self.k = p["first_trial"] - 1
        self.status = C.status_record(self.k, "idle", T=self.T, dt=self.dt)
        self.dt_ns = round(self.dt * 1e9)
        self._pending = None            # (k, reference message, request time) while the plant resets
        self._closing = False
        self.supervisor = TrialSupervisor(self.T, p["supervision_margin_s"])
        self.supervised_aborts = 0
        self.plant_refusal = None       # why the plant's last reset answer was refused (its dt), if it was
        self.diagnostics = D.NodeDiagnostics(self, "trials", self._diagnostics)     # no loop: no loop thresholds
        self.ref_pub = self.create_publisher(JointTrajectory, C.REFERENCE, C.LATCHED_QOS)
        self.status_pub = self.create_publisher(String, C.TRIAL_STATUS, C.LATCHED_QOS)
        self.create_subscription(String, C.TRIAL_SUMMARY, self._on_summary, C.RECORD_QOS)
        self.plant_reset = self.create_client(Trigger, C.PLANT_RESET)
        self.create_service(Trigger, C.TRIAL_RESET, self._on_trial_reset)
        # steady time: in lockstep a restarted plant's /clock starts again at 0 (or stops), and a
        # sim-time timer would never fire to time out a reset sent to the plant that died
        self.create_timer(0.1, self._check_pending, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._publish_status()
        self.get_logger().info(f"reference up: {p['trajectories']} T={self.T} s dt={self.dt} s, "
                               f"first trial {p['first_trial']}")

    def _publish_status(self) -> None:
        if not self._closing:
            C.publish(self, self.status_pub, C.json_msg(self.status))

    def _set_status(self, phase: str, reason: str = "") -> None:
        self.status = {**self.status, "phase": phase, "reason": reason}
        self._publish_status()

    # -- trial lifecycle ----------------------------------------------------------------------
    def _on_trial_reset(self, request, response):
        if self._pending is not None:
            response.success = False
            response.message = f"trial {self._pending[0]} is still being reset; try again"
            return response
        if not self.plant_reset.service_is_ready():
            response.success = False
            response.message = f"plant reset service {self.plant_reset.srv_name} is not available"
            return response
        if self.plant_refusal is not None:
            response.success = False
            response.message = f"trial refused: {self.plant_refusal}"
            return response
        if self.status["phase"] == "running":
            self.supervisor.stop()
            i = self._sample_now()
            if i >= self.N:
                self._set_status("aborted", "superseded by a trial reset after its last sample, before the "
                                            "controller's summary")
            else:
                self._set_status("aborted", f"superseded by a trial reset at sample {i}/{self.N}")
        k = self.k + 1
        ref = self.trajectories.samples(k, self.T, self.dt)
        msg = C.reference_cdr(k, ref.name, 0, self.dt, ref.x1d, ref.x2d, ref.dx2d)     # stamped once started
        self._pending = (k, msg, ref, time.monotonic())
        future = self.plant_reset.call_async(Trigger.Request())
        future.add_done_callback(lambda fut, k=k: self._on_plant_reset(k, fut))
        response.success = True
        response.message = C.json_msg({"k": k, "reference": ref.name}).data
        return response

    def _on_plant_reset(self, k: int, future) -> None:
        if self._pending is None or self._pending[0] != k:
            return      # timed out meanwhile
        _, msg, ref, _ = self._pending
        self._pending = None
        self.k = k
        try:
            answer = future.result()
            if not answer.success:
                raise RuntimeError(answer.message)
            info = C.json_from(answer.message)
            start_ns, x1_0 = int(info["start_ns"]), float(info["x1_0"])
        except Exception as exc:  # the plant's answer is outside this process: report, don't crash
            self.status = C.status_record(k, "aborted", f"plant reset failed: {exc}", T=self.T, dt=self.dt,
                                          reference=ref.name)
            self._publish_status()
            return
        facts, refusal = plant_facts(info, self.dt)
        if refusal is not None:
            self.plant_refusal = refusal
            self.status = C.status_record(k, "aborted", f"trial refused: {refusal}", T=self.T, dt=self.dt,
                                          reference=ref.name)
            self._publish_status()
            self.get_logger().error(f"trial {k} refused: {refusal}")
            return
        if not self._closing:
            C.publish(self, self.ref_pub, C.stamp_reference(msg, start_ns))
        self.status = {**C.status_record(k, "running", start_ns=start_ns, T=self.T, dt=self.dt,
                                         reference=ref.name, x1_0=x1_0),
                       **{name: v for name, v in facts.items() if name != "dt"}}   # the plant's u_o, valve range
        self.supervisor.start(k, self.get_clock().now().nanoseconds, time.monotonic())
        self._publish_status()
        self.get_logger().info(f"trial {k} running: {ref.name}, x1(0) = {x1_0:.6f} rad")

    def _check_pending(self) -> None:
        self._supervise()
        if self.plant_refusal is not None and not self.plant_reset.service_is_ready():
            self.plant_refusal = None   # that plant is gone; the next one's answer is judged afresh
        if self._pending is not None and time.monotonic() - self._pending[3] > self.params["plant_reset_timeout_s"]:
            k = self._pending[0]
            self._pending = None
            self.k = k
            self.status = C.status_record(k, "aborted", "plant reset timed out", T=self.T, dt=self.dt)
            self._publish_status()

    def _supervise(self) -> None:
        """End the running trial as aborted once it outlived T + margin without a summary."""
        if self.status["phase"] != "running" or self.supervisor.k != self.status["k"]:
            return
        self.supervisor.margin_s = self.params["supervision_margin_s"]      # settable while running
        reason = self.supervisor.check(self.get_clock().now().nanoseconds, time.monotonic())
        if reason is not None:
            self.supervised_aborts += 1
            self.get_logger().error(f"trial {self.status['k']} aborted: {reason}")
            self._set_status("aborted", reason)

    def _sample_now(self) -> int:
        """The running trial's sample by this node's clock (the plant's time base: system time, or
        /clock in lockstep): (now - start_ns) // dt, from -1 to N."""
        elapsed = self.get_clock().now().nanoseconds - int(self.status["start_ns"])
        return max(-1, min(self.N, elapsed // self.dt_ns))

    def _on_summary(self, msg: String) -> None:
        try:
            s = C.json_from(msg)
        except ValueError:
            return
        if s.get("k") != self.k or self.status["phase"] != "running":
            return
        self.supervisor.stop()
        if s.get("status") == "ok":
            self._set_status("ended")
        else:
            self._set_status("aborted", f"{s.get('status')}: {s.get('reason', '')}")

    def _diagnostics(self) -> D.Report:
        """/diagnostics (1 Hz): trial phase and k, progress (by the clock), refusals."""
        s = self.status
        values = {"phase": s["phase"], "k": s["k"], "reason": s["reason"] or "none", "reference": s.get("reference") or "none",
                  "sample": self._sample_now() if s["phase"] == "running" else None, "N": self.N,
                  "plant_reset_pending": self._pending is not None}
        refused, counters = D.refused_counts(getattr(self, "bad_messages", {}))
        values.update(refused)
        values["supervised_aborts"] = self.supervised_aborts
        values["trial_age_s"] = self.supervisor.age_s if self.supervisor.k is not None else None
        problems = []
        if self.plant_refusal is not None:
            problems.append((D.ERROR, f"trials refused: {self.plant_refusal}"))
        if s["phase"] == "aborted":
            silent = s["reason"].startswith("controller silent")
            problems.append((D.ERROR if silent else D.WARN, f"trial {s['k']} aborted: {s['reason']}"))
        return D.Report(values, counters, problems)

    def shutdown(self) -> None:
        self._closing = True


def main(args=None):
    return run_node(ReferenceNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
