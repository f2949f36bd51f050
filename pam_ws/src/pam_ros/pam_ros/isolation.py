"""A ROS domain of one's own: what keeps two experiments (or test runs) on one machine or one lab
network from hearing each other.

:func:`claim_domain` picks a ``ROS_DOMAIN_ID`` that no other claimant on this machine holds (an
``flock`` on a file per id, held as long as the returned object lives) and
:func:`isolated_env` returns an environment with that id and discovery kept on this machine.  No
rclpy import: child processes get the environment before they start ROS.

The transport (``PAM_DDS_TRANSPORT``, or the ``transport`` argument):

- ``udp`` (default): UDPv4 on 127.0.0.1 only, through the Fast DDS profile
  ``profiles/fastdds_loopback_udp.xml``.  rmw_fastrtps honours a profile's transports only under
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (under LOCALHOST it installs its own shared-memory and
  UDP transports), so this sets SUBNET with the profile, whose white list and unicast-only
  discovery keep every packet on the loopback interface.
- ``shm``: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, rmw_fastrtps's shared memory plus UDP.
  Fast DDS 2.14 checks a shared-memory port's health inside the first send to it and, against an
  idle listener, sleeps 333 ms holding the participant's send mutex: every publisher of the
  process waits (eProsima/Fast-DDS issue 6535; why ``udp`` is the default, README "Running the
  nodes by hand").
"""
from __future__ import annotations

import fcntl
import os
import random
import tempfile

# 0 is everybody's default domain; stay clear of it and of the low ids labs use by hand.
DOMAIN_RANGE = (101, 232)

TRANSPORTS = ("udp", "shm")
DEFAULT_TRANSPORT = "udp"
LOOPBACK_UDP_PROFILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "profiles",
                                    "fastdds_loopback_udp.xml")
# What a process that starts ROS in-process takes over from an isolated environment.
ROS_ENV_KEYS = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                "ROS_STATIC_PEERS")


class DomainClaim:
    def __init__(self, domain_id: int, handle):
        self.domain_id = domain_id
        self._handle = handle

    def release(self) -> None:
        if self._handle is not None:
            try:
                fcntl.flock(self._handle, fcntl.LOCK_UN)
            finally:
                self._handle.close()
                self._handle = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def claim_domain(preferred: int | None = None, lock_dir: str | None = None) -> DomainClaim:
    """Claim a free domain id (``preferred`` first, when given)."""
    lock_dir = lock_dir or os.path.join(tempfile.gettempdir(), "pam_ws_domains")
    os.makedirs(lock_dir, exist_ok=True)
    lo, hi = DOMAIN_RANGE
    ids = list(range(lo, hi + 1))
    random.SystemRandom().shuffle(ids)
    if preferred is not None:
        ids = [int(preferred)] + [i for i in ids if i != int(preferred)]
    for domain_id in ids:
        handle = open(os.path.join(lock_dir, f"domain_{domain_id}.lock"), "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return DomainClaim(domain_id, handle)
    raise RuntimeError(f"no free ROS domain id in {DOMAIN_RANGE}")


def isolated_env(domain_id: int, base: dict | None = None, transport: str | None = None) -> dict:
    env = dict(os.environ if base is None else base)
    transport = transport or env.get("PAM_DDS_TRANSPORT") or DEFAULT_TRANSPORT
    if transport not in TRANSPORTS:
        raise ValueError(f"PAM_DDS_TRANSPORT must be one of {TRANSPORTS}, not {transport!r}")
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env["PAM_DDS_TRANSPORT"] = transport
    env.pop("ROS_STATIC_PEERS", None)               # nothing beyond this machine
    if transport == "udp":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"     # the only range where rmw takes the profile's transports
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = LOOPBACK_UDP_PROFILE
    else:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def join_line(env: dict) -> str:
    """The environment another process needs to join the ROS graph of ``env`` (shell syntax)."""
    return " ".join(f"{k}={env[k]}" for k in ROS_ENV_KEYS if k in env)


def adopt(env: dict) -> None:
    """Make this process's ROS environment that of ``env`` (before it starts ROS)."""
    for key in ROS_ENV_KEYS:
        if key in env:
            os.environ[key] = env[key]
        else:
            os.environ.pop(key, None)
