"""Two computers on this machine for a test: the rig computer and the control computer, each a
network namespace, joined by a veth pair on a private /24 (scripts/netns.sh makes and removes them).

:class:`TwoComputers` is a context manager: entered, both namespaces exist (or the test is skipped
with the reason, where namespaces cannot be made: not root, no ``ip``, a kernel without them);
left, every process in them is stopped and both namespaces and the link are gone, whatever the
test did.  :meth:`TwoComputers.inside` runs the block with this thread in one namespace, so that a
process started there (a NodeProcess, ``subprocess``) lives on that computer; nothing else of this
process moves.  Each computer's ROS environment comes from pam_ros.isolation with
``hosts=LabHosts(...)``, as a lab's would.
"""
from __future__ import annotations

import contextlib
import ctypes
import json
import os
import shutil
import subprocess

import pytest

from pam_ros.isolation import LabHosts, isolated_env

NETNS_SH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts", "netns.sh")
CLONE_NEWNET = 0x40000000
_libc = ctypes.CDLL(None, use_errno=True)


def _setns(fd: int) -> None:
    if _libc.setns(fd, CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"setns: {os.strerror(err)}")


def netns_sh(*args, check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run(["bash", NETNS_SH, *args], capture_output=True, text=True, timeout=60,
                         stdin=subprocess.DEVNULL)
    if check and out.returncode != 0:
        raise RuntimeError(f"netns.sh {' '.join(args)} failed ({out.returncode}): {out.stderr.strip()}")
    return out


class Computer:
    """One side: its namespace, address, link device and ROS environment."""

    def __init__(self, netns: str, address: str, device: str):
        self.netns, self.address, self.device = netns, address, device
        self.env: dict = {}

    def link_bytes(self) -> dict:
        """{"rx": bytes, "tx": bytes} the link device has counted so far."""
        out = subprocess.run(["ip", "-n", self.netns, "-s", "-j", "link", "show", "dev", self.device],
                             capture_output=True, text=True, timeout=10, check=True)
        stats = json.loads(out.stdout)[0]["stats64"]
        return {"rx": stats["rx"]["bytes"], "tx": stats["tx"]["bytes"]}


class TwoComputers:
    """``rig`` (10.231.N.1) and ``ctl`` (10.231.N.2); ``N`` from the test's ROS domain (unique on
    this machine while its claim lasts), so that concurrent runs get distinct names and subnets."""

    def __init__(self, domain_id: int, profile_dir: str):
        self.tag = f"d{int(domain_id)}p{os.getpid() % 10000}"
        self.n = int(domain_id) % 254 + 1
        self.domain_id, self.profile_dir = int(domain_id), profile_dir
        self.rig = self.ctl = None

    def __enter__(self) -> "TwoComputers":
        why = self._cannot()
        if why:
            pytest.skip(f"two computers need network namespaces: {why}")
        try:
            lines = netns_sh("up", self.tag, str(self.n)).stdout.split("\n")
        except RuntimeError as exc:
            netns_sh("down", self.tag, check=False)
            pytest.skip(f"two computers need network namespaces: {exc}")
        sides = {}
        for line in lines:
            if line.strip():
                role, netns, address, device = line.split()
                sides[role] = Computer(netns, address, device)
        self.rig, self.ctl = sides["rig"], sides["ctl"]
        for me, other in ((self.rig, self.ctl), (self.ctl, self.rig)):
            me.env = isolated_env(self.domain_id, dict(os.environ), "udp", LabHosts(me.address, (other.address,)),
                                  self.profile_dir)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        out = netns_sh("down", self.tag, check=False)
        left = netns_sh("exists", self.tag, check=False).returncode == 0
        if (out.returncode != 0 or left) and exc_type is None:     # (a failing test keeps its own failure)
            raise AssertionError(f"netns.sh down {self.tag}: {out.stderr.strip()} (left behind: {left})")

    @staticmethod
    def _cannot() -> str | None:
        if os.geteuid() != 0:
            return "not root (ip netns add needs CAP_SYS_ADMIN)"
        if shutil.which("ip") is None or shutil.which("tc") is None:
            return "no ip or tc command (iproute2)"
        if not os.path.exists("/proc/thread-self/ns/net"):
            return "this kernel has no network namespaces"
        return None

    @contextlib.contextmanager
    def inside(self, computer: Computer):
        """This thread in ``computer``'s namespace for the block (what it starts lives there)."""
        home = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        target = os.open(f"/run/netns/{computer.netns}", os.O_RDONLY)
        try:
            _setns(target)
            try:
                yield computer
            finally:
                _setns(home)
        finally:
            os.close(target)
            os.close(home)

    def degrade(self, rate: str, burst: str, latency: str) -> None:
        """tbf rate limiting on both ends of the link (tc-tbf units)."""
        netns_sh("degrade", self.tag, rate, burst, latency)

    def clear(self) -> None:
        netns_sh("clear", self.tag)


def shm_segments_mapped(pid: int) -> list[str]:
    """The Fast DDS shared-memory segments (/dev/shm/fastrtps_*) process ``pid`` has mapped."""
    with open(f"/proc/{pid}/maps") as fh:
        return sorted({line.split()[-1] for line in fh if "/dev/shm/fastrtps_" in line})


def child_pids(pid: int) -> list[int]:
    """The children of ``pid`` (one level)."""
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            return [int(p) for p in fh.read().split()]
    except OSError:
        return []
