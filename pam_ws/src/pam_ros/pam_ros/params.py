"""Declared, validated ROS parameters for the PAM nodes, and the nodes' common main().

A node describes its parameters as a table of :class:`Param` (= pam_core.params.ParamSpec,
the entry the controllers' tables use).  :class:`ParameterTable`
declares each with a descriptor (description, range, read-only), validates every value at
start and at runtime in an on-set callback, and refuses a bad one with a reason: at start
the node does not come up (the process exits with status 2 and the reason), at runtime the
``set_parameters`` answer is ``successful=False`` with the reason.
"""
from __future__ import annotations

import gc
import signal
import sys

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult

from pam_core.actuation import ValveLimits
from pam_core.params import ParamSpec


Param = ParamSpec   # the same table entry the controllers use; read_only marks a fixed ROS parameter


def descriptor(spec, read_only: bool = False) -> ParameterDescriptor:
    d = ParameterDescriptor(name=spec.name, description=spec.description, read_only=read_only)
    default = spec.default
    if getattr(spec, "choices", ()):
        d.additional_constraints = f"one of {list(spec.choices)}"
    elif isinstance(default, bool) or isinstance(default, str):
        pass
    elif isinstance(default, int):
        if spec.low is not None and spec.high is not None:
            d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    elif spec.low is not None and spec.high is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high),
                                                     step=0.0)]
    elif spec.low is not None or spec.high is not None:
        d.additional_constraints = f"range [{spec.low}, {spec.high}]"
    return d


class ParameterTable:
    """The node's parameters: declared once, validated on every set, current values in ``values``.

    ``on_change(changed: dict)`` is called after a runtime set that passed validation; it may
    raise ValueError to refuse the set as a whole (e.g. a combination that does not hold)."""

    def __init__(self, node, specs, read_only=(), on_change=None, cross_check=None):
        self.node = node
        self.specs = {s.name: s for s in specs}
        self.read_only = set(read_only)
        self.on_change = on_change
        self.cross_check = cross_check
        self.values = {}
        self._declaring = True
        node.add_on_set_parameters_callback(self._on_set)
        for s in self.specs.values():
            p = node.declare_parameter(s.name, s.default, descriptor(s, s.name in self.read_only
                                                                     or getattr(s, "read_only", False)))
            self.values[s.name] = s.check(p.value)
        if cross_check is not None:
            cross_check(dict(self.values))
        self._declaring = False

    def __getitem__(self, name):
        return self.values[name]

    def _on_set(self, params) -> SetParametersResult:
        changed = {}
        for p in params:
            spec = self.specs.get(p.name)
            if spec is None:
                continue    # use_sim_time and other rclpy-owned parameters
            try:
                changed[p.name] = spec.check(p.value)
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        if not changed:
            return SetParametersResult(successful=True)
        try:
            if self.cross_check is not None and not self._declaring:
                self.cross_check({**self.values, **changed})
            if not self._declaring and self.on_change is not None:
                self.on_change(changed)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.values.update(changed)
        return SetParametersResult(successful=True)


def run_node(node_cls, args=None) -> int:
    """main() of every PAM node: build, spin on the EventsExecutor (always with a timeout,
    platform notes), stop on Ctrl-C or SIGTERM, destroy, shut down.  A node whose parameters
    are refused at start exits with status 2 and the reason on stderr."""
    import rclpy
    from rclpy.exceptions import InvalidParameterValueException
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor

    from rclpy.signals import SignalHandlerOptions

    # SIGINT/SIGTERM only ask the loop to stop (rclpy's own handler would shut the context down
    # first, and then no node could send its last, safe message): the loop ends within one
    # spin timeout, ``node.shutdown()`` runs while the context is still valid (the ILC node
    # publishes the preload command there, docs/safety.md), then the node is destroyed.
    stop_requests = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop_requests.append(signum))
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = 0
    try:
        node = node_cls()
        gc.collect()
        gc.freeze()        # what exists now is never scanned again: shorter collector pauses in the loop
        executor = EventsExecutor()
        executor.add_node(node)
        while rclpy.ok() and not stop_requests:
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (InvalidParameterValueException, ValueError) as exc:
        print(f"{node_cls.__name__}: refused: {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            if hasattr(node, "shutdown"):
                node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


REALTIME_PRIORITY = Param("realtime_priority", 0,
                          "SCHED_FIFO priority of every thread of this process (1-98), 0 = normal scheduling; "
                          "what a rig uses to keep the 1 kHz loop on a loaded machine (needs CAP_SYS_NICE)",
                          0, 98, read_only=True)


# the valve range of the hardware contract, declared the same by every node that drives valves
VALVE_RANGE = (
    Param("valve_v_min", ValveLimits.v_min, "lowest voltage a valve is given (V); commands are clipped",
          -1e3, 1e3),
    Param("valve_v_max", ValveLimits.v_max, "highest voltage a valve is given (V); commands are clipped",
          -1e3, 1e3),
)


def apply_realtime_priority(node, priority: int) -> bool:
    """Put every thread of this process (executor, DDS receive threads) under SCHED_FIFO."""
    import os

    if priority <= 0:
        return False
    try:
        for tid in os.listdir("/proc/self/task"):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        node.get_logger().warning(f"realtime_priority={priority} not applied: {exc}")
        return False
    node.get_logger().info(f"SCHED_FIFO priority {priority} on every thread")
    return True
