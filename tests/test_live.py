"""pam_live: a real Foxglove WebSocket client (``websockets``; the protocol
foxglove.websocket.v1, which foxglove-sdk 0.30 names foxglove.sdk.v1) connects to the bridge beside a running lockstep stack, gets the channels
advertised, subscribes, and decodes the message-data frames: the decimated loop samples of the
trial equal the ILC's own trace at those samples, eps1 lies inside the band ±b_eps (b_eps read
from the ILC node), and the trial status, summary and plant loop channels are ROS 2 channels (their
ros2msg definition as the schema, CDR messages) that an independent decoder (mcap-ros2-support)
reads the typed fields of, the run_trials action's feedback (the trial runs as its goal) too.  The shipped layout
plots only fields the bridge serves.  And pam_live's records, without processes."""
from __future__ import annotations

import contextlib
import json
import os
import re
import struct
import threading
import time

import numpy as np
import pytest
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from pam_bringup.experiment import node_parameters
from pam_bringup.processes import NodeProcess, leftover_nodes
from pam_core.ilc.controllers import TrialSpec
from pam_live.records import LOOP_FIELDS, LoopRecords, health_record
from pam_interfaces.action import RunTrials
from pam_interfaces.msg import PlantLoop, TrialStatus, TrialSummary
from pam_offline.config import load_config
from pam_tools.interfaces import message_definition, schema_name
from stack import discovered_by

LAYOUT = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src", "pam_live", "share", "pam_live_layout.json")
WANTED = ("/pam/live/loop", "/pam/trial/status", "/pam/trial/summary", "/pam/live/health", "/pam/plant/loop")
TYPED = {"/pam/trial/status": "pam_interfaces/msg/TrialStatus", "/pam/trial/summary": "pam_interfaces/msg/TrialSummary",
         "/pam/plant/loop": "pam_interfaces/msg/PlantLoop",
         "/pam/run_trials/_action/feedback": "pam_interfaces/action/RunTrials_FeedbackMessage"}
WANTED += ("/pam/run_trials/_action/feedback",)


def strict(data):
    def refuse(name):
        raise AssertionError(f"not strict JSON: {name}")
    return json.loads(data, parse_constant=refuse)


class FoxgloveClient(threading.Thread):
    """Subscribes to every channel of ``wanted`` as it is advertised; keeps the decoded messages."""

    def __init__(self, url: str, wanted=WANTED):
        super().__init__(daemon=True)
        self.wanted = tuple(wanted)
        # the wire format of foxglove.websocket.v1 under the name foxglove-sdk serves (docs/observability.md)
        self.ws = connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=20).__enter__()
        assert self.ws.subprotocol == "foxglove.sdk.v1"
        self.server_info, self.channels, self.subs = None, {}, {}
        self.messages = {t: [] for t in self.wanted}
        self.error = None
        self.last_subscribe_ns = None           # when the newest subscribe op went out
        self.decoders = {}                      # channel id -> the CDR decoder built from its advertised schema

    def run(self):
        try:
            for frame in self.ws:
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "serverInfo":
                        self.server_info = msg
                    elif msg["op"] == "advertise":
                        new = []
                        for ch in msg["channels"]:
                            self.channels[ch["id"]] = ch
                            if ch["encoding"] == "cdr":
                                schema = Schema(id=ch["id"], name=ch["schemaName"], encoding=ch["schemaEncoding"],
                                                data=ch["schema"].encode())
                                self.decoders[ch["id"]] = DecoderFactory().decoder_for("cdr", schema)
                            if ch["topic"] in self.wanted and ch["id"] not in self.subs.values():
                                sub_id = len(self.subs) + 1
                                self.subs[sub_id] = ch["id"]
                                new.append({"id": sub_id, "channelId": ch["id"]})
                        if new:
                            self.last_subscribe_ns = time.time_ns()
                            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                elif frame[0] == 0x01:           # message data: op, subscription id, log time, payload
                    sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                    channel = self.subs[sub_id]
                    decode = self.decoders.get(channel, strict)
                    self.messages[self.channels[channel]["topic"]].append((log_time, decode(bytes(frame[13:]))))
        except Exception as exc:       # (closed at the end of the test)
            self.error = exc

    def close(self):
        self.ws.__exit__(None, None, None)
        self.join(5.0)


@contextlib.contextmanager
def live_beside(stack, ros_domain_id: int, args=("--port", "0", "--decimate", "20")):
    """pam_live started beside ``stack`` (one of its processes); yields (its process, a list for the
    test's clients).  On leaving: the clients closed and the stack stopped; then, unless the body
    failed, no node of the domain is left and the bridge exited 0."""
    live = NodeProcess("pam_live", "pam_live", list(args), env=dict(os.environ),
                       log_path=os.path.join(stack.logs, "pam_live.log"))
    stack.procs.append(live)                 # (stopped by stack.close())
    clients = []
    try:
        yield live, clients
    finally:
        for client in clients:
            client.close()
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    assert live.proc.returncode == 0, live.log_text()


