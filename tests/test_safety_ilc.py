"""Bad messages at the ILC node (its own process, real DDS), refused, counted by kind and never
reaching the learning law or the valves: joint states with wrong/missing names, wrong lengths or
NaN/inf values, and references that are malformed.  The test process plays plant and reference
node: it publishes the trial status and reference (latched) and the joint states, and reads the
valve commands.  (The controller side's own rules -- stamps going back, a reference that does not
match the controller's grid -- are tested without processes in tests/test_controller_side.py.)

Proof that nothing reached the law: after the bad messages, each good sample's command equals
the command an offline controller (same class, same gains, same ValveStage) computes for the good
samples alone, to 1e-12 V."""
from __future__ import annotations

import os
import re

import pytest
import rclpy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from pam_bringup.experiment import Driver
from pam_bringup.processes import NodeProcess, leftover_nodes, ros_args, stop_all
from pam_core.actuation import ValveLimits, ValveStage
from pam_core.mathops import SCALAR
from pam_contract import contract, records
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.reference.trajectories import paper_pair

pytestmark = pytest.mark.ros

T, DT, T_DELTA, B_EPS = 1.0, 1e-3, 0.5, 0.15
DT_NS = contract.period_ns(DT)
START = 5_000_000_000
X1_0 = 0.74


class IlcHarness:
    """The ILC node in a namespace of its own (no latched message of another test can reach it)."""

    runs = 0

    def __init__(self, tmp_path):
        IlcHarness.runs += 1
        self.ns = ns = f"/safety_ilc_{os.getpid()}_{IlcHarness.runs}"
        params = {"controller": "barrier", "T": T, "t_delta": T_DELTA, "b_eps": B_EPS, "sensor_timeout_s": 600.0,
                  "auto_advance": False}
        self.proc = NodeProcess("pam_ilc", "ilc_node", ros_args(params=params, remaps=[f"__ns:={ns}"]),
                                env=dict(os.environ),
                                log_path=str(tmp_path / "ilc_node.log"))
        self.procs = [self.proc]
        self.driver = d = Driver("safety_ilc_test")
        n = d.node
        self.commands = []
        self.summaries = {}
        n.create_subscription(JointState, f"{ns}/{contract.VALVE_COMMAND}",
                              lambda m: self.commands.append(contract.valve_command_from(m)), contract.LOOP_QOS)
        n.create_subscription(contract.TYPES[contract.TRIAL_SUMMARY], f"{ns}/{contract.TRIAL_SUMMARY}", self._on_summary,
                              contract.RECORD_QOS)
        self.state_pub = n.create_publisher(JointState, f"{ns}/{contract.JOINT_STATE}", contract.LOOP_QOS)
        # the status and the reference come from a node named as the stack's reference node, in the
        # ILC's namespace: the ILC takes them from no other
        self.ref_node = rclpy.create_node("reference_node", namespace=ns, context=n.context)
        self.status_pub = self.ref_node.create_publisher(contract.TYPES[contract.TRIAL_STATUS], contract.TRIAL_STATUS,
                                                        contract.LATCHED_QOS)
        self.ref_pub = self.ref_node.create_publisher(JointTrajectory, contract.REFERENCE, contract.LATCHED_QOS)
        assert d.spin_until(lambda: all(p.get_subscription_count() >= 1
                                        for p in (self.state_pub, self.status_pub, self.ref_pub))
                            and n.count_publishers(f"{ns}/{contract.VALVE_COMMAND}") >= 1
                            and n.count_publishers(f"{ns}/{contract.TRIAL_SUMMARY}") >= 1, 60.0, self.procs)

    def _on_summary(self, msg):
        s = records.summary_from(msg)
        self.summaries[s["k"]] = s

    def spin_until(self, predicate, timeout=10.0):
        return self.driver.spin_until(predicate, timeout, self.procs)

    def start_trial(self, k, ref, x1_0, start_ns=START, dt=DT, points=None):
        trial_id = contract.new_trial_id()          # as the plant issues one at the trial's reset
        msg = contract.reference_msg(k, ref.name, start_ns, dt, ref.x1d, ref.x2d, ref.dx2d, trial_id)
        if points is not None:
            msg.points = msg.points[:points]
        self.ref_pub.publish(msg)
        self.status_pub.publish(records.status_msg(contract.status_record(k, "running", start_ns=start_ns, T=T, dt=dt,
                                                                          reference=ref.name, x1_0=x1_0,
                                                                          trial_id=trial_id)))
        return trial_id

    def answer(self, stamp, x1, x2, timeout=10.0):
        """Publish the state until the command answering it arrives; that command's (u_l, u_r)."""
        def answered():
            return [c for c in self.commands if c[0] == stamp]
        while not answered():
            self.state_pub.publish(contract.joint_state_msg(stamp, x1, x2))
            assert self.spin_until(lambda: bool(answered()), 0.05) or timeout > 0, "no answer"
            timeout -= 0.05
            assert timeout > -0.05, f"no answer to the state at {stamp}:\n{self.proc.log_text()}"
        return answered()[0][1:3]

    def refused(self, what, kind) -> int:
        found = re.findall(rf"{what} refused \[{kind}\] \((\d+) so far\)", self.proc.log_text())
        return max(map(int, found)) if found else 0

    def close(self):
        self.ref_node.destroy_node()
        self.driver.close()
        stop_all(self.procs)


