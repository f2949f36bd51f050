"""An arm's traces on pam/ilc/trace without processes: one message per joint, its rows named
``<joint>.<field>`` (as the signals name them), read back as that joint's columns; a one-joint
trace is today's message byte for byte; a trace that mixes joints or lacks a field is refused;
the ILC node's arm wire sends every joint's trace of a trial before its summaries; and where a
resumed arm's run starts (pam_bringup.arm_experiment)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from pam_contract import contract

COLUMNS = {f: np.linspace(0.0, 1.0, 7) * (n + 1) for n, f in enumerate(contract.TRACE_SIGNALS)}
TODAYS_LABEL = "fields:x1,x2,u,u_l,u_r,x1d,x2d,dx2d"


def todays_trace(k: int, columns: dict):
    """The one-joint trace message as the contract documents it, built by hand."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    n, rows = len(columns["x1"]), len(contract.TRACE_SIGNALS)
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=TODAYS_LABEL, size=rows, stride=rows * n),
                      MultiArrayDimension(label=f"trial:{k}", size=n, stride=n)]
    msg.data = [float(v) for f in contract.TRACE_SIGNALS for v in columns[f]]
    return msg


def test_a_one_joint_trace_is_todays_message_byte_for_byte_and_reads_as_no_joint():
    msg = contract.trace_msg(4, COLUMNS)
    assert serialize_message(msg) == serialize_message(todays_trace(4, COLUMNS))
    k, joint, cols = contract.joint_trace_from(msg)
    assert (k, joint) == (4, None) and all(np.array_equal(cols[f], COLUMNS[f]) for f in contract.TRACE_SIGNALS)


def test_an_arms_joint_trace_names_its_rows_after_the_joint_and_reads_back_bit_for_bit():
    msg = contract.trace_msg(2, COLUMNS, joint="elbow")
    assert msg.layout.dim[0].label == "fields:" + ",".join(f"elbow.{f}" for f in contract.TRACE_SIGNALS)
    k, joint, cols = contract.joint_trace_from(msg)
    assert (k, joint) == (2, "elbow") and set(cols) == set(contract.TRACE_SIGNALS)
    assert all(cols[f].tobytes() == COLUMNS[f].tobytes() for f in contract.TRACE_SIGNALS)


@pytest.mark.parametrize("names", [["a.x1", "b.x2", "a.u", "a.u_l", "a.u_r", "a.x1d", "a.x2d", "a.dx2d"],
                                   ["a.x1", "a.x2", "a.u", "a.u_l", "a.u_r", "a.x1d", "a.x2d", "a.e1"],
                                   ["x1", "x2", "u", "u_l", "u_r", "x1d", "x2d", "a.dx2d"]])
def test_a_trace_mixing_joints_or_lacking_a_field_is_refused_as_names(names):
    msg = contract.trace_msg(0, COLUMNS)
    msg.layout.dim[0].label = "fields:" + ",".join(names)
    with pytest.raises(contract.BadMessage) as exc:
        contract.joint_trace_from(msg)
    assert exc.value.kind == "names"


def test_the_trace_qos_of_one_joint_is_todays_and_an_arms_holds_two_trials_of_every_joint():
    assert contract.trace_qos(1) == contract.TRACE_QOS
    assert contract.trace_qos(16).depth == 32 and contract.trace_qos(4).depth == contract.TRACE_QOS.depth
    assert contract.trace_qos(16).reliability == contract.TRACE_QOS.reliability


def test_an_arms_wire_sends_every_joints_trace_before_the_summaries_of_the_trial():
    from types import SimpleNamespace

    from pam_contract.records import summary_from
    from pam_ilc.arm_wire import ArmWire

    names = ("shoulder", "elbow")
    joint = {"k": 3, "x1_0": 0.7, "J": 0.01, "max_e1": 0.01, "rms_e1": 0.005, "max_e2": 0.1, "max_u": 1.0,
             "tv_u": 2.0, "constraint_ok": True, "status": "ok", "reason": "", "saturated": 0, "reference": "r"}
    entry = {**{k: v for k, v in joint.items() if k not in ("x1_0", "reference")}, "filled_samples": 0,
             "joints": [{"joint": n, **joint} for n in names]}
    cols = {n: {f: v + j for f, v in COLUMNS.items()} for j, n in enumerate(names)}
    out = ArmWire(names).finished(SimpleNamespace(k=3, columns=cols, entry=entry))
    assert [topic for topic, _ in out] == [contract.TRIAL_TRACE] * 2 + [contract.TRIAL_SUMMARY, contract.ARM_SUMMARY]
    for (_, msg), name in zip(out, names):
        k, joint_name, got = contract.joint_trace_from(msg)
        assert (k, joint_name) == (3, name) and all(np.array_equal(got[f], cols[name][f]) for f in got)
    assert summary_from(out[2][1])["J"] == 0.01 and json.loads(out[3][1].data)["joints"][1]["joint"] == "elbow"


def test_a_resumed_arm_starts_after_the_trial_every_joint_stored_and_refuses_joints_that_differ(tmp_path):
    from pam_bringup.arm_experiment import resume_first_trial

    names = ("shoulder", "elbow")
    assert resume_first_trial(str(tmp_path), names) == 0
    for name, ks in (("shoulder", (0, 1)), ("elbow", (0, 1))):
        (tmp_path / "weights" / name).mkdir(parents=True)
        for k in ks:
            (tmp_path / "weights" / name / f"trial_{k:06d}.weights.npz").write_bytes(b"")
    assert resume_first_trial(str(tmp_path), names) == 2
    (tmp_path / "weights" / "elbow" / "trial_000001.weights.npz").unlink()
    with pytest.raises(ValueError) as exc:
        resume_first_trial(str(tmp_path), names)
    assert "joint 0 (shoulder): trial 1, joint 1 (elbow): trial 0" in str(exc.value)
    assert len(str(exc.value).splitlines()) == 1
