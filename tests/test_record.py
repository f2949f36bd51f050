"""pam_record end to end: a real rclpy publisher process, the installed `pam_record` command as
another process in the test's ROS domain, SIGINT, then the bag read back (rosbags reader + rclpy
deserialiser): topics, types, QoS adaptation, exact counts and every value."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import yaml

from pam_bringup.processes import NodeProcess, clean_shared_memory, executable
from pam_report.bag import bag_info, read_bag

N = 40
TIMEOUT = 60.0

PUBLISHER = textwrap.dedent('''
    """Publishes N JointState (every array filled) and N String on reliable topics and N String
    on a best-effort one, once the publishers of the topics named in argv[2] have a matched
    subscription; then waits until the reliable ones are acknowledged, says so, and idles."""
    import sys, time
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    N = int(sys.argv[1])
    rclpy.init()
    node = rclpy.create_node("bag_test_publisher")
    reliable = QoSProfile(depth=N + 10)
    joints = node.create_publisher(JointState, "/bag_test/joint_states", reliable)
    chatter = node.create_publisher(String, "/bag_test/chatter", reliable)
    fast = node.create_publisher(String, "/bag_test/best_effort",
                                 QoSProfile(depth=N + 10, reliability=ReliabilityPolicy.BEST_EFFORT))
    hidden = node.create_publisher(String, "/bag_test/_hidden/chatter", reliable)     # (as an action's topics)
    need = [p for p in (joints, chatter, fast, hidden) if p.topic_name in sys.argv[2].split(",")]
    deadline = time.monotonic() + 30.0
    while not all(p.get_subscription_count() >= 1 for p in need):
        if time.monotonic() > deadline:
            print("NO MATCH", [p.get_subscription_count() for p in need], flush=True)
            sys.exit(3)
        time.sleep(0.01)
    print("MATCHED", flush=True)
    for i in range(N):
        js = JointState()
        js.header.stamp.sec, js.header.stamp.nanosec = 1000 + i, 500 * i
        js.header.frame_id = f"frame_{i}"
        js.name = ["left", "right"]
        js.position = [0.1 * i, -0.1 * i]
        js.velocity = [1.0 + i, 2.0 + i]
        js.effort = [i * 0.5, i * 0.25]
        joints.publish(js)
        chatter.publish(String(data=f"message {i}"))
        fast.publish(String(data=f"fast {i}"))
        hidden.publish(String(data=f"hidden {i}"))
    acked = all(p.wait_for_all_acked(Duration(seconds=20)) for p in (joints, chatter, hidden) if p in need)
    print("ACKED" if acked else "NOT ACKED", flush=True)
    try:
        while rclpy.ok():           # rclpy's SIGINT/SIGTERM handler shuts the context down
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
''')


def _read_line(proc, want: str, deadline: float) -> str:
    """The first stdout line of ``proc`` that starts with ``want`` (reading, not sleeping)."""
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith(want):
            return line
        if line.startswith(("NO MATCH", "NOT ACKED")):
            pytest.fail(f"publisher: {line.strip()}")
    pytest.fail(f"no '{want}' line from the publisher (exit {proc.poll()})")


def _stop(proc) -> None:
    """SIGTERM the publisher's group; SIGKILL (and clean its shared memory) if it hangs."""
    if proc is None or proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)
    except ProcessLookupError:
        pass
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        clean_shared_memory()


@pytest.fixture
def publisher_script(tmp_path):
    path = tmp_path / "bag_test_publisher.py"
    path.write_text(PUBLISHER)
    return path


ALL = ("/bag_test/joint_states", "/bag_test/chatter", "/bag_test/best_effort")


