"""plant_node running an arm (parameter ``joints``, each joint's plant from pam_offline.arm_config's
YAML: pam_hardware.arm_side) in its own process, in lockstep, stepped by this test as the
controller: its states over DDS are pam_core.arm's ArmPlant bit for bit for the same commands, one
reset homes every joint with one answer, and a malformed N-joint command of each kind is refused
(counted by kind in the node's log) and never steps the arm; over the serial arm without its device it
refuses to start."""
from __future__ import annotations

import os
import re

import numpy as np
import pytest
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from pam_bringup.experiment import Driver, write_params_file
from pam_bringup.processes import NodeProcess, leftover_nodes, ros_args, stop_all
from pam_contract import contract
from pam_core.arm import ArmPlant
from test_arm_plant import ARM4, NAMES

pytestmark = pytest.mark.ros
SEED = 11


class ArmHarness:
    """The test process as the controller of a 4-joint plant_node in lockstep."""

    def __init__(self, tmp_path):
        from pam_offline.arm_config import load_arm_config

        self.cfg = load_arm_config(ARM4)
        params = {**self.cfg.plant_parameter_values(), "mode": "lockstep", "seed": SEED}
        ns = self.ns = f"/arm_plant_{os.getpid()}"
        path = write_params_file(str(tmp_path / "params.yaml"), {f"{ns}/plant_node": params}, sim_time=False)
        self.proc = NodeProcess("pam_plant", "plant_node", ros_args(path, remaps=[f"__ns:={ns}"]),
                                env=dict(os.environ), log_path=str(tmp_path / "plant_node.log"))
        self.procs = [self.proc]
        self.arm = contract.ArmContract(NAMES)
        self.driver = None
        try:
            self.driver = Driver("arm_plant_test")
            n = self.driver.node
            self.states, self.foreign = {}, []
            # made in this order, as a participant announces its endpoints in order: a state heard proves that
            # the plant has discovered the reset client made before (its answer is not lost), and a reset
            # answered that it has discovered the command publisher made before that (no command is lost)
            self.cmd_pub = n.create_publisher(JointState, f"{ns}/{contract.VALVE_COMMAND}", contract.LOOP_QOS)
            self.reset_client = n.create_client(Trigger, f"{ns}/{contract.PLANT_RESET}")
            n.create_subscription(JointState, f"{ns}/{contract.JOINT_STATE}", self._on_state, contract.LOOP_QOS)
            assert self.spin_until(lambda: self.reset_client.service_is_ready()
                                   and self.cmd_pub.get_subscription_count() >= 1 and self.states, 60.0), self.foreign[:1]
        except BaseException:
            self.close()              # the plant process stops with the harness that could not start
            raise

    def _on_state(self, msg) -> None:
        try:
            stamp, x1, x2 = self.arm.state_from(msg)
        except contract.BadMessage as exc:        # not the arm's state: the waits for the arm's time out
            self.foreign.append(str(exc))
            return
        self.states[stamp] = (x1, x2)

    def spin_until(self, predicate, timeout=20.0):
        return self.driver.spin_until(predicate, timeout, self.procs)

    def reset(self) -> dict:
        fut = self.reset_client.call_async(Trigger.Request())
        assert self.spin_until(fut.done)
        assert fut.result().success, fut.result().message
        answer = contract.json_from(fut.result().message)
        assert self.spin_until(lambda: answer["start_ns"] in self.states)
        return answer

    def step(self, stamp, u_l, u_r, trial_id, dt_ns):
        """Answer the state of ``stamp``; the next state (the arm stepped once)."""
        self.cmd_pub.publish(self.arm.command_msg(stamp, u_l, u_r, trial_id))
        assert self.spin_until(lambda: stamp + dt_ns in self.states), f"no state after {stamp}"
        return self.states[stamp + dt_ns]

    def close(self):
        if self.driver is not None:
            self.driver.close()
        stop_all(self.procs)


@pytest.fixture
def arm_plant(tmp_path, ros_domain_id):
    h = ArmHarness(tmp_path)
    try:
        yield h
    finally:
        h.close()
    assert leftover_nodes(ros_domain_id) == []


