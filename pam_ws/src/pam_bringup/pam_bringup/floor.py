"""The floor: what a bare rclpy loop achieves on this host, measured beside the stack.

Two processes and nothing else: ``pam_floor_plant`` publishes the same JointState message the
plant publishes (pam_contract.contract.joint_state_msg, stamped on the nominal tick grid) from a
wall-clock timer at ``rate_hz``; ``pam_floor_controller`` answers each state with the same
valve-command message the ILC sends (valve_command_msg with the state's stamp).  Same executor
(EventsExecutor, spin with a timeout), same QoS (pam_contract.contract.LOOP_QOS), the stack's SCHED_FIFO
priorities (pam_ros.params.apply_realtime_priority; pam_bringup.processes.loop_priorities: the
plant one above the controller), the CPU placement the caller gives
(pam_bringup.processes.NodeProcess ``cpus``) and, with ``codec="cdr"`` (the default), the same
message path as the loop nodes: raw subscriptions and serialized publishing (pam_contract.cdr);
``codec="message"`` takes and publishes JointState objects, rclpy's default path.  No law, no
recording, no diagnostics.

The floor plant counts a period on time when its answer arrived before the next tick, and the
latency tick -> answer: the definitions of the plant's own loop figures.  It writes its figures as
one JSON line to ``out`` when it has run ``duration_s`` after the first answer.

    run_floor(rate_hz=1000.0, duration_s=10.0, priority=50, placement="one-core", codec="cdr") -> dict
"""
from __future__ import annotations

import json
import os
import time

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState

from pam_bringup.processes import NodeProcess, ros_args, stop_all
from pam_contract import contract
from pam_core import durable
from pam_core.loop_stats import p99, period_jitter_ms
from pam_ros.params import apply_realtime_priority, run_node

CODECS = ("cdr", "message")


def _codec(node: Node) -> bool:
    """True for the loop nodes' serialized path (``codec`` "cdr"), False for message objects."""
    codec = node.declare_parameter("codec", "cdr").value
    if codec not in CODECS:
        raise ValueError(f"codec {codec!r}: one of {CODECS}")
    return codec == "cdr"


def _figures(ticks: np.ndarray, answers: np.ndarray, dt_ns: float) -> dict:
    """On-time fraction, latency and period jitter of one run (ns arrays; answer 0 = none)."""
    n = len(ticks)
    answered = answers > 0
    nxt = np.append(ticks[1:], np.iinfo(np.int64).max)
    on_time = answered & (answers < nxt)
    lat = (answers[answered] - ticks[answered]) * 1e-6
    periods = np.diff(ticks).astype(float)
    return {"samples": int(n), "on_time": float(on_time.sum() / n) if n else float("nan"),
            "missed": int(n - on_time.sum()),
            "latency_p50_ms": float(np.median(lat)) if len(lat) else float("nan"),
            "latency_p99_ms": p99(lat) if len(lat) else float("nan"),
            "period_jitter_p99_ms": period_jitter_ms(periods, dt_ns)}


class FloorPlant(Node):
    """A timer publishing the plant's state message on the tick grid; records tick and answer times."""

    def __init__(self):
        super().__init__("pam_floor_plant")
        self.rate = self.declare_parameter("rate_hz", 1000.0).value
        self.duration = self.declare_parameter("duration_s", 10.0).value
        self.out = self.declare_parameter("out", "").value
        self.dt_ns = contract.period_ns(1.0 / self.rate)
        self.pub = self.create_publisher(JointState, contract.JOINT_STATE, contract.LOOP_QOS)
        raw = _codec(self)
        self.state = contract.PeriodCdr.joint_state() if raw else contract.PeriodMessage.joint_state()
        self.decode = contract.valve_command_from_cdr if raw else contract.valve_command_from
        self.create_subscription(JointState, contract.VALVE_COMMAND, self.on_answer, contract.LOOP_QOS, raw=raw)
        n = int(self.duration * self.rate) + 1
        self.ticks = np.zeros(n, dtype=np.int64)
        self.answers = np.zeros(n, dtype=np.int64)
        self.first = None           # index of the first tick counted (after the first answer)
        self.n = -1
        self.done = False           # run_node stops the spin once this is set
        self.origin = self.get_clock().now().nanoseconds
        self.create_timer(1.0 / self.rate, self.tick)
        apply_realtime_priority(self, self.declare_parameter("realtime_priority", 0).value)

    def tick(self):
        now = self.get_clock().now().nanoseconds
        t = time.perf_counter_ns()
        n = max(contract.sample_index(now, self.origin, self.dt_ns), self.n + 1)
        self.n = n
        if self.first is not None:
            i = n - self.first
            if i >= len(self.ticks):
                self.finish()
                return
            self.ticks[i] = t
        contract.publish(self, self.pub, self.state.fill(self.origin + n * self.dt_ns, 0.7, 0.0))

    def on_answer(self, msg):
        t = time.perf_counter_ns()
        stamp = self.decode(msg)[0]
        n = contract.sample_index(stamp, self.origin, self.dt_ns)
        if self.first is None:
            self.first = n + 1       # counted from the next tick on
            self.cpu0 = time.process_time()
            durable.write_atomic(self.out + ".started", "started\n")
            return
        i = n - self.first
        if 0 <= i < len(self.answers) and self.answers[i] == 0:
            self.answers[i] = t

    def finish(self):
        if self.done:
            return
        self.done = True
        fig = _figures(self.ticks, self.answers, self.dt_ns)
        fig["rate_hz"] = self.rate
        fig["plant_cpu_s"] = time.process_time() - self.cpu0
        durable.write_atomic(self.out, json.dumps(fig) + "\n")


