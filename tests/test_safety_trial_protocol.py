"""The trial reset over the three real nodes (lockstep): two requests at once start one trial
(the other is refused with the reason), and a reset during a running trial aborts that trial
cleanly (summary "aborted", nothing learned) and the next trial is exactly the offline trial of
a controller that never learned from it.  The reference node's rules alone (the plant's facts, a
plant refused by its dt, supervision, time-outs) are unit-tested in tests/test_trial_lifecycle.py."""
from __future__ import annotations

import os
import signal
import time

import pytest
from sensor_msgs.msg import JointState

from pam_bringup.experiment import node_parameters
from pam_bringup.processes import leftover_nodes
from pam_contract import contract
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config
from pam_offline.runner import build, run_trial

pytestmark = pytest.mark.ros


def test_two_resets_at_once_start_one_trial_and_a_reset_mid_trial_aborts_it_unlearned(tmp_path, ros_domain_id,
                                                                                       ros_stack):
    cfg = load_config(None, trials=2, seed=5)
    cfg.spec = TrialSpec(T=3.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    params["ilc_node"]["auto_advance"] = False
    stack = ros_stack(params)
    procs = stack.launch()
    try:
        driver = stack.connect("trial_protocol_test")
        samples = []
        driver.node.create_subscription(JointState, contract.ILC_STATE,
                                        lambda m: samples.append(contract.named_values_from(m)["i"]), contract.LOOP_QOS)
        stack.wait_for_graph()
        driver.discovered_by("reference_node", 60.0, procs)   # the answers to the first pair are not lost
        # two requests at once: one trial 0, the other refused while the first reset is in progress
        # (until the reference node itself has discovered the plant's reset service, both are refused
        # with "not available": that pair is asked again)
        # (the plant held by SIGSTOP while the pair is asked: its reset answer cannot reach the reference node
        # between the two requests, which a loaded host's scheduling allowed, and then both started a trial)
        plant = stack.node("plant_node")
        deadline = time.monotonic() + 20.0
        while True:
            os.killpg(plant.pid, signal.SIGSTOP)
            try:
                futures = [driver.trial_reset.call_async(driver.Trigger.Request()) for _ in range(2)]
                assert driver.spin_until(lambda: all(f.done() for f in futures), 10.0, procs)
            finally:
                os.killpg(plant.pid, signal.SIGCONT)
            answers = [f.result() for f in futures]
            if any(a.success for a in answers) or not all("not available" in a.message for a in answers):
                break
            assert time.monotonic() < deadline, [a.message for a in answers]
            driver.spin_until(lambda: False, 0.2, procs)
        assert sorted(a.success for a in answers) == [False, True], [a.message for a in answers]
        assert contract.json_from([a for a in answers if a.success][0].message)["k"] == 0
        assert "still being reset" in [a for a in answers if not a.success][0].message
        # a reset while trial 0 runs (past sample 300 of 3000)
        assert driver.spin_until(lambda: samples and samples[-1] >= 300, 30.0, procs)
        assert driver.request_trial()["k"] == 1
        assert driver.spin_until(lambda: 0 in driver.summaries and 1 in driver.summaries, 90.0, procs)
        aborted, second = driver.summaries[0], driver.summaries[1]
        assert aborted["status"] == "aborted" and "superseded" in aborted["reason"], aborted
        assert second["status"] == "ok"
        assert [s["k"] for s in driver.statuses if s["phase"] == "running"] == [0, 1]   # never a third
        assert any(s["k"] == 0 and s["phase"] == "aborted" and "superseded" in s["reason"] for s in driver.statuses)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    # trial 1 = the offline trial 1 of a controller that learned nothing (the plant spent draw 0)
    plant, ctrl, valves = build(cfg)
    plant.reset()
    expected = run_trial(cfg, plant, ctrl, valves, 1).summary_entry()
    for m in ("x1_0", "J", "max_e1", "rms_e1", "max_u", "tv_u"):
        assert second[m] == pytest.approx(expected[m], rel=1e-9), m
