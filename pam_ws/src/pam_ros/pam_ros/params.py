"""Declared, validated ROS parameters for the PAM nodes, and the nodes' common main().

A node describes its parameters as a table of :class:`pam_core.params.ParamSpec` (the entry the
controllers' tables and the configuration sections of pam_core.sections use).  :class:`ParameterTable`
declares each with a descriptor (description, range, read-only), validates every value at
start and at runtime in an on-set callback, and refuses a bad one with a reason: at start
the node does not come up (the process exits with status 2 and the reason), at runtime the
``set_parameters`` answer is ``successful=False`` with the reason.  A parameter given on the
command line (``-p name:=value``) or in a params file that the node does not declare is refused
with the closest declared name (a typo is never ignored); an integer given for a float
parameter (``-p rate_hz:=1000``) is taken as that float.
"""
from __future__ import annotations

import difflib
import gc
import signal
import sys

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult

from pam_core.params import ParamSpec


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


# given to every node by rclpy or the ROS tooling, never declared by a PAM table
_FOREIGN_PREFIXES = ("qos_overrides.",)
# declared by a table made after the node's own (pam_ros.diagnostics): checked once the node is up
_LATER_PREFIXES = ("diagnostics.",)


def undeclared_overrides(node, candidates=None) -> list[str]:
    """One line per parameter given to ``node`` (command line, params file) that it has not
    declared, with the closest declared name (or of ``candidates`` when given)."""
    declared = set(node._parameters)
    names = sorted(declared | set(candidates or ()))
    lines = []
    for name in sorted(node._parameter_overrides):
        if name in declared or name in (candidates or ()) or name.startswith(_FOREIGN_PREFIXES):
            continue
        if candidates and name.startswith(_LATER_PREFIXES):
            continue
        close = difflib.get_close_matches(name, list(candidates) if candidates else names, n=1, cutoff=0.6)
        if candidates and not close:
            continue        # not a typo of this table's names: left to the check after start
        hint = f"did you mean {close[0]!r}?" if close else f"known: {', '.join(names)}"
        lines.append(f"unknown parameter {name!r} ({hint})")
    return lines


def refuse_undeclared(node, candidates=None) -> None:
    lines = undeclared_overrides(node, candidates)
    if lines:
        raise ValueError("; ".join(lines))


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
        refuse_undeclared(node, candidates=self.specs)      # a typo of one of these names, now
        self._coerce_overrides()
        for s in self.specs.values():
            p = node.declare_parameter(s.name, s.default, descriptor(s, s.name in self.read_only
                                                                     or getattr(s, "read_only", False)))
            self.values[s.name] = s.check(p.value)
        if cross_check is not None:
            cross_check(dict(self.values))
        self._declaring = False

    def __getitem__(self, name):
        return self.values[name]

    def _coerce_overrides(self) -> None:
        """Check each given value against its entry before rclpy sees it: a value of the wrong
        kind is refused with the entry's reason (one line), an integer for a float entry
        becomes that float (rclpy itself would refuse ``rate_hz:=1000`` by type)."""
        from rclpy.parameter import Parameter

        overrides = self.node._parameter_overrides
        for name, spec in self.specs.items():
            given = overrides.get(name)
            if given is None:
                continue
            value = spec.check(given.value)
            if not isinstance(spec.default, (bool, str, int)) and not spec.choices:
                value = float(value)
            overrides[name] = Parameter(name, value=value)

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
    are refused at start exits with status 2 and the reason on stderr; a node that ends by itself
    (``node.done``) exits with its ``exit_code`` (0 when it has none)."""
    import rclpy
    from rclpy.exceptions import InvalidParameterValueException
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future

    from rclpy.signals import SignalHandlerOptions

    # SIGINT/SIGTERM only ask the loop to stop (rclpy's own handler would shut the context down
    # first, and then no node could send its last, safe message): the loop ends within one
    # spin timeout, ``node.shutdown()`` runs while the context is still valid (the ILC node
    # publishes the preload command there, docs/safety.md), then the node is destroyed.
    stop_requests = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop_requests.append(signum))
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.exceptions import InvalidParameterTypeException

    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as exc:         # e.g. a params file that is not valid YAML
        print(f"{node_cls.__name__}: refused: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
        return 2
    node = None
    code = 0
    try:
        node = node_cls()
        refuse_undeclared(node)
        gc.collect()
        gc.freeze()        # what exists now is never scanned again: shorter collector pauses in the loop
        executor = EventsExecutor()
        executor.add_node(node)
        # spin 0.1 s at a time in C++ (a future that never completes, with a timeout: the
        # EventsExecutor runs no callbacks without one), not one event per Python iteration, which
        # costs more CPU per period (measured: docs/results-log.md)
        never = Future()
        while rclpy.ok() and not stop_requests and not getattr(node, "done", False):   # done: a node that ends by itself
            executor.spin_until_future_complete(never, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (InvalidParameterValueException, InvalidParameterTypeException, ValueError) as exc:
        print(f"{node_cls.__name__}: refused: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            if hasattr(node, "shutdown"):
                node.shutdown()
            code = code or getattr(node, "exit_code", 0)     # a node that ended itself says with what
            node.destroy_node()
        rclpy.try_shutdown()
    return code


REALTIME_PRIORITY = ParamSpec("realtime_priority", 0,
                              "SCHED_FIFO priority of every thread of this process (1-98), 0 = normal scheduling; "
                              "what a rig uses to keep the 1 kHz loop on a loaded machine (needs CAP_SYS_NICE)",
                              0, 98, read_only=True)


def node_log(node):
    """``log(level, text)`` over the node's logger, level "info" | "warning" | "error": the log of
    the ROS-free objects (pam_core.refusals.RefusalLog, PlantSide, the controller side, the
    trial lifecycle) in a node."""
    logger = node.get_logger()

    def log(level: str, text: str) -> None:
        # one call site per severity: rclpy refuses a call site whose severity changes
        if level == "error":
            logger.error(text)
        elif level == "warning":
            logger.warning(text)
        else:
            logger.info(text)
    return log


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
