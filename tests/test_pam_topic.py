"""`pam_topic` (pam_tools) against a real publisher process in the test's ROS domain: list, echo
(YAML, --once, --field, latched and best-effort publishers), hz, info, pub, and signals.  Plus the
ROS-free message walker and rate statistics it is built on."""
from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
import yaml

import cli_run
from pam_bringup.processes import clean_shared_memory, executable
from pam_tools.introspection import (fill_message, import_message_type, message_to_dict, period_statistics,
                                     select_field, to_yaml)

PUBLISHER = textwrap.dedent('''
    import sys
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    NS = sys.argv[1]


    class Publisher(Node):
        """JointState at 200 Hz (reliable and best-effort), a latched String, a String sink."""

        def __init__(self):
            super().__init__("pam_topic_test_publisher")
            self.joint = self.create_publisher(JointState, NS + "/joint_states", 10)
            self.fast = self.create_publisher(JointState, NS + "/fast",
                                              QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
            latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.status = self.create_publisher(String, NS + "/status", latched)
            self.status.publish(String(data="latched hello"))       # once, before anyone listens
            self.create_subscription(String, NS + "/command", self.on_command, 10)
            self.n = 0
            self.create_timer(1.0 / 200.0, self.tick)
            print("ready", flush=True)

        def tick(self):
            self.n += 1
            msg = JointState(name=["pam_joint"], position=[1.25], velocity=[-0.5], effort=[float(self.n)])
            msg.header.frame_id = "base"
            msg.header.stamp = self.get_clock().now().to_msg()
            try:
                self.joint.publish(msg)
                self.fast.publish(msg)
            except Exception:                                        # context gone at teardown
                pass

        def on_command(self, msg):
            print("command", msg.data, flush=True)


    rclpy.init()
    node = Publisher()
    executor = EventsExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
''')

PAM_TOPIC = executable("pam_tools", "pam_topic")


