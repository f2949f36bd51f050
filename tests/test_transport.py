"""The stack's DDS transport: UDPv4 on 127.0.0.1 through pam_ros's Fast DDS profile, no shared
memory (Fast DDS 2.14's SHM port health check stalls every publisher of a process for 333 ms when it
opens a port to an idle listener: eProsima/Fast-DDS issue 6535, README "Running the nodes by hand").

The two-process tests run tests/dds_probe.py in child processes on this module's ROS domain, with
the environment pam_ros.isolation gives every experiment, bench and test."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from pam_ros.isolation import LOOPBACK_UDP_PROFILE, TRANSPORTS, adopt, isolated_env, join_line

PROBE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "dds_probe.py")


def test_isolated_env_puts_udp_on_the_subnet_range_with_the_loopback_profile():
    env = isolated_env(150, base={"ROS_STATIC_PEERS": "10.0.0.7", "FASTRTPS_DEFAULT_PROFILES_FILE": "/x.xml"})
    assert env["ROS_DOMAIN_ID"] == "150" and env["PAM_DDS_TRANSPORT"] == "udp"
    # rmw_fastrtps takes a profile's transports only under SUBNET; the profile keeps it on loopback
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == LOOPBACK_UDP_PROFILE and os.path.isfile(LOOPBACK_UDP_PROFILE)
    assert "ROS_STATIC_PEERS" not in env                  # no peer beyond this machine
    with open(LOOPBACK_UDP_PROFILE) as f:
        xml = f.read()
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in xml
    assert "<address>127.0.0.1</address>" in xml and "SHM" not in xml.split("-->", 1)[1]


def test_isolated_env_with_shm_is_rmw_localhost_and_drops_any_profile():
    env = isolated_env(151, base={"FASTRTPS_DEFAULT_PROFILES_FILE": "/x.xml", "PAM_DDS_TRANSPORT": "shm"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and "FASTRTPS_DEFAULT_PROFILES_FILE" not in env
    assert isolated_env(151, base={}, transport="shm")["PAM_DDS_TRANSPORT"] == "shm"
    assert set(TRANSPORTS) == {"udp", "shm"}


def test_isolated_env_refuses_an_unknown_transport():
    with pytest.raises(ValueError, match="PAM_DDS_TRANSPORT must be one of"):
        isolated_env(152, base={"PAM_DDS_TRANSPORT": "tcp"})


def test_join_line_and_adopt_carry_exactly_the_ros_graph_keys(monkeypatch):
    env = isolated_env(153, base={"PATH": "/bin"})
    line = join_line(env)
    assert line.startswith("ROS_DOMAIN_ID=153 ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET FASTRTPS_DEFAULT_PROFILES_FILE=")
    assert "PATH" not in line
    monkeypatch.setenv("ROS_STATIC_PEERS", "10.0.0.7")
    monkeypatch.setenv("ROS_DOMAIN_ID", "7")
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", "/x.xml")
    adopt(isolated_env(153, base={}, transport="shm"))
    assert os.environ["ROS_DOMAIN_ID"] == "153" and "ROS_STATIC_PEERS" not in os.environ
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ


def _pair(talker_env: dict, listener_env: dict, tmp_path) -> tuple[dict, dict]:
    listener = subprocess.Popen([sys.executable, PROBE, "listener"], env=listener_env, stdout=subprocess.PIPE,
                                stderr=open(tmp_path / "listener.log", "w"), text=True)
    try:
        talker = subprocess.run([sys.executable, PROBE, "talker"], env=talker_env, capture_output=True,
                                text=True, timeout=60)
        out, _ = listener.communicate(timeout=60)
    finally:
        if listener.poll() is None:
            listener.kill()
            listener.wait()
    assert talker.returncode == 0, talker.stderr[-2000:]
    assert listener.returncode == 0, (tmp_path / "listener.log").read_text()[-2000:]
    return json.loads(talker.stdout.strip().splitlines()[-1]), json.loads(out.strip().splitlines()[-1])


@pytest.mark.ros
def test_two_processes_talk_over_udp_on_loopback_with_no_shared_memory_port(ros_domain_id, tmp_path):
    env = isolated_env(ros_domain_id, transport="udp")
    talker, listener = _pair(env, env, tmp_path)
    assert talker["sent"] >= 3 and listener["received"] >= 3          # messages crossed a process boundary
    assert talker["shm_maps"] == [] and listener["shm_maps"] == []     # no Fast DDS SHM segment in either
    assert talker["udp"] and set(talker["udp"]) == {"127.0.0.1"}       # every socket on the loopback interface
    # the receiving sockets (metatraffic and user unicast at least) got the profile's 4 MiB, or what
    # the kernel allows (Linux reports twice the size set); the OS default (208 KiB) overflowed
    with open("/proc/sys/net/core/rmem_max") as f:
        granted = 2 * min(4194304, int(f.read()))
    assert sum(size >= granted for size in talker["rcvbuf"]) >= 2, talker["rcvbuf"]


@pytest.mark.ros
def test_a_shared_memory_participant_still_talks_to_the_loopback_stack(ros_domain_id, tmp_path):
    """A tool started by hand with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (SHM + UDP) hears the
    stack and is heard by it: the two meet on UDP."""
    udp = isolated_env(ros_domain_id, transport="udp")
    shm = isolated_env(ros_domain_id, transport="shm")
    talker, listener = _pair(udp, shm, tmp_path)
    assert listener["received"] >= 3 and talker["shm_maps"] == []
    talker, listener = _pair(shm, udp, tmp_path)
    assert listener["received"] >= 3 and listener["shm_maps"] == []


@pytest.mark.ros
def test_a_joining_participant_hears_a_running_publisher_within_1_2_seconds(ros_domain_id, tmp_path):
    """A node that joins learns of the others at their next announcement: the profile's 0.5 s
    (Fast DDS's default 3 s let a restarted ILC node go 2 s without a state and abort its trial as
    a stale sensor).  Measured: at most 0.39 s over 20 joins; 2.6 s with the default."""
    env = isolated_env(ros_domain_id, transport="udp")
    beacon = subprocess.Popen([sys.executable, PROBE, "beacon"], env=env, stdout=subprocess.DEVNULL,
                              stderr=open(tmp_path / "beacon.log", "w"))
    try:
        first = []
        for _ in range(6):
            joiner = subprocess.run([sys.executable, PROBE, "joiner"], env=env, capture_output=True, text=True,
                                    timeout=60)
            assert joiner.returncode == 0, joiner.stderr[-2000:]
            first.append(json.loads(joiner.stdout.strip().splitlines()[-1])["first_s"])
        assert max(first) < 1.2, first
    finally:
        beacon.kill()
        beacon.wait()


@pytest.mark.ros
def test_a_closed_driver_that_had_spun_leaves_the_graph_of_its_domain(ros_domain_id):
    """A Driver (pam_experiment's node, and every process test's) closed in a process that lives on,
    its executor spun and its pam/run_trials action client made, is gone from the graph: no node of its name, none of its endpoints, for whatever later claims the
    domain (a graph guard reading it would otherwise see a stray publisher)."""
    import rclpy
    from sensor_msgs.msg import JointState

    from pam_bringup.experiment import Driver
    from pam_contract import contract

    peek_context = rclpy.Context()
    rclpy.init(context=peek_context)
    peek = rclpy.create_node("graph_peek", context=peek_context)
    driver = None
    try:
        driver = Driver("closed_driver_test")
        driver.node.create_publisher(JointState, contract.VALVE_COMMAND, contract.LOOP_QOS)
        driver.node.create_subscription(JointState, contract.JOINT_STATE, lambda msg: None, contract.LOOP_QOS)

        def seen():
            return "closed_driver_test" in [n for n, _ in peek.get_node_names_and_namespaces()]
        assert driver.spin_until(seen, 20.0, [])            # discovered, and the driver's executor has spun
        with pytest.raises(RuntimeError, match="pam/run_trials is not there"):
            driver.run_trials(1, -1, timeout=0.5)          # its action client made (no server on this domain)
        from rclpy.action import ActionClient
        from pam_interfaces.action import RunTrials
        ActionClient(driver.node, RunTrials, "pam/other_goals")   # one a test makes on the driver's node
        driver.close()
        driver = None
        deadline = time.monotonic() + 10.0
        while seen() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not seen(), peek.get_node_names_and_namespaces()
        assert peek.get_publishers_info_by_topic("/" + contract.VALVE_COMMAND) == []
    finally:
        if driver is not None:
            driver.close()
        peek.destroy_node()
        rclpy.try_shutdown(context=peek_context)