@pytest.fixture
def ilc(tmp_path, ros_domain_id):
    h = IlcHarness(tmp_path)
    try:
        yield h
    finally:
        h.close()
    assert leftover_nodes(ros_domain_id) == []


def offline_commands(ref, samples):
    """The commands the same controller gives for ``samples`` [(i, x1, x2)], offline."""
    spec = TrialSpec(T=T, dt=DT, t_delta=T_DELTA, b_eps=B_EPS)
    ctrl = make_controller("barrier", None, spec)
    valves = ValveStage(2.5, 1.0, ValveLimits(), DT)
    ctrl.begin_trial(0, ref, samples[0][1])
    out = []
    for i, x1, x2 in samples:
        u_l, u_r, _ = valves.apply(ctrl.step(i, x1, x2), SCALAR)
        out.append((u_l, u_r))
    return out


def bad_state(stamp, names, position, velocity):
    msg = JointState()
    msg.header.stamp = contract.to_time(stamp)
    msg.name, msg.position, msg.velocity, msg.effort = names, position, velocity, [0.0] * len(names)
    return msg


BAD_STATES = [
    ("names", lambda s: bad_state(s, ["other_joint"], [0.75], [0.3])),
    ("names", lambda s: bad_state(s, [], [], [])),
    ("length", lambda s: bad_state(s, ["pam_joint"], [0.75, 0.1], [0.3])),
    ("non_finite", lambda s: bad_state(s, ["pam_joint"], [float("nan")], [0.3])),
    ("non_finite", lambda s: bad_state(s, ["pam_joint"], [0.75], [float("inf")])),
]


def test_bad_joint_states_are_refused_counted_and_never_reach_the_law_or_the_valves(ilc):
    ref = paper_pair().samples(0, T, DT)
    ilc.start_trial(0, ref, X1_0)
    good = [(0, X1_0, 0.0), (1, X1_0 + 1e-5, 0.01), (2, X1_0 + 3e-5, 0.02)]
    expected = offline_commands(ref, good)
    got = [ilc.answer(START, X1_0, 0.0)]
    # sample 1 arrives only after every kind of bad state with sample 1's stamp
    stamp1 = START + DT_NS
    for kind, make in BAD_STATES:
        before = ilc.refused("joint state", kind)
        ilc.state_pub.publish(make(stamp1))
        assert ilc.spin_until(lambda: ilc.refused("joint state", kind) > before
                              or f"refused [{kind}]" in ilc.proc.log_text()), (kind, ilc.proc.log_text())
    assert not [c for c in ilc.commands if c[0] == stamp1]          # no valve command answered them
    got.append(ilc.answer(stamp1, *good[1][1:]))
    got.append(ilc.answer(START + 2 * DT_NS, *good[2][1:]))
    for (gl, gr), (el, er) in zip(got, expected):
        assert gl == pytest.approx(el, abs=1e-12) and gr == pytest.approx(er, abs=1e-12)
    assert ilc.proc.log_text().count("refused [names]") >= 1 and ilc.refused("joint state", "length") == 1


