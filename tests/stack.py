"""The node processes of a test, started and stopped in one place (the fixtures ``ros_stack`` and
``module_ros_stack`` of tests/conftest.py open them).

A :class:`Stack` writes its node parameters to a params file (``use_sim_time`` for the reference
and ILC nodes in lockstep), starts the three nodes or a chosen few (each again after a kill, with
a log of its own), opens a :class:`~pam_bringup.experiment.Driver` in this process and waits for
the graph by matched peers (``Driver.wait_for_graph``, ``Driver.wait_for_peers``), never a fixed
sleep.  :meth:`Stack.close` stops every process (SIGINT, then SIGTERM, then SIGKILL) and cleans the
Fast DDS shared memory a killed process left; it is idempotent, so a test may stop its stack before
it asserts on what the run left, and the fixture's teardown still stops it when the test failed.
"""
from __future__ import annotations

import os
import signal

from sensor_msgs.msg import JointState

from pam_bringup.experiment import Driver, write_params_file
from pam_bringup.processes import NodeProcess, clean_shared_memory, ros_args, stop_all
from pam_contract import contract

PACKAGES = {"plant_node": "pam_plant", "reference_node": "pam_reference", "ilc_node": "pam_ilc"}
THREE_NODES = ("plant_node", "reference_node", "ilc_node")
MODES = ("lockstep", "realtime")
GRAPH_TIMEOUT_S = 60.0


class Stack:
    """Node processes on this test's ROS domain, run from one params file, and the driver that
    watches them.  ``procs``: the processes running (a killed one leaves the list; a test may add
    one of its own, which :meth:`close` stops too); ``started``: every process started here;
    ``logs``: the directory of their logs; ``samples``: the sample indices the ILC node computed
    (pam/ilc/state), when the driver follows them."""

    def __init__(self, out: str, params: dict, mode: str = "lockstep"):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, not {mode!r}")
        plant_mode = params.get("plant_node", {}).get("mode", mode)
        if plant_mode != mode:
            raise ValueError(f"a {mode} stack with a {plant_mode} plant")
        self.mode, self.domain_id = mode, int(os.environ["ROS_DOMAIN_ID"])
        os.makedirs(out, exist_ok=True)
        self.params_file = write_params_file(os.path.join(out, "params.yaml"), params, sim_time=mode == "lockstep")
        self.logs = os.path.join(out, "logs")
        os.makedirs(self.logs, exist_ok=True)
        self.procs, self.started, self.driver, self.samples = [], [], None, []

    def start(self, exe: str, package: str | None = None, args=()) -> NodeProcess:
        """Start ``exe`` (one of the three nodes, or any executable of ``package``) on the params
        file, with ``args`` after it; a restart writes a log of its own (``exe_2.log``, ...)."""
        runs = sum(p.name == exe for p in self.started)
        log = os.path.join(self.logs, f"{exe}.log" if runs == 0 else f"{exe}_{runs + 1}.log")
        proc = NodeProcess(package or PACKAGES[exe], exe, ros_args(self.params_file) + list(args),
                           env=dict(os.environ), log_path=log)
        self.procs.append(proc)
        self.started.append(proc)
        return proc

    def launch(self, order=THREE_NODES) -> list[NodeProcess]:
        """Start the nodes ``order`` names, in that order."""
        return [self.start(exe) for exe in order]

    def connect(self, name: str = "stack_test", follow_samples: bool = False) -> Driver:
        """The driver (an rclpy node of this process); with ``follow_samples`` it records the ILC
        node's sample index of every state (``samples``, for :meth:`trial_until_sample`)."""
        self.driver = Driver(name)
        if follow_samples:
            self.driver.node.create_subscription(
                JointState, contract.ILC_STATE, lambda m: self.samples.append(contract.named_values_from(m)["i"]), contract.LOOP_QOS)
        return self.driver

    def wait_for_graph(self, peers: bool = False, timeout: float = GRAPH_TIMEOUT_S) -> Driver:
        """Until the three nodes are up and matched (and, with ``peers``, until the ILC and the
        plant hear each other by their own count, as pam_experiment waits before trial 0)."""
        self.driver.wait_for_graph(timeout, self.procs)
        if peers:
            self.driver.wait_for_peers(timeout, self.procs)
        return self.driver

    def up(self, name: str = "stack_test", order=THREE_NODES, follow_samples: bool = False,
           peers: bool = False) -> Driver:
        """:meth:`launch`, :meth:`connect` and :meth:`wait_for_graph`: the stack ready for trial 0."""
        self.launch(order)
        self.connect(name, follow_samples)
        return self.wait_for_graph(peers)

    def node(self, exe: str) -> NodeProcess:
        """The running (or last started) process of ``exe``."""
        return [p for p in self.procs if p.name == exe][-1]

    def kill9(self, exe: str) -> NodeProcess:
        """SIGKILL to the node's process group (first thing: no delay), then reap it."""
        proc = self.node(exe)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.proc.wait(timeout=10)
        proc.stop()
        self.procs.remove(proc)
        return proc

    def trial_until_sample(self, k: int, i: int, timeout: float = 30.0) -> None:
        """Request trial k and wait until the ILC has computed its sample i (``follow_samples``)."""
        assert self.driver.request_trial()["k"] == k
        self.samples.clear()
        assert self.driver.spin_until(lambda: self.samples and self.samples[-1] >= i, timeout, self.procs)

    def close(self) -> None:
        """Stop the driver and every process; clean the shared memory a killed process left."""
        try:
            if self.driver is not None:
                self.driver.close()
                self.driver = None
        finally:
            every = self._every()
            stop_all([p for p in every if p.alive()])
            for p in every:                 # (idempotent) the logs closed, no child of a node left
                p.stop()
            clean_shared_memory()

    def running(self) -> list[str]:
        """The processes of this stack still running (none after :meth:`close`)."""
        return [f"{p.name} (pid {p.pid})" for p in self._every() if p.alive()]

    def _every(self) -> list[NodeProcess]:
        """Every process started here, and any a test added to ``procs`` itself (a bridge)."""
        return self.started + [p for p in self.procs if p not in self.started]


def discovered_by(driver, node: str, procs=(), timeout: float = GRAPH_TIMEOUT_S) -> None:
    """Until the running ``node`` has discovered every reader the driver's process made before this
    call (``Driver.discovered_by``: the client a test made after the graph was up matches its server
    at once on this side, the server matches its reply reader only later)."""
    try:
        driver.discovered_by(node, timeout, procs)
    except RuntimeError as exc:
        raise AssertionError(str(exc)) from None


class Stacks:
    """The stacks one fixture opened: the first in ``out``, the next in ``out/stack_2``, ..."""

    def __init__(self, out: str):
        self.out, self.opened = out, []

    def open(self, params: dict, mode: str = "lockstep", out: str | None = None) -> Stack:
        n = len(self.opened)
        stack = Stack(out or (self.out if n == 0 else os.path.join(self.out, f"stack_{n + 1}")), params, mode)
        self.opened.append(stack)
        return stack

    def close(self) -> None:
        """Close every stack; fails if a process of one outlived it."""
        for stack in self.opened:
            stack.close()
        left = [name for stack in self.opened for name in stack.running()]
        assert not left, f"still running after the stack closed: {left}"
