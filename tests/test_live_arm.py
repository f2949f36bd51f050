"""pam_live on an arm: the ILC state of an arm (``i``, ``k``, ``<joint>.<field>``, as
pam_core.ilc.arm_controller_side names them) gives a record per joint of a lone joint's fields on
``/pam/live/loop/<joint>``, one sample in ``decimate``; a one-joint stack's records stay
pam_live.records.LoopRecords' on ``/pam/live/loop`` (the plant's joint state read only for an ILC
state without x1); a state of other joints, with a joint's
field missing, or of the wrong shape for the stack is refused whole, counted, and nothing of it
forwarded, and the next good one is; an arm's states that come before the joints are known are
forwarded once they are.  The layout of one joint is the shipped file byte for byte, an arm's has
the three loop panels once per joint on that joint's channel, and ``pam_live --write-layout``
writes them; an arm's trial summary is checked against the joints.  And, in processes: pam_live
beside a 2-joint lockstep arm learns the joints from the ILC node, writes their layout
(``--layout-out``), reads neither the plant's joint state nor the reference, refuses a foreign ILC
state of other joints in one line, and serves every joint's records over the Foxglove WebSocket,
each equal the ILC's own signals at that sample, and the arm's trial summaries (every joint's J)."""
from __future__ import annotations

import json
import math
import os
import re
import time

import numpy as np
import pytest

from pam_core.ilc.controllers import REGISTRY
from pam_core.refusals import RefusalLog
from pam_live.bridge import main as pam_live_main
from pam_live.layout import LOOP_PANELS, STACK_PANELS, layout_for, layout_text
from pam_live.records import LOOP_FIELDS, LiveLoop, LoopRecords, NotALoopRecord, check_arm_summary

LAYOUT = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src", "pam_live", "share", "pam_live_layout.json")
JOINTS = ("shoulder", "elbow")
SIGNALS = REGISTRY["barrier"].SIGNALS


def arm_state(i: int, k: int = 1, joints=JOINTS, drop=()) -> dict:
    """An arm's ILC state of sample i as ilc_node names it (barrier on every joint)."""
    fields = {"i": float(i), "k": float(k)}
    for j, name in enumerate(joints):
        values = {"x1": 0.5 + 0.01 * i + j, "x2": 0.1, "x1d": 0.5 + j, "x2d": 0.0,
                  **{s: 0.001 * i * (j + 1) for s in SIGNALS}, "valve_left": 3.0 + j, "valve_right": 2.0 - j}
        fields.update({f"{name}.{f}": v for f, v in values.items() if f"{name}.{f}" not in drop})
    return fields


def running(loop: LiveLoop, k: int = 1) -> None:
    loop.lone.on_status({"k": k, "phase": "running", "start_ns": 0, "dt": 0.001})


def test_an_arms_state_gives_every_joint_a_lone_joints_record_on_its_channel_one_in_decimate():
    loop = LiveLoop(decimate=5, b_eps=0.15, joints=JOINTS)
    running(loop)
    assert loop.channels() == ["/pam/live/loop/shoulder", "/pam/live/loop/elbow"]
    out = [r for i in range(11) for r in loop.on_controller_state(1000 + i, arm_state(i))]
    assert [(ch, r["i"]) for ch, r in out] == [(f"/pam/live/loop/{j}", i) for i in (0, 5, 10) for j in JOINTS]
    assert loop.lone.seen == 11 and loop.lone.sent == 3          # samples, as /pam/live/health counts them
    for channel, rec in out:
        joint = channel.rsplit("/", 1)[1]
        j, i = JOINTS.index(joint), rec["i"]
        assert list(rec) == list(LOOP_FIELDS)
        assert rec["k"] == 1 and rec["t"] == pytest.approx(i * 1e-3)
        assert rec["x1"] == 0.5 + 0.01 * i + j and rec["x1d"] == 0.5 + j and rec["e1"] == rec["x1"] - rec["x1d"]
        assert rec["eps1"] == 0.001 * i * (j + 1) and rec["u"] == rec["eps1"]
        assert (rec["u_l"], rec["u_r"]) == (3.0 + j, 2.0 - j) and (rec["b_eps"], rec["neg_b_eps"]) == (0.15, -0.15)
    # a law without eps1 (pid): eps1 null, the rest there; a value that is not finite: null (strict JSON)
    pid = {key: v for key, v in arm_state(0).items() if not key.endswith(".eps1")}
    pid["elbow.u"] = math.nan
    (_, s), (_, e) = loop.on_controller_state(2000, pid)
    assert s["eps1"] is None and e["u"] is None and e["x1"] == 1.5


