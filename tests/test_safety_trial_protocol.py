"""The trial reset over the three real nodes (lockstep): two requests at once start one trial
(the other is refused with the reason), and a reset during a running trial aborts that trial
cleanly (summary "aborted", nothing learned) and the next trial is exactly the offline trial of
a controller that never learned from it."""
from __future__ import annotations

import os
import time

import pytest
from sensor_msgs.msg import JointState

from pam_bringup.experiment import Driver, node_parameters
from pam_bringup.processes import leftover_nodes, stop_all
from pam_contract import contract as C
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
        driver.node.create_subscription(JointState, C.ILC_STATE,
                                        lambda m: samples.append(C.named_values_from(m)["i"]), C.LOOP_QOS)
        stack.wait_for_graph()
        # two requests at once: one trial 0, the other refused while the first reset is in progress
        # (until the reference node itself has discovered the plant's reset service, both are refused
        # with "not available": that pair is asked again)
        deadline = time.monotonic() + 20.0
        while True:
            futures = [driver.trial_reset.call_async(driver.Trigger.Request()) for _ in range(2)]
            assert driver.spin_until(lambda: all(f.done() for f in futures), 10.0, procs)
            answers = [f.result() for f in futures]
            if any(a.success for a in answers) or not all("not available" in a.message for a in answers):
                break
            assert time.monotonic() < deadline, [a.message for a in answers]
            driver.spin_until(lambda: False, 0.2, procs)
        assert sorted(a.success for a in answers) == [False, True], [a.message for a in answers]
        assert C.json_from([a for a in answers if a.success][0].message)["k"] == 0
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


def test_reference_node_copies_the_plants_facts_aborts_a_silent_trial_in_wall_time_and_refuses_another_dt(
        tmp_path, ros_domain_id):
    """The reference node alone (realtime) against a plant side in this process that answers the
    plant reset with its facts: u_o and the valve range go into the trial status; with no controller
    the trial is aborted (controller silent) T + margin of wall time after its start; a plant that
    states another dt is refused: that trial aborted with the reason, the next reset answered
    success=False with it."""
    from std_srvs.srv import Trigger

    from pam_bringup.processes import NodeProcess, ros_args

    T, margin = 1.0, 0.5
    facts = {"dt": 0.001, "u_o": 2.5, "valve_v_min": 0.5, "valve_v_max": 9.5}
    resets = []
    ref = NodeProcess("pam_reference", "reference_node",
                      ros_args(params={"T": T, "rate_hz": 1000.0, "supervision_margin_s": margin}),
                      env=dict(os.environ), log_path=str(tmp_path / "reference_node.log"))
    driver = None
    try:
        driver = Driver("plant_side_test")

        def plant_reset(request, response):
            resets.append(time.monotonic())
            response.success = True
            response.message = C.json_msg({"x1_0": 0.75, "start_ns": time.time_ns(), **facts}).data
            return response
        driver.node.create_service(Trigger, C.PLANT_RESET, plant_reset)
        assert driver.spin_until(lambda: driver.trial_reset.service_is_ready()
                                 and driver.node.count_subscribers(C.TRIAL_SUMMARY) >= 1, 30.0, [ref])
        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: any(s["phase"] == "running" for s in driver.statuses), 10.0, [ref])
        running = [s for s in driver.statuses if s["phase"] == "running"][0]
        assert (running["u_o"], running["valve_v_min"], running["valve_v_max"]) == (2.5, 0.5, 9.5)
        t_start = resets[0]
        assert driver.spin_until(lambda: any(s["phase"] == "aborted" for s in driver.statuses), 10.0, [ref])
        waited = time.monotonic() - t_start
        aborted = [s for s in driver.statuses if s["phase"] == "aborted"][0]
        assert aborted["k"] == 0 and aborted["reason"].startswith("controller silent"), aborted
        assert T + margin - 0.05 < waited < T + margin + 1.0, waited       # (a 0.1 s check period, a loaded machine)
        # a plant at 2 kHz: the trial is refused, and so is the next reset, with the reason
        facts["dt"] = 0.0005
        assert driver.request_trial()["k"] == 1
        assert driver.spin_until(lambda: any(s["k"] == 1 and s["phase"] == "aborted" for s in driver.statuses),
                                 10.0, [ref])
        refused = [s for s in driver.statuses if s["k"] == 1][-1]
        assert "trial refused: the plant runs dt=0.0005 s (2000 Hz)" in refused["reason"], refused
        assert not any(s["k"] == 1 and s["phase"] == "running" for s in driver.statuses)
        fut = driver.trial_reset.call_async(driver.Trigger.Request())
        assert driver.spin_until(fut.done, 10.0, [ref])
        assert not fut.result().success and "the plant runs dt=0.0005 s" in fut.result().message
        assert len(resets) == 2                     # the refused reset never reached the plant
    finally:
        if driver is not None:
            driver.close()
        stop_all([ref])
    assert leftover_nodes(ros_domain_id) == []
