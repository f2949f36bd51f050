"""The QoS a subscriber needs to hear every publisher of a topic (the rule of ros2cli).

Reliable only if every publisher offers reliable (a reliable subscription never matches a
best-effort publisher); transient local only if every publisher offers it (so latched topics
deliver their last message to late joiners, and volatile publishers still match).
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def subscription_qos(offered, depth: int = 10, reliability: str | None = None,
                     durability: str | None = None) -> QoSProfile:
    """A KEEP_LAST(depth) profile compatible with every QoS in ``offered`` (the publishers'
    profiles, e.g. ``[i.qos_profile for i in node.get_publishers_info_by_topic(topic)]``);
    ``reliability`` / ``durability`` (policy names, e.g. "best_effort") override the choice."""
    offered = list(offered)
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    rel = ReliabilityPolicy[reliability.upper()] if reliability else (
        ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)
    dur = DurabilityPolicy[durability.upper()] if durability else (
        DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=rel, durability=dur)
