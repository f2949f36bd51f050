"""The ROS graph as the graph guard reads it (pam_core.graph_guard): rclpy's graph queries on
one node, no spinning needed (the middleware's discovery fills the graph in its own thread).

:func:`view` is what the reference node checks at a trial reset; :class:`LoopGraph` what it reads
while a trial runs, on its 10 Hz timer (the loop topics' publisher counts, and their full view when
pam_core.graph_guard.FullViewSchedule says it is due); :func:`survey` is what pam_experiment reads
off a domain before it starts any node.
"""
from __future__ import annotations

import time

from pam_core import graph_guard
from pam_core.graph_guard import GraphView, Publisher, full_name

# a survey's wait for discovery (s): a joining participant announces itself at once and the others
# answer it directly; with the loopback profile's 0.5 s announcements two of them fit in the wait
SURVEY_S = 1.0


def _nodes(node) -> list:
    """(name, namespace) of every node in the graph, one entry per node (duplicated names twice)."""
    return list(node.get_node_names_and_namespaces())


def _services_by_node(node, nodes) -> list:
    """[(full node name, [fully qualified service names])]; a node gone meanwhile offers none."""
    out = []
    for name, ns in nodes:
        try:
            names = [s for s, _ in node.get_service_names_and_types_by_node(name, ns)]
        except Exception:          # rclpy's NodeNameNonExistentError: it left between the two queries
            names = []
        out.append((full_name(ns, name), names))
    return out


def _publishers(node, names: dict) -> dict:
    """topic -> the Publishers on it; ``names``: topic -> the resolved name rclpy is asked for."""
    return {topic: tuple(Publisher(full_name(i.node_namespace, i.node_name), bytes(i.endpoint_gid).hex())
                         for i in node.get_publishers_info_by_topic(name))
            for topic, name in names.items()}


def view(node, topics=graph_guard.LOOP_TOPICS, services=graph_guard.SERVICES) -> GraphView:
    """The publishers of ``topics`` and the servers of ``services`` (the stack's relative names,
    resolved in ``node``'s namespace as the stack's own nodes resolve them).  ``services=()``:
    the publishers alone, without asking every node of the graph for its services."""
    publishers = _publishers(node, {topic: node.resolve_topic_name(topic) for topic in topics})
    resolved = {node.resolve_service_name(s): s for s in services}
    servers = {s: [] for s in services}
    for who, offered in _services_by_node(node, _nodes(node)) if services else ():
        for name in offered:
            if name in resolved:
                servers[resolved[name]].append(who)
    return GraphView(publishers, {s: tuple(by) for s, by in servers.items()})


class LoopGraph:
    """The publishers of ``topics`` on ``node``'s graph, their names resolved once (a node's name,
    namespace and remappings are fixed for its life): :meth:`counts` (rclpy's count_publishers: a
    number a topic) and :meth:`view` (the full view without services, what :func:`view` reads with
    ``services=()``: rclpy builds an endpoint and a QoS object per publisher)."""

    def __init__(self, node, topics=graph_guard.LOOP_TOPICS):
        self.node = node
        self.names = {topic: node.resolve_topic_name(topic) for topic in topics}
        # get_publishers_info_by_topic remaps the name it is given, count_publishers does not: the
        # counts are asked under the name the full view reads
        self.counted = {topic: node.resolve_topic_name(name) for topic, name in self.names.items()}

    def counts(self) -> dict:
        """topic -> how many publishers the graph holds on it now."""
        return {topic: self.node.count_publishers(name) for topic, name in self.counted.items()}

    def view(self) -> GraphView:
        """The publishers of the topics now (gids, node names), no servers."""
        return GraphView(_publishers(self.node, self.names), {})


def survey(node, wait_s: float = SURVEY_S) -> tuple[list, dict, dict]:
    """After ``wait_s`` of discovery: (the full names of the domain's nodes but ``node`` itself,
    {topic: publishing nodes}, {service: serving nodes}) for pam_core.graph_guard.stack_found."""
    time.sleep(wait_s)
    me = node.get_fully_qualified_name()
    nodes = [(n, ns) for n, ns in _nodes(node) if full_name(ns, n) != me]
    publishers = {}
    for topic, _ in node.get_topic_names_and_types():
        by = [full_name(i.node_namespace, i.node_name) for i in node.get_publishers_info_by_topic(topic)]
        if by:
            publishers[topic] = by
    servers = {}
    for who, offered in _services_by_node(node, nodes):
        for name in offered:
            servers.setdefault(name, []).append(who)
    return [full_name(ns, n) for n, ns in nodes], publishers, servers


def survey_domain(wait_s: float = SURVEY_S, node_name: str = "pam_domain_survey") -> tuple[list, dict, dict]:
    """:func:`survey` of this process's ROS domain (its environment) by a node of its own, in a
    context of its own that is shut down before this returns."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "-p", "use_sim_time:=false"],
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node(node_name, context=context)
        try:
            return survey(node, wait_s)
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def leave(executor, node, rclpy, context) -> None:
    """``node`` and its DDS participant gone from the graph, in a process that lives on (a test
    run, a tool driving an experiment): the executor lets go of the node first (an EventsExecutor
    that has spun keeps a node it holds alive through destroy_node: still in the graph, with its
    publishers and subscriptions, of whatever later claims this domain), then the node, then the
    context.  The node's waitables (an rclpy action client or server) are not destroyed with it and
    keep it there too: they are destroyed first."""
    try:
        try:
            executor.shutdown(timeout_sec=1.0)
        finally:
            for waitable in list(node.waitables):
                destroy = getattr(waitable, "destroy", None)
                if destroy is not None:
                    destroy()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
