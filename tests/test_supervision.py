"""Trial supervision over three real processes (lockstep): the reference node ends a trial whose
controller went silent.  ``kill -9`` of the ILC node mid-trial, the trial status turns ``aborted``
(controller silent) within T + margin, and a new reset starts the next trial, which a restarted
ILC node runs to its end.  The rule itself (pam_core.trial_lifecycle.TrialSupervisor: the age on
the node's clock, on wall time while it stands still) is unit-tested in tests/test_trial_lifecycle.py."""
from __future__ import annotations

import re
import time

import pytest

from kill_stack import publisher_gids, wait_for_replaced_publisher
from pam_bringup.experiment import node_parameters
from pam_bringup.processes import leftover_nodes
from pam_contract import contract
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config


@pytest.mark.ros
def test_kill_9_of_the_ilc_mid_trial_aborts_the_trial_as_controller_silent_and_the_next_reset_works(
        tmp_path, ros_domain_id, ros_stack):
    T, margin = 2.0, 1.5
    cfg = load_config(None, controller="barrier", trials=2, seed=3)
    cfg.spec = TrialSpec(T=T, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=False)
    params["ilc_node"]["auto_advance"] = False
    params["reference_node"]["supervision_margin_s"] = margin
    stack = ros_stack(params)
    try:
        driver = stack.up("supervision_test", follow_samples=True)
        procs = stack.procs
        stack.trial_until_sample(0, 300)
        before = publisher_gids(driver, contract.VALVE_COMMAND)
        stack.kill9("ilc_node")
        t_kill = time.monotonic()

        def silent():
            return any(s["k"] == 0 and s["phase"] == "aborted" for s in driver.statuses)
        assert driver.spin_until(silent, T + margin + 5.0, procs)
        waited = time.monotonic() - t_kill
        status = [s for s in driver.statuses if s["k"] == 0 and s["phase"] == "aborted"][0]
        assert status["reason"].startswith("controller silent: no summary of trial 0"), status
        # not before T + margin of the trial's age ran out, and at the node's next check after it (every
        # 0.1 s): the age the node counted (its clock while the plant stepped, then wall time), as its
        # reason gives it; how long this process took to hear of it after the kill is the host's (printed)
        age = float(re.search(r"no summary of trial 0 ([0-9.]+) s after its start", status["reason"]).group(1))
        print(f"controller silent: aborted at the trial's age {age:.1f} s, heard {waited:.2f} s after the kill")
        assert T + margin <= age < T + margin + 1.0, status
        assert 0 not in driver.summaries          # nobody else said so: the reference node did
        ref = stack.node("reference_node")
        assert "aborted: controller silent" in ref.log_text()
        # the next reset starts the next trial, which a restarted ILC node runs to its end
        ilc = stack.start("ilc_node")
        # (the killed node's entities stay in the graph for a while: wait for the new node's own word)
        assert driver.spin_until(lambda: "ilc up" in ilc.log_text(), 30.0, procs), ilc.log_text()
        driver.wait_for_graph(60.0, procs)
        driver.wait_for_peers(30.0, procs)
        wait_for_replaced_publisher(driver, contract.VALVE_COMMAND, before, procs)
        assert driver.request_trial()["k"] == 1
        assert driver.spin_until(lambda: 1 in driver.summaries, 60.0, procs)
        assert driver.summaries[1]["status"] == "ok", driver.summaries[1]
        assert driver.spin_until(lambda: any(s["k"] == 1 and s["phase"] == "ended" for s in driver.statuses),
                                 10.0, procs)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
