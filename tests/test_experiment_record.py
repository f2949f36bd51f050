"""pam_experiment records every topic of the stack: a short lockstep experiment with recording,
the bag read back (rosbags reader + rclpy deserialiser) and checked against what the experiment
wrote itself (summary.json, the traces): topics, types, counts, and values.  By default the two
per-period topics are not recorded (every sample's state and command is in pam/ilc/signals); a
second experiment with ``record_loop_topics`` records them too.  An independent MCAP reader
(mcap-ros2-support) decodes every message of the bag, the typed records included, from the
message definitions stored in the file."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import yaml

from pam_bringup.experiment import LOOP_TOPICS, run
from pam_bringup.processes import leftover_nodes
from pam_contract import contract, records
from pam_ros import diagnostics
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config
from pam_offline.runner import load_trace
from pam_report.bag import bag_info, read_bag

TRIALS, T = 2, 1.5


def _type_name(cls) -> str:
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


# every contract topic (pam_contract.contract.TYPES), plus what every node publishes besides
STACK_TYPES = {**{("/" + t).replace("//", "/"): _type_name(cls) for t, cls in contract.TYPES.items()},
               "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray", "/rosout": "rcl_interfaces/msg/Log"}
SILENT_IN_LOCKSTEP = {"/pam/plant/loop"}     # the plant's loop record is a realtime figure


def _recorded(tmp_path_factory, name, **kwargs):
    out = str(tmp_path_factory.mktemp(name))
    cfg = load_config(None, controller="barrier", trials=TRIALS, seed=6)
    cfg.spec = TrialSpec(T=T, dt=1e-3, t_delta=1.0, b_eps=0.15)
    cfg.validate()
    # lockstep runs a 1.5-s trial in about a quarter of a second: /diagnostics every 0.1 s (not 1 s)
    # so that every node's status lands in the bag however fast the host
    fast_diagnostics = {node: {"diagnostics.period_s": 0.1} for node in ("plant_node", "reference_node", "ilc_node")}
    summary = run(cfg, "lockstep", out, quiet=True, record=True, node_params=fast_diagnostics, **kwargs)
    return out, cfg, summary, read_bag(summary["bag"])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return _recorded(tmp_path_factory, "recorded")


@pytest.fixture(scope="module")
def recorded_with_loop_topics(tmp_path_factory):
    return _recorded(tmp_path_factory, "recorded_loop", record_loop_topics=True)


def test_the_loop_topics_named_are_the_contracts_per_period_topics():
    assert LOOP_TOPICS == ("/" + contract.JOINT_STATE, "/" + contract.VALVE_COMMAND)


@pytest.mark.ros
@pytest.mark.parametrize("loop_topics", [False, True], ids=["default", "record_loop_topics"])
def test_the_bag_is_closed_in_out_bag_and_holds_every_topic_of_the_stack_with_its_type(request, loop_topics):
    out, _, summary, bag = request.getfixturevalue("recorded_with_loop_topics" if loop_topics else "recorded")
    assert summary["bag"] == os.path.join(out, "bag")
    assert summary["processes"]["pam_record"] == {"exit": 0, "stopped_by": "SIGINT"}
    assert leftover_nodes(summary["domain_id"]) == []
    meta = yaml.safe_load(open(os.path.join(out, "bag", "metadata.yaml")))["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    info = bag_info(summary["bag"])
    for topic, type_name in STACK_TYPES.items():
        if topic in LOOP_TOPICS and not loop_topics:
            assert topic not in info["topics"] and topic not in bag, topic
            continue
        assert info["topics"].get(topic, {}).get("type") == type_name, topic
        assert info["topics"][topic]["count"] >= (0 if topic in SILENT_IN_LOCKSTEP else 1), topic
        assert len(bag[topic]) == info["topics"][topic]["count"]
    with open(os.path.join(out, "summary.json")) as fh:
        assert json.load(fh)["bag"] == summary["bag"]
    assert summary["bag_topics"] == ("all" if loop_topics else "all but /pam/joint_state, /pam/valve_command")


@pytest.mark.ros
def test_one_reference_and_one_summary_per_trial_equal_to_summary_json(recorded):
    _, cfg, summary, bag = recorded
    refs = [contract.reference_from(m) for _, m in bag["/pam/reference"]]
    assert [r["k"] for r in refs] == list(range(TRIALS))
    for r in refs:
        want = cfg.trajectories.samples(r["k"], T, 1e-3)
        assert r["reference"] == want.name and len(r["x1d"]) == cfg.spec.samples
        np.testing.assert_allclose(r["x1d"], want.x1d, rtol=0, atol=1e-15)
    summaries = [records.summary_from(m) for _, m in bag["/pam/trial/summary"]]
    assert [s["k"] for s in summaries] == list(range(TRIALS))
    for got, entry in zip(summaries, summary["trials"]):
        for key in ("x1_0", "J", "max_e1", "rms_e1", "status", "saturated"):
            assert got[key] == entry[key], key
    phases = [(s["k"], s["phase"]) for s in map(records.status_from, (m for _, m in bag["/pam/trial/status"]))]
    for k in range(TRIALS):
        assert (k, "running") in phases and (k, "ended") in phases
        assert phases.index((k, "running")) < phases.index((k, "ended"))


@pytest.mark.ros
def test_the_per_period_topics_recorded_on_request_hold_about_every_sample(recorded_with_loop_topics):
    _, cfg, _, bag = recorded_with_loop_topics
    N1 = cfg.spec.samples
    # lockstep: each sample's state once (plus re-sends while the plant waits), each answered once;
    # best-effort topics, so "about": at least 95 % of the samples of every trial
    for topic in LOOP_TOPICS:
        stamps = {contract.from_time(m.header.stamp) for _, m in bag[topic]}
        assert 0.95 * TRIALS * N1 <= len(stamps) <= TRIALS * N1 + 10, (topic, len(stamps))
    js = [m for _, m in bag["/pam/joint_state"]]
    assert list(js[0].name) == [contract.JOINT_NAME] and len(js[0].effort) == 1
    cmd = [m for _, m in bag["/pam/valve_command"]]
    assert list(cmd[0].name) == list(contract.VALVE_NAMES) and len(cmd[0].effort) == 2


@pytest.mark.ros
def test_traces_and_per_sample_topics_match_the_experiment_traces(recorded):
    out, cfg, _, bag = recorded
    N1 = cfg.spec.samples                                   # samples 0..N of a trial
    traces = [contract.trace_from(m) for _, m in bag["/pam/ilc/trace"]]
    assert [k for k, _ in traces] == list(range(TRIALS))
    for k, cols in traces:
        on_disk = load_trace(os.path.join(out, "traces", f"trial_{k:03d}.npz"))
        np.testing.assert_array_equal(cols["x1"], on_disk["x1"])
        np.testing.assert_array_equal(cols["u"], on_disk["u"])
    # the live view of the controller's signals is decimated (state_every = 10): every 10th sample
    live = [contract.named_values_from(m) for _, m in bag["/pam/ilc/state"]]
    assert 0.95 * TRIALS * N1 / 10 <= len(live) <= TRIALS * (N1 // 10 + 1) + 10
    assert all(int(v["i"]) % 10 == 0 for v in live)
    # the complete record: every sample's signals in reliable blocks, equal to the trace
    by_k = dict(traces)
    blocks = {}
    for _, m in bag["/pam/ilc/signals"]:
        k, cols = contract.signals_block_from(m)
        blocks.setdefault(k, []).append(cols)
    assert sorted(blocks) == list(range(TRIALS))
    for k, parts in blocks.items():
        i = np.concatenate([p["i"] for p in parts])
        np.testing.assert_array_equal(i, np.arange(N1))
        np.testing.assert_array_equal(np.concatenate([p["u"] for p in parts]), by_k[k]["u"])
        # what the per-period topics carried, sample by sample: the state the law was given ...
        np.testing.assert_array_equal(np.concatenate([p["x1"] for p in parts]), by_k[k]["x1"])
        np.testing.assert_array_equal(np.concatenate([p["x2"] for p in parts]), by_k[k]["x2"])
        # ... and the voltages commanded: at sample N the trial is over, the valves preload
        for name, col in (("valve_left", "u_l"), ("valve_right", "u_r")):
            sent = np.concatenate([p[name] for p in parts])
            np.testing.assert_array_equal(sent[:-1], by_k[k][col][:-1])
            assert sent[-1] == cfg.plant.u_o
    # the setpoint rides in the ILC's state and blocks (the reference node relays nothing per
    # sample): x1d, x2d of each recorded sample are the published reference of its trial there
    refs = {r["k"]: r for r in (contract.reference_from(m) for _, m in bag["/pam/reference"])}
    for v in live:
        ref = refs[int(v["k"])]
        assert (v["x1d"], v["x2d"]) == (ref["x1d"][int(v["i"])], ref["x2d"][int(v["i"])]), v
    for k, parts in blocks.items():
        np.testing.assert_array_equal(np.concatenate([p["x1d"] for p in parts]), refs[k]["x1d"])
        np.testing.assert_array_equal(np.concatenate([p["x2d"] for p in parts]), refs[k]["x2d"])
    assert "/pam/reference/setpoint" not in bag
    for v in live[:N1 // 10]:
        assert v["u"] == by_k[0]["u"][int(v["i"])]


@pytest.mark.ros
def test_every_node_diagnostics_are_in_the_bag(recorded):
    _, _, _, bag = recorded
    names = {s.name.split(":")[0] for _, m in bag["/diagnostics"] for s in m.status}
    assert {"plant_node", "reference_node", "ilc_node"} <= names
    levels = {diagnostics.level_value(s) for _, m in bag["/diagnostics"] for s in m.status}
    assert levels <= {diagnostics.OK, diagnostics.WARN, diagnostics.ERROR}


def _fields_equal(decoded, msg, where: str) -> None:
    """Every field of the rclpy message ``msg`` equals the independently decoded one's (NaN = NaN)."""
    for name in type(msg).get_fields_and_field_types():
        want, got = getattr(msg, name), getattr(decoded, name)
        if hasattr(type(want), "get_fields_and_field_types"):
            _fields_equal(got, want, f"{where}.{name}")
        elif isinstance(want, list) and want and hasattr(type(want[0]), "get_fields_and_field_types"):
            assert len(got) == len(want), f"{where}.{name}"
            for i, (g, w) in enumerate(zip(got, want)):
                _fields_equal(g, w, f"{where}.{name}[{i}]")
        else:
            if isinstance(want, bytes):          # a byte field: rclpy's bytes, the reader's int(s)
                want = list(want) if isinstance(got, (list, bytes, bytearray)) else want[0]
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=f"{where}.{name}")


