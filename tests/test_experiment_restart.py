"""Learning survives an ILC node restart: the weights of every trial are written, the node is
stopped (SIGINT) and started again on the same weights directory, and the next trial (lockstep)
equals that trial of an experiment that never restarted; a fresh start would differ."""
from __future__ import annotations

import json
import os
import subprocess

import pytest

from pam_bringup.experiment import node_parameters, write_params_file
from pam_bringup.processes import NodeProcess, executable, leftover_nodes, ros_args
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_offline.config import load_config
from pam_offline.runner import build, run_experiment, run_trial

pytestmark = pytest.mark.ros

METRICS = ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u")


def config():
    cfg = load_config(None, controller="barrier", trials=3, seed=11)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    return cfg


def test_ilc_restart_resumes_from_stored_weights_and_trial_k_plus_1_equals_no_restart(tmp_path, ros_domain_id,
                                                                                        ros_stack):
    out = str(tmp_path)
    cfg = config()
    params = node_parameters(cfg, "lockstep", 1000.0, out, first_trial=0, fresh=False)
    params["ilc_node"]["auto_advance"] = False
    stack = ros_stack(params)
    procs = stack.procs
    try:
        driver = stack.up("restart_test")
        for k in (0, 1):
            assert driver.request_trial()["k"] == k
            assert driver.spin_until(lambda k=k: k in driver.summaries and k in driver.traces, 60.0, procs)
        weights = sorted(os.listdir(params["ilc_node"]["weights_dir"]))
        assert weights == ["trial_000000.weights.npz", "trial_000001.weights.npz"]
        ilc = procs.pop()
        assert ilc.stop() == 0 and ilc.stopped_by == "SIGINT"
        ilc2 = stack.start("ilc_node")
        driver.wait_for_graph(60.0, procs)
        driver.wait_for_peers(60.0, procs)      # the new node and the plant hear each other, by their own count
        assert driver.request_trial()["k"] == 2
        assert driver.spin_until(lambda: 2 in driver.summaries, 60.0, procs)
        assert "resumed from" in ilc2.log_text() and "trial_000001.weights.npz" in ilc2.log_text()
        resumed = driver.summaries[2]
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []

    offline, _, _ = run_experiment(config())
    for m in METRICS:
        assert resumed[m] == pytest.approx(offline["trials"][2][m], rel=1e-9, abs=1e-12), m
    # without the stored weights trial 2 would be another trial: the restart kept the learning
    cfg = config()
    plant, ctrl, valves = build(cfg)
    for k in (0, 1):
        run_trial(cfg, plant, ctrl, valves, k)
    fresh = run_trial(cfg, plant, make_controller(cfg.controller, cfg.controller_params, cfg.spec), valves, 2)
    assert abs(fresh.metrics["max_e1"] - resumed["max_e1"]) > 1e-6


def test_ilc_node_refuses_to_start_on_weights_of_another_controller(tmp_path, ros_domain_id):
    from pam_core.ilc.weights_store import WeightStore

    cfg = config()
    ctrl = make_controller("barrier", {"c": 4.0}, cfg.spec)      # other gains than the node's
    WeightStore(str(tmp_path / "weights")).save(k=0, controller="barrier", params=ctrl.learning_params(),
                                                memory=ctrl.memory())
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=False)
    path = write_params_file(str(tmp_path / "params.yaml"), {"ilc_node": params["ilc_node"]}, sim_time=False)
    node = NodeProcess("pam_ilc", "ilc_node", ros_args(path), log_path=str(tmp_path / "ilc.log"))
    try:
        node.proc.wait(timeout=30)
    finally:
        node.stop()
    assert node.proc.returncode == 2
    assert "learned with other parameters" in node.log_text() and "c: file 4.0, now 5.0" in node.log_text()


def test_whole_stack_resume_runs_trial_k_with_the_plant_draws_and_weights_of_trial_k(tmp_path, ros_domain_id):
    # pam_experiment twice on one folder: trials 0-1, then --resume (trial 2, every node new);
    # trial 2 must equal offline trial 2 of one uninterrupted run: same weights, same x1(0) draw
    out = str(tmp_path / "exp")
    common = ["--mode", "lockstep", "--T", "2.0", "--seed", "11", "--no-record", "--quiet", "--out", out]
    exe = executable("pam_bringup", "pam_experiment")
    first = subprocess.run([exe, "--trials", "2", *common], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    second = subprocess.run([exe, "--trials", "1", "--resume", *common], capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr[-2000:]
    with open(os.path.join(out, "summary.json")) as fh:
        resumed = {t["k"]: t for t in json.load(fh)["trials"]}[2]
    offline, _, _ = run_experiment(config())
    for m in METRICS:
        assert resumed[m] == pytest.approx(offline["trials"][2][m], rel=1e-9, abs=1e-12), m
    assert leftover_nodes(ros_domain_id) == []
