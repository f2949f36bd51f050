"""Fault injection at the plant (the fault-injecting backend pam_hardware.faults behind plant_node,
its ``fault.*`` parameters, as ros2_control's mock hardware offers) and what the ILC node does about it: a sensor that stops publishing, or one that repeats a single reading, aborts the
running trial with the reason, nothing of it is learned, and the next trial runs normally."""
from __future__ import annotations

import os

import pytest

from kill_stack import METRICS, offline_without
from pam_bringup.experiment import SENSOR_TIMEOUT_S, node_parameters
from pam_bringup.processes import leftover_nodes
from pam_core.ilc.controllers import TrialSpec
from pam_core.ilc.weights_store import WeightStore
from pam_offline.config import load_config

pytestmark = pytest.mark.ros


def run_with_a_fault_in_trial_1(tmp_path, ros_domain_id, ros_stack, ilc: dict, fault: dict, cleared: dict):
    """Three lockstep trials: 0 normal, 1 with the plant's fault parameters ``fault`` set, 2 with
    them back at ``cleared``.  Returns the config, node parameters, and the driver's summaries,
    traces and statuses (every process stopped, none left over)."""
    cfg = load_config(None, trials=3, seed=2)
    cfg.spec = TrialSpec(T=1.5, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    params["ilc_node"].update(auto_advance=False, **ilc)
    stack = ros_stack(params)
    procs = stack.procs
    try:
        driver = stack.up("faults_test")

        def set_plant(values):
            assert all(r.successful for r in driver.set_parameters("/plant_node", values, procs))

        for k, values in ((0, None), (1, fault), (2, cleared)):
            if values:
                set_plant(values)
            assert driver.request_trial()["k"] == k
            assert driver.spin_until(lambda k=k: k in driver.summaries and k in driver.traces, 60.0, procs)
        assert driver.spin_until(lambda: any(s["k"] == 1 and s["phase"] == "aborted" for s in driver.statuses),
                                 10.0, procs)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    return cfg, params, driver.summaries, driver.traces, driver.statuses


def assert_trial_2_learned_from_trial_0_only(cfg, summaries):
    """The aborted trial 1 taught nothing: trial 2 is the offline trial 2 of a controller that
    learned from trial 0 only (the plant still spent reset draw 1 on trial 1)."""
    assert summaries[0]["status"] == "ok" and summaries[2]["status"] == "ok"
    expected, _ = offline_without(cfg, 3, cut_off={1})
    for m in METRICS:
        assert summaries[2][m] == pytest.approx(expected[2][m], rel=1e-9), m


def test_dropped_sensor_aborts_the_trial_unlearned_and_the_next_trial_runs(tmp_path, ros_domain_id, ros_stack):
    # (the stale-sensor bound pam_experiment runs with, for trials 0 and 2 too: a lockstep trial on a
    # loaded host may go longer than a shorter bound without a state, and must still end ok)
    cfg, params, summaries, _, statuses = run_with_a_fault_in_trial_1(
        tmp_path, ros_domain_id, ros_stack, {"sensor_timeout_s": SENSOR_TIMEOUT_S}, {"fault.stale_sensor": True},
        {"fault.stale_sensor": False})
    aborted = summaries[1]
    assert aborted["status"] == "aborted" and "stale sensor" in aborted["reason"]
    assert not aborted["constraint_ok"]
    assert "stale sensor" in [s for s in statuses if s["k"] == 1 and s["phase"] == "aborted"][-1]["reason"]
    # the aborted trial never began: nothing stored for it
    store = WeightStore(params["ilc_node"]["weights_dir"])
    assert [os.path.basename(p) for p in store.list()] == ["trial_000000.weights.npz", "trial_000002.weights.npz"]
    assert_trial_2_learned_from_trial_0_only(cfg, summaries)


def test_frozen_sensor_aborts_the_trial_unlearned_and_the_next_trial_runs(tmp_path, ros_domain_id, ros_stack):
    # the plant keeps publishing one reading (fault.freeze_sensor) with new stamps: the ILC must not
    # take it for a joint that holds still; after frozen_sensor_s of identical states it aborts
    cfg, _, summaries, traces, _ = run_with_a_fault_in_trial_1(
        tmp_path, ros_domain_id, ros_stack, {"frozen_sensor_s": 0.1}, {"fault.freeze_sensor": True},
        {"fault.freeze_sensor": False})
    aborted = summaries[1]
    assert aborted["status"] == "aborted" and "frozen sensor" in aborted["reason"], aborted
    assert "for 100 samples" in aborted["reason"]                  # 0.1 s at 1 kHz
    assert len(traces[1]["x1"]) < 100 + 5                           # stopped at once, not at T
    assert_trial_2_learned_from_trial_0_only(cfg, summaries)