@pytest.mark.ros
def test_an_independent_mcap_reader_decodes_every_message_of_the_bag_from_the_schemas_stored_in_it(recorded):
    # mcap-ros2-support knows no ROS type: it reads each channel's ros2msg schema from the file
    from mcap.reader import make_reader
    from mcap_ros2.reader import read_ros2_messages

    _, _, summary, bag = recorded
    path = os.path.join(summary["bag"], os.path.basename(summary["bag"]) + ".mcap")
    with open(path, "rb") as fh:
        schemas = {s.name: s for s in make_reader(fh).get_summary().schemas.values()}
    for type_name in ("pam_interfaces/msg/TrialStatus", "pam_interfaces/msg/TrialSummary"):
        assert schemas[type_name].encoding == "ros2msg"
    assert "MSG: pam_interfaces/ControllerLoop" in schemas["pam_interfaces/msg/TrialSummary"].data.decode()
    decoded = {}
    for m in read_ros2_messages(path):
        decoded.setdefault(m.channel.topic, []).append((m.log_time_ns, m.ros_msg))
    assert {t: len(v) for t, v in decoded.items()} == {t: len(v) for t, v in bag.items() if v}
    for topic, messages in bag.items():          # each message as rclpy's own deserialiser reads it
        if not messages:
            continue
        for i, ((t_ns, msg), (t_dec, dec)) in enumerate(zip(messages, decoded[topic])):
            assert t_dec == t_ns
            _fields_equal(dec, msg, f"{topic}[{i}]")
    entries = summary["trials"]
    summaries = [m for _, m in decoded["/pam/trial/summary"]]
    assert [s.k for s in summaries] == [e["k"] for e in entries] == list(range(TRIALS))
    for s, e in zip(summaries, entries):
        assert (s.j, s.max_e1, s.status) == (e["J"], e["max_e1"], e["status"])
        assert len(s.controller_loop) == 1 and s.controller_loop[0].states > 0
    phases = [(m.k, m.phase) for _, m in decoded["/pam/trial/status"]]
    assert (TRIALS - 1, 2) in phases                  # TrialStatus.ENDED of the last trial
