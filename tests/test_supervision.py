"""Trial supervision (issue 13 item 2): the reference node ends a trial whose controller went silent.

The rule (pam_core.trial_supervisor) without processes: a trial still without a summary T + margin
after its start is aborted with the reason, its age running on the node's clock (/clock in
lockstep) and on wall time while that clock stands still; the plant's reset answer is refused when
its dt disagrees with the trials'.  Then over three real processes (lockstep): ``kill -9`` of the
ILC node mid-trial, the trial status turns ``aborted`` (controller silent) within T + margin, and a
new reset starts the next trial, which a restarted ILC node runs to its end."""
from __future__ import annotations

import time

import pytest

from pam_bringup.experiment import node_parameters
from pam_bringup.processes import leftover_nodes
from pam_core.ilc.controllers import TrialSpec
from pam_core.trial_supervisor import TrialSupervisor, plant_facts
from pam_offline.config import load_config

S = 1_000_000_000


def test_supervisor_aborts_only_after_T_plus_margin_of_clock_time():
    sup = TrialSupervisor(T=2.0, margin_s=1.0)
    sup.start(0, clock_ns=10 * S, wall_s=100.0)
    # lockstep at 3x real time: 2.9 s of /clock in 1 s of wall time is not yet T + margin
    for j in range(1, 30):
        assert sup.check(10 * S + j * S // 10, 100.0 + j / 30) is None
    assert sup.age_s == pytest.approx(2.9)
    reason = sup.check(13 * S + 1, 101.0)
    assert reason is not None and reason.startswith("controller silent") and "trial 0" in reason
    assert sup.check(14 * S, 102.0) is None            # said once; the trial is no longer watched
    assert sup.k is None


def test_supervisor_counts_wall_time_while_the_clock_stands_still():
    """In lockstep a dead controller stops /clock (the plant steps on commands only)."""
    sup = TrialSupervisor(T=2.0, margin_s=1.0)
    sup.start(3, clock_ns=5 * S, wall_s=0.0)
    assert sup.check(5 * S + S // 2, 0.2) is None      # 0.5 s of /clock
    for j in range(1, 25):                             # then the clock stops: 2.4 s of wall time
        assert sup.check(5 * S + S // 2, 0.2 + j * 0.1) is None
    assert sup.age_s == pytest.approx(2.9)
    assert "trial 3" in sup.check(5 * S + S // 2, 2.8)  # 0.5 + 2.6 > 3


def test_supervisor_stopped_by_a_summary_never_aborts_and_a_restarted_clock_counts_wall_time():
    sup = TrialSupervisor(T=1.0, margin_s=0.5)
    sup.start(1, clock_ns=50 * S, wall_s=0.0)
    sup.stop()
    assert sup.check(60 * S, 10.0) is None
    sup.start(2, clock_ns=60 * S, wall_s=10.0)
    assert sup.check(1 * S, 11.0) is None               # the plant restarted: its /clock went back to 1 s
    assert sup.age_s == pytest.approx(1.0)
    assert sup.check(1 * S, 11.6) is not None


def test_supervisor_refuses_a_margin_or_trial_length_that_is_not_positive():
    with pytest.raises(ValueError, match="margin_s=0"):
        TrialSupervisor(T=1.0, margin_s=0.0)


def test_plant_facts_refuse_another_dt_and_copy_the_others():
    facts, refusal = plant_facts({"x1_0": 0.1, "start_ns": 5, "dt": 0.001, "u_o": 2.5, "valve_v_min": 0.0,
                                  "valve_v_max": 10.0}, 0.001)
    assert refusal is None and facts == {"dt": 0.001, "u_o": 2.5, "valve_v_min": 0.0, "valve_v_max": 10.0}
    facts, refusal = plant_facts({"dt": 0.0005, "u_o": 2.5}, 0.001)
    assert "dt=0.0005 s (2000 Hz)" in refusal and "rate_hz=1000" in refusal
    assert plant_facts({"x1_0": 0.1, "start_ns": 5}, 0.001) == ({}, None)       # a plant that states nothing
    assert "not a number" in plant_facts({"dt": "fast"}, 0.001)[1]
    assert "is empty" in plant_facts({"valve_v_min": 5.0, "valve_v_max": 5.0}, 0.001)[1]
    assert "not a period" in plant_facts({"dt": 0.0}, 0.001)[1]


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
        stack.kill9("ilc_node")
        t_kill = time.monotonic()

        def silent():
            return any(s["k"] == 0 and s["phase"] == "aborted" for s in driver.statuses)
        assert driver.spin_until(silent, T + margin + 5.0, procs)
        waited = time.monotonic() - t_kill
        status = [s for s in driver.statuses if s["k"] == 0 and s["phase"] == "aborted"][0]
        assert status["reason"].startswith("controller silent: no summary of trial 0"), status
        # not before the margin ran out, and within T + margin of the trial's start (0.3 s of it had run)
        assert margin < waited < T + margin, waited
        assert 0 not in driver.summaries          # nobody else said so: the reference node did
        ref = stack.node("reference_node")
        assert "aborted: controller silent" in ref.log_text()
        # the next reset starts the next trial, which a restarted ILC node runs to its end
        ilc = stack.start("ilc_node")
        # (the killed node's entities stay in the graph for a while: wait for the new node's own word)
        assert driver.spin_until(lambda: "ilc up" in ilc.log_text(), 30.0, procs), ilc.log_text()
        driver.wait_for_graph(60.0, procs)
        driver.wait_for_peers(30.0, procs)
        assert driver.request_trial()["k"] == 1
        assert driver.spin_until(lambda: 1 in driver.summaries, 60.0, procs)
        assert driver.summaries[1]["status"] == "ok", driver.summaries[1]
        assert driver.spin_until(lambda: any(s["k"] == 1 and s["phase"] == "ended" for s in driver.statuses),
                                 10.0, procs)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
