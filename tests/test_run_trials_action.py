"""The action pam/run_trials of the reference node, through processes (lockstep, 1 s trials, one
stack for the module): a goal of 2 trials gives the 2 summaries pam_offline's trials give, with
feedback in and after each trial; during a goal a second goal is rejected and a trial reset call
refused; a cancel mid-trial ends that trial aborted "cancelled", and the next goal's trial runs
from the weights stored before it (pam_offline with that trial's reset spent and nothing learned)."""
from __future__ import annotations

import os

import numpy as np
import pytest

from pam_bringup.experiment import node_parameters
from pam_bringup.processes import leftover_nodes
from pam_core.ilc.controllers import TrialSpec
from pam_core.ilc.weights_store import WeightStore
from pam_offline.config import load_config
from pam_offline.runner import build, run_trial
from stack import discovered_by

pytestmark = pytest.mark.ros

METRICS = {"x1_0": "x1_0", "j": "J", "max_e1": "max_e1", "rms_e1": "rms_e1", "max_e2": "max_e2",
           "max_u": "max_u", "tv_u": "tv_u"}
T = 1.0


def config():
    cfg = load_config(None, trials=4, seed=3)
    cfg.spec = TrialSpec(T=T, dt=1e-3, t_delta=0.5, b_eps=0.15)
    cfg.validate()
    return cfg


def offline_trials(ks, spent=()):
    """pam_offline's entries of trials ``ks`` in order on one lane; the trials ``spent`` have their
    plant reset taken and nothing run (a cancelled trial: the controller learned nothing from it)."""
    cfg = config()
    plant, ctrl, valves = build(cfg)
    out = {}
    for k in sorted(set(ks) | set(spent)):
        if k in spent:
            plant.reset()
        else:
            out[k] = run_trial(cfg, plant, ctrl, valves, k).summary_entry()
    return out


class Goals:
    """An action client on the driver's node, and the feedback heard, by goal."""

    def __init__(self, driver, procs):
        from rclpy.action import ActionClient

        from pam_interfaces.action import RunTrials

        self.RunTrials, self.driver, self.procs = RunTrials, driver, procs
        self.client = ActionClient(driver.node, RunTrials, "pam/run_trials")
        assert driver.spin_until(self.client.server_is_ready, 30.0, procs)
        discovered_by(driver, "reference_node", procs)       # (made after the stack was up)
        self.feedback = []

    def send(self, trials, first_k=-1):
        fut = self.client.send_goal_async(self.RunTrials.Goal(trials=trials, first_k=first_k),
                                          feedback_callback=lambda m: self.feedback.append(m.feedback))
        assert self.driver.spin_until(fut.done, 30.0, self.procs)
        return fut.result()

    def result(self, handle, timeout=120.0):
        fut = handle.get_result_async()
        assert self.driver.spin_until(fut.done, timeout, self.procs)
        return fut.result()


@pytest.fixture(scope="module")
def stack(tmp_path_factory, ros_domain_id, module_ros_stack):
    out = str(tmp_path_factory.mktemp("run_trials"))
    params = node_parameters(config(), "lockstep", 1000.0, out, first_trial=0, fresh=True)
    params["ilc_node"]["auto_advance"] = False          # the run asks for the trials
    nodes = module_ros_stack(params, out=out)
    try:
        driver = nodes.up("run_trials_test", peers=True)
        yield nodes, driver, Goals(driver, nodes.procs), out
    finally:
        nodes.close()
        assert leftover_nodes(ros_domain_id) == []


def assert_equal_to_offline(summary, offline):
    assert summary.status == offline["status"] == "ok", (summary.k, summary.status, summary.reason)
    assert summary.reference == offline["reference"] and summary.saturated == offline["saturated"]
    for field, key in METRICS.items():
        assert getattr(summary, field) == pytest.approx(offline[key], rel=1e-9, abs=1e-12), (summary.k, field)


