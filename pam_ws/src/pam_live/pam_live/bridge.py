"""pam_live: the contract topics of a running stack served on the Foxglove WebSocket protocol.

    pam_live [--host 127.0.0.1] [--port 8765] [--decimate 10] [--b-eps B] [--joints A,B,...]
             [--namespace /NS] [--layout-out FILE] [--ros-args ...]
    pam_live --write-layout FILE [--joints A,B,...] [--namespace /NS]   # a stack's layout, and exit

Open ``ws://HOST:PORT`` in Foxglove or Lichtblick and import the layout
``share/pam_live/layouts/pam_live_layout.json`` (docs/observability.md).  Channels:

- ``/pam/live/loop`` (JSON, JSON schema): one sample in ``--decimate`` of the loop: k, i, t, x1, x1d,
  e1, eps1, the band ±b_eps, u and the two valve voltages (pam_live.records); on an arm
  ``/pam/live/loop/<joint>`` instead, the same record per joint (the joints are the ILC node's
  ``joints`` parameter unless given; a state of other joints is refused, not forwarded);
- ``/pam/trial/status``, ``/pam/trial/summary``, ``/pam/plant/loop`` and the run_trials action's
  feedback (``/pam/run_trials/_action/feedback``: the running J, margin and on-time of a goal's
  trial): the typed messages as ROS 2 channels (schema encoding ros2msg with the definition text of
  pam_interfaces, message encoding cdr), so Foxglove shows their fields; a record the contract's reader
  refuses is not forwarded (the names as resolved, so ``-r __ns:=/rig1`` moves them too);
- on an arm, ``/pam/trial/arm_summary`` (JSON): the arm's trial summary, every joint's entry;
- ``/pam/live/health`` (JSON): /diagnostics per node (loop rate, jitter, overruns, levels), about 1 Hz.

It runs in a process of its own, subscribes best-effort to the loop topics and does nothing per
sample but keep or drop it, so the loop never waits for it (measured: docs/observability.md).  x1
is the ILC state's (the state the ILC was given); pam/joint_state is read only for an ILC state
without it.  On an arm it reads the ILC state alone (every joint's x1 and x1d are in it): once it
knows the joints, not the reference either.
b_eps and the joints are asked from the ILC node's parameters unless given.
"""
from __future__ import annotations

import argparse
import sys
import time

import foxglove
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from pam_contract import contract, records as typed_records
from pam_interfaces.action import RunTrials
from pam_core import durable
from pam_core.arm import joint_names
from pam_core.refusals import RefusalLog
from pam_live.layout import ROOT, checked_namespace, layout_for, layout_path, layout_text, load_template
from pam_live.records import (LOOP_CHANNEL, LOOP_FIELDS, LiveLoop, NamedValuesReader, NotALoopRecord,
                              check_arm_summary, health_record)
from pam_ros import diagnostics
from pam_core.params import ParamSpec
from pam_ros.params import ParameterTable, node_log, run_node
from pam_tools.interfaces import message_definition, schema_name
from pam_tools.introspection import type_name_of

LIVE_PARAMS = (
    ParamSpec("host", "127.0.0.1", "address the WebSocket server binds (0.0.0.0: every interface)", read_only=True),
    ParamSpec("port", 8765, "WebSocket port (0: any free port, printed at start)", 0, 65535, read_only=True),
    ParamSpec("decimate", 10, "forward one loop sample in this many", 1, 100000, read_only=True),
    ParamSpec("b_eps", 0.0, "the constraint band b_eps (rad) drawn around eps1; 0: ask the ILC node", 0.0, 100.0,
              read_only=True),
    ParamSpec("ilc_node", "/ilc_node", "the ILC node whose b_eps and joints parameters are read", read_only=True),
    ParamSpec("joints", "", "the stack's joints, comma-separated (an arm); empty: the ILC node's", read_only=True),
    ParamSpec("layout_out", "", "write the layout of the stack's joints to this file once they are known",
              read_only=True),
)
HEALTH_CHANNEL = "/pam/live/health"
RUN_TRIALS = "pam/run_trials"                  # the reference node's action; its feedback topic is served
FEEDBACK_TOPIC = RUN_TRIALS + "/_action/feedback"
FEEDBACK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)        # (rclpy's action feedback QoS)
TYPED_RECORDS = (contract.TRIAL_STATUS, contract.TRIAL_SUMMARY, contract.PLANT_LOOP)
DECODERS = {contract.TRIAL_STATUS: typed_records.status_from, contract.TRIAL_SUMMARY: typed_records.summary_from,
            contract.PLANT_LOOP: typed_records.plant_loop_from}