def test_records_join_the_three_messages_of_a_sample_and_forward_one_in_decimate():
    rec = LoopRecords(decimate=5, b_eps=0.15)
    rec.on_status({"k": 2, "phase": "running", "start_ns": 1_000_000, "dt": 0.001})
    rec.on_reference(2, np.linspace(0.0, 1.0, 11))
    sent = []
    for i in range(11):
        stamp = 1_000_000 + i * 1_000_000
        rec.on_joint_state(stamp, 0.1 * i)
        r = rec.on_controller_state(stamp, {"i": float(i), "eps1": 0.01 * i, "u": 1.0, "valve_left": 3.0,
                                            "valve_right": float("nan")})
        if r is not None:
            sent.append(r)
    assert [r["i"] for r in sent] == [0, 5, 10] and rec.seen == 11 and rec.sent == 3
    assert sent[1]["x1"] == pytest.approx(0.5) and sent[1]["x1d"] == pytest.approx(0.5) and sent[1]["e1"] == pytest.approx(0.0)
    assert sent[2]["t"] == pytest.approx(0.01) and sent[2]["neg_b_eps"] == -0.15 and sent[2]["u_r"] is None
    assert set(sent[0]) == set(LOOP_FIELDS)
    with pytest.raises(ValueError, match="decimate=0"):
        LoopRecords(decimate=0)
    assert health_record([("plant_node: loop", 1, "slow", {"jitter_p99_ms": "0.2", "mode": "lockstep",
                                                             "x": "nan"})]) == {
        "plant_node": {"level": 1, "message": "slow", "jitter_p99_ms": 0.2, "mode": "lockstep", "x": None}}


def test_records_that_arrive_before_their_trials_reference_are_held_and_sent_when_it_comes():
    # (the reliable latched reference can reach the bridge after the first best-effort states; the
    # ILC's record names its trial and state, so neither the status nor the joint state is needed)
    rec = LoopRecords(decimate=2, b_eps=0.15)
    fields = [{"i": float(i), "k": 3.0, "x1": 0.7 + 0.01 * i, "eps1": 0.0, "u": 0.5, "valve_left": 3.0,
               "valve_right": 2.0} for i in range(6)]
    assert all(rec.on_controller_state(1000 + i, f) is None for i, f in enumerate(fields))
    out = rec.on_reference(3, np.linspace(1.0, 1.5, 6), np.arange(6) * 0.001)
    assert [r["i"] for r in out] == [0, 2, 4] and [r["k"] for r in out] == [3, 3, 3]
    assert out[1]["x1"] == pytest.approx(0.72) and out[1]["x1d"] == pytest.approx(1.2) and out[2]["t"] == pytest.approx(0.004)
    assert rec.on_reference(4, np.zeros(3)) == []          # nothing held for trial 4


def test_the_layout_plots_x1_x1d_eps1_band_u_valves_and_loop_health_from_served_fields():
    layout = json.load(open(LAYOUT))
    paths = [p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])]
    loop = {p.split(".", 1)[1] for p in paths if p.startswith("/pam/live/loop.")}
    assert {"x1", "x1d", "eps1", "b_eps", "neg_b_eps", "u", "u_l", "u_r"} <= loop <= set(LOOP_FIELDS)
    assert {p.split(".")[0] for p in paths} <= set(WANTED)
    assert "/pam/plant/loop.on_time" in paths and "/pam/plant/loop.latency_p99_ms" in paths
    # the trial's J, margin and on-time from the typed channels, each path a field of the channel's type
    feedback = "/pam/run_trials/_action/feedback.feedback."
    assert {"/pam/trial/summary.j", feedback + "j", feedback + "margin", feedback + "on_time"} <= set(paths)
    types = {"/pam/trial/summary": TrialSummary, "/pam/plant/loop": PlantLoop, "/pam/trial/status": TrialStatus,
             "/pam/run_trials/_action/feedback": RunTrials.Impl.FeedbackMessage}
    for p in paths:
        topic, _, fields = p.partition(".")
        if topic in types:
            cls = types[topic]
            for name in fields.split("."):
                assert name in cls.get_fields_and_field_types(), p
                cls = getattr(cls(), name).__class__

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])
    assert sorted(panels(layout["layout"])) == sorted(layout["configById"])