class Graph:
    """The publisher process, its namespace, and the lines it prints."""

    def __init__(self):
        self.ns = f"/pam_topic_test_{os.getpid()}"
        self.proc = subprocess.Popen([sys.executable, "-c", PUBLISHER, self.ns], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def wait_line(self, wanted: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            assert left > 0 and self.proc.poll() is None, f"publisher never printed {wanted!r}"
            try:
                line = self.lines.get(timeout=min(left, 1.0))
            except queue.Empty:
                continue
            if line.startswith(wanted):
                return line

    def stop(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)
                clean_shared_memory()
        self.proc.stdout.close()


@pytest.fixture(scope="module")
def graph():
    g = Graph()
    try:
        g.wait_line("ready")
        yield g
    finally:
        g.stop()


def pam_topic(*args, timeout: float = 90.0) -> subprocess.CompletedProcess:
    return cli_run.run(PAM_TOPIC, *args, timeout=timeout)


def documents(text: str) -> list:
    """The YAML documents of an echo output (each ends with ---)."""
    assert text.endswith("---\n"), text
    return [yaml.safe_load(part) for part in text.split("---\n")[:-1]]


# -- against the running publisher ---------------------------------------------------------------

def hz_report(stdout: str, duration: float) -> tuple[float, int]:
    """The last (rate, window) of a `hz --duration` run, checked against each other: the arrivals
    counted (window) at that rate span the measured duration (from the first message to the end,
    within a second of spinning late), so a rate computed wrongly from the arrivals is caught on any
    host.  How many messages the host delivered is the host's figure: printed, not asserted."""
    rates = [float(r) for r in re.findall(r"^average rate: ([0-9.]+)$", stdout, re.M)]
    assert len(rates) >= 2, stdout
    last = re.findall(r"min: ([0-9.]+)s max: ([0-9.]+)s std dev: ([0-9.]+)s jitter p99: ([0-9.]+)s "
                      r"window: (\d+)", stdout)[-1]
    mn, mx, std, jitter = map(float, last[:4])
    window = int(last[4])
    assert mn <= 1.0 / rates[-1] <= mx and std >= 0.0 and jitter >= 0.0, stdout
    assert window >= 2 and duration - 1.0 <= (window - 1) / rates[-1] <= duration + 1.0, stdout
    print(f"hz: {rates[-1]:.1f} Hz over {window} arrivals in {duration:g} s")
    return rates[-1], window


def run_until(args, ok) -> subprocess.CompletedProcess:
    out = cli_run.run_until(PAM_TOPIC, args, ok)
    assert out.returncode == 0, out.stderr
    return out


@pytest.mark.ros
def test_list_shows_the_topics_with_their_types(graph):
    expected = [f"{graph.ns}/fast [sensor_msgs/msg/JointState]", f"{graph.ns}/joint_states [sensor_msgs/msg/JointState]",
                f"{graph.ns}/status [std_msgs/msg/String]", f"{graph.ns}/command [std_msgs/msg/String]"]
    out = run_until(["list", "-t"], lambda text: all(e in text.splitlines() for e in expected))
    lines = out.stdout.splitlines()
    for e in expected:
        assert e in lines, out.stdout
    assert lines == sorted(lines)
    assert "/rosout [rcl_interfaces/msg/Log]" in lines
    plain = run_until(["list"], lambda text: f"{graph.ns}/status" in text.splitlines()).stdout.splitlines()
    assert f"{graph.ns}/status" in plain and not any("[" in line for line in plain)
    count = run_until(["list", "-c"], lambda text: int(text) >= len(lines))
    assert int(count.stdout) == len(lines)          # the same graph, counted


@pytest.mark.ros
def test_echo_once_prints_the_published_joint_state_as_yaml(graph):
    out = pam_topic("echo", f"{graph.ns}/joint_states", "--once", "--timeout", "60")
    assert out.returncode == 0, out.stderr
    (msg,) = documents(out.stdout)
    assert list(msg) == ["header", "name", "position", "velocity", "effort"]      # .msg field order
    assert out.stdout.startswith("header:\n  stamp:\n    sec: ")
    assert msg["header"]["frame_id"] == "base"
    assert msg["name"] == ["pam_joint"] and msg["position"] == [1.25] and msg["velocity"] == [-0.5]
    assert msg["effort"][0] >= 1.0 and float(msg["effort"][0]).is_integer()
    assert abs(msg["header"]["stamp"]["sec"] - time.time()) < 120


@pytest.mark.ros
def test_echo_receives_the_latched_message_of_a_transient_local_publisher(graph):
    # published once at start-up: only a transient-local subscription (chosen from the
    # publisher's QoS) can still get it
    out = pam_topic("echo", f"{graph.ns}/status", "--once", "--timeout", "60")
    assert out.returncode == 0, out.stderr
    assert out.stdout == "data: latched hello\n---\n"


@pytest.mark.ros
def test_echo_matches_a_best_effort_publisher(graph):
    out = pam_topic("echo", f"{graph.ns}/fast", "--count", "3", "--timeout", "60")
    assert out.returncode == 0, out.stderr
    docs = documents(out.stdout)
    assert len(docs) == 3
    counters = [d["effort"][0] for d in docs]
    assert counters == sorted(counters) and len(set(counters)) == 3


@pytest.mark.ros
def test_echo_field_filter_prints_only_that_field(graph):
    frame = pam_topic("echo", f"{graph.ns}/joint_states", "--once", "--field", "header.frame_id", "--timeout", "60")
    assert frame.returncode == 0 and frame.stdout == "base\n---\n", frame.stderr
    pos = pam_topic("echo", f"{graph.ns}/joint_states", "--once", "--field", "position", "--timeout", "60")
    assert documents(pos.stdout) == [[1.25]]
    vel = pam_topic("echo", f"{graph.ns}/joint_states", "--once", "--field", "velocity.0", "--timeout", "60")
    assert documents(vel.stdout) == [-0.5]
    bad = pam_topic("echo", f"{graph.ns}/joint_states", "--once", "--field", "header.nope", "--timeout", "60")
    assert bad.returncode == 2 and bad.stdout == ""
    assert "'nope'" in bad.stderr and "fields: stamp, frame_id" in bad.stderr


@pytest.mark.ros
def test_hz_reports_the_rate_its_arrivals_span_and_at_most_the_publishers_200_hz(graph):
    out = pam_topic("hz", f"{graph.ns}/joint_states", "--duration", "3", "--timeout", "60")
    assert out.returncode == 0, out.stderr
    rate, _ = hz_report(out.stdout, 3.0)
    # the publisher's 5 ms timer decides the most it sends; how much of it a loaded host delivers is the host's
    assert rate < 250.0, out.stdout


@pytest.mark.ros
def test_info_counts_publishers_and_subscriptions(graph):
    status = pam_topic("info", f"{graph.ns}/status", "--timeout", "60")
    assert status.returncode == 0, status.stderr
    assert status.stdout == "Type: std_msgs/msg/String\nPublisher count: 1\nSubscription count: 0\n"
    command = pam_topic("info", f"{graph.ns}/command", "-v", "--timeout", "60")
    assert "Publisher count: 0" in command.stdout and "Subscription count: 1" in command.stdout
    assert "Node name: pam_topic_test_publisher" in command.stdout
    assert "Endpoint type: SUBSCRIPTION" in command.stdout
    fast = pam_topic("info", f"{graph.ns}/fast", "-v", "--timeout", "60")
    assert "Publisher count: 1" in fast.stdout and "Reliability: BEST_EFFORT" in fast.stdout
    unknown = pam_topic("info", f"{graph.ns}/no_such_topic", "--timeout", "1")
    assert unknown.returncode == 1 and "not known to the graph" in unknown.stderr


@pytest.mark.ros
def test_pub_once_reaches_a_subscriber_in_another_process(graph):
    out = pam_topic("pub", f"{graph.ns}/command", "std_msgs/msg/String", "{data: hello from pam_topic}",
                    "--once", "--timeout", "60")
    assert out.returncode == 0, out.stderr
    assert "publishing #1: {data: hello from pam_topic}" in out.stdout
    assert graph.wait_line("command ") == "command hello from pam_topic"


@pytest.mark.ros
def test_pub_refuses_an_unknown_field(graph):
    out = pam_topic("pub", f"{graph.ns}/command", "std_msgs/msg/String", "{text: hi}", "--once")
    assert out.returncode == 2 and "no field 'text'" in out.stderr


@pytest.mark.ros
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_running_echo_ends_cleanly_on_a_signal(graph, sig):
    proc = subprocess.Popen([PAM_TOPIC, "echo", f"{graph.ns}/fast", "--field", "effort"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        seen = 0
        for line in proc.stdout:                    # it is echoing: two messages seen
            seen += line == "---\n"
            if seen == 2:
                break
        assert seen == 2
        proc.send_signal(sig)
        assert proc.wait(timeout=10) == 0
        assert "Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            clean_shared_memory()
        proc.stdout.close()
        proc.stderr.close()


@pytest.mark.ros
def test_pam_topic_inspects_the_running_plant_node(tmp_path):
    """The real plant node of the stack: its 1 kHz best-effort joint state and its command input."""
    from pam_bringup.processes import NodeProcess
    from pam_contract import contract

    plant = NodeProcess("pam_plant", "plant_node", log_path=str(tmp_path / "plant.log"))
    try:
        state = "/" + contract.JOINT_STATE
        echo = pam_topic("echo", state, "--once", "--field", "name", "--timeout", "60")
        assert echo.returncode == 0, echo.stderr + plant.log_text()
        assert documents(echo.stdout) == [[contract.JOINT_NAME]]
        # (a publisher's node name reaches the tool after the publisher itself: until then ros2's own
        # _NODE_NAME_UNKNOWN_, as `ros2 topic info -v` prints it too)
        info = run_until(["info", state, "-v", "--timeout", "60"], lambda text: "Node name: plant_node" in text)
        assert "Type: sensor_msgs/msg/JointState" in info.stdout and "Publisher count: 1" in info.stdout
        assert "Node name: plant_node" in info.stdout and "Reliability: BEST_EFFORT" in info.stdout
        command = pam_topic("info", "/" + contract.VALVE_COMMAND, "--timeout", "60")
        assert command.stdout == "Type: sensor_msgs/msg/JointState\nPublisher count: 0\nSubscription count: 1\n"
        hz = pam_topic("hz", state, "--duration", "2", "--timeout", "60")
        assert hz.returncode == 0, hz.stderr
        rate, _ = hz_report(hz.stdout, 2.0)
        # rate_hz 1000 decides the most it sends (a shared CI host delivered 454-516 Hz of it: the host's figure)
        assert rate < 1500.0, hz.stdout
    finally:
        plant.stop()
        if plant.killed:
            clean_shared_memory()


# -- the ROS-free core -------------------------------------------------------------------------

def test_message_walker_handles_nested_messages_fixed_arrays_and_truncation():
    pose_cls = import_message_type("geometry_msgs/msg/PoseWithCovariance")
    msg = fill_message(pose_cls, {"pose": {"position": {"x": 1, "y": 2.5}}, "covariance": list(range(36))})
    d = message_to_dict(msg)
    assert d["pose"]["position"] == {"x": 1.0, "y": 2.5, "z": 0.0}
    assert d["covariance"] == [float(v) for v in range(36)] and isinstance(d["covariance"][3], float)
    assert message_to_dict(msg, truncate_length=4)["covariance"] == [0.0, 1.0, 2.0, 3.0, "..."]
    assert message_to_dict(msg, no_arr=True)["covariance"] == "<sequence type: float64, length: 36>"
    assert select_field(msg, "pose.position.y") == 2.5
    assert to_yaml(select_field(msg, "pose.position.y")) == "2.5\n"
    assert to_yaml(d["pose"]["orientation"], flow_style=True) == "{x: 0.0, y: 0.0, z: 0.0, w: 1.0}\n"
    traj = fill_message(import_message_type("trajectory_msgs/JointTrajectory"),
                        {"joint_names": ["a"], "points": [{"positions": [0.5]}, {"positions": [0.75]}]})
    assert [p["positions"] for p in message_to_dict(traj)["points"]] == [[0.5], [0.75]]
    with pytest.raises(ValueError, match="is not an integer"):
        fill_message(import_message_type("std_msgs/msg/Int32"), {"data": 1.5})
    with pytest.raises(ValueError, match="not a message type"):
        import_message_type("std_msgs.String")
    with pytest.raises(ValueError, match="not installed"):
        import_message_type("no_such_pkg/msg/Thing")


def test_period_statistics_from_known_arrivals():
    # periods alternate 4 ms and 6 ms: 200 Hz, min 4 ms, max 6 ms, std 1 ms, |dev| always 1 ms
    periods_ns = np.tile([4_000_000, 6_000_000], 50)
    arrivals = np.concatenate([[0], np.cumsum(periods_ns)])
    s = period_statistics(arrivals)
    assert s["rate"] == pytest.approx(200.0)
    assert s["min"] == pytest.approx(0.004) and s["max"] == pytest.approx(0.006)
    assert s["std"] == pytest.approx(0.001) and s["jitter_p99"] == pytest.approx(0.001)
    assert s["window"] == 101
    assert period_statistics([5]) is None
