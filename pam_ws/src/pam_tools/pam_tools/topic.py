"""`pam_topic`: inspect the topics of a running ROS 2 graph, modelled on `ros2 topic`
(ros2cli is not installable here).

    pam_topic list [-t] [-c] [--include-hidden-topics] [--spin-time S]
    pam_topic echo TOPIC [TYPE] [--once] [--count N] [--field a.b] [--timeout S]
                   [--qos-reliability R] [--qos-durability D] [--qos-depth N]
                   [--truncate-length L | --full-length] [--no-arr] [--no-str] [--flow-style]
    pam_topic hz TOPIC [--window N] [--duration S] [--timeout S] [--report-period S]
    pam_topic info TOPIC [-v] [--timeout S] [--spin-time S]
    pam_topic pub TOPIC TYPE [VALUES] [--once | --times N] [--rate HZ] [-w N] [--qos-...]

Works on any topic: the type comes from the graph (``get_topic_names_and_types``), the class is
imported from it (``pkg/msg/Type`` -> ``pkg.msg.Type``), and the subscription's QoS is chosen to
match the publishers (``get_publishers_info_by_topic``): reliable only if every publisher is,
transient-local only if every publisher is, as ros2cli does.  One node (hidden name
``_pam_topic_<pid>``) on an EventsExecutor, always spun with a timeout; SIGINT and SIGTERM end
it cleanly (exit status 0); an error ends it with one line on stderr and status 1 (the graph:
unknown topic, timeout) or 2 (the input: bad YAML, unknown type or field).  The same verbs are
`pam_ros2 topic` (pam_tools.ros2).
"""
from __future__ import annotations

import argparse
import collections
import sys
import time

import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

from pam_core import yaml_input
from pam_tools.introspection import (DEFAULT_TRUNCATE_LENGTH, fill_message, import_message_type, is_message,
                                     message_to_dict, period_statistics, select_field, to_plain, to_yaml)
from pam_tools.qos import subscription_qos
from pam_tools.tool import GraphTool, ToolError, UsageError, add_discovery_arguments, add_list_arguments, positive, run