def test_a_one_joint_stack_forwards_exactly_loop_records_on_the_one_joint_channel():
    fields = [{"i": float(i), "k": 3.0, "x1": 0.7 + 0.01 * i, "x2": 0.0, "x1d": 0.7, "x2d": 0.0, "eps1": 0.01 * i,
               "u": 0.5, "valve_left": 3.0, "valve_right": float("nan")} for i in range(6)]
    for joints in (None, ()):            # the joints not known yet, or known: one joint
        loop, lone = LiveLoop(decimate=2, b_eps=0.15, joints=joints), LoopRecords(decimate=2, b_eps=0.15)
        for r in (loop.lone, lone):
            r.on_status({"k": 3, "phase": "running", "start_ns": 0, "dt": 0.001})
        ref = (3, np.linspace(1.0, 1.5, 6), np.arange(6) * 0.001)
        assert loop.on_reference(*ref) == [] and lone.on_reference(*ref) == []
        got = [r for i, f in enumerate(fields) for r in loop.on_controller_state(i, f)]
        want = [r for r in (lone.on_controller_state(i, f) for i, f in enumerate(fields)) if r is not None]
        assert got == [("/pam/live/loop", r) for r in want] and len(want) == 3
    assert loop.channels() == ["/pam/live/loop"] and not loop.wants_joint_state     # (x1 is the ILC state's)
    # an ILC state without x1: the plant's joint state is wanted, x1 joined by stamp
    loop.on_joint_state(10, 0.42)
    assert not loop.wants_joint_state
    assert loop.on_controller_state(10, {"i": 0.0, "k": 3.0, "eps1": 0.0})[0][1]["x1"] == 0.42
    assert loop.wants_joint_state
    # a lone joint's state whose i or k is not a count: refused (no int() of a NaN in the callback),
    # the next one forwarded
    refusals = RefusalLog()
    loop.refuse = refusals.refuse
    for bad in ({**fields[0], "i": math.nan}, {**fields[0], "k": math.inf}, {**fields[0], "i": -2.0}):
        assert loop.on_controller_state(0, bad) == []
    assert refusals.counts == {"record": 3} and loop.on_controller_state(0, fields[0])[0][1]["i"] == 0


def test_a_state_that_does_not_fit_the_stacks_joints_is_refused_whole_and_the_next_good_one_forwarded():
    refusals = RefusalLog()
    loop = LiveLoop(decimate=1, b_eps=0.15, joints=JOINTS, refuse=refusals.refuse)
    running(loop)
    bad = [arm_state(0, joints=("shoulder", "wrist")),            # other joints
           arm_state(0, joints=("elbow", "shoulder")),            # the joints in another order
           arm_state(0, joints=JOINTS + ("wrist",)),              # one joint more
           arm_state(0, drop=("elbow.x1d",)),                     # a joint's field missing
           {**arm_state(0), "i": -1.0}, {**arm_state(0), "i": 2.5}, {**arm_state(0), "k": math.nan},
           {key: v for key, v in arm_state(0).items() if key != "i"},
           {"i": 0.0, "k": 1.0, "x1": 0.5, "eps1": 0.0, "u": 1.0}]   # a lone joint's state
    for fields in bad:
        assert loop.on_controller_state(0, fields) == [], fields
    assert refusals.counts == {"names": 5, "record": 4} and loop.lone.sent == 0
    assert [ch for ch, _ in loop.on_controller_state(0, arm_state(0))] == ["/pam/live/loop/shoulder",
                                                                           "/pam/live/loop/elbow"]
    lone = LiveLoop(decimate=1, b_eps=0.15, joints=(), refuse=refusals.refuse)     # an arm's state, one joint
    assert lone.on_controller_state(0, arm_state(0)) == [] and refusals.counts["names"] == 6


def test_an_arms_states_before_the_joints_are_known_wait_and_are_forwarded_once_they_are():
    refusals = RefusalLog()
    loop = LiveLoop(decimate=2, b_eps=None, refuse=refusals.refuse)
    running(loop)
    assert all(loop.on_controller_state(i, arm_state(i)) == [] for i in range(5))
    assert loop.channels() == ["/pam/live/loop"]
    loop.lone.b_eps = 0.2
    out = loop.learn(JOINTS)
    assert [(ch.rsplit("/", 1)[1], r["i"]) for ch, r in out] == [(j, i) for i in (0, 2, 4) for j in JOINTS]
    assert all(r["b_eps"] == 0.2 for _, r in out) and loop.learn(("a", "b")) == [] and loop.joints == JOINTS
    # waiting states of an arm the stack turns out not to be (one joint): refused, none forwarded
    other = LiveLoop(decimate=1, refuse=refusals.refuse)
    other.on_controller_state(0, arm_state(0))
    assert other.learn(()) == [] and refusals.counts["names"] == 1


