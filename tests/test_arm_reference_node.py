"""reference_node of an arm (parameter ``joints``, each joint's references and reach from
``joints.<name>.*``: pam_offline.arm_config's YAML gives them) beside plant_node of the same arm,
in lockstep: one trial reset homes every joint through the plant's one reset, one running status
and trial id for the arm, and pam/reference holds trial k of every joint (joint_names = the joints,
each joint's own iteration-varying set, as pam_core.arm runs it) with the plant's x1(0) and facts
per joint; a reference node whose joints are not the plant's refuses the trial."""
from __future__ import annotations

import numpy as np
import pytest
import yaml
from trajectory_msgs.msg import JointTrajectory

from pam_contract import contract
from pam_core.arm import ArmPlant
from test_arm_reference import ARM4, NAMES

pytestmark = pytest.mark.ros
SEED, T = 3, 1.0


def arm_params(tmp_path, reference_changes=None):
    from pam_offline.arm_config import load_arm_config

    cfg = load_arm_config(ARM4)

    def spec_file(name, spec):
        path = tmp_path / f"trajectories_{name}.yaml"
        path.write_text(yaml.safe_dump(spec))
        return str(path)

    trial = {"rate_hz": 1000.0, "T": T}
    reference = {**cfg.reference_parameter_values(spec_file), **trial, "graph_guard": False,
                 **(reference_changes or {})}
    plant = {**cfg.plant_parameter_values(), "rate_hz": 1000.0, "mode": "lockstep", "seed": SEED}
    return cfg, {"plant_node": plant, "reference_node": reference}


def start(ros_stack, tmp_path, params):
    stack = ros_stack(params)
    stack.launch(("plant_node", "reference_node"))
    driver = stack.connect("arm_reference_test")
    references = []
    driver.node.create_subscription(JointTrajectory, contract.REFERENCE, lambda m: references.append(m),
                                    contract.LATCHED_QOS, raw=True)
    assert driver.spin_until(lambda: driver.trial_reset.service_is_ready()
                             and driver.node.count_subscribers(contract.TRIAL_STATUS) >= 1, 60.0, stack.procs)
    return stack, driver, references


def test_an_arm_reference_node_starts_every_joints_trial_through_the_plants_one_reset(ros_stack, tmp_path):
    cfg, params = arm_params(tmp_path)
    stack, driver, references = start(ros_stack, tmp_path, params)
    arm = contract.ArmContract(NAMES)
    offline = cfg.arm()
    twin = ArmPlant(offline.joints, offline.coupling, 1e-3, seed=SEED)
    for k in (0, 1):
        heard = len(references)
        assert driver.request_trial(timeout=30.0)["k"] == k
        def running():
            return [s for s in driver.statuses if s["k"] == k and s["phase"] == "running"]
        assert driver.spin_until(lambda: len(references) > heard and running(), 30.0, stack.procs)
        running = running()
        assert len(running) == 1, driver.statuses
        status, ref = running[0], arm.reference_from_cdr(references[-1])
        assert status["reference"] == ",".join(ref["reference"]) and status["trial_id"] == ref["trial_id"]
        assert "x1_0" not in status or status["x1_0"] is None or np.isnan(status["x1_0"])
        assert ref["k"] == k and ref["facts"]["x1_0"] == twin.reset()      # the plant's reset k: ArmPlant's draws
        assert ref["facts"]["u_o"] == [j.plant.u_o for j in offline.joints]
        assert ref["facts"]["valve_v_max"] == [j.valves.v_max for j in offline.joints]
        for j, joint in enumerate(offline.joints):
            own = joint.trajectories.samples(k, T, 1e-3)
            assert ref["reference"][j] == own.name
            assert np.array_equal(ref["x1d"][:, j], own.x1d) and np.array_equal(ref["dx2d"][:, j], own.dx2d)
        # no controller: the trial ends for want of a summary once the next reset supersedes it


def test_an_arm_reference_node_whose_joints_are_not_the_plants_refuses_the_trial(ros_stack, tmp_path):
    _, params = arm_params(tmp_path)
    three = {k: v for k, v in params["reference_node"].items() if not k.startswith("joints.wrist.")}
    three["joints"] = "shoulder,upper_arm,elbow"
    stack, driver, references = start(ros_stack, tmp_path, {**params, "reference_node": three})
    assert driver.request_trial(timeout=30.0)["k"] == 0
    assert driver.spin_until(lambda: any(s["phase"] == "aborted" for s in driver.statuses), 30.0, stack.procs)
    aborted = [s for s in driver.statuses if s["phase"] == "aborted"][-1]
    assert aborted["reason"].startswith("trial refused: the plant's reset answer has joints=") and \
        "the trials run ['shoulder', 'upper_arm', 'elbow']" in aborted["reason"], aborted
    assert references == []