class FloorController(Node):
    """Answers each state with the ILC's command message (same stamp), nothing else."""

    def __init__(self):
        super().__init__("pam_floor_controller")
        self.pub = self.create_publisher(JointState, contract.VALVE_COMMAND, contract.LOOP_QOS)
        raw = _codec(self)
        self.cmd = contract.PeriodCdr.valve_command() if raw else contract.PeriodMessage.valve_command()
        self.decode = contract.joint_state_from_cdr if raw else contract.joint_state_from
        self.create_subscription(JointState, contract.JOINT_STATE, self.on_state, contract.LOOP_QOS, raw=raw)
        apply_realtime_priority(self, self.declare_parameter("realtime_priority", 0).value)

    def on_state(self, msg):
        stamp, _, _ = self.decode(msg)
        contract.publish(self, self.pub, self.cmd.fill(stamp, 2.5, 2.5))


def plant_main(args=None) -> int:
    return run_node(FloorPlant, args)        # the nodes' own main(): the same executor and spin


def controller_main(args=None) -> int:
    return run_node(FloorController, args)


def run_floor(rate_hz: float = 1000.0, duration_s: float = 10.0, priority: int = 0, placement: str = "spread",
              env: dict | None = None, log_dir: str | None = None, timeout_s: float | None = None,
              codec: str = "cdr") -> dict:
    """Both floor processes on a ROS domain of their own; their figures plus the CPU of each
    (fraction of a core over the run) and in all per simulated second."""
    import tempfile

    from pam_bringup.processes import loop_priorities, placement_cpus
    from pam_ros.isolation import claim_domain, isolated_env

    log_dir = log_dir or tempfile.mkdtemp(prefix="pam_floor_")
    os.makedirs(log_dir, exist_ok=True)
    out = os.path.join(log_dir, "floor.json")
    claim = None
    if env is None:
        claim = claim_domain()
        env = isolated_env(claim.domain_id, dict(os.environ))
    cpus = placement_cpus(placement)
    procs = []
    try:
        rt = loop_priorities(priority)     # the stack's two priorities: the plant one above the controller
        ctrl = NodeProcess("pam_bringup", "pam_floor_controller",
                           ros_args(params={"realtime_priority": rt["ilc_node"], "codec": codec}),
                           env=env, log_path=os.path.join(log_dir, "floor_controller.log"), cpus=cpus["ilc_node"])
        procs.append(ctrl)
        plant = NodeProcess("pam_bringup", "pam_floor_plant",
                            ros_args(params={"rate_hz": float(rate_hz), "duration_s": float(duration_s), "out": out,
                                             "realtime_priority": rt["plant_node"], "codec": codec}),
                            env=env, log_path=os.path.join(log_dir, "floor_plant.log"), cpus=cpus["plant_node"])
        procs.append(plant)
        deadline = time.monotonic() + (timeout_s or duration_s * 3 + 60.0)

        def wait_for(path):
            while not os.path.exists(path) and plant.alive() and time.monotonic() < deadline:
                time.sleep(0.01)
            if not os.path.exists(path):
                raise RuntimeError(f"floor loop: no {os.path.basename(path)}: {plant.log_text()[-400:]}")

        wait_for(out + ".started")
        c0, t0 = ctrl.cpu_seconds(), time.monotonic()
        wait_for(out)
        controller_cpu, wall = ctrl.cpu_seconds() - c0, time.monotonic() - t0
        time.sleep(0.05)
        fig = json.loads(open(out).read())
    finally:
        stop_all(procs)
        if claim is not None:
            claim.release()
    fig["cpu"] = {"plant": fig["plant_cpu_s"] / duration_s, "controller": controller_cpu / wall}
    fig["cpu_s_per_sim_s"] = fig["plant_cpu_s"] / duration_s + controller_cpu / wall
    fig["placement"] = placement
    fig["priority"] = priority
    return fig