def test_a_goal_of_two_trials_gives_two_summaries_equal_to_offline_with_feedback_in_and_after_each(stack):
    from action_msgs.msg import GoalStatus
    from pam_interfaces.msg import TrialStatus

    nodes, driver, goals, _ = stack
    handle = goals.send(2)
    assert handle.accepted
    answer = goals.result(handle)
    assert answer.status == GoalStatus.STATUS_SUCCEEDED and answer.result.reason == ""
    summaries = answer.result.summaries
    assert [s.k for s in summaries] == [0, 1]
    offline = offline_trials([0, 1])
    for s in summaries:
        assert_equal_to_offline(s, offline[s.k])
        assert s.verdict[0].lifecycle_status == "ended" and s.verdict[0].controller_status == "ok"
        assert s.controller_loop and s.controller_loop[0].states == 1001
    for k in (0, 1):
        mine = [f for f in goals.feedback if f.k == k]
        assert any(f.phase == TrialStatus.RUNNING for f in mine), (k, mine)
        ended = [f for f in mine if f.phase == TrialStatus.ENDED]
        assert ended and ended[-1].samples == 1000
    # during a trial: a sample the controller answered, with the running J and barrier margin of it
    during = [f for f in goals.feedback if f.phase == TrialStatus.RUNNING and 0 <= f.sample < 1000]
    assert during and all(np.isfinite(f.j) and np.isfinite(f.margin) for f in during)
    assert all(f.j <= summaries[f.k].j + 1e-12 for f in during)
    assert all(np.isnan(f.on_time) for f in goals.feedback)          # lockstep: no plant loop figures


def test_during_a_goal_a_second_goal_is_rejected_a_reset_refused_and_cancel_aborts_the_trial_cancelled(stack):
    from action_msgs.msg import GoalStatus
    from pam_interfaces.msg import TrialStatus

    nodes, driver, goals, out = stack
    goals.feedback.clear()
    handle = goals.send(2)
    assert handle.accepted
    assert driver.spin_until(lambda: any(f.k == 2 and f.phase == TrialStatus.RUNNING and f.sample >= 0
                                         for f in goals.feedback), 60.0, nodes.procs)
    assert not goals.send(1).accepted                                       # one goal at a time
    reset = driver.call(driver.trial_reset, driver.Trigger.Request(), 10.0, nodes.procs)
    assert not reset.success and "a run of trials (pam/run_trials) is under way" in reset.message
    cancel = handle.cancel_goal_async()
    assert driver.spin_until(cancel.done, 10.0, nodes.procs) and cancel.result().goals_canceling
    answer = goals.result(handle)
    assert answer.status == GoalStatus.STATUS_CANCELED and answer.result.reason == "cancelled"
    [cancelled] = answer.result.summaries
    assert cancelled.k == 2 and cancelled.status == "aborted", cancelled
    assert cancelled.verdict[0].lifecycle_status == "aborted" and cancelled.verdict[0].lifecycle_reason == "cancelled"
    assert any(s["k"] == 2 and s["phase"] == "aborted" and s["reason"] == "cancelled" for s in driver.statuses)
    assert "rejected: a run of trials is under way" in nodes.node("reference_node").log_text()
    # the controller stored what it had learned before trial 2: trial 2's file holds trial 1's memory
    store = WeightStore(os.path.join(out, "weights"))
    names = [os.path.basename(p) for p in store.list()]
    assert names == [f"trial_{k:06d}.weights.npz" for k in (0, 1, 2)], names
    one, two = (store.load(p).memory for p in store.list()[1:])
    assert one and set(one) == set(two) and all(np.array_equal(one[n], two[n]) for n in one)

    # the next goal: trial 3, from the weights stored before trial 2 (its reset spent, nothing learned)
    handle = goals.send(1)
    assert handle.accepted
    answer = goals.result(handle)
    assert answer.status == GoalStatus.STATUS_SUCCEEDED
    [resumed] = answer.result.summaries
    assert resumed.k == 3
    assert_equal_to_offline(resumed, offline_trials([0, 1, 3], spent=[2])[3])
