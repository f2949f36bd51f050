"""``kill -9`` of the ILC node (lockstep, three real processes), mid-trial and right after a trial
end, then a restart on the same weights directory: the restarted node resumes from the last
completed trial with nothing lost.  The trial that was cut off is reported aborted (the restarted
node finds the plant away from its start pose and does not join it) and is never learned; every
later trial equals the offline trial of a controller that learned from the completed trials only."""
from __future__ import annotations

import os
import signal

import pytest
from sensor_msgs.msg import JointState

from pam_bringup.experiment import Driver, node_parameters, write_params_file
from pam_bringup.processes import NodeProcess, clean_shared_memory, leftover_nodes, ros_args, stop_all
from pam_contract import contract as C
from pam_ilc.controllers import TrialSpec
from pam_offline.config import load_config
from pam_offline.runner import build, run_trial

METRICS = ("x1_0", "J", "max_e1", "rms_e1", "max_u", "tv_u")


class LockstepStack:
    """The three node processes (lockstep, restartable one by one) and a driver that also follows
    the sample index the ILC node computes (pam/ilc/state)."""

    def __init__(self, out: str, params: dict):
        self.path = write_params_file(os.path.join(out, "params.yaml"), params, sim_time=True)
        self.logs = os.path.join(out, "logs")
        os.makedirs(self.logs)
        self.runs, self.procs, self.driver, self.samples = 0, [], None, []

    def start(self, pkg: str, exe: str) -> NodeProcess:
        self.runs += 1
        p = NodeProcess(pkg, exe, ros_args(self.path), env=dict(os.environ),
                        log_path=os.path.join(self.logs, f"{exe}_{self.runs}.log"))
        self.procs.append(p)
        return p

    def up(self, order=("plant_node", "reference_node", "ilc_node")) -> Driver:
        pkgs = {"plant_node": "pam_plant", "reference_node": "pam_reference", "ilc_node": "pam_ilc"}
        for exe in order:
            self.start(pkgs[exe], exe)
        self.driver = Driver("safety_restart_test")
        self.driver.node.create_subscription(JointState, C.ILC_STATE,
                                             lambda m: self.samples.append(C.named_values_from(m)["i"]), C.LOOP_QOS)
        self.driver.wait_for_graph(60.0, self.procs)
        return self.driver

    def node(self, exe: str) -> NodeProcess:
        return [p for p in self.procs if p.name == exe][-1]

    def kill9(self, exe: str) -> None:
        proc = self.node(exe)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.proc.wait(timeout=10)
        proc.stop()
        self.procs.remove(proc)

    def trial_until_sample(self, k: int, i: int) -> None:
        """Request trial k and wait until the ILC has computed its sample i."""
        assert self.driver.request_trial()["k"] == k
        self.samples.clear()
        assert self.driver.spin_until(lambda: self.samples and self.samples[-1] >= i, 30.0, self.procs)

    def close(self) -> None:
        if self.driver is not None:
            self.driver.close()
        stop_all(self.procs)
        clean_shared_memory()


def request_after_kill(driver, k: int, procs) -> None:
    """Trial k requested; right after a peer's kill -9 the service answer can be lost although the
    request was served (Fast DDS), so a lost answer is judged by the status the reference publishes."""
    try:
        assert driver.request_trial()["k"] == k
    except RuntimeError:
        assert driver.spin_until(lambda: any(s["k"] == k and s["phase"] == "running" for s in driver.statuses),
                                 10.0, procs)


def test_kill_9_mid_trial_and_after_a_trial_end_then_restart_loses_nothing(tmp_path, ros_domain_id):
    cfg = load_config(None, controller="barrier", trials=4, seed=13)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=False)
    params["ilc_node"]["auto_advance"] = False
    wdir = params["ilc_node"]["weights_dir"]
    stack = LockstepStack(str(tmp_path), params)
    try:
        driver = stack.up()
        procs = stack.procs
        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: 0 in driver.summaries, 60.0, procs)
        # kill -9 in the middle of trial 1
        stack.trial_until_sample(1, 300)
        stack.kill9("ilc_node")
        assert sorted(os.listdir(wdir)) == ["trial_000000.weights.npz"]
        ilc = stack.start("pam_ilc", "ilc_node")
        driver.wait_for_graph(60.0, procs)
        # the restarted node resumes after trial 0 and reports the cut-off trial 1 aborted, unlearned
        assert driver.spin_until(lambda: 1 in driver.summaries, 30.0, procs), ilc.log_text()
        assert driver.summaries[1]["status"] == "aborted" and "already under way" in driver.summaries[1]["reason"]
        assert "resumed from" in ilc.log_text() and "trial_000000.weights.npz" in ilc.log_text()
        request_after_kill(driver, 2, procs)
        assert driver.spin_until(lambda: 2 in driver.summaries, 60.0, procs)
        # kill -9 right after trial 2 ended (its summary is published after its weights are stored)
        stack.kill9("ilc_node")
        ilc = stack.start("pam_ilc", "ilc_node")
        # (a killed node's entities stay in the graph for a while: wait for the new node's own word)
        assert driver.spin_until(lambda: "trial_000002.weights.npz (next trial 3)" in ilc.log_text(),
                                 30.0, procs), ilc.log_text()
        driver.wait_for_graph(60.0, procs)
        request_after_kill(driver, 3, procs)
        assert driver.spin_until(lambda: 3 in driver.summaries, 60.0, procs)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    assert sorted(os.listdir(wdir)) == [f"trial_00000{k}.weights.npz" for k in (0, 2, 3)]
    # offline: learn from trials 0 and 2; the plant spent its reset draw 1 on the cut-off trial
    plant, ctrl, valves = build(cfg)
    expected = {0: run_trial(cfg, plant, ctrl, valves, 0).summary_entry()}
    plant.reset()
    for k in (2, 3):
        expected[k] = run_trial(cfg, plant, ctrl, valves, k).summary_entry()
    for k in (0, 2, 3):
        assert driver.summaries[k]["status"] == "ok"
        for m in METRICS:
            assert driver.summaries[k][m] == pytest.approx(expected[k][m], rel=1e-9, abs=1e-12), (k, m)