def test_bad_references_are_refused_by_kind_before_anything_uses_them(ilc):
    ref = paper_pair().samples(0, T, DT)
    # a NaN in the reference, and a reference for another joint: refused before anything uses them
    msg = contract.reference_msg(0, ref.name, START, DT, ref.x1d, ref.x2d, ref.dx2d)
    msg.points[10].positions = [float("nan")]
    ilc.ref_pub.publish(msg)
    assert ilc.spin_until(lambda: ilc.refused("reference", "non_finite") == 1), ilc.proc.log_text()
    msg = contract.reference_msg(0, ref.name, START, DT, ref.x1d, ref.x2d, ref.dx2d)
    msg.joint_names = ["elbow"]
    ilc.ref_pub.publish(msg)
    assert ilc.spin_until(lambda: ilc.refused("reference", "names") == 1), ilc.proc.log_text()
    # neither armed a trial: a good trial 0 then answers as a controller that never learned
    trial_id = ilc.start_trial(0, ref, X1_0)
    got = ilc.answer(START, X1_0, 0.0)
    assert got == pytest.approx(offline_commands(ref, [(0, X1_0, 0.0)])[0], abs=1e-12)
    assert {c[3] for c in ilc.commands} == {trial_id.encode()}       # every command carries the trial's id
    assert not ilc.summaries


def test_learning_parameters_cannot_change_during_a_trial_and_the_refusal_names_them(ilc):
    """Every learning-relevant parameter (gains, grid, T, dt, b_eps, valve stage, weights) is
    read-only: a set during a running trial is refused with a reason naming the parameter, the
    trial goes on with the old value; an operational one (sensor_timeout_s) is accepted."""
    ref = paper_pair().samples(0, T, DT)
    ilc.start_trial(0, ref, X1_0)
    first = ilc.answer(START, X1_0, 0.0)

    def set_double(name, value):
        return ilc.driver.set_parameters(f"{ilc.ns}/ilc_node", {name: float(value)}, ilc.procs)[0]

    for name, value in (("barrier.c", 50.0), ("barrier.gamma_1", 1.0), ("b_eps", 0.3), ("T", 2.0),
                        ("u_o", 3.0), ("valve_rate_limit", 10.0)):
        result = set_double(name, value)
        assert not result.successful and name in result.reason and "read-only" in result.reason.lower(), name
    assert set_double("sensor_timeout_s", 300.0).successful
    # the trial goes on with the gains it started with: sample 1 as the offline controller computes it
    expected = offline_commands(ref, [(0, X1_0, 0.0), (1, X1_0 + 1e-5, 0.01)])
    assert first == pytest.approx(expected[0], abs=1e-12)
    assert ilc.answer(START + DT_NS, X1_0 + 1e-5, 0.01) == pytest.approx(expected[1], abs=1e-12)


def test_frozen_sensor_rule_counts_identical_new_samples_and_resets_on_any_change():
    from pam_core.ilc.safety import FrozenSensor

    f = FrozenSensor(5)
    assert not f.update(0.7, 0.0)                       # the held start pose, sample 0
    assert not f.update(0.7, 0.0, samples=3)            # one state standing for 3 samples: run 4
    assert f.update(0.7, 0.0)                           # the 5th identical sample
    assert not f.update(0.7, 1e-12)                     # any change, even in the velocity, restarts the run
    assert f.run == 1
    # a new value after a long gap (a stalled process, lost messages) is one reading, not a frozen run;
    # the same value again after the gap counts for the whole gap
    assert not f.update(0.71, 0.5, samples=341) and f.run == 1
    assert f.update(0.71, 0.5, samples=4) and f.run == 5
    assert not FrozenSensor(0).update(0.7, 0.0, samples=10 ** 6)    # 0 disables it
    with pytest.raises(ValueError):
        FrozenSensor(-1)