@pytest.mark.ros
def test_a_foxglove_client_subscribes_and_decodes_the_loop_status_and_summary_of_a_lockstep_trial(
        tmp_path, ros_domain_id, ros_stack):
    cfg = load_config(None, trials=1, seed=4)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    params["ilc_node"]["auto_advance"] = False
    stack = ros_stack(params)
    driver = stack.up("live_test")
    with live_beside(stack, ros_domain_id) as (live, clients):
        procs = stack.procs
        assert driver.spin_until(lambda: "ws://" in live.log_text(), 30.0, procs), live.log_text()
        url = re.search(r"ws://\S+", live.log_text()).group(0)
        # the bridge has read b_eps from the ILC node and subscribed to the loop
        assert driver.spin_until(lambda: "b_eps = 0.15" in live.log_text(), 30.0, procs), live.log_text()
        # the bridge's readers of the latched status and reference, and of the loop, are in the graph
        # (a reader that joins after the trial started gets only the newest latched status)
        def bridge_subscribed():
            return all(any(i.node_name == "pam_live" for i in driver.node.get_subscriptions_info_by_topic(t))
                       for t in ("/pam/trial/status", "/pam/reference", "/pam/ilc/state", "/pam/trial/summary"))
        assert driver.spin_until(bridge_subscribed, 30.0, procs)
        with pytest.raises(InvalidStatus, match="400"):       # the old name alone is refused by this server
            connect(url, subprotocols=["foxglove.websocket.v1"], open_timeout=20)
        client = FoxgloveClient(url)
        clients.append(client)
        client.start()
        # every wanted channel subscribed, and the server has served the subscriptions: a health record
        # (about 1 Hz) logged after the last subscribe op went out (the ops are served in order; a
        # status logged before the status subscription was served never reaches this client)
        def all_served():
            return (len(client.subs) == len(WANTED) and client.last_subscribe_ns is not None
                    and any(t > client.last_subscribe_ns for t, _ in list(client.messages["/pam/live/health"])))
        assert driver.spin_until(all_served, 30.0, procs), (client.channels, client.subs)
        assert client.server_info["name"] == "pam_live"
        # the trial as a goal of the reference node's pam/run_trials: its feedback is served too
        from rclpy.action import ActionClient
        goals = ActionClient(driver.node, RunTrials, "pam/run_trials")
        assert driver.spin_until(goals.server_is_ready, 30.0, procs)
        discovered_by(driver, "reference_node", procs)       # (made after the stack was up)
        sent = goals.send_goal_async(RunTrials.Goal(trials=1, first_k=0))
        assert driver.spin_until(sent.done, 30.0, procs) and sent.result().accepted
        answer = sent.result().get_result_async()
        assert driver.spin_until(answer.done, 60.0, procs)
        assert [s.k for s in answer.result().result.summaries] == [0]
        assert driver.spin_until(lambda: 0 in driver.summaries and 0 in driver.traces, 60.0, procs)
        assert driver.spin_until(lambda: client.messages["/pam/trial/summary"]
                                 and any(m.phase == TrialStatus.ENDED for _, m in client.messages["/pam/trial/status"]),
                                 20.0, procs), client.messages
    trace = driver.traces[0]
    samples = [m for _, m in client.messages["/pam/live/loop"] if m["k"] == 0]
    health = [m.get("pam_live") for _, m in client.messages["/pam/live/health"]]
    assert len(samples) >= 50, (len(samples), client.subs, {t: len(v) for t, v in client.messages.items()}, health[-3:])  # of the 101 forwarded (best effort: a few may drop)
    assert all(m["i"] % 20 == 0 for m in samples)
    joined = [m for m in samples if m["x1"] is not None]     # (x1 of a joint state the bridge missed: null)
    assert len(joined) >= 0.9 * len(samples), (len(joined), len(samples))
    for m in samples:
        i = m["i"]
        assert m["x1"] in (None, trace["x1"][i]) and m["x1d"] == trace["x1d"][i] and m["u"] == trace["u"][i], m
        # the voltages sent: the law's, and the preload at the last sample N (the trial is over there)
        sent = (cfg.plant.u_o,) * 2 if i == len(trace["x1"]) - 1 else (trace["u_l"][i], trace["u_r"][i])
        assert (m["u_l"], m["u_r"]) == sent, (m, sent)
        assert m["b_eps"] == 0.15 and -0.15 < m["eps1"] < 0.15
    for topic, type_name in TYPED.items():      # ROS 2 channels: the definition text as the schema
        channel = next(ch for ch in client.channels.values() if ch["topic"] == topic)
        assert (channel["encoding"], channel["schemaEncoding"], channel["schemaName"]) == ("cdr", "ros2msg", schema_name(type_name))
        assert channel["schema"] == message_definition(type_name)
    summary = client.messages["/pam/trial/summary"][0][1]
    assert summary.k == 0 and summary.status == "ok" and summary.j == driver.summaries[0]["J"]
    assert summary.max_e1 == driver.summaries[0]["max_e1"] and summary.reference == driver.summaries[0]["reference"]
    assert len(summary.controller_loop) == 1 and summary.controller_loop[0].states > 0
    assert [m.phase for _, m in client.messages["/pam/trial/status"]][-2:] == [TrialStatus.RUNNING, TrialStatus.ENDED]
    assert client.messages["/pam/trial/status"][-1][1].k == 0
    feedback = [m.feedback for _, m in client.messages["/pam/run_trials/_action/feedback"]]
    running = [f for f in feedback if f.k == 0 and f.phase == TrialStatus.RUNNING and f.sample >= 0]
    assert running, feedback                         # the running J and margin of trial 0, decoded
    assert all(0.0 <= f.j <= summary.j + 1e-12 and f.margin > 0.0 for f in running), running
