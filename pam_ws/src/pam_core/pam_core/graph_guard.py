"""The graph guard, ROS-free: does the ROS graph hold the one stack the trials expect, and nobody
else on the loop?

The rule (docs/safety.md, "The graph guard"):

* **at a trial reset** (:func:`refusal`): each loop topic (``LOOP_TOPICS``) has exactly one
  publisher, from the node the stack expects there (:func:`expected`: the plant for
  pam/joint_state, the ILC for pam/valve_command, the reference node for pam/reference and
  pam/trial/status), and each trial service (``SERVICES``) exactly one server, from its node;
  otherwise the one line names every topic or service that is not so and the nodes found on it.
* **during a trial** (:func:`appeared`): a publisher on a loop topic whose endpoint gid was not in
  the graph at the trial's reset is named (the trial is then aborted by its lifecycle), as UNNAMED
  while the graph knows its endpoint and not yet its node (the abort does not wait for the name).  A
  publisher that goes away is not news here (a dead plant or controller ends the trial by its own
  watchdogs), and one that drops out of discovery and comes back has the gid it had.
* **how often during a trial** (:class:`FullViewSchedule`): each check (``CHECK_PERIOD_S``, 10 Hz)
  reads the publisher counts of the loop topics; the full view (gids, node names) is read at once
  when a count differs from the last full view's, and otherwise at least every ``GUARD_FULL_VIEW_S``
  (a publisher that left and another that appeared between two checks keep the count: the bounded
  full view names the newcomer within that time).
* **before an experiment starts** (:func:`stack_found`): any node publishing or serving a pam/
  name, or named as one of the stack's nodes, is a stack already on the domain.

What the graph holds is a :class:`GraphView` (pam_ros.graph reads it off an rclpy node).  Node
names are fully qualified (``/plant_node``, ``/rig/driver``: :func:`full_name`); names from the
graph are shown through :func:`shown` (a participant that is no ROS node can announce any text).
A server has no gid in rclpy's graph API: a service's servers are the nodes offering it, one entry
per node of that name in the graph (two processes both named /plant_node count twice).
"""
from __future__ import annotations

from dataclasses import dataclass, field

# the contract's names (pam_contract.contract, which needs rclpy; tests/test_graph_guard.py checks they agree)
JOINT_STATE = "pam/joint_state"
VALVE_COMMAND = "pam/valve_command"
REFERENCE = "pam/reference"
TRIAL_STATUS = "pam/trial/status"
PLANT_RESET = "pam/plant/reset"
TRIAL_RESET = "pam/trial/reset"
PLANT_LOOP = "pam/plant/loop"

LOOP_TOPICS = (JOINT_STATE, VALVE_COMMAND, REFERENCE, TRIAL_STATUS)
SERVICES = (PLANT_RESET, TRIAL_RESET)
STACK_NODES = ("plant_node", "reference_node", "ilc_node")
PAM_PREFIX = "/pam/"
# what a rig's driver publishes and serves (pam_experiment --plant external: the plant side is on the domain)
PLANT_SIDE_TOPICS = ("/" + JOINT_STATE, "/" + PLANT_LOOP)
PLANT_SIDE_SERVICES = ("/" + PLANT_RESET,)
NAME_CHARS = 80
APPEARED = "a new publisher during the trial"      # how appeared()'s line begins
REFUSED = "graph not as expected"                  # how refusal()'s line begins
# an endpoint discovered before its node's name (rmw announces names apart, a few ms later), or one of a
# DDS participant that is no ROS node: rmw's markers, and how the guard names it
RMW_UNKNOWN_NAME, RMW_UNKNOWN_NAMESPACE = "_NODE_NAME_UNKNOWN_", "_NODE_NAMESPACE_UNKNOWN_"
UNNAMED = "<a participant without a node name>"
CHECK_PERIOD_S = 0.1        # the reference node's check of the graph while a trial runs (10 Hz)
GUARD_FULL_VIEW_S = 1.0     # the longest the full view waits while the loop topics' counts stay the same


def full_name(namespace: str, name: str) -> str:
    """The fully qualified node name: ``/plant_node`` in the root namespace, ``/ns/plant_node``;
    UNNAMED for an endpoint whose node the graph does not know (yet)."""
    if name == RMW_UNKNOWN_NAME or namespace == RMW_UNKNOWN_NAMESPACE:
        return UNNAMED
    ns = (namespace or "/").rstrip("/")
    return f"{ns}/{name}"


def shown(name) -> str:
    """A name from the graph as text for one line: printable, at most NAME_CHARS characters."""
    text = "".join(c if c.isprintable() else "?" for c in str(name))
    return text if len(text) <= NAME_CHARS else text[:NAME_CHARS - 3] + "..."


@dataclass(frozen=True)
class Publisher:
    """One publisher endpoint: its node's full name and its gid (any hashable, e.g. hex text)."""
    node: str
    gid: object


@dataclass(frozen=True)
class GraphView:
    """What the graph holds: ``publishers`` topic -> the Publishers on it, ``servers`` service ->
    the nodes serving it (topic and service names as the stack names them: ``pam/joint_state``)."""
    publishers: dict = field(default_factory=dict)
    servers: dict = field(default_factory=dict)

    def gids(self, topic: str) -> frozenset:
        return frozenset(p.gid for p in self.publishers.get(topic, ()))


def publisher_counts(view: GraphView, topics=LOOP_TOPICS) -> dict:
    """topic -> how many publishers ``view`` holds on it, for each of ``topics``."""
    return {topic: len(view.publishers.get(topic, ())) for topic in topics}


