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

Across hosts (a rig computer and a control computer, docs/two-computers.md) the caller asks with
``hosts=LabHosts(address, peers)``: ``address`` is this host's address on the lab network,
``peers`` the other hosts' addresses.  The environment then carries a Fast DDS profile written for
them (:func:`lab_profile_xml`: UDPv4 on ``address`` only, never shared memory, unicast discovery
to ``address`` and the peers, no multicast) and ``ROS_STATIC_PEERS`` naming the peers; the
``shm`` transport is refused there (between two hosts it does not exist, and between two network
namespaces of one host it would bypass the link).  Without ``hosts`` nothing leaves this machine.
"""
from __future__ import annotations

import fcntl
import hashlib
import ipaddress
import os
import random
import tempfile
from dataclasses import dataclass

# 0 is everybody's default domain; stay clear of it and of the low ids labs use by hand.
DOMAIN_RANGE = (101, 232)

TRANSPORTS = ("udp", "shm")
DEFAULT_TRANSPORT = "udp"
LOOPBACK_UDP_PROFILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "profiles",
                                    "fastdds_loopback_udp.xml")
# What a process that starts ROS in-process takes over from an isolated environment.
ROS_ENV_KEYS = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
                "ROS_STATIC_PEERS")


LAB_PROFILE_DIR = os.path.join(tempfile.gettempdir(), "pam_ws_profiles")


@dataclass(frozen=True)
class LabHosts:
    """This host's address on the lab network and the other hosts' (IPv4, no names: discovery is
    limited to these addresses)."""

    address: str
    peers: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "peers", tuple(self.peers))
        for what, value in (("address", self.address), *(("peer", p) for p in self.peers)):
            try:
                ipaddress.IPv4Address(value)
            except ValueError:
                raise ValueError(f"lab {what} {value!r} is not an IPv4 address") from None
        if not self.peers:
            raise ValueError("a lab set-up needs the address of at least one other host (peers)")
        if self.address in self.peers:
            raise ValueError(f"lab address {self.address} is among its own peers")


def lab_profile_xml(hosts: LabHosts) -> str:
    """The Fast DDS participant profile of a lab host (the loopback profile's settings, on the lab
    address): UDPv4 on ``hosts.address`` only (no shared memory), discovery by unicast to this host
    and every peer, up to 32 participants each."""
    peers = "\n".join(f"            <locator><udpv4><address>{a}</address></udpv4></locator>"
                      for a in (hosts.address, *hosts.peers))
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<!-- pam_ws lab host {hosts.address}, peers {", ".join(hosts.peers)} (pam_ros.isolation.lab_profile_xml) -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>pam_udp_lab</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>{hosts.address}</address></interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <receiveBufferSize>4194304</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="pam_udp_lab" is_default_profile="true">
      <rtps>
        <userTransports><transport_id>pam_udp_lab</transport_id></userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <discovery_config>
            <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
          </discovery_config>
          <metatrafficUnicastLocatorList><locator/></metatrafficUnicastLocatorList>
          <initialPeersList>
{peers}
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def write_lab_profile(hosts: LabHosts, directory: str | None = None) -> str:
    """The path of ``hosts``' profile, written (atomically) under ``directory`` unless a file of the
    same content is there: one name per content, so concurrent callers never see half a file."""
    from pam_core import durable

    text = lab_profile_xml(hosts)
    path = os.path.join(directory or LAB_PROFILE_DIR,
                        f"fastdds_lab_{hashlib.sha256(text.encode()).hexdigest()[:16]}.xml")
    try:
        with open(path, encoding="utf-8") as fh:
            if fh.read() == text:
                return path
    except OSError:
        pass
    durable.make_folder(os.path.dirname(path))
    return durable.write_atomic(path, text)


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


def isolated_env(domain_id: int, base: dict | None = None, transport: str | None = None,
                 hosts: LabHosts | None = None, profile_dir: str | None = None) -> dict:
    """``base`` (default: this process's environment) on domain ``domain_id``: discovery on this
    machine only, or with ``hosts`` on the lab hosts only (module docstring; the profile is
    written under ``profile_dir``)."""
    env = dict(os.environ if base is None else base)
    transport = transport or env.get("PAM_DDS_TRANSPORT") or DEFAULT_TRANSPORT
    if transport not in TRANSPORTS:
        raise ValueError(f"PAM_DDS_TRANSPORT must be one of {TRANSPORTS}, not {transport!r}")
    if hosts is not None and transport != "udp":
        raise ValueError(f"across hosts the transport is udp, not {transport!r} (shared memory does not cross a "
                         "network; between namespaces of one machine it would bypass the link)")
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env["PAM_DDS_TRANSPORT"] = transport
    env.pop("ROS_STATIC_PEERS", None)               # nothing beyond this machine
    if hosts is not None:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = write_lab_profile(hosts, profile_dir)
        env["ROS_STATIC_PEERS"] = ";".join(hosts.peers)
    elif transport == "udp":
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


def main(argv=None) -> int:
    """``python -m pam_ros.isolation --domain D --address A --peer B [--peer C ...]``: the
    ``export`` line of a lab host (its profile written), to paste into the shell of each host."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m pam_ros.isolation", description=main.__doc__.split("\n\n")[0])
    ap.add_argument("--domain", type=int, required=True, help="the lab's ROS_DOMAIN_ID (the same on every host)")
    ap.add_argument("--address", required=True, help="this host's IPv4 address on the lab network")
    ap.add_argument("--peer", action="append", default=[], help="another host's IPv4 address (repeat)")
    ap.add_argument("--profile-dir", default=None, help=f"where the profile goes (default {LAB_PROFILE_DIR})")
    args = ap.parse_args(argv)
    try:
        env = isolated_env(args.domain, {}, "udp", LabHosts(args.address, args.peer), args.profile_dir)
    except (ValueError, OSError) as exc:
        print(f"pam_ros.isolation: {exc}", file=sys.stderr)
        return 2
    print("export " + " ".join(f"{k}='{env[k]}'" for k in (*ROS_ENV_KEYS, "PAM_DDS_TRANSPORT") if k in env))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
