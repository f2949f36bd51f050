"""pam_record: record topics of the running graph to a rosbag2 (MCAP) bag, like `ros2 bag record`.

    pam_record [-o BAG_DIR] [--exclude REGEX] [TOPIC ...]        (no TOPIC: every topic but the hidden)
    pam_record --ros-args -p output:=BAG_DIR -p topics:=/a,/b -p discovery_period:=0.5

The command line is sugar for the node's parameters (below).  Topics are (re)discovered every
``discovery_period`` seconds; each is subscribed with ``raw=True`` (the CDR bytes, stored as
received) and a QoS compatible with its publishers (best effort if any publisher is, transient
local if all are).  The message time stamp is the receive time.  SIGINT or SIGTERM closes the bag
(metadata.yaml and the .mcap summary are written) and prints what was recorded.  A write to the bag
that fails (a full disk) stops the recorder: one line ``[pam_record] stopped: cannot write <path>:
<cause>`` on stderr, the bag closed as far as it can be, exit status 4
(pam_core.durable.EXIT_WRITE_FAILED), which pam_experiment notices.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import re
import sys
import time

from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

from pam_core import durable
from pam_core.params import ParamSpec
from pam_ros.params import ParameterTable, run_node
from pam_report.bag import BagWriter
from pam_tools.introspection import import_message_type
from pam_tools.qos import subscription_qos

RECORD_PARAMS = (
    ParamSpec("output", "", "bag directory to create (must not exist); empty: bags/pam_<UTC time>", read_only=True),
    ParamSpec("topics", "", "topics to record, separated by commas or spaces; empty: every topic of the graph but the hidden ones",
              read_only=True),
    ParamSpec("exclude", "", "regular expression: topics matching it are not recorded (empty: none)",
              read_only=True),
    ParamSpec("discovery_period", 0.5, "how often the graph is searched for new topics (s)", 0.05, 60.0),
    ParamSpec("depth", 1000, "subscription queue depth (KEEP_LAST)", 1, 100000, read_only=True),
)


def _check(values: dict) -> None:
    """Values the parameter table cannot check alone (called with the values declared so far)."""
    if values.get("exclude"):
        try:
            re.compile(values["exclude"])
        except re.error as exc:
            raise ValueError(f"exclude={values['exclude']!r}: not a regular expression ({exc})") from None
    for t in split_topics(values.get("topics", "")):
        if not t.startswith("/"):
            raise ValueError(f"topics: {t!r} is not an absolute topic name (start it with /)")


def split_topics(text: str) -> list:
    return [t for t in re.split(r"[,\s]+", text.strip()) if t]


def default_output() -> str:
    return os.path.join("bags", "pam_" + _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d_%H%M%S"))


def _qos_time(duration) -> QosTime:
    ns = int(duration.nanoseconds)
    return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)


def rosbags_qos(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile as the rosbags tuple stored in metadata.yaml (offered_qos_profiles)."""
    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)),
               durability=QosDurability(int(profile.durability)),
               deadline=_qos_time(profile.deadline), lifespan=_qos_time(profile.lifespan),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