class FullViewSchedule:
    """When the check while a trial runs reads the full view (:class:`GraphView`: gids and node
    names) rather than the loop topics' publisher counts alone.  A publisher that appears raises its
    topic's count unless another left between the same two checks, so the full view is due at once
    when any count differs from the last full view's (a publisher gone, too: the next one to appear
    then raises the count again), and otherwise on the check nearest ``bound_s`` after the last full
    view (due from half a check period before it): a swap with equal counts is named within
    ``bound_s`` on a timer that keeps its period.  Times are monotonic seconds; a time before the
    last full view's makes it due; before any full view it is due."""

    def __init__(self, bound_s: float = GUARD_FULL_VIEW_S, period_s: float = CHECK_PERIOD_S, topics=LOOP_TOPICS):
        if not 0.0 < period_s <= bound_s:
            raise ValueError(f"the check period {period_s} s must be > 0 and at most the bound {bound_s} s")
        self.bound_s, self.period_s, self.topics = float(bound_s), float(period_s), tuple(topics)
        self._counts = None         # publisher_counts of the last full view
        self._at = None             # and its time

    def viewed(self, view: GraphView, now_s: float) -> None:
        """The full view ``view`` was read at ``now_s``."""
        self._counts, self._at = publisher_counts(view, self.topics), float(now_s)

    def due(self, counts: dict, now_s: float) -> bool:
        """Whether the full view is due now, given the loop topics' publisher counts ``counts``
        (topic -> count) read at ``now_s``."""
        if self._at is None or {t: counts.get(t) for t in self.topics} != self._counts:
            return True
        return not 0.0 <= float(now_s) - self._at < self.bound_s - self.period_s / 2


@dataclass(frozen=True)
class Expected:
    """The stack's graph: ``publishers`` topic -> the node that must be its one publisher,
    ``servers`` service -> the node that must be its one server."""
    publishers: dict
    servers: dict


def expected(plant: str = "/plant_node", ilc: str = "/ilc_node", reference: str = "/reference_node") -> Expected:
    """The stack's graph with these node names (full names; a rig's driver may have its own)."""
    return Expected({JOINT_STATE: plant, VALVE_COMMAND: ilc, REFERENCE: reference, TRIAL_STATUS: reference},
                    {PLANT_RESET: plant, TRIAL_RESET: reference})


def _nodes(names) -> str:
    return ", ".join(shown(n) for n in names)


def _what_is_wrong(kind: str, found: list, node: str) -> str | None:
    """None when ``found`` (node names) is exactly [node]; else what is there instead (sorted)."""
    found = sorted(found)
    if found == [node]:
        return None
    if not found:                   # (as a service not there yet: a caller waiting for discovery asks again)
        return f"no {kind}: {shown(node)} is not available"
    plural = "" if len(found) == 1 else "s"
    return f"{len(found)} {kind}{plural} ({_nodes(found)}), expected one from {shown(node)}"


def refusal(view: GraphView, want: Expected) -> str | None:
    """None while the graph is the stack's; else one line naming every loop topic and service that
    has not exactly its one expected publisher / server, with the nodes found there."""
    problems = []
    for topic, node in want.publishers.items():
        wrong = _what_is_wrong("publisher", [p.node for p in view.publishers.get(topic, ())], node)
        if wrong is not None:
            problems.append(f"{topic} has {wrong}")
    for service, node in want.servers.items():
        wrong = _what_is_wrong("server", list(view.servers.get(service, ())), node)
        if wrong is not None:
            problems.append(f"{service} has {wrong}")
    return f"{REFUSED}: " + "; ".join(problems) if problems else None


def appeared(start: GraphView, now: GraphView, topics=LOOP_TOPICS) -> str | None:
    """None while every publisher on ``topics`` in ``now`` was there at ``start`` (by gid); else
    one line naming the new ones, topic by topic, and who publishes there now."""
    news = []
    for topic in topics:
        before = start.gids(topic)
        new = sorted(p.node for p in now.publishers.get(topic, ()) if p.gid not in before)
        if new:
            every = sorted(p.node for p in now.publishers.get(topic, ()))
            news.append(f"{topic} from {_nodes(new)} (publishers now: {_nodes(every)})")
    return f"{APPEARED}: " + "; ".join(news) if news else None


def stack_found(nodes, publishers: dict, servers: dict, plant_side: bool = False) -> str | None:
    """What of a pam stack a domain already holds, as one line, or None.  ``nodes``: the full
    names of the domain's nodes; ``publishers`` / ``servers``: fully qualified topic / service name
    -> the nodes publishing / serving it (any names: only ``/pam/...`` ones count).
    ``plant_side``: the plant is a rig's driver expected on the domain, so its topics and service
    (``PLANT_SIDE_TOPICS``, ``PLANT_SIDE_SERVICES``, one publisher of the joint state) and any
    node name but reference_node's and ilc_node's are allowed."""
    found = {}
    for table, what, allowed in ((publishers, "publishes", PLANT_SIDE_TOPICS), (servers, "serves", PLANT_SIDE_SERVICES)):
        for topic, by in sorted(table.items()):
            if not topic.startswith(PAM_PREFIX):
                continue
            if plant_side and topic in allowed and (topic != "/" + JOINT_STATE or len(by) <= 1):
                continue
            for node in by:
                found.setdefault(node, []).append(f"{what} {shown(topic)}")
    stack_names = STACK_NODES[1:] if plant_side else STACK_NODES
    for node in nodes:
        if node.rsplit("/", 1)[-1] in stack_names:
            found.setdefault(node, []).append("a node name of the stack")
    if not found:
        return None
    return "; ".join(f"{shown(node)} ({', '.join(dict.fromkeys(what))})" for node, what in sorted(found.items()))
