"""The reference side of an arm, ROS-free: the arm's reference message (pam_contract.contract.
ArmContract.reference_cdr: joint_names = the joints, a position, velocity and acceleration per
joint at every point, what rclpy's deserializer reads, the plant's facts per joint in its
header; a one-joint layout unchanged), the references of trial k per joint
(pam_core.reference.arm_references: each joint's own iteration-varying set, as pam_core.arm's
Joint runs it) and one TrialLifecycle for every joint: one reset, one status and trial id, the
arm's reset answer checked per joint, a reach refused naming the joint."""
from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from trajectory_msgs.msg import JointTrajectory

from pam_contract import cdr, contract
from pam_contract.contract import ArmContract, BadMessage
from pam_core.reference.arm_references import ArmReach, ArmReferences, arm_reference_params, arm_references_of
from pam_core.reference.reach import Reach
from pam_core.trial_lifecycle import ARM_FACTS, TrialLifecycle
from pam_offline.arm_config import load_arm_config

ARM4 = os.path.join(os.environ.get("PAM_WS", os.path.join(os.path.dirname(__file__), "..", "pam_ws")),
                    "install", "pam_offline", "share", "pam_offline", "config", "arm4.yaml")
NAMES = ("shoulder", "upper_arm", "elbow", "wrist")
S, MS = 1_000_000_000, 1_000_000
T, DT = 1.0, 1e-3
TRIAL = "0123456789abcdef"


def arm4():
    return load_arm_config(ARM4)


def arm_answer(now_ns: int, **changes) -> dict:
    """An arm plant's reset answer (pam_hardware.plant_side's fields)."""
    n = len(NAMES)
    return {"joints": list(NAMES), "x1_0": [0.7, 0.55, 0.71, 0.4], "x2_0": [0.0] * n, "start_ns": now_ns + 5 * MS,
            "reset_index": 1, "trial_id": TRIAL, "dt": DT, "u_o": [2.5] * n, "valve_v_min": [0.0] * n,
            "valve_v_max": [5.0, 5.0, 6.0, 5.0], **changes}


class ArmTrials:
    """One TrialLifecycle over the arm4's references and reaches, its clock and its log."""

    def __init__(self, reach=True):
        cfg = arm4()
        self.cfg = cfg
        self.refs = ArmReferences(cfg.names, [c.trajectories for c in cfg.joints])
        self.reach = ArmReach(cfg.names, [c.reach for c in cfg.joints], self.refs) if reach else None
        self.clock_ns, self.logs = 10 * S, []
        self.life = TrialLifecycle(self.refs, T, DT, 0, 1.0, plant_service="/pam/plant/reset",
                                   clock=lambda: self.clock_ns, wall=lambda: 100.0,
                                   log=lambda level, text: self.logs.append((level, text)),
                                   reach=self.reach, joints=cfg.names)

    def start(self, **changes):
        step = self.life.trial_reset(True)
        assert step.answer[0], step.answer
        return self.life.plant_reset_answered(step.reset_plant, arm_answer(self.clock_ns, **changes))


# -- the message ----------------------------------------------------------------------------------
def test_one_joint_reference_point_layout_is_todays_and_reads_back_as_today():
    assert cdr._point_dtypes(1) == (cdr._POINT_ON_8, cdr._POINT_OFF_8)
    x = np.linspace(-1.0, 1.0, 9)
    data = bytes(contract.reference_cdr(3, "paper_even", 0, DT, x, 2 * x, 3 * x))
    msg = deserialize_message(data, JointTrajectory)
    assert list(msg.joint_names) == [contract.JOINT_NAME] and [p.positions.tolist() for p in msg.points] == \
        [[v] for v in x]
    assert contract.reference_from_cdr(data)["x1d"].tolist() == x.tolist()


@pytest.mark.parametrize("names", [("a", "b"), ("shoulder", "upper_arm", "elbow"), NAMES,
                                   tuple(f"j{i}" for i in range(16))])