OBJECT_SCHEMA = {"type": "object", "additionalProperties": True}
LOOP_SCHEMA = {"type": "object", "properties": {f: {"type": ["number", "null"]} for f in LOOP_FIELDS}}
# the loop topics, best effort as the loop's own readers, with a deeper queue: a burst (lockstep runs
# at several kHz) waits here instead of being overwritten; the publishers never wait for this reader
BRIDGE_LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200, reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
# the status is latched (depth 1 at its writer); this reader keeps 20, so that a bridge that lags
# behind the 1 kHz loop topics does not lose a phase (in a depth-1 queue 'ended' can overwrite
# 'running' before the callback takes it)
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
RECORD_QOS = {contract.TRIAL_STATUS: STATUS_QOS, contract.TRIAL_SUMMARY: contract.RECORD_QOS,
              contract.PLANT_LOOP: contract.RECORD_QOS}


class LiveBridge(Node):
    def __init__(self):
        super().__init__("pam_live")
        self.params = ParameterTable(self, LIVE_PARAMS)
        p = self.params
        self.refusals = RefusalLog(contract.BAD_KINDS, log=node_log(self))     # records refused, by kind
        given = joint_names(p["joints"], "pam_live's") if p["joints"].strip() else None
        self.loop = LiveLoop(p["decimate"], p["b_eps"] or None, refuse=self.refusals.refuse)
        self.records = self.loop.lone
        try:
            self.server = foxglove.start_server(name="pam_live", host=p["host"], port=p["port"])
        except Exception as exc:          # (port taken, address not here): one line, exit status 2
            raise ValueError(f"cannot serve on {p['host']}:{p['port']}: {exc}") from exc
        self.loop_channels = {LOOP_CHANNEL: foxglove.Channel(LOOP_CHANNEL, schema=LOOP_SCHEMA)}
        self.health_channel = foxglove.Channel(HEALTH_CHANNEL, schema=OBJECT_SCHEMA)
        self.record_channels = {}
        for topic in TYPED_RECORDS:
            self.record_channels[topic] = ros2_channel(self.resolve_topic_name(topic), contract.TYPES[topic])
            self.create_subscription(contract.TYPES[topic], topic, lambda m, t=topic: self._on_record(t, m),
                                     RECORD_QOS[topic])
        feedback = ros2_channel(self.resolve_topic_name(FEEDBACK_TOPIC), RunTrials.Impl.FeedbackMessage)
        self.create_subscription(RunTrials.Impl.FeedbackMessage, FEEDBACK_TOPIC,
                                 lambda m: feedback.log(serialize_message(m), log_time=time.time_ns()), FEEDBACK_QOS)
        # the serialized reference, read at once (a 7-s reference at 1 kHz is 7001 points)
        self._reference_sub = self.create_subscription(JointTrajectory, contract.REFERENCE, self._on_reference,
                                                       contract.LATCHED_QOS, raw=True)
        self._joint_state_sub = None        # read only for an ILC whose state lacks x1 (LiveLoop.wants_joint_state)
        self._state_reader = NamedValuesReader()          # the ILC's serialized state, read without a message object
        self.create_subscription(JointState, contract.ILC_STATE, self._on_controller_state, BRIDGE_LOOP_QOS, raw=True)
        self.create_subscription(DiagnosticArray, diagnostics.DIAGNOSTICS, self._on_diagnostics,
                                 diagnostics.DIAGNOSTICS_QOS)
        self._params_client = None
        if given is not None:
            self._learn(given, "given")
        if self.records.b_eps is None or self.loop.joints is None:
            self._params_client = self.create_client(GetParameters, f"{p['ilc_node']}/get_parameters")
            self._params_timer = self.create_timer(0.5, self._ask_params)
        print(f"pam_live: ws://{p['host']}:{self.server.port} (Foxglove WebSocket, subprotocol "
              f"foxglove.websocket.v1); layout: {layout_path() or 'share/pam_live/layouts/pam_live_layout.json'}",
              flush=True)

    # -- the typed records, as they came (CDR) ------------------------------------------------------
    def _on_record(self, topic: str, msg) -> None:
        try:
            record = DECODERS[topic](msg)
        except contract.BadMessage as exc:
            self.refusals.refuse(f"record on {topic}", exc.kind, str(exc))
            return
        if topic == contract.TRIAL_STATUS:
            self.records.on_status(record)
        self.record_channels[topic].log(serialize_message(msg), log_time=time.time_ns())

    def _on_arm_summary(self, msg: String) -> None:
        """An arm's trial summary (every joint's entry), forwarded as it came once it fits the joints."""
        try:
            check_arm_summary(contract.json_from(msg), self.loop.joints)
        except (contract.BadMessage, NotALoopRecord) as exc:
            self.refusals.refuse(f"record on {contract.ARM_SUMMARY}", exc.kind, str(exc))
            return
        self.arm_summary_channel.log(msg.data.encode(), log_time=time.time_ns())

    def _on_reference(self, data: bytes) -> None:
        try:
            r = contract.reference_from_cdr(data)
        except contract.BadMessage:
            return
        self._forward(self.loop.on_reference(r["k"], r["x1d"], r["t"]))

    # -- the loop, decimated -------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        if msg.position:
            self.loop.on_joint_state(contract.from_time(msg.header.stamp), msg.position[0])

    def _on_controller_state(self, data: bytes) -> None:
        read = self._state_reader.read(data)
        if read is None:            # (another encoding than the usual: rclpy's deserializer reads it)
            try:
                msg = deserialize_message(data, JointState)
            except Exception as exc:      # the rmw's error for bytes that are no JointState
                self.refusals.refuse(LiveLoop.WHAT, "encoding", f"{len(data)} bytes that are not a JointState: {exc}")
                return
            read = contract.from_time(msg.header.stamp), contract.named_values_from(msg)
        self._forward(self.loop.on_controller_state(*read))
        if self.loop.wants_joint_state and self._joint_state_sub is None:
            self._joint_state_sub = self.create_subscription(JointState, contract.JOINT_STATE, self._on_joint_state,
                                                             BRIDGE_LOOP_QOS)

    def _forward(self, records) -> None:
        for channel, rec in records:
            self.loop_channels[channel].log(rec, log_time=time.time_ns())

    def _learn(self, joints, source: str) -> None:
        """The stack's joints: an arm's loop channels (one per joint), its layout when asked for."""
        if self.loop.joints is not None:
            return
        if joints:
            self.loop_channels.pop(LOOP_CHANNEL).close()
            for channel in (f"{LOOP_CHANNEL}/{j}" for j in joints):
                self.loop_channels[channel] = foxglove.Channel(channel, schema=LOOP_SCHEMA)
            # an arm's ILC state carries each joint's x1 and x1d: the reference is not read
            self.destroy_subscription(self._reference_sub)
            self.arm_summary_channel = foxglove.Channel(self.resolve_topic_name(contract.ARM_SUMMARY),
                                                        schema=OBJECT_SCHEMA)
            self.create_subscription(String, contract.ARM_SUMMARY, self._on_arm_summary, contract.RECORD_QOS)
            self.get_logger().info(f"an arm of {len(joints)} joints ({source}): {', '.join(joints)}; channels "
                                   f"{LOOP_CHANNEL}/<joint>; its layout: pam_live --write-layout FILE "
                                   f"--joints {','.join(joints)}")
        self._forward(self.loop.learn(joints))
        if self.params["layout_out"]:
            try:
                layout = layout_for(load_template(), joints, self.get_namespace())
                path = durable.write_atomic(self.params["layout_out"], layout_text(layout))
                self.get_logger().info(f"layout of {'the arm' if joints else 'one joint'}: {path}")
            except (OSError, ValueError) as exc:
                self.get_logger().error(f"layout not written: {exc}")

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        health = health_record((st.name, st.level[0] if isinstance(st.level, bytes) else st.level, st.message,
                                {kv.key: kv.value for kv in st.values}) for st in msg.status)
        health["pam_live"] = {"samples_seen": self.records.seen, "samples_sent": self.records.sent,
                              "decimate": self.records.decimate, "records_refused": self.refusals.nonzero()}
        if self.loop.joints:
            health["pam_live"]["joints"] = list(self.loop.joints)
        self.health_channel.log(contract.json_msg(health).data.encode(), log_time=time.time_ns())

    def _ask_params(self) -> None:
        unknown = [n for n, v in (("b_eps", self.records.b_eps), ("joints", self.loop.joints)) if v is None]
        if not unknown:
            self.destroy_timer(self._params_timer)
            return
        if getattr(self, "_params_future", None) is None and self._params_client.service_is_ready():
            self._params_future = self._params_client.call_async(GetParameters.Request(names=unknown))
            self._params_future.add_done_callback(lambda f: self._on_params(unknown, f))

    def _on_params(self, names, future) -> None:
        self._params_future = None
        try:
            values = dict(zip(names, future.result().values))
        except Exception:     # (the node went away: asked again)
            return
        if not values and "joints" in names:      # (one name it lacks empties the answer) a lone joint's ILC node
            values = {"joints": ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="")}
        b_eps, joints = values.get("b_eps"), values.get("joints")
        if b_eps is not None and b_eps.type == ParameterType.PARAMETER_DOUBLE and b_eps.double_value > 0.0:
            self.records.b_eps = b_eps.double_value
            self.get_logger().info(f"b_eps = {b_eps.double_value} rad (from {self.params['ilc_node']})")
        if joints is not None:
            try:
                names = joint_names(joints.string_value if joints.type == ParameterType.PARAMETER_STRING else "")
            except ValueError as exc:
                self.refusals.refuse(f"joints of {self.params['ilc_node']}", "record", str(exc))
                return
            self._learn(names, f"from {self.params['ilc_node']}")

    def shutdown(self) -> None:
        self.server.stop()


