"""Fault injection at the plant (as ros2_control's mock hardware offers) and what the ILC node
does about it: a sensor that stops publishing aborts the running trial with the reason, nothing
of it is learned, and the next trial runs normally."""
from __future__ import annotations

import os

import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters

from pam_bringup.experiment import Driver, node_parameters, start_nodes, write_params_file
from pam_bringup.processes import leftover_nodes, stop_all
from pam_ilc.controllers import TrialSpec
from pam_ilc.weights_store import WeightStore
from pam_offline.config import load_config
from pam_offline.runner import build, run_trial


def test_dropped_sensor_aborts_the_trial_unlearned_and_the_next_trial_runs(tmp_path, ros_domain_id):
    cfg = load_config(None, trials=3, seed=2)
    cfg.spec = TrialSpec(T=1.5, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    params["ilc_node"].update(auto_advance=False, sensor_timeout_s=0.3)
    path = write_params_file(str(tmp_path / "params.yaml"), params, sim_time=True)
    procs = start_nodes(path, dict(os.environ), str(tmp_path / "logs"))
    driver = None
    try:
        driver = Driver("faults_test")
        driver.wait_for_graph(60.0, procs)
        set_params = driver.node.create_client(SetParameters, "/plant_node/set_parameters")
        assert driver.spin_until(set_params.service_is_ready, 20.0, procs)

        def drop_rate(value):
            req = SetParameters.Request(parameters=[Parameter(name="fault_drop_rate", value=ParameterValue(
                type=ParameterType.PARAMETER_DOUBLE, double_value=value))])
            fut = set_params.call_async(req)
            assert driver.spin_until(fut.done, 10.0, procs) and fut.result().results[0].successful

        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: 0 in driver.summaries, 60.0, procs)
        assert driver.summaries[0]["status"] == "ok"
        drop_rate(1.0)
        assert driver.request_trial()["k"] == 1
        assert driver.spin_until(lambda: 1 in driver.summaries, 30.0, procs)
        aborted = driver.summaries[1]
        assert aborted["status"] == "aborted" and "stale sensor" in aborted["reason"]
        assert not aborted["constraint_ok"]
        assert driver.spin_until(lambda: driver.statuses[-1]["k"] == 1 and driver.statuses[-1]["phase"] == "aborted",
                                 10.0, procs)
        assert "stale sensor" in driver.statuses[-1]["reason"]
        drop_rate(0.0)
        assert driver.request_trial()["k"] == 2
        assert driver.spin_until(lambda: 2 in driver.summaries, 60.0, procs)
        assert driver.summaries[2]["status"] == "ok"
    finally:
        if driver is not None:
            driver.close()
        stop_all(procs)
    assert leftover_nodes(ros_domain_id) == []
    # the aborted trial never began: nothing stored for it, and trial 2 is the offline trial 2 of a
    # controller that learned from trial 0 only (the plant still spent reset draw 1 on trial 1)
    store = WeightStore(params["ilc_node"]["weights_dir"])
    assert [os.path.basename(p) for p in store.list()] == ["trial_000000.weights.npz", "trial_000002.weights.npz"]
    plant, ctrl, valves = build(cfg)
    run_trial(cfg, plant, ctrl, valves, 0)
    plant.reset()
    expected = run_trial(cfg, plant, ctrl, valves, 2).summary_entry()
    for m in ("x1_0", "J", "max_e1", "rms_e1", "max_u", "tv_u"):
        assert driver.summaries[2][m] == pytest.approx(expected[m], rel=1e-9), m


def test_frozen_sensor_aborts_the_trial_unlearned_and_the_next_trial_runs(tmp_path, ros_domain_id):
    # the plant keeps publishing one reading (fault_freeze_sensor) with new stamps: the ILC must not
    # take it for a joint that holds still; after frozen_sensor_s of identical states it aborts
    cfg = load_config(None, trials=3, seed=2)
    cfg.spec = TrialSpec(T=1.5, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    params["ilc_node"].update(auto_advance=False, frozen_sensor_s=0.1)
    path = write_params_file(str(tmp_path / "params.yaml"), params, sim_time=True)
    procs = start_nodes(path, dict(os.environ), str(tmp_path / "logs"))
    driver = None
    try:
        driver = Driver("frozen_test")
        driver.wait_for_graph(60.0, procs)
        set_params = driver.node.create_client(SetParameters, "/plant_node/set_parameters")
        assert driver.spin_until(set_params.service_is_ready, 20.0, procs)

        def freeze(on: bool):
            req = SetParameters.Request(parameters=[Parameter(name="fault_freeze_sensor", value=ParameterValue(
                type=ParameterType.PARAMETER_BOOL, bool_value=on))])
            fut = set_params.call_async(req)
            assert driver.spin_until(fut.done, 10.0, procs) and fut.result().results[0].successful

        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: 0 in driver.summaries, 60.0, procs)
        assert driver.summaries[0]["status"] == "ok"
        freeze(True)
        assert driver.request_trial()["k"] == 1
        assert driver.spin_until(lambda: 1 in driver.summaries and 1 in driver.traces, 30.0, procs)
        aborted = driver.summaries[1]
        assert aborted["status"] == "aborted" and "frozen sensor" in aborted["reason"], aborted
        assert "for 100 samples" in aborted["reason"]                  # 0.1 s at 1 kHz
        assert len(driver.traces[1]["x1"]) < 100 + 5                     # stopped at once, not at T
        freeze(False)
        assert driver.request_trial()["k"] == 2
        assert driver.spin_until(lambda: 2 in driver.summaries, 60.0, procs)
        assert driver.summaries[2]["status"] == "ok"
    finally:
        if driver is not None:
            driver.close()
        stop_all(procs)
    assert leftover_nodes(ros_domain_id) == []
    # nothing of trial 1 was learned: trial 2 is the offline trial 2 of a controller taught by trial 0 only
    plant, ctrl, valves = build(cfg)
    run_trial(cfg, plant, ctrl, valves, 0)
    plant.reset()
    expected = run_trial(cfg, plant, ctrl, valves, 2).summary_entry()
    for m in ("x1_0", "J", "max_e1", "rms_e1", "max_u", "tv_u"):
        assert driver.summaries[2][m] == pytest.approx(expected[m], rel=1e-9), m