def test_arm_reference_is_a_joint_trajectory_rclpy_reads_with_a_value_per_joint_at_every_point(names):
    arm, n, rng = ArmContract(names), len(names), np.random.default_rng(len(names))
    x1d, x2d, dx2d = (rng.normal(size=(11, n)) for _ in range(3))
    facts = {f: [0.25 * j + i for j in range(n)] for i, f in enumerate(ARM_FACTS)}
    data = arm.reference_cdr(4, [f"ref_{j}" for j in range(n)], 12 * S + 345, DT, x1d, x2d, dx2d, TRIAL, facts)
    msg = deserialize_message(data, JointTrajectory)
    assert tuple(msg.joint_names) == names and len(msg.points) == 11
    for i, p in enumerate(msg.points):
        assert (p.positions.tolist(), p.velocities.tolist(), p.accelerations.tolist()) == \
            (x1d[i].tolist(), x2d[i].tolist(), dx2d[i].tolist())
        assert p.time_from_start.sec * S + p.time_from_start.nanosec == i * MS and len(p.effort) == 0
    assert contract.from_time(msg.header.stamp) == 12 * S + 345
    info = json.loads(msg.header.frame_id)
    assert info["k"] == 4 and info["trial_id"] == TRIAL and info["reference"] == [f"ref_{j}" for j in range(n)]
    for rec in (arm.reference_from_cdr(data), arm.reference_from_cdr(serialize_message(msg))):
        assert rec["k"] == 4 and rec["trial_id"] == TRIAL and rec["facts"] == facts
        assert np.array_equal(rec["x1d"], x1d) and np.array_equal(rec["dx2d"], dx2d)
        assert np.array_equal(rec["t"], np.arange(11) * DT)


def test_arm_reference_not_of_the_arm_is_refused_whole_by_kind():
    arm = ArmContract(NAMES)
    x = np.zeros((5, 4))
    facts = {f: [1.0] * 4 for f in ARM_FACTS}
    other = ArmContract(("shoulder", "upper_arm", "elbow", "hand")).reference_cdr(0, list("abcd"), 0, DT, x, x, x,
                                                                                 TRIAL, facts)
    one = bytes(contract.reference_cdr(0, "paper", 0, DT, x[:, 0], x[:, 0], x[:, 0]))
    short = dict(facts, u_o=[1.0] * 3)
    cases = [(other, "names"), (one, "names"), (b"\x00\x01junk", "encoding"),
             (arm.reference_cdr(0, list("abcd"), 0, DT, x, x, x, TRIAL, short), "record")]
    for data, kind in cases:
        with pytest.raises(BadMessage) as exc:
            arm.reference_from_cdr(data)
        assert exc.value.kind == kind, exc.value
    with pytest.raises(ValueError, match="a column per joint"):
        arm.reference_cdr(0, list("abcd"), 0, DT, x[:, :3], x, x, TRIAL, facts)


# -- the references of trial k, per joint --------------------------------------------------------
def test_arm_references_of_trial_k_are_each_joints_own_set_as_pam_core_arm_runs_it():
    cfg = arm4()
    arm = cfg.arm()
    refs = ArmReferences(cfg.names, [c.trajectories for c in cfg.joints])
    for k in (0, 1, 2, 7):
        samples = refs.samples(k, cfg.spec.T, cfg.spec.dt)
        x1d, x2d, dx2d = samples.columns()
        for j, joint in enumerate(arm.joints):
            own = joint.trajectories.samples(k, cfg.spec.T, cfg.spec.dt)
            assert samples.joints[j].name == own.name
            assert np.array_equal(x1d[:, j], own.x1d) and np.array_equal(x2d[:, j], own.x2d)
            assert np.array_equal(dx2d[:, j], own.dx2d)
    assert refs.samples(1, T, DT).name == "paper_odd_cos(0.2pi t),upper_odd,elbow_odd,wrist_odd"


def test_reference_parameters_of_the_arm_yaml_build_the_same_references_and_reaches(tmp_path):
    cfg = arm4()
    written = {}

    def spec_file(name, spec):
        path = str(tmp_path / f"{name}.yaml")
        import yaml
        with open(path, "w") as fh:
            yaml.safe_dump(spec, fh)
        written[name] = path
        return path

    values = cfg.reference_parameter_values(spec_file)
    assert values["joints"] == ",".join(NAMES) and values["joints.shoulder.trajectories"] == "paper"
    assert sorted(written) == ["elbow", "upper_arm", "wrist"]
    table = {s.name: s.default for s in arm_reference_params(NAMES)}
    assert set(values) - {"joints"} == set(table)
    refs, reach = arm_references_of(NAMES, values)
    for k in (0, 1):
        mine, theirs = refs.samples(k, T, DT), ArmReferences(cfg.names, [c.trajectories for c in cfg.joints]).samples(k, T, DT)
        assert all(np.array_equal(a.x1d, b.x1d) and a.name == b.name for a, b in zip(mine.joints, theirs.joints))
    assert list(reach.reaches) == [c.reach for c in cfg.joints]
    with pytest.raises(ValueError, match=r"^joint 2 \(elbow\): trajectories='/nonexistent.yaml'"):
        arm_references_of(NAMES, {**values, "joints.elbow.trajectories": "/nonexistent.yaml"})


