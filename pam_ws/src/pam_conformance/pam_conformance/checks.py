"""The verdicts of pam_conformance, from recorded samples: plain numpy, no rclpy.

A sample is what crossed the process boundary on pam/joint_state: (arrival_ns of the local
monotonic clock, stamp_ns, names, n_position, n_velocity, x1, x2 of the first joint, and every
joint's x1 and x2).  An arm's joint j is checked on :func:`joint_samples` (its x1 and x2 as the
sample's), with the same rows as one joint.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pam_contract.contract import JOINT_NAME
from pam_core.loop_stats import period_jitter_ms


@dataclass
class Row:
    name: str
    ok: bool
    detail: str


@dataclass
class Sample:
    arrival_ns: int
    stamp_ns: int
    names: tuple
    n_position: int
    n_velocity: int
    x1: float
    x2: float
    x1s: tuple = ()
    x2s: tuple = ()


def joint_samples(samples, j: int) -> list:
    """The samples as joint j's (x1, x2 its own); those without a joint j are left out."""
    return [Sample(s.arrival_ns, s.stamp_ns, s.names, s.n_position, s.n_velocity, s.x1s[j], s.x2s[j])
            for s in samples if len(s.x1s) > j and len(s.x2s) > j]


def rate_row(samples, rate_hz: float, tolerance: float) -> Row:
    """Messages per second of the local clock within ``tolerance`` (fraction) of rate_hz."""
    if len(samples) < 10:
        return Row("state_rate", False, f"only {len(samples)} states received")
    span = (samples[-1].arrival_ns - samples[0].arrival_ns) * 1e-9
    rate = (len(samples) - 1) / span if span > 0 else float("inf")
    ok = abs(rate / rate_hz - 1.0) <= tolerance
    return Row("state_rate", ok, f"{rate:.1f} Hz received, contract {rate_hz:g} Hz +- {tolerance:.0%}")


def stamp_period_row(samples, rate_hz: float, max_lost: float) -> Row:
    """Stamps on the grid of dt = 1/rate_hz: median step dt (1 %), fraction of lost periods."""
    stamps = np.array([s.stamp_ns for s in samples], dtype=np.int64)
    if len(stamps) < 10:
        return Row("stamp_period", False, f"only {len(stamps)} states received")
    dt_ns = 1e9 / rate_hz
    steps = np.diff(stamps)
    median = float(np.median(steps))
    periods = np.rint(steps / dt_ns)
    lost = float(np.sum(np.maximum(periods - 1, 0))) / max(float(np.sum(np.maximum(periods, 1))), 1.0)
    ok = abs(median / dt_ns - 1.0) <= 0.01 and lost <= max_lost
    # the smallest step is the publishing grid itself, whatever share of periods a loaded host lost
    return Row("stamp_period", ok, f"median stamp step {median * 1e-6:.4f} ms, smallest {steps.min() * 1e-6:.4f} ms "
               f"(dt {dt_ns * 1e-6:.4f} ms), {lost:.2%} of periods without a state (max {max_lost:.0%})")


def monotonic_row(samples) -> Row:
    stamps = np.array([s.stamp_ns for s in samples], dtype=np.int64)
    back = int(np.sum(np.diff(stamps) <= 0)) if len(stamps) > 1 else 0
    return Row("stamps_monotonic", len(stamps) > 1 and back == 0,
               f"{back} of {max(len(stamps) - 1, 0)} steps not increasing")


def jitter_row(samples, rate_hz: float, max_jitter_ms: float) -> Row:
    """Period jitter (pam_core.loop_stats.period_jitter_ms) of the arrivals: p99 of |arrival interval
    - k dt| for consecutive states k grid periods apart (the publishing clock's jitter)."""
    if len(samples) < 10:
        return Row("period_jitter", False, f"only {len(samples)} states received")
    arr = np.array([s.arrival_ns for s in samples], dtype=np.int64)
    dt_ns = 1e9 / rate_hz
    stamps = np.array([s.stamp_ns for s in samples], dtype=np.int64)
    nominal = np.maximum(np.rint(np.diff(stamps) / dt_ns), 1.0) * dt_ns
    intervals = np.diff(arr)
    jitter = period_jitter_ms(intervals, nominal)
    worst = float(np.max(np.abs(intervals - nominal))) * 1e-6
    return Row("period_jitter", jitter <= max_jitter_ms,
               f"p99 {jitter:.3f} ms, max {worst:.3f} ms (limit p99 {max_jitter_ms:g} ms)")


