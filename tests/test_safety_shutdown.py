"""SIGINT and SIGTERM during a running realtime trial (three real node processes): the ILC node's
last valve command is the preload voltage on both valves, the trial it interrupted is neither
learned nor stored (the weights directory holds the completed trials only, and they load), the
node exits 0; the plant, stopped the same way, puts its valves at the preload voltage."""
from __future__ import annotations

import os
import signal

import pytest
from sensor_msgs.msg import JointState

from pam_bringup.experiment import node_parameters
from pam_bringup.processes import leftover_nodes
from pam_contract import contract
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.weights_store import WeightStore, expected_shapes
from pam_offline.config import load_config

pytestmark = pytest.mark.ros


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_mid_trial_leaves_valves_at_preload_and_weights_of_completed_trials_only(tmp_path, ros_domain_id,
                                                                                           ros_stack, sig):
    cfg = load_config(None, trials=2, seed=3)
    # 3 s: the signal lands mid-trial even when this process reads the commands late on a loaded host
    cfg.spec = TrialSpec(T=3.0, dt=1e-3, t_delta=0.5, b_eps=0.15)
    # SCHED_FIFO as a rig runs the loop (where permitted): trial 0 must complete on a loaded host too
    params = node_parameters(cfg, "realtime", 1000.0, str(tmp_path), first_trial=0, fresh=True, priority=50)
    params["ilc_node"].update(auto_advance=False, sensor_timeout_s=5.0)
    stack = ros_stack(params, "realtime")
    procs = stack.launch()
    plant, _, ilc = procs
    u_o = cfg.plant.u_o
    try:
        driver = stack.connect("shutdown_test")
        commands = []
        driver.node.create_subscription(JointState, contract.VALVE_COMMAND,
                                        lambda m: commands.append(contract.valve_command_from(m)), contract.LOOP_QOS)
        stack.wait_for_graph()
        assert driver.spin_until(lambda: driver.node.count_publishers(contract.VALVE_COMMAND) >= 1, 10.0, procs)
        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: 0 in driver.summaries, 30.0, procs)
        # trial 0 completed (on a loaded host a realtime trial may end aborted, e.g. by the barrier guard:
        # its memory is stored all the same, which is what the weights check below needs)
        assert driver.summaries[0]["status"] in ("ok", "aborted"), driver.summaries[0]
        assert driver.request_trial()["k"] == 1
        assert driver.spin_until(lambda: any(s["k"] == 1 and s["phase"] == "running" for s in driver.statuses),
                                 10.0, procs)
        start = [s for s in driver.statuses if s["k"] == 1 and s["phase"] == "running"][-1]["start_ns"]
        # mid-trial: sample 300 answered (by its stamp: this process may read few of the best-effort commands
        # on a loaded host), the pushes are not the preload
        past = start + 300 * contract.period_ns(cfg.spec.dt)
        assert driver.spin_until(lambda: any(c[0] >= past for c in commands), 10.0, procs)
        assert any((ul, ur) != (u_o, u_o) for stamp, ul, ur, _ in commands if stamp >= start)
        ilc._signal_group(sig)
        assert ilc.proc.wait(timeout=10) == 0, ilc.log_text()
        assert driver.spin_until(lambda: commands[-1][1:3] == (u_o, u_o), 5.0)
        assert "stopping during trial 1" in ilc.log_text() and "sent the preload command" in ilc.log_text()
        assert 1 not in driver.summaries
        plant._signal_group(sig)
        assert plant.proc.wait(timeout=10) == 0, plant.log_text()
        assert f"stopping: valves at the preload voltage {u_o} V" in plant.log_text()
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    store = WeightStore(params["ilc_node"]["weights_dir"])
    assert [os.path.basename(p) for p in store.list()] == ["trial_000000.weights.npz"]
    ctrl = make_controller(cfg.controller, cfg.controller_params, cfg.spec)
    rec = store.load_latest(controller=cfg.controller, params=ctrl.learning_params(), shapes=expected_shapes(ctrl))
    assert rec.k == 0