# -- one lifecycle for every joint ---------------------------------------------------------------
def test_one_reset_starts_trial_k_of_every_joint_with_one_status_and_the_plants_facts_per_joint():
    t = ArmTrials()
    step = t.start()
    status = step.statuses[-1]
    assert status["phase"] == "running" and status["k"] == 0 and status["trial_id"] == TRIAL
    assert status["reference"] == "paper_even_0.5cos(0.4pi t),upper_even,elbow_even,wrist_even"
    assert status["x1_0"] is None and "u_o" not in status        # one value each: an arm's are per joint
    assert step.facts == {"x1_0": [0.7, 0.55, 0.71, 0.4], "u_o": [2.5] * 4, "valve_v_min": [0.0] * 4,
                          "valve_v_max": [5.0, 5.0, 6.0, 5.0]}
    assert step.start_ns == t.clock_ns + 5 * MS and step.trial_id == TRIAL
    assert isinstance(step.reference.joints[2].x1d, np.ndarray) and step.reference.names == NAMES
    # the trial ends on the controller's one summary
    end = t.life.summary({"k": 0, "status": "ok", "reason": ""})
    assert end.statuses[-1]["phase"] == "ended"
    step = t.start()
    assert step.statuses[-1]["k"] == 1 and step.reference.name.endswith("wrist_odd")


@pytest.mark.parametrize("changes, why", [
    ({"joints": ["shoulder", "upper_arm", "elbow"]}, r"has joints=\['shoulder', 'upper_arm', 'elbow'\]; the trials run"),
    ({"valve_v_max": [5.0, 0.0, 6.0, 5.0]}, r"joint 1 \(upper_arm\)'s valve range \[0, 0\] V empty"),
    ({"u_o": [2.5, 2.5, float("nan"), 2.5]}, r"u_o=nan for joint 2 \(elbow\), not a finite number"),
    ({"u_o": [2.5, 2.5]}, r"u_o=\[2.5, 2.5\], not a number per joint \(4\)"),
    ({"dt": 0.002}, "the plant runs dt=0.002 s"),
])
def test_an_arm_plants_reset_answer_is_checked_per_joint_and_a_bad_one_refuses_the_trial(changes, why):
    t = ArmTrials()
    step = t.start(**changes)
    status = step.statuses[-1]
    assert status["phase"] == "aborted" and status["reason"].startswith("trial refused: ")
    assert re.search(why, status["reason"]), status["reason"]
    assert step.reference is None and t.life.trial_reset(True).answer[0] is False


def test_an_arm_answer_without_a_list_of_x1_0_is_a_refused_record_not_a_crash():
    t = ArmTrials()
    step = t.start(x1_0=0.7)
    assert step.statuses[-1]["phase"] == "aborted"
    assert step.statuses[-1]["reason"].startswith("plant reset failed: ")
    assert t.life.refusals.counts["record"] == 1


def test_a_joints_reference_outside_its_reach_refuses_the_trial_naming_the_joint():
    cfg = arm4()
    refs = ArmReferences(cfg.names, [c.trajectories for c in cfg.joints])
    tight = [c.reach for c in cfg.joints]
    tight[3] = Reach(angle_limit=0.5, margin=0.05)        # the wrist's odd trials reach 0.6 rad
    life = TrialLifecycle(refs, T, DT, 0, 1.0, plant_service="/s", reach=ArmReach(cfg.names, tight, refs),
                          joints=cfg.names, clock=lambda: 0, wall=lambda: 0.0)
    step = life.trial_reset(True)
    assert step.answer[0]
    life.plant_reset_answered(0, arm_answer(0))
    ok, why = life.trial_reset(True).answer
    assert not ok and why.startswith("trial refused: joint 3 (wrist): reference 'wrist_odd' trial 1 at sample 0")
    with pytest.raises(ValueError, match=r"^joint 3 \(wrist\): reference 'wrist_odd' trial 1"):
        TrialLifecycle(refs, T, DT, 1, 1.0, plant_service="/s", reach=ArmReach(cfg.names, tight, refs),
                       joints=cfg.names)
