"""A plant killed in the middle of a trial and restarted (lockstep, three real processes; the plant is
killed with SIGKILL, as a crash or a power cut would): the running trial ends aborted with a
reason and is not learned, the experiment does not hang, and the next trial runs normally on the
new plant: it equals the offline trial of a controller that learned from the completed trial only
(the new plant starts its reset draws at 0 again, docs/interfaces.md "Known limits")."""
from __future__ import annotations

import pytest
from kill_stack import METRICS

from pam_bringup.experiment import SENSOR_TIMEOUT_S, node_parameters
from pam_bringup.processes import leftover_nodes
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config
from pam_offline.runner import build, run_trial

pytestmark = pytest.mark.ros


def test_plant_killed_mid_trial_and_restarted_aborts_that_trial_and_the_next_one_is_normal(tmp_path,
                                                                                          ros_domain_id, ros_stack):
    cfg = load_config(None, controller="barrier", trials=3, seed=17)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    # (the stale-sensor bound pam_experiment runs with: a lockstep trial on a loaded host may go longer
    # than the node's 0.5-s default without a state, and a trial aborted by chance would not be learned)
    params["ilc_node"].update(auto_advance=False, sensor_timeout_s=SENSOR_TIMEOUT_S)
    params["reference_node"]["plant_reset_timeout_s"] = 2.0
    stack = ros_stack(params)
    try:
        driver = stack.up("plant_restart_test", order=("reference_node", "ilc_node", "plant_node"), follow_samples=True)
        procs = stack.procs
        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: 0 in driver.summaries, 60.0, procs)
        stack.trial_until_sample(1, 300)
        stack.kill9("plant_node")
        # the trial the plant died in: aborted with a reason, by the ILC's stale-sensor watchdog (the new
        # plant started once it did: within the watchdog's bound it would be up and publishing)
        assert driver.spin_until(lambda: 1 in driver.summaries, 30.0, procs)
        assert driver.summaries[1]["status"] == "aborted" and "stale sensor" in driver.summaries[1]["reason"]
        plant = stack.start("plant_node")
        assert driver.spin_until(lambda: "plant up" in plant.log_text(), 30.0, procs)
        driver.wait_for_graph(60.0, procs)
        # and until the ILC hears the new plant by its own count: this process's graph can be ahead
        # of the ILC's, and a trial started then would abort on a stale sensor before its first state
        # (x1(0) never measured)
        driver.wait_for_peers(60.0, procs)
        # the next trial: a first reset may still go to the dead plant's service (its entities stay in
        # the graph for a while); the reference node then times it out (aborted, reason) and the
        # next request reaches the new plant.  Never a hang: every request ends in a trial or a reason.
        for attempt in range(4):
            k = driver.request_trial(timeout=30.0)["k"]
            assert driver.spin_until(lambda: k in driver.summaries or any(
                s["k"] == k and s["phase"] == "aborted" for s in driver.statuses), 60.0, procs), stack.node("reference_node").log_text()
            if k in driver.summaries:
                break
            assert any(s["k"] == k and "plant reset timed out" in s["reason"] for s in driver.statuses)
        assert k in driver.summaries, stack.node("reference_node").log_text()
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    plant, ctrl, valves = build(cfg)
    run_trial(cfg, plant, ctrl, valves, 0)
    # the restarted plant draws its resets from 0 again; a reset that reached it but was answered too
    # late (timed out at the reference) spent a draw: find which draw the trial ran on
    second = driver.summaries[k]
    probe, _, _ = build(cfg)
    draws = [probe.reset() for _ in range(attempt + 1)]
    assert second["x1_0"] in draws, (second["x1_0"], draws)
    new_plant, _, _ = build(cfg)
    for _ in range(draws.index(second["x1_0"])):
        new_plant.reset()
    expected = run_trial(cfg, new_plant, ctrl, valves, k).summary_entry()
    assert second["status"] == "ok", second
    for m in METRICS:
        assert second[m] == pytest.approx(expected[m], rel=1e-9, abs=1e-12), m