class TopicTool(GraphTool):
    """The one node of a `pam_topic` (or `pam_ros2 topic`) run; each verb is a method."""

    def topic_types(self, include_hidden: bool = True) -> dict:
        return {name: types for name, types in self.get_topic_names_and_types()
                if include_hidden or not topic_or_service_is_hidden(name)}

    def wait_for_topic(self, topic: str, timeout: float | None, with_publisher: bool = False) -> str:
        """The single type of ``topic`` once the graph shows it (and a publisher if asked)."""
        name = self.full_name(topic)

        def known():
            if name not in self.topic_types():
                return False
            return not with_publisher or self.count_publishers(name) > 0

        if not self.spin_for(timeout, until=known):
            if not rclpy.ok(context=self.context):
                raise KeyboardInterrupt
            what = "published" if with_publisher else "known to the graph"
            raise ToolError(f"topic {name!r} is not {what} after {timeout:g} s")
        types = self.topic_types()[name]
        if len(types) != 1:
            raise ToolError(f"topic {name!r} carries more than one type: {', '.join(types)}")
        return types[0]

    def subscription_qos(self, topic: str, args) -> QoSProfile:
        """A QoS that matches every publisher of ``topic``, unless the user says otherwise."""
        return subscription_qos([p.qos_profile for p in self.get_publishers_info_by_topic(topic)],
                                depth=args.qos_depth or 10, reliability=args.qos_reliability,
                                durability=args.qos_durability)

    # -- list -----------------------------------------------------------------------------------
    def cmd_list(self, args) -> int:
        self.spin_for(args.spin_time)                  # discovery window, as `ros2 topic list`
        return self.emit_list(self.topic_types(args.include_hidden_topics), args.show_types, args.count_topics)

    # -- echo -----------------------------------------------------------------------------------
    def cmd_echo(self, args) -> int:
        name = self.full_name(args.topic)
        # wait for a publisher even when the type is given: its QoS decides the subscription's
        graph_type = self.wait_for_topic(name, args.timeout, with_publisher=True)
        if args.message_type and import_message_type_or_error(args.message_type) is not \
                import_message_type_or_error(graph_type):
            raise UsageError(f"{name} carries {graph_type}, not {args.message_type}")
        type_name = args.message_type or graph_type
        msg_type = import_message_type_or_error(type_name)
        wanted = 1 if args.once else args.count
        truncate = None if args.full_length else args.truncate_length
        state = {"n": 0, "error": None}

        def on_message(msg):
            if state["error"] or (wanted and state["n"] >= wanted):
                return
            try:
                value = select_field(msg, args.field)
            except KeyError as exc:
                state["error"] = str(exc.args[0])
                return
            plain = (message_to_dict(value, truncate, args.no_arr, args.no_str) if is_message(value)
                     else to_plain(value, truncate, args.no_arr, args.no_str))
            self.emit(to_yaml(plain, args.flow_style) + "---\n")
            state["n"] += 1

        self.create_subscription(msg_type, name, on_message, self.subscription_qos(name, args))
        done = self.spin_for(args.timeout, until=lambda: state["error"] or (wanted and state["n"] >= wanted))
        if state["error"]:
            raise UsageError(state["error"])
        if not done and args.timeout is not None and rclpy.ok(context=self.context):
            raise ToolError(f"{state['n']} of {wanted or 'any'} message(s) on {name} within {args.timeout:g} s")
        return 0

    # -- hz -------------------------------------------------------------------------------------
    def cmd_hz(self, args) -> int:
        name = self.full_name(args.topic)
        type_name = self.wait_for_topic(name, args.timeout, with_publisher=True)
        msg_type = import_message_type_or_error(type_name)
        arrivals = collections.deque(maxlen=args.window)
        clock = time.monotonic_ns

        def on_message(_serialized):                    # raw: no deserialisation per message
            arrivals.append(clock())

        self.create_subscription(msg_type, name, on_message, self.subscription_qos(name, args), raw=True)
        if not self.spin_for(args.timeout, until=lambda: len(arrivals) > 0):
            if not rclpy.ok(context=self.context):
                return 0
            raise ToolError(f"no message on {name} within {args.timeout:g} s")
        end = None if args.duration is None else time.monotonic() + args.duration
        last = None
        while rclpy.ok(context=self.context):
            period = args.report_period if end is None else min(args.report_period, end - time.monotonic())
            if period > 0:
                self.spin_for(period)
            stats = period_statistics(arrivals)
            if stats is not None and arrivals[-1] != last:
                self.emit(format_hz(stats))
                last = arrivals[-1]
            elif stats is not None:
                self.emit("no new messages\n")
            if end is not None and time.monotonic() >= end:
                break
        return 0

    # -- info -----------------------------------------------------------------------------------
    def cmd_info(self, args) -> int:
        name = self.full_name(args.topic)
        type_name = self.wait_for_topic(name, args.timeout)
        self.spin_for(args.spin_time)                    # let the other endpoints be discovered
        pubs = [p for p in self.get_publishers_info_by_topic(name) if p.node_name != self.get_name()]
        subs = [s for s in self.get_subscriptions_info_by_topic(name) if s.node_name != self.get_name()]
        sep = "\n" if args.verbose else ""
        text = f"Type: {type_name}\n{sep}Publisher count: {len(pubs)}\n{sep}"
        if args.verbose:
            text += "".join(f"{p}\n\n" for p in pubs)
        text += f"Subscription count: {len(subs)}\n"
        if args.verbose:
            text += "".join(f"\n{s}\n" for s in subs)
        self.emit(text)
        return 0

    # -- pub ------------------------------------------------------------------------------------
    def cmd_pub(self, args) -> int:
        name = self.full_name(args.topic)
        try:
            msg_type = import_message_type(args.message_type)
            values = yaml_input.load(args.values, where="values") if args.values else None
            msg = fill_message(msg_type, values)
        except ValueError as exc:
            raise UsageError(str(exc)) from exc
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=args.qos_depth or 10,
                         reliability=ReliabilityPolicy[(args.qos_reliability or "reliable").upper()],
                         durability=DurabilityPolicy[(args.qos_durability or "volatile").upper()])
        pub = self.create_publisher(msg_type, name, qos)
        times = 1 if args.once else args.times
        wait = args.wait_matching_subscriptions
        if wait is None:
            wait = 1 if times else 0
        if wait and not self.spin_for(args.timeout, until=lambda: pub.get_subscription_count() >= wait):
            if not rclpy.ok(context=self.context):
                return 0
            raise ToolError(f"{pub.get_subscription_count()} of {wait} subscription(s) matched on {name} "
                            f"within {args.timeout:g} s")
        self.emit("publisher: beginning loop\n")
        sent = 0
        period = 1.0 / args.rate
        next_at = time.monotonic()
        while rclpy.ok(context=self.context) and (not times or sent < times):
            pub.publish(msg)
            sent += 1
            self.emit(f"publishing #{sent}: {to_yaml(message_to_dict(msg), flow_style=True).strip()}\n")
            if times and sent >= times:
                break
            next_at += period
            self.spin_for(max(0.0, next_at - time.monotonic()))
        self.spin_for(args.keep_alive)                   # let reliable delivery finish
        return 0