def _record(bag_dir, publisher_script, extra=(), recorded=ALL, stop=signal.SIGINT):
    """Run publisher + recorder, signal the recorder once every message is acknowledged.
    Returns the recorder's exit code and output."""
    pub = rec = None
    deadline = time.monotonic() + TIMEOUT
    try:
        pub = subprocess.Popen([sys.executable, str(publisher_script), str(N), ",".join(recorded)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        rec = NodeProcess("pam_report", "pam_record", ["-o", str(bag_dir), "--discovery-period", "0.1", *extra],
                          log_path=str(bag_dir) + ".log")
        _read_line(pub, "MATCHED", deadline)
        _read_line(pub, "ACKED", deadline)
        os.killpg(rec.pid, stop)
        code = rec.proc.wait(timeout=15)
        return code, rec.log_text()
    finally:
        if rec is not None:
            rec.stop()
            if rec.killed:
                clean_shared_memory()
        _stop(pub)


@pytest.mark.ros
def test_recorder_writes_every_acknowledged_message_with_types_and_values(tmp_path, publisher_script):
    bag_dir = tmp_path / "bag"
    code, out = _record(bag_dir, publisher_script)
    assert code == 0, out
    assert f"closed {bag_dir}" in out, out

    meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    assert [p for p in os.listdir(bag_dir) if p.endswith(".mcap")] == meta["relative_file_paths"]
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert topics["/bag_test/joint_states"]["topic_metadata"]["type"] == "sensor_msgs/msg/JointState"
    assert topics["/bag_test/chatter"]["topic_metadata"]["type"] == "std_msgs/msg/String"
    assert topics["/bag_test/joint_states"]["message_count"] == N
    assert topics["/bag_test/chatter"]["message_count"] == N
    assert "/bag_test/_hidden/chatter" not in topics          # every topic but the hidden ones
    offered = topics["/bag_test/best_effort"]["topic_metadata"]["offered_qos_profiles"]
    assert [q["reliability"] for q in offered] == ["best_effort"]

    info = bag_info(str(bag_dir))
    assert info["topics"]["/bag_test/joint_states"] == {"type": "sensor_msgs/msg/JointState", "count": N}
    shown = subprocess.run([executable("pam_report", "pam_bag_info"), str(bag_dir)], capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0, shown.stderr
    assert "std_msgs/msg/String" in shown.stdout
    assert [ln.split()[-1] for ln in shown.stdout.splitlines() if "/bag_test/joint_states" in ln] == [str(N)]

    bag = read_bag(str(bag_dir))
    joints = [m for _, m in bag["/bag_test/joint_states"]]
    assert [type(m).__name__ for m in joints] == ["JointState"] * N
    for i, js in enumerate(joints):
        assert (js.header.stamp.sec, js.header.stamp.nanosec, js.header.frame_id) == (1000 + i, 500 * i, f"frame_{i}")
        assert list(js.name) == ["left", "right"]
        assert list(js.position) == [0.1 * i, -0.1 * i]
        assert list(js.velocity) == [1.0 + i, 2.0 + i]
        assert list(js.effort) == [i * 0.5, i * 0.25]
    assert [m.data for _, m in bag["/bag_test/chatter"]] == [f"message {i}" for i in range(N)]
    stamps = [t for t, _ in bag["/bag_test/chatter"]]
    assert stamps == sorted(stamps) and abs(stamps[0] - time.time_ns()) < 300e9
    # best effort: subscribed with a compatible QoS (else the publisher never matched), every
    # message that arrived is in order and intact
    fast = [m.data for _, m in bag["/bag_test/best_effort"]]
    assert 1 <= len(fast) <= N
    assert fast == sorted(fast, key=lambda s: int(s.split()[1]))
    assert all(s in {f"fast {i}" for i in range(N)} for s in fast)


@pytest.mark.ros
def test_recorder_records_only_listed_topics_minus_the_excluded_ones_and_closes_on_sigterm(
        tmp_path, publisher_script):
    bag_dir = tmp_path / "bag"
    code, out = _record(bag_dir, publisher_script, ["/bag_test/joint_states", "/bag_test/chatter",
                                                    "--exclude", "^/bag_test/chat"],
                        recorded=("/bag_test/joint_states",), stop=signal.SIGTERM)
    assert code == 0, out
    assert (bag_dir / "metadata.yaml").is_file() and f"closed {bag_dir}: {N} messages on 1 topics" in out
    bag = read_bag(str(bag_dir))
    assert set(bag) == {"/bag_test/joint_states"}
    assert [m.header.frame_id for _, m in bag["/bag_test/joint_states"]] == [f"frame_{i}" for i in range(N)]


@pytest.mark.ros
def test_recorder_records_a_hidden_topic_when_it_is_listed(tmp_path, publisher_script):
    bag_dir = tmp_path / "bag"
    code, out = _record(bag_dir, publisher_script, ["/bag_test/_hidden/chatter"], recorded=("/bag_test/_hidden/chatter",))
    assert code == 0, out
    bag = read_bag(str(bag_dir))
    assert set(bag) == {"/bag_test/_hidden/chatter"}
    assert [m.data for _, m in bag["/bag_test/_hidden/chatter"]] == [f"hidden {i}" for i in range(N)]


@pytest.mark.ros
def test_recorder_refuses_a_bad_exclude_regex_and_an_existing_bag_at_start(tmp_path):
    rec = subprocess.run([executable("pam_report", "pam_record"), "-o", str(tmp_path / "bag"),
                          "--exclude", "(unclosed"], capture_output=True, text=True, timeout=30)
    assert rec.returncode == 2
    assert "not a regular expression" in rec.stderr
    assert not (tmp_path / "bag").exists()
    (tmp_path / "old").mkdir()
    rec = subprocess.run([executable("pam_report", "pam_record"), "-o", str(tmp_path / "old")],
                         capture_output=True, text=True, timeout=30)
    assert rec.returncode == 2
    assert "exists already" in rec.stderr
    assert os.listdir(tmp_path / "old") == []


def test_a_type_missing_from_the_rosbags_store_is_registered_from_its_msg_file(tmp_path):
    """nav_msgs/msg/Goals is not in rosbags' Jazzy store: the writer reads share/nav_msgs/msg/
    Goals.msg, and both rosbags (with that definition) and rclpy read the message back."""
    from nav_msgs.msg import Goals
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import serialize_message
    from rosbags.typesys import Stores, get_typestore

    from pam_report.bag import BagWriter

    assert "nav_msgs/msg/Goals" not in get_typestore(Stores.ROS2_JAZZY).fielddefs
    msg = Goals()
    msg.header.frame_id = "map"
    for i in range(3):
        p = PoseStamped()
        p.header.frame_id = f"goal_{i}"
        p.pose.position.x, p.pose.orientation.w = float(i), 1.0
        msg.goals.append(p)
    writer = BagWriter(str(tmp_path / "bag"))
    writer.add_topic("/goals", "nav_msgs/msg/Goals")
    writer.write("/goals", 123, serialize_message(msg))
    writer.close()
    theirs = writer.typestore.deserialize_cdr(serialize_message(msg), "nav_msgs/msg/Goals")
    assert [g.pose.position.x for g in theirs.goals] == [0.0, 1.0, 2.0]
    (t_ns, back), = read_bag(str(tmp_path / "bag"))["/goals"]
    assert t_ns == 123 and back == msg