def ros2_channel(topic: str, msg_type) -> foxglove.Channel:
    """A Foxglove channel of a ROS 2 message type: its ros2msg definition text as the schema, CDR
    messages (what Foxglove decodes a ROS 2 topic of a bag or a bridge from)."""
    type_name = type_name_of(msg_type)
    schema = foxglove.Schema(name=schema_name(type_name), encoding="ros2msg",
                             data=message_definition(type_name).encode())
    return foxglove.Channel(topic, schema=schema, message_encoding="cdr")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ros = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    own = argv[:len(argv) - len(ros)]
    ap = argparse.ArgumentParser(prog="pam_live", description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default=None, help="address to bind (default 127.0.0.1)")
    ap.add_argument("--port", type=int, default=None, help="WebSocket port (default 8765; 0: any free port)")
    ap.add_argument("--decimate", type=int, default=None, help="forward one loop sample in this many (default 10)")
    ap.add_argument("--b-eps", type=float, default=None, help="the band b_eps (rad; default: the ILC node's)")
    ap.add_argument("--joints", default=None, help="the arm's joints, comma-separated (default: the ILC node's)")
    ap.add_argument("--layout-out", default=None, metavar="FILE",
                    help="write the layout of the stack's joints to FILE once they are known")
    ap.add_argument("--write-layout", default=None, metavar="FILE",
                    help="write the layout of --joints (none: one joint, the shipped file) to FILE and exit")
    ap.add_argument("--namespace", default=None, metavar="/NS",
                    help="the stack's namespace (default /): the bridge's (-r __ns:=/NS), and the layout's topics")
    args = ap.parse_args(own)
    if args.write_layout is not None:
        return write_layout(args.write_layout, args.joints or "", args.namespace or ROOT)
    sets = [f"{name}:={value}" for name, value in (("host", args.host), ("port", args.port),
                                                   ("decimate", args.decimate), ("b_eps", args.b_eps),
                                                   ("joints", args.joints), ("layout_out", args.layout_out))
            if value is not None]
    ros_args = (ros or ["--ros-args"]) + [x for s in sets for x in ("-p", s)]
    if args.namespace is not None:
        try:
            ros_args += ["-r", f"__ns:={checked_namespace(args.namespace)}"]
        except ValueError as exc:
            print(f"pam_live: {exc}", file=sys.stderr)
            return 2
    return run_node(LiveBridge, ["pam_live"] + ros_args)


def write_layout(path: str, joints: str, namespace: str = ROOT) -> int:
    """``pam_live --write-layout``: exit status 0, 2 (bad joints or namespace, no layout installed) or 4
    (not written)."""
    try:
        layout = layout_for(load_template(), joint_names(joints, "pam_live's"), namespace)
    except ValueError as exc:
        print(f"pam_live: {exc}", file=sys.stderr)
        return 2
    try:
        durable.write_atomic(path, layout_text(layout))
    except durable.WriteFailed as exc:
        print(f"pam_live: {exc}", file=sys.stderr)
        return durable.EXIT_WRITE_FAILED
    print(f"pam_live: layout written to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
