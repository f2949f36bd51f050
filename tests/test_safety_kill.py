"""``kill -9`` of the ILC node (lockstep, three real processes), mid-trial and right after a trial
end, then a restart on the same weights directory: the restarted node resumes from the last
completed trial with nothing lost.  The trial that was cut off is reported aborted (the restarted
node finds the plant away from its start pose and does not join it) and is never learned; every
later trial equals the offline trial of a controller that learned from the completed trials only.
(A kill inside the node's own weights write: tests/test_safety_kill_during_write.py; the shared
helpers: tests/kill_stack.py.)"""
from __future__ import annotations

import os

import pytest

from kill_stack import (METRICS, cut_off_by_the_restart, offline_without, publisher_gids, request_after_kill,
                        wait_for_replaced_publisher)
from pam_bringup.experiment import node_parameters
from pam_bringup.processes import leftover_nodes
from pam_contract import contract
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config

pytestmark = pytest.mark.ros


def test_kill_9_mid_trial_and_after_a_trial_end_then_restart_loses_nothing(tmp_path, ros_domain_id, ros_stack):
    cfg = load_config(None, controller="barrier", trials=4, seed=13)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=False)
    params["ilc_node"]["auto_advance"] = False
    wdir = params["ilc_node"]["weights_dir"]
    stack = ros_stack(params)
    try:
        driver = stack.up("safety_kill_test", follow_samples=True)
        procs = stack.procs
        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: 0 in driver.summaries, 60.0, procs)
        # kill -9 in the middle of trial 1
        stack.trial_until_sample(1, 300)
        before = publisher_gids(driver, contract.VALVE_COMMAND)
        stack.kill9("ilc_node")
        assert sorted(os.listdir(wdir)) == ["trial_000000.weights.npz"]
        ilc = stack.start("ilc_node")
        driver.wait_for_graph(60.0, procs)
        # the restarted node resumes after trial 0; the cut-off trial 1 ends aborted, unlearned
        cut_off_by_the_restart(driver, 1, procs)
        assert driver.spin_until(lambda: "resumed from" in ilc.log_text(), 30.0, procs), ilc.log_text()
        assert "trial_000000.weights.npz" in ilc.log_text()
        wait_for_replaced_publisher(driver, contract.VALVE_COMMAND, before, procs)
        request_after_kill(driver, 2, procs)
        assert driver.spin_until(lambda: 2 in driver.summaries, 60.0, procs)
        # kill -9 right after trial 2 ended (its summary is published after its weights are stored)
        before = publisher_gids(driver, contract.VALVE_COMMAND)
        stack.kill9("ilc_node")
        ilc = stack.start("ilc_node")
        # (a killed node's entities stay in the graph for a while: wait for the new node's own word)
        assert driver.spin_until(lambda: "trial_000002.weights.npz (next trial 3)" in ilc.log_text(),
                                 30.0, procs), ilc.log_text()
        driver.wait_for_graph(60.0, procs)
        wait_for_replaced_publisher(driver, contract.VALVE_COMMAND, before, procs)
        request_after_kill(driver, 3, procs)
        assert driver.spin_until(lambda: 3 in driver.summaries, 60.0, procs)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    assert sorted(os.listdir(wdir)) == [f"trial_00000{k}.weights.npz" for k in (0, 2, 3)]
    # offline: learn from trials 0 and 2; the plant spent its reset draw 1 on the cut-off trial
    expected, _ = offline_without(cfg, 4, cut_off={1})
    for k in (0, 2, 3):
        assert driver.summaries[k]["status"] == "ok", (k, driver.summaries[k].get("reason"))
        for m in METRICS:
            assert driver.summaries[k][m] == pytest.approx(expected[k][m], rel=1e-9, abs=1e-12), (k, m)