def test_an_arm_summary_is_checked_against_the_stacks_joints():
    entry = {"k": 2, "J": 0.05, "joints": [{"joint": "shoulder", "J": 0.05}, {"joint": "elbow", "J": None}]}
    check_arm_summary(entry, JOINTS)
    for bad, kind in (({**entry, "k": -1}, "record"), ({**entry, "joints": entry["joints"][::-1]}, "names"),
                      ({**entry, "joints": entry["joints"][:1]}, "names"), ({**entry, "joints": "shoulder"}, "names"),
                      ({**entry, "joints": [entry["joints"][0], {"joint": "elbow", "J": "big"}]}, "record")):
        with pytest.raises(NotALoopRecord) as err:
            check_arm_summary(bad, JOINTS)
        assert err.value.kind == kind, bad


def test_the_one_joint_layout_is_the_shipped_file_and_an_arms_has_the_loop_panels_once_per_joint():
    text = open(LAYOUT).read()
    template = json.loads(text)
    assert layout_text(layout_for(template)) == text and layout_for(template, ()) == template
    joints = ("shoulder", "upper_arm", "elbow", "wrist")
    arm = layout_for(template, joints)
    assert template == json.loads(text)                   # (the template is not touched)

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])
    assert sorted(panels(arm["layout"])) == sorted(arm["configById"])
    assert set(arm["configById"]) == set(STACK_PANELS) | {f"{p}_{j}" for p in LOOP_PANELS for j in joints}
    for p in STACK_PANELS:                                # the stack's panels as they are
        assert arm["configById"][p] == template["configById"][p]
    for j in joints:
        for p in LOOP_PANELS:
            mine, lone = arm["configById"][f"{p}_{j}"], template["configById"][p]
            assert mine["title"] == f"{j}: {lone['title']}"
            own = [q["value"].replace("/pam/live/loop.", f"/pam/live/loop/{j}.") for q in lone["paths"]]
            if p == "Plot!pameps1":      # the joint's J per trial beside its band
                own.append(f"/pam/trial/arm_summary.joints[{joints.index(j)}].J")
            assert [q["value"] for q in mine["paths"]] == own
            served = {q["value"].split(".", 1)[1] for q in mine["paths"] if q["value"].startswith("/pam/live/")}
            assert served <= set(LOOP_FIELDS)
    every = [q["value"] for cfg in arm["configById"].values() for q in cfg.get("paths", [])]
    assert not [v for v in every if v.startswith("/pam/live/loop.")]
    # the columns: one per joint, each the joint's three panels, in the joints' order
    columns = arm["layout"]["first"]
    assert [p.split("_", 1)[1] for p in panels(columns)] == \
        [j for j in joints for _ in LOOP_PANELS]
    assert arm["layout"]["splitPercentage"] == 80.0


def test_pam_live_write_layout_writes_one_joints_or_an_arms_layout_and_refuses_bad_joints(tmp_path, capsys):
    one, arm = tmp_path / "one.json", tmp_path / "arm.json"
    assert pam_live_main(["--write-layout", str(one)]) == 0
    assert one.read_text() == open(LAYOUT).read()
    assert pam_live_main(["--write-layout", str(arm), "--joints", "shoulder,elbow"]) == 0
    assert json.loads(arm.read_text()) == layout_for(json.loads(open(LAYOUT).read()), JOINTS)
    assert pam_live_main(["--write-layout", str(tmp_path / "x.json"), "--joints", "shoulder,shoulder"]) == 2
    assert pam_live_main(["--write-layout", str(tmp_path / "no" / "x.json"), "--joints", "a,b"]) == 4
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "names a joint already" in err[0] and "cannot write" in err[1], err
    assert not (tmp_path / "x.json").exists()


def channels_of(layout: dict) -> list:
    """Every channel a layout's panels read: the RawMessages' topicPath, the plots' path values."""
    return [cfg["topicPath"] for cfg in layout["configById"].values() if "topicPath" in cfg] + \
        [q["value"] for cfg in layout["configById"].values() for q in cfg.get("paths", [])]