class Recorder(Node):
    def __init__(self):
        super().__init__("pam_record")
        self.params = ParameterTable(self, RECORD_PARAMS, on_change=self._on_change, cross_check=_check)
        self.wanted = split_topics(self.params["topics"])
        self.exclude = re.compile(self.params["exclude"]) if self.params["exclude"] else None
        self.output = self.params["output"] or default_output()
        if os.path.exists(self.output):
            raise ValueError(f"output={self.output!r}: exists already; a bag is never overwritten")
        self._subs = {}
        self._skipped = {}
        self._closed = False
        self.done, self.exit_code = False, 0        # (run_node: a node that ends by itself, its status)
        self.bag = None
        try:
            durable.make_folder(os.path.dirname(os.path.abspath(self.output)))
            self.bag = BagWriter(self.output)
        except durable.WriteFailed as exc:
            self._stop_on(exc)
            return
        self.get_logger().info(f"recording to {self.output} "
                               f"({'topics ' + ', '.join(self.wanted) if self.wanted else 'every topic'})")
        self._discover()
        self._timer = self.create_timer(self.params["discovery_period"], self._discover)

    def _stop_on(self, failure: durable.WriteFailed) -> None:
        """A write to the bag failed: record nothing more, say so in one line, end with
        EXIT_WRITE_FAILED (the bag is closed by :meth:`shutdown`)."""
        if not self.done:
            print(f"[pam_record] stopped: {failure}", file=sys.stderr, flush=True)
        self.done, self.exit_code = True, durable.EXIT_WRITE_FAILED

    def _on_change(self, changed: dict) -> None:
        if "discovery_period" in changed:
            self._timer.timer_period_ns = int(changed["discovery_period"] * 1e9)

    def _selected(self, topic: str) -> bool:
        """A listed topic, or without a list every topic but the hidden ones (a name part starting
        with ``_``: an action's ``_action/`` topics), as `ros2 bag record --all` does; minus the
        excluded."""
        if self.wanted and topic not in self.wanted:
            return False
        if not self.wanted and topic_or_service_is_hidden(topic):
            return False
        return not (self.exclude and self.exclude.search(topic))

    def _skip(self, topic: str, why: str) -> None:
        if self._skipped.get(topic) != why:
            self._skipped[topic] = why
            self.get_logger().warning(f"not recording {topic}: {why}")

    def _discover(self) -> None:
        if self._closed or self.done:
            return
        for topic, types in self.get_topic_names_and_types():
            if topic in self._subs or not self._selected(topic):
                continue
            if len(types) != 1:
                self._skip(topic, f"{len(types)} types on one topic: {types}")
                continue
            type_name = types[0]
            offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]
            if not offered:
                continue        # no publisher yet: its QoS decides ours, wait for it
            try:
                msg_cls = import_message_type(type_name)
                self.bag.add_topic(topic, type_name, [rosbags_qos(q) for q in offered])
            except (ImportError, ValueError, KeyError) as exc:
                self._skip(topic, str(exc))
                continue
            except durable.WriteFailed as exc:
                self._stop_on(exc)
                return
            qos = subscription_qos(offered, self.params["depth"])
            self._subs[topic] = self.create_subscription(
                msg_cls, topic, lambda data, t=topic: self._on_message(t, data), qos, raw=True)
            self._skipped.pop(topic, None)
            self.get_logger().info(f"recording {topic} ({type_name}, "
                                   f"{'reliable' if qos.reliability == ReliabilityPolicy.RELIABLE else 'best effort'})")

    def _on_message(self, topic: str, data: bytes) -> None:
        if not self._closed and not self.done:
            try:
                self.bag.write(topic, self.get_clock().now().nanoseconds, data)
            except durable.WriteFailed as exc:
                self._stop_on(exc)

    def _drain(self) -> int:
        """Write what is still queued in the subscriptions (received, not yet handed to a
        callback when the signal came), so that stopping loses nothing already delivered."""
        n = 0
        for topic, sub in self._subs.items():
            while True:
                try:
                    with sub.handle:
                        got = sub.handle.take_message(sub.msg_type, sub.raw)
                except Exception:       # handle gone or context invalid: nothing more to take
                    break
                if got is None:
                    break
                data, info = got
                t_ns = info.get("received_timestamp") if isinstance(info, dict) else None
                self.bag.write(topic, t_ns or time.time_ns(), data)
                n += 1
        return n

    def shutdown(self) -> None:
        """Drain the queues and close the bag (run_node calls it on SIGINT/SIGTERM, before the
        node is destroyed)."""
        if self._closed or self.bag is None:
            return
        self._closed = True
        try:
            drained = 0 if self.done else self._drain()
            self.bag.close()
        except durable.WriteFailed as exc:
            self._stop_on(exc)
            return
        if drained:
            print(f"[pam_record] {drained} queued messages written at stop", flush=True)
        total = sum(self.bag.counts.values())
        lines = [f"[pam_record] closed {self.output}: {total} messages on {len(self.bag.counts)} topics"]
        lines += [f"[pam_record]   {t}  {self.bag.topics[t]}  {n}" for t, n in sorted(self.bag.counts.items())]
        print("\n".join(lines), flush=True)


def ros_args(argv: list) -> list:
    """The command line for rclpy.init: the options become node parameter overrides in a
    ``--ros-args`` block of their own, after any the user gave (rcl reads every block)."""
    from rclpy.utilities import remove_ros_args

    own = remove_ros_args(args=["pam_record"] + list(argv))[1:]
    ap = argparse.ArgumentParser(prog="pam_record", description=__doc__.split("\n\n")[0])
    ap.add_argument("topics", nargs="*", help="topics to record (default: every topic)")
    ap.add_argument("-o", "--output", default=None, help="bag directory to create (default bags/pam_<time>)")
    ap.add_argument("--exclude", default=None, help="regular expression of topics not to record")
    ap.add_argument("--discovery-period", type=float, default=None, help="graph search period (s)")
    args = ap.parse_args(own)
    params = []
    for name, value in (("output", args.output), ("topics", ",".join(args.topics) or None),
                        ("exclude", args.exclude)):
        if value is not None:
            if "'" in value:
                raise SystemExit(f"pam_record: {name} may not contain a single quote")
            params += ["-p", f"{name}:='{value}'"]      # quoted: a YAML string whatever it looks like
    if args.discovery_period is not None:
        params += ["-p", f"discovery_period:={args.discovery_period}"]
    return ["pam_record"] + list(argv) + (["--ros-args"] + params if params else [])


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    return run_node(Recorder, ros_args(argv))


if __name__ == "__main__":
    sys.exit(main())
