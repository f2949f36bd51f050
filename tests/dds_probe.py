"""A two-process DDS probe for tests/test_transport.py (run as a script, never imported by a test).

    python dds_probe.py talker   # publishes std_msgs/String on probe/chat until it hears probe/ack,
                                 # then prints one JSON line: what its process maps and binds
    python dds_probe.py listener # acks once it has received 3 messages on probe/chat

Both wait for each other by discovery (matched peers), never a fixed sleep, and give up after
``PROBE_TIMEOUT_S`` (default 30) with exit status 1.
"""
from __future__ import annotations

import json
import os
import sys
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

TIMEOUT_S = float(os.environ.get("PROBE_TIMEOUT_S", "30"))
QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def shared_memory_maps() -> list[str]:
    """Fast DDS shared-memory segments this process has mapped (/dev/shm/fastrtps_*)."""
    with open("/proc/self/maps") as f:
        return sorted({line.split()[-1] for line in f if "/dev/shm/fastrtps" in line})


def _socket_fds() -> dict[int, str]:
    """{fd: socket inode} of this process."""
    fds = {}
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            fds[int(fd)] = target[8:-1]
    return fds


def udp_receive_buffers() -> list[int]:
    """SO_RCVBUF of every UDP socket this process holds (Linux reports twice the size set)."""
    import socket
    sizes = []
    for fd in _socket_fds():
        with socket.socket(fileno=os.dup(fd)) as s:
            if s.type == socket.SOCK_DGRAM:
                sizes.append(s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    return sorted(sizes)


def udp_local_addresses() -> list[str]:
    """The local IPv4 address of every UDP socket this process holds, dotted."""
    inodes = set(_socket_fds().values())
    addresses = []
    with open("/proc/self/net/udp") as f:
        next(f)
        for line in f:
            cols = line.split()
            if cols[9] in inodes:
                hex_ip = cols[1].split(":")[0]
                addresses.append(".".join(str(int(hex_ip[i:i + 2], 16)) for i in (6, 4, 2, 0)))
    return sorted(addresses)


def main(role: str) -> int:
    rclpy.init()
    node = rclpy.create_node(f"pam_probe_{role}")
    created = time.monotonic()
    deadline = created + TIMEOUT_S
    try:
        if role == "beacon":                  # publishes until it is stopped (or the time-out)
            pub = node.create_publisher(String, "probe/beacon", QOS)
            node.create_timer(0.02, lambda: pub.publish(String(data="beacon")))
            while time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.05)
            return 0
        if role == "joiner":                  # a participant that joins: how long until it hears the beacon
            got = []
            node.create_subscription(String, "probe/beacon", lambda m: got.append(time.monotonic()), QOS)
            while not got and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.01)
            print(json.dumps({"first_s": got[0] - created if got else None}), flush=True)
            return 0 if got else 1
        if role == "talker":
            heard = []
            pub = node.create_publisher(String, "probe/chat", QOS)
            node.create_subscription(String, "probe/ack", heard.append, QOS)
            n = 0
            while not heard and time.monotonic() < deadline:
                if pub.get_subscription_count():
                    pub.publish(String(data=f"chat {n}"))
                    n += 1
                rclpy.spin_once(node, timeout_sec=0.05)
            if not heard:
                return 1
            print(json.dumps({"sent": n, "shm_maps": shared_memory_maps(), "udp": udp_local_addresses(),
                              "rcvbuf": udp_receive_buffers()}), flush=True)
            return 0
        got = []
        node.create_subscription(String, "probe/chat", got.append, QOS)
        ack = node.create_publisher(String, "probe/ack", QOS)
        while len(got) < 3 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        if len(got) < 3:
            return 1
        while not ack.get_subscription_count() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        ack.publish(String(data=f"got {len(got)}"))
        # stay until the talker has gone (it leaves once it heard the ack), so the ack is delivered
        while ack.get_subscription_count() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        print(json.dumps({"received": len(got), "shm_maps": shared_memory_maps()}), flush=True)
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