@pytest.mark.parametrize("joints", [(), JOINTS])
def test_a_layout_in_a_namespace_reads_the_stacks_topics_there_and_pam_lives_own_channels_where_they_are(joints):
    template = json.loads(open(LAYOUT).read())
    root, rig = layout_for(template, joints), layout_for(template, joints, "/lab/rig1")
    assert layout_for(template, joints, "/") == root
    pairs = list(zip(channels_of(root), channels_of(rig)))
    assert len(pairs) == len(channels_of(rig)) > 10
    for here, there in pairs:
        assert there == (here if here.startswith("/pam/live/") else "/lab/rig1" + here), (here, there)
    topics = {there.split(".", 1)[0] for _, there in pairs if not there.startswith("/pam/live/")}
    wanted = {"/lab/rig1/pam/trial/status", "/lab/rig1/pam/trial/summary", "/lab/rig1/pam/plant/loop",
              "/lab/rig1/pam/run_trials/_action/feedback"}
    assert topics == (wanted | {"/lab/rig1/pam/trial/arm_summary"} if joints else wanted)
    for bad in ("rig1", "/rig1/", "/1rig", "/rig 1", ""):
        with pytest.raises(ValueError, match="not an absolute ROS namespace"):
            layout_for(template, joints, bad)


def test_pam_live_write_layout_namespace_writes_the_layout_of_a_stack_in_that_namespace(tmp_path, capsys):
    path = tmp_path / "rig.json"
    assert pam_live_main(["--write-layout", str(path), "--joints", "shoulder,elbow", "--namespace", "/rig1"]) == 0
    assert json.loads(path.read_text()) == layout_for(json.loads(open(LAYOUT).read()), JOINTS, "/rig1")
    assert "/rig1/pam/trial/arm_summary.joints[1].J" in channels_of(json.loads(path.read_text()))
    assert pam_live_main(["--write-layout", str(tmp_path / "x.json"), "--namespace", "rig1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "namespace 'rig1': not an absolute ROS namespace" in err[0], err
    assert not (tmp_path / "x.json").exists()
    assert pam_live_main(["--namespace", "rig 1"]) == 2            # the bridge refuses it too, before it starts
    assert "namespace 'rig 1': not an absolute ROS namespace" in capsys.readouterr().err


def two_joint_arm(tmp_path) -> str:
    import yaml

    from test_arm_reference import ARM4

    data = yaml.safe_load(open(ARM4))
    data["joints"] = [j for j in data["joints"] if j["name"] in JOINTS]
    for j in data["joints"]:          # a set named relative to arm4 made absolute
        if isinstance(j.get("trajectories"), str) and j["trajectories"] != "paper":
            j["trajectories"] = os.path.join(os.path.dirname(ARM4), j["trajectories"])
    data["trial"].update(T=1.0, t_delta=0.5)
    data.update(trials=2, seed=3)
    path = tmp_path / "arm2.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


@pytest.mark.ros
def test_a_foxglove_client_gets_every_joints_records_of_a_lockstep_arm_equal_the_ilcs_signals(
        tmp_path, ros_domain_id, ros_stack):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from pam_bringup.arm_experiment import arm_node_parameters
    from pam_contract import contract
    from pam_offline.arm_config import load_arm_config
    from test_live import FoxgloveClient, live_beside

    cfg = load_arm_config(two_joint_arm(tmp_path))
    assert list(cfg.names) == list(JOINTS)
    params = arm_node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    channels = [f"/pam/live/loop/{j}" for j in JOINTS]
    stack, signals = ros_stack(params), {}

    def on_signals(msg):
        k, block = contract.signals_block_from(msg)
        for row in range(len(block["i"])):
            signals.setdefault(k, {})[int(block["i"][row])] = {name: v[row] for name, v in block.items()}
    stack.launch()
    driver = stack.connect("live_arm_test")
    driver.node.create_subscription(Float64MultiArray, contract.ILC_SIGNALS, on_signals, contract.RECORD_QOS)
    stack.wait_for_graph()
    layout_out = tmp_path / "live_layout.json"
    with live_beside(stack, ros_domain_id, ("--port", "0", "--decimate", "20", "--layout-out", str(layout_out))) as (
            live, clients):
        procs = stack.procs
        # the bridge has asked the ILC node its b_eps and joints, and serves a channel per joint
        assert driver.spin_until(lambda: "an arm of 2 joints" in live.log_text() and "b_eps = 0.15" in live.log_text(),
                                 30.0, procs), live.log_text()
        assert "--joints shoulder,elbow" in live.log_text()
        assert driver.spin_until(lambda: f"layout of the arm: {layout_out}" in live.log_text(), 10.0, procs)
        assert layout_out.read_text() == layout_text(layout_for(json.loads(open(LAYOUT).read()), JOINTS))
        assert driver.spin_until(lambda: any(i.node_name == "pam_live" for i in
                                             driver.node.get_subscriptions_info_by_topic("/pam/ilc/state")), 30.0, procs)
        # an arm's bridge reads neither the plant's joint state nor the reference (the ILC state has both joints')
        assert driver.spin_until(lambda: not any(i.node_name == "pam_live" for t in ("/pam/joint_state", "/pam/reference")
                                                 for i in driver.node.get_subscriptions_info_by_topic(t)), 30.0, procs)
        client = FoxgloveClient(re.search(r"ws://\S+", live.log_text()).group(0),
                                wanted=channels + ["/pam/live/health", "/pam/trial/arm_summary"])
        clients.append(client)
        client.start()
        assert driver.spin_until(lambda: len(client.subs) == 4 and client.last_subscribe_ns is not None and any(
            t > client.last_subscribe_ns for t, _ in list(client.messages["/pam/live/health"])), 30.0, procs)
        assert "/pam/live/loop" not in {ch["topic"] for ch in client.channels.values()}   # (one joint's: closed)
        # a foreign ILC state (other joints): refused, counted, nothing of it forwarded, nothing stopped
        foreign = driver.node.create_publisher(JointState, contract.ILC_STATE, contract.LOOP_QOS)
        bad = arm_state(0, k=0, joints=("wrist", "elbow"))
        assert driver.spin_until(lambda: foreign.get_subscription_count() >= 1, 30.0, procs)
        # best effort, and the publisher may see the bridge before the bridge sees it: sent again every 0.25 s
        # until the bridge's health counts a refusal (a lost copy is the transport's, not the bridge's)
        sent = []

        def refused_once_sent():
            if not sent or time.monotonic() - sent[-1] > 0.25:
                foreign.publish(contract.named_values_msg(1, list(bad), list(bad.values())))
                sent.append(time.monotonic())
            return any(m["pam_live"]["records_refused"] for _, m in client.messages["/pam/live/health"])
        assert driver.spin_until(refused_once_sent, 30.0, procs), live.log_text()
        assert driver.request_trial(timeout=30.0)["k"] == 0
        assert driver.spin_until(lambda: set(driver.summaries) == {0, 1}, 120.0, procs), driver.summaries.keys()
        n = int(round(cfg.spec.T / cfg.spec.dt))
        assert driver.spin_until(lambda: all(len(signals.get(k, ())) == n + 1 for k in (0, 1)), 20.0, procs)
        assert driver.spin_until(lambda: all(any(m["k"] == 1 and m["i"] == n for _, m in client.messages[c])
                                             for c in channels), 20.0, procs)
        assert driver.spin_until(lambda: len(client.messages["/pam/trial/arm_summary"]) == 2, 20.0, procs)
    health = [m["pam_live"] for _, m in client.messages["/pam/live/health"]]
    refused = health[-1]["records_refused"]
    assert health[-1]["joints"] == list(JOINTS) and set(refused) == {"names"} and 1 <= refused["names"] <= len(sent), (
        health[-1], len(sent))
    assert ("record on pam/ilc/state refused [names] (1 so far): an ILC state of the joints ['wrist', 'elbow']"
            in live.log_text())
    for k, (_, entry) in enumerate(client.messages["/pam/trial/arm_summary"]):   # every joint's J per trial
        assert entry["k"] == k and [e["joint"] for e in entry["joints"]] == list(JOINTS)
        assert max(e["J"] for e in entry["joints"]) == entry["J"] == driver.summaries[k]["J"]
    for joint, channel in zip(JOINTS, channels):
        for k in (0, 1):
            got = [m for _, m in client.messages[channel] if m["k"] == k]
            assert len(got) >= 0.9 * (n // 20 + 1) and all(m["i"] % 20 == 0 for m in got), (joint, k, len(got))
            for m in got:
                row = signals[k][m["i"]]
                fields = ("x1", "x1d", "eps1", "u")
                assert tuple(m[f] for f in fields) == tuple(row[f"{joint}.{f}"] for f in fields), (m, row)
                assert m["e1"] == m["x1"] - m["x1d"] and m["t"] == pytest.approx(m["i"] * cfg.spec.dt, abs=1e-12)
                assert m["b_eps"] == 0.15 and -0.15 < m["eps1"] < 0.15
                if m["i"] < n:           # (at sample N every valve is at its preload)
                    assert (m["u_l"], m["u_r"]) == (row[f"{joint}.valve_left"], row[f"{joint}.valve_right"]), m