def test_a_four_joint_plant_node_in_lockstep_equals_the_arm_plant_bit_for_bit_and_refuses_malformed_commands(
        arm_plant):
    h, dt_ns = arm_plant, 1_000_000
    offline = h.cfg.arm()
    twin = ArmPlant(offline.joints, offline.coupling, 1e-3, seed=SEED)
    rng = np.random.default_rng(5)
    for reset in range(2):
        answer = h.reset()
        x1 = twin.reset()
        assert answer["joints"] == list(NAMES) and answer["x1_0"] == x1 and answer["reset_index"] == reset
        assert h.states[answer["start_ns"]] == (tuple(x1), (0.0,) * 4)
        stamp, trial = answer["start_ns"], answer["trial_id"]
        for i in range(100):
            u_l, u_r = rng.uniform(0.0, 5.0, 4).tolist(), rng.uniform(0.0, 5.0, 4).tolist()
            state = h.step(stamp, u_l, u_r, trial, dt_ns)
            assert state == tuple(tuple(v) for v in twin.step(u_l, u_r)), f"reset {reset}, sample {i}"
            stamp += dt_ns
    # malformed commands answering the current stamp: each refused whole by kind, the arm not stepped
    cases = {"names": dict(name=list(h.arm.valves[:-1]) + ["wrist_middle"]), "length": dict(effort=[3.0] * 7),
             "non_finite": dict(effort=[3.0] * 7 + [float("nan")])}
    for kind, change in cases.items():          # one at a time (the loop QoS keeps the newest message only)
        msg = h.arm.command_msg(stamp, [3.0] * 4, [2.0] * 4, trial)
        for field, value in change.items():
            setattr(msg, field, value)
        assert h.spin_until(lambda: h.cmd_pub.publish(msg) or re.search(rf"refused \[{kind}\] \(1 so far\)",
                                                                          h.proc.log_text())), kind
    assert stamp + dt_ns not in h.states
    state = h.step(stamp, [3.0] * 4, [2.0] * 4, trial, dt_ns)
    assert state == tuple(tuple(v) for v in twin.step([3.0] * 4, [2.0] * 4))


def test_pam_conformance_checks_every_joint_of_a_four_joint_plant_node_in_one_table(tmp_path, ros_domain_id):
    from pam_offline.arm_config import load_arm_config
    from test_conformance import ALL_ROWS, assert_passes_the_contract, run_conformance

    params = {**load_arm_config(ARM4).plant_parameter_values(), "realtime_priority": 50}
    path = write_params_file(str(tmp_path / "params.yaml"), {"plant_node": params}, sim_time=False)
    code, rows, text = run_conformance(tmp_path, {}, params_file=path)
    per_joint = ALL_ROWS[ALL_ROWS.index("commands_obeyed"):]
    expected = ALL_ROWS[:ALL_ROWS.index("commands_obeyed")] + tuple(f"{r}.{j}" for j in NAMES for r in per_joint)
    assert_passes_the_contract(code, rows, text, expected_rows=expected)
    assert str(list(NAMES)) in rows["names_units"][1], rows["names_units"][1]
    assert all(f"{j}: answered" in rows["reset"][1] for j in NAMES), rows["reset"][1]
    assert leftover_nodes(ros_domain_id) == []


def test_plant_node_over_the_serial_arm_without_its_device_refuses_to_start_in_one_line(tmp_path, ros_domain_id):
    from pam_offline.arm_config import load_arm_config

    params = {**load_arm_config(ARM4).plant_parameter_values(), "backend": "serial_line",
              "port": str(tmp_path / "none")}
    path = write_params_file(str(tmp_path / "params.yaml"), {"plant_node": params}, sim_time=False)
    proc = NodeProcess("pam_plant", "plant_node", ros_args(path), env=dict(os.environ),
                       log_path=str(tmp_path / "plant_node.log"))
    try:
        assert proc.proc.wait(timeout=60) == 2, proc.log_text()
    finally:
        stop_all([proc])
    assert f"PlantNode: refused: device: cannot open {tmp_path / 'none'}" in proc.log_text(), proc.log_text()