def names_units_row(samples, angle_limit: float, velocity_limit: float, joints=(JOINT_NAME,)) -> Row:
    """name == the joints (one joint: [pam_joint]), one position and one velocity per joint, finite,
    each joint within the state limits."""
    problems, n = [], len(joints)
    bad_names = [s.names for s in samples if s.names != tuple(joints)]
    if bad_names:
        problems.append(f"{len(bad_names)} states named {bad_names[0]} (contract: {list(joints)})")
    bad_len = [s for s in samples if s.n_position != n or s.n_velocity != n]
    if bad_len:
        problems.append(f"{len(bad_len)} states with {bad_len[0].n_position} positions/"
                        f"{bad_len[0].n_velocity} velocities (contract: {n}/{n})")
    per_joint = [joint_samples(samples, j) if n > 1 else samples for j in range(n)]
    x1 = [np.array([s.x1 for s in js], dtype=float) for js in per_joint]
    x2 = [np.array([s.x2 for s in js], dtype=float) for js in per_joint]
    if not all(np.all(np.isfinite(a)) and np.all(np.isfinite(b)) for a, b in zip(x1, x2)):
        problems.append("non-finite angle or velocity")
    else:
        for name, a, b in zip(joints, x1, x2):
            if len(a) and (np.max(np.abs(a)) > angle_limit or np.max(np.abs(b)) > velocity_limit):
                problems.append(f"{name + ': ' if n > 1 else ''}|x1| up to {np.max(np.abs(a)):.3f} rad (limit "
                                f"{angle_limit}), |x2| up to {np.max(np.abs(b)):.3f} rad/s (limit {velocity_limit})")
    if not samples:
        problems.append("no states")
    detail = "; ".join(problems) if problems else f"{len(samples)} states named {list(joints)}, " + "; ".join(
        f"{name + ' ' if n > 1 else ''}x1 in [{a.min():.4f}, {a.max():.4f}] rad, |x2| <= {np.max(np.abs(b)):.4f} rad/s"
        for name, a, b in zip(joints, x1, x2))
    return Row("names_units", not problems, detail)


def held_start_row(answer_s: float, timeout_s: float, reply: dict | None, held, pose_tol: float,
                   velocity_tol: float, error: str = "") -> Row:
    """The reset answered in time with x1_0 and start_ns; every state from start_ns until the first
    command at (x1_0, 0) within the tolerances."""
    if error:
        return Row("reset", False, error)
    if answer_s > timeout_s:
        return Row("reset", False, f"answered after {answer_s:.3f} s (time-out {timeout_s} s)")
    if not held:
        return Row("reset", False, f"no state stamped >= start_ns={reply['start_ns']} after the reset")
    x1_0 = float(reply["x1_0"])
    dx1 = max(abs(s.x1 - x1_0) for s in held)
    dx2 = max(abs(s.x2) for s in held)
    ok = dx1 <= pose_tol and dx2 <= velocity_tol and math.isfinite(dx1 + dx2)
    return Row("reset", ok, f"answered in {answer_s * 1e3:.1f} ms, x1_0={x1_0:.4f} rad; {len(held)} states "
               f"after it: |x1 - x1_0| <= {dx1:.2e} rad (tol {pose_tol}), |x2| <= {dx2:.2e} rad/s "
               f"(tol {velocity_tol})")


def acceleration(samples) -> float:
    """Least-squares slope of the reported velocity against the stamps (rad/s^2)."""
    if len(samples) < 5:
        return float("nan")
    t = np.array([s.stamp_ns for s in samples], dtype=float) * 1e-9
    v = np.array([s.x2 for s in samples], dtype=float)
    if not np.all(np.isfinite(v)):
        return float("nan")
    t -= t.mean()
    return float(np.dot(t, v - v.mean()) / np.dot(t, t))


def obeyed_row(a_preload: float, a_push: float, min_effect: float) -> Row:
    effect = a_push - a_preload
    ok = math.isfinite(effect) and abs(effect) >= min_effect
    return Row("commands_obeyed", ok, f"acceleration {a_preload:+.3f} rad/s^2 at preload, {a_push:+.3f} under the "
               f"test command (effect {effect:+.3f}, needs >= {min_effect})")


def like_preload_row(name: str, a_preload: float, effect: float, a_seen: float, fraction: float,
                     what: str) -> Row:
    """The joint accelerates as under preload, not as under the test command: |a_seen - a_preload|
    within ``fraction`` of the test command's effect (measured in commands_obeyed).  ``a_preload`` is
    the acceleration of the replay that does what the contract asks, over the same stamp window."""
    dev = a_seen - a_preload
    ok = math.isfinite(dev) and math.isfinite(effect) and abs(effect) > 0 and abs(dev) <= fraction * abs(effect)
    return Row(name, ok, f"{what}: acceleration {a_seen:+.3f} rad/s^2 against {a_preload:+.3f} in the replay "
               f"at preload (|deviation| {abs(dev):.3f}, allowed {fraction:.0%} of the test command's effect "
               f"{abs(effect):.3f})")


def table(rows) -> str:
    width = max(len(r.name) for r in rows)
    lines = [f"{'check':<{width}}  result  detail", f"{'-' * width}  ------  ------"]
    lines += [f"{r.name:<{width}}  {'PASS' if r.ok else 'FAIL':<6}  {r.detail}" for r in rows]
    return "\n".join(lines)
