"""/diagnostics of the PAM nodes: diagnostic_msgs/DiagnosticArray at about 1 Hz, OK/WARN/ERROR by
thresholds that are node parameters (as ros2_control's controller manager names them:
``diagnostics.threshold.<key>.warn`` / ``.error``).

A node builds one :class:`NodeDiagnostics` with a ``collect()`` method returning what it
already counts; a timer on the steady clock (wall time even under ``use_sim_time``) says when a
status is due, so nothing runs on the 1 kHz path but :meth:`pam_core.loop_stats.LoopStats.tick`.
A loop node calls :attr:`NodeDiagnostics.loop_slot` right after each period's output, and a due
status is built and published there, one step a period (its collect() may be a generator that
yields between its own steps: the loop window first), where the loop has the most time to spare
(pam_core.loop_slot); a node that never calls it publishes from the timer, whole.

What ``collect()`` returns (a :class:`Report`):
* ``values``: key -> number or text, published as they are; ``None`` = not applicable now
  (published as ``n/a`` and never judged);
* ``counters``: key -> a count since the node started; published as ``<key>_total`` and
  ``<key>_window`` (the increase since the previous publication), thresholds apply to the latter;
* ``problems``: (level, text) the node judges itself (e.g. a trial that diverged).

Adding a value is one entry in the node's ``collect()``; judging it is one :class:`Threshold`.
The status goes out as the serialized DiagnosticArray (:func:`array_bytes`, written by
pam_contract.cdr: the timer shares the loop's thread, and no rclpy message object is built or
serialized for it); every reader sees the DiagnosticArray that :func:`array_msg` of
:meth:`Status.msg` builds. Documented in docs/observability.md ("Diagnostics").
"""
from __future__ import annotations

import inspect
import math
import time
from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from pam_contract import cdr, contract
from pam_core.loop_slot import LoopSlot
from pam_core.params import ParamSpec
from pam_ros.params import ParameterTable

DIAGNOSTICS = "/diagnostics"       # the standard, absolute topic (diagnostic_aggregator, rqt_robot_monitor)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}
NOT_APPLICABLE = "n/a"


@dataclass(frozen=True)
class Threshold:
    """WARN when the value reaches ``warn``, ERROR when it reaches ``error`` (``below=True``:
    when it falls to them, e.g. a margin).  Its parameters: ``diagnostics.threshold.<key>.warn``
    and ``.error``."""
    key: str
    warn: float
    error: float
    description: str
    below: bool = False
    low: float = 0.0
    high: float = 1e9

    def param_names(self):
        return f"diagnostics.threshold.{self.key}.warn", f"diagnostics.threshold.{self.key}.error"

    def params(self):
        w, e = self.param_names()
        side = "at or below" if self.below else "at or above"
        return (ParamSpec(w, float(self.warn), f"/diagnostics WARN when {self.key} ({self.description}) is {side} this",
                          self.low, self.high),
                ParamSpec(e, float(self.error), f"/diagnostics ERROR when {self.key} ({self.description}) is {side} this",
                          self.low, self.high))


def level_of(value, warn: float, error: float, below: bool = False) -> int:
    """OK / WARN / ERROR of one value; a value that is not a finite number is not judged (OK)."""
    if value is None or isinstance(value, (str, bool)):
        return OK
    v = float(value)
    if not math.isfinite(v):
        return OK
    if below:
        return ERROR if v <= error else WARN if v <= warn else OK
    return ERROR if v >= error else WARN if v >= warn else OK


def judge(values: dict, limits: dict, problems=()) -> tuple[int, str]:
    """(level, message): the worst level over the thresholds ``limits`` (key -> (warn, error,
    below)) and the node's own ``problems``; the message names every value that is not OK."""
    level, why = OK, []
    for key, (warn, error, below) in limits.items():
        lv = level_of(values.get(key), warn, error, below)
        if lv != OK:
            bound = error if lv == ERROR else warn
            why.append(f"{key}={_text(values[key])} {'<=' if below else '>='} {bound:g} ({LEVEL_NAMES[lv]})")
            level = max(level, lv)
    for lv, text in problems:
        why.append(f"{text} ({LEVEL_NAMES[lv]})")
        level = max(level, lv)
    return level, "; ".join(why) if why else "ok"