def import_message_type_or_error(type_name: str):
    try:
        return import_message_type(type_name)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


def format_hz(stats: dict) -> str:
    """The `ros2 topic hz` report, with the p99 jitter added."""
    return (f"average rate: {stats['rate']:.3f}\n"
            f"\tmin: {stats['min']:.6f}s max: {stats['max']:.6f}s std dev: {stats['std']:.6f}s "
            f"jitter p99: {stats['jitter_p99']:.6f}s window: {stats['window']}\n")


# -- command line ------------------------------------------------------------------------------

def _add_qos(p, subscribe: bool) -> None:
    who = "subscribe" if subscribe else "publish"
    p.add_argument("--qos-reliability", choices=("reliable", "best_effort"),
                   help=f"reliability to {who} with" + (" (default: what the publishers offer)" if subscribe else
                                                       " (default: reliable)"))
    p.add_argument("--qos-durability", choices=("volatile", "transient_local"),
                   help=f"durability to {who} with" + (" (default: transient_local if every publisher is)"
                                                      if subscribe else " (default: volatile)"))
    p.add_argument("--qos-depth", type=positive(int), help="history depth (default 10)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pam_topic", description="Inspect the topics of a running ROS 2 graph "
                                     "(the ros2 topic verbs list, echo, hz, info, pub).")
    add_verbs(parser.add_subparsers(dest="command", required=True))
    return parser


def add_verbs(sub) -> None:
    """The verbs list, echo, hz, info, pub as sub-parsers of ``sub`` (also `pam_ros2 topic`'s)."""

    add_list_arguments(sub.add_parser("list", help="topic names (and types)"), "topic")

    p = sub.add_parser("echo", help="print messages as YAML")
    p.add_argument("topic")
    p.add_argument("message_type", nargs="?", help="pkg/msg/Type (default: from the graph)")
    p.add_argument("--once", action="store_true", help="print one message and exit")
    p.add_argument("--count", type=positive(int), help="print N messages and exit")
    p.add_argument("--field", help="print only this field (a.b.c; list indices allowed)")
    p.add_argument("--timeout", type=positive(float), help="give up (status 1) after S s without the messages")
    p.add_argument("-l", "--truncate-length", type=int, default=DEFAULT_TRUNCATE_LENGTH,
                   help=f"cut strings and arrays after L elements (default {DEFAULT_TRUNCATE_LENGTH})")
    p.add_argument("-f", "--full-length", action="store_true", help="never cut")
    p.add_argument("--no-arr", action="store_true", help="arrays as their length only")
    p.add_argument("--no-str", action="store_true", help="strings as their length only")
    p.add_argument("--flow-style", action="store_true", help="YAML flow style")
    _add_qos(p, subscribe=True)

    p = sub.add_parser("hz", help="message rate and period jitter")
    p.add_argument("topic")
    p.add_argument("--window", type=positive(int), default=10000, help="arrivals kept (default 10000)")
    p.add_argument("--duration", type=positive(float), help="measure for S s after the first message, then exit")
    p.add_argument("--timeout", type=positive(float), help="give up (status 1) after S s without a message")
    p.add_argument("--report-period", type=positive(float), default=1.0, help="s between reports (default 1)")
    _add_qos(p, subscribe=True)

    p = sub.add_parser("info", help="type, publishers and subscriptions")
    p.add_argument("topic")
    p.add_argument("-v", "--verbose", action="store_true", help="each endpoint's node, GID and QoS")
    add_discovery_arguments(p, "topic")

    p = sub.add_parser("pub", help="publish a message given as YAML")
    p.add_argument("topic")
    p.add_argument("message_type", help="pkg/msg/Type")
    p.add_argument("values", nargs="?", help="field values as YAML, e.g. \"{data: hello}\"")
    p.add_argument("-1", "--once", action="store_true", help="publish once and exit")
    p.add_argument("-t", "--times", type=positive(int), help="publish N times and exit")
    p.add_argument("-r", "--rate", type=positive(float), default=1.0, help="Hz (default 1)")
    p.add_argument("-w", "--wait-matching-subscriptions", type=int,
                   help="wait for N matched subscriptions first (default 1 with --once/--times, else 0)")
    p.add_argument("--timeout", type=positive(float), help="give up waiting for subscriptions after S s")
    p.add_argument("--keep-alive", type=float, default=0.5, help="s to stay after the last message (default 0.5)")
    _add_qos(p, subscribe=False)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run("pam_topic", TopicTool, args, f"pam_topic {args.command}")


if __name__ == "__main__":
    sys.exit(main())