def _text(value) -> str:
    if value is None:
        return NOT_APPLICABLE
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def status_msg(name: str, hardware_id: str, level: int, message: str, values: dict) -> DiagnosticStatus:
    return DiagnosticStatus(level=bytes([level]), name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=k, value=_text(v)) for k, v in values.items()])


def array_msg(stamp_ns: int, statuses) -> DiagnosticArray:
    msg = DiagnosticArray(status=list(statuses))
    msg.header.stamp = contract.to_time(stamp_ns)
    return msg


@dataclass(frozen=True)
class Status:
    """One status as it goes out: its level, name, message, hardware_id and values (key -> the
    text published, in order)."""
    level: int
    name: str
    message: str
    hardware_id: str
    values: dict

    @classmethod
    def of(cls, name: str, hardware_id: str, level: int, message: str, values: dict) -> Status:
        """The status :func:`status_msg` builds of the same arguments."""
        return cls(int(level), name, message, hardware_id, {k: _text(v) for k, v in values.items()})

    def msg(self) -> DiagnosticStatus:
        return status_msg(self.name, self.hardware_id, self.level, self.message, self.values)


def array_bytes(stamp_ns: int, statuses) -> bytes:
    """The serialized DiagnosticArray of ``statuses`` (:class:`Status`): what rclpy makes of
    ``array_msg(stamp_ns, [s.msg() for s in statuses])``, without building it."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return cdr.write_diagnostic_array(sec, nanosec, "", [(s.level, s.name, s.message, s.hardware_id, s.values.items())
                                                         for s in statuses])


def level_value(status: DiagnosticStatus) -> int:
    """The level as an int (rclpy gives the byte field as bytes)."""
    lv = status.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


def status_values(status: DiagnosticStatus) -> dict:
    """{key: value text} of a status (for readers and tests)."""
    return {kv.key: kv.value for kv in status.values}


@dataclass
class Report:
    values: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)
    problems: list = field(default_factory=list)


def loop_values(window, nominal_hz: float | None) -> dict:
    """The published loop keys of a :class:`pam_core.loop_stats.LoopWindow`; ``nominal_hz``
    None (lockstep: no wall-clock rate to hold) leaves the rate error, jitter and overruns
    unjudged (n/a)."""
    realtime = nominal_hz is not None
    rate_err = (abs(window.rate_hz - nominal_hz) / nominal_hz * 100.0
                if realtime and window.iterations > 1 else None)
    return {"loop_rate_hz": window.rate_hz, "rate_error_pct": rate_err,
            "period_mean_ms": window.period_mean_ms, "period_max_ms": window.period_max_ms,
            "jitter_p99_ms": window.jitter_p99_ms if realtime else None,
            "overruns": window.overruns if realtime else None,
            "overruns_total": window.overruns_total if realtime else None,
            "loop_iterations": window.iterations, "loop_iterations_total": window.iterations_total}


# thresholds every loop has (judged in realtime only, see loop_values)
LOOP_THRESHOLDS = (
    Threshold("rate_error_pct", 5.0, 20.0, "|loop rate - rate_hz| / rate_hz in %, over the window", high=1e6),
    Threshold("jitter_p99_ms", 0.5, 2.0, "99th percentile of |period - dt| over the window, ms"),
    Threshold("overruns", 5, 50, "periods longer than 1.5 dt in the window"),
    Threshold("bad_messages_window", 1, 100, "messages refused in the window"),
)


class NodeDiagnostics:
    """Publishes ``collect()`` as one DiagnosticStatus named ``"<node>: <task>"`` every
    ``diagnostics.period_s`` (steady clock), levels by ``thresholds`` (node parameters)."""

    def __init__(self, node, task: str, collect, thresholds=(), hardware_id: str = contract.JOINT_NAME,
                 period_s: float = 1.0):
        self.node, self.collect, self.hardware_id = node, collect, hardware_id
        self.name = f"{node.get_name()}: {task}"
        self.thresholds = {t.key: t for t in thresholds}
        self._limit_names = {t.key: (*t.param_names(), t.below) for t in self.thresholds.values()}
        specs = [ParamSpec("diagnostics.period_s", float(period_s), "period of the /diagnostics status (s)", 0.05, 60.0)]
        for t in self.thresholds.values():
            specs += t.params()
        self.params = ParameterTable(node, specs, on_change=self._on_change, cross_check=self._cross_check)
        self._previous = {}
        self.published = 0
        self._last = None
        self.cost_ms = float("nan")
        self.pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS, DIAGNOSTICS_QOS)
        # due by the timer, run at the loop's quiet moment when the node has a loop that calls
        # loop_slot() once a period (pam_core.loop_slot), at once otherwise
        self._slot = LoopSlot(self.steps)
        self.loop_slot = self._slot.slot
        self.timer = node.create_timer(self.params["diagnostics.period_s"], self._slot.due,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _cross_check(self, values: dict) -> None:
        for t in self.thresholds.values():
            w, e = (values.get(n) for n in t.param_names())
            if w is None or e is None:
                continue
            if (t.below and e > w) or (not t.below and e < w):
                raise ValueError(f"{t.param_names()[1]}={e} must be {'at or below' if t.below else 'at or above'} "
                                 f"{t.param_names()[0]}={w}")

    def _on_change(self, changed: dict) -> None:
        if "diagnostics.period_s" in changed:
            self.timer.timer_period_ns = int(changed["diagnostics.period_s"] * 1e9)

    def limits(self) -> dict:
        v = self.params.values
        return {key: (v[warn], v[error], below) for key, (warn, error, below) in self._limit_names.items()}

    @property
    def last(self) -> DiagnosticStatus | None:
        """The status of the last :meth:`publish` (None before the first) as its readers get it."""
        return None if self._last is None else self._last.msg()

    def _status_of(self, report) -> Status:
        """The status of collect()'s Report: counters' windows, the judgement, the previous cost."""
        values = dict(report.values)
        for key, total in report.counters.items():
            values[f"{key}_total"] = int(total)
            values[f"{key}_window"] = int(total) - self._previous.get(key, 0)
            self._previous[key] = int(total)
        level, message = judge(values, self.limits(), report.problems)
        values["diagnostics_ms"] = self.cost_ms       # what the previous status took (it shares the loop's thread)
        return Status.of(self.name, self.hardware_id, level, message, values)

    def steps(self):
        """One status built and published in steps (a generator; the loop's slots run one each):
        collect() (itself in steps when it is a generator: a loop node's window first), then the
        status, then its bytes and the publish.  ``cost_ms``: the steps' own time, summed."""
        spent, t = 0.0, time.perf_counter()
        collected = self.collect()
        if inspect.isgenerator(collected):
            while True:
                try:
                    next(collected)
                except StopIteration as done:
                    report = done.value
                    break
                spent += time.perf_counter() - t
                yield
                t = time.perf_counter()
        else:
            report = collected
        status = self._status_of(report)
        spent += time.perf_counter() - t
        yield
        t = time.perf_counter()
        data = array_bytes(self.node.get_clock().now().nanoseconds, [status])
        self.cost_ms = (spent + time.perf_counter() - t) * 1e3
        self._last = status
        if contract.publish(self.node, self.pub, data):
            self.published += 1

    def publish(self) -> None:
        """One status now, whole."""
        for _ in self.steps():
            pass


def refused_counts(by_kind: dict) -> tuple[dict, dict]:
    """(values, counters) of a node's refused-message counts by kind (``{kind: count}``):
    ``bad_messages.<kind>`` each, and the counter ``bad_messages`` (their sum)."""
    return ({f"bad_messages.{kind}": int(n) for kind, n in sorted(by_kind.items())},
            {"bad_messages": int(sum(by_kind.values()))})
