"""pam_conformance: attach to whatever implements the plant side (plant_node, a rig's drivers) and
check it against docs/hardware-contract.md; print a pass/fail table, exit 1 on any failure (4 when
``--json FILE`` cannot be written: one line naming it; the table is printed first).

    pam_conformance [--rate-hz 1000] [--duration 2] [--command-timeout 0.1] [--push-v 2]
                    [--json FILE] [--ros-args -r __ns:=/rig1 ...]

The check commands the valves: it answers states like the ILC node does (preload, then a small
differential "test command" of +-push_v around the preload voltage), so run it with the rig in a
safe range of motion and nothing else commanding the valves (no ilc_node running).

Sequence and rows (each row's criterion is in docs/hardware-contract.md, "Conformance check"):
  discovery          a joint-state publisher, a valve-command subscriber, the reset service
  state_rate / stamp_period / stamps_monotonic / period_jitter / names_units
                     from ``duration`` s of the state stream (no command sent)
  reset              answered within its time-out; the states from start_ns hold (x1_0, 0)
  commands_obeyed    the test command changes the acceleration, against preload
  stale_command_preload   the check stops commanding: after command_timeout the joint
                     accelerates as under preload, not as under the test command it last received
  malformed_*        each malformed test command (wrong names, too few / too many efforts, inf,
                     NaN) leaves the joint accelerating as under preload

An arm (the first state names several joints, or ``--joints a,b,...``) is checked in the same table
with its messages (pam_contract.contract.ArmContract): names_units and reset over every joint, and
the command rows once per joint, ``commands_obeyed.<joint>`` and so on, each pushing that joint
alone (every other joint's valves at its preload: ``--preload-v``, else the joint's u_o from the
plant's reset answer) and fitting that joint's acceleration; a
malformed command is made so on that joint's valves.  One joint's table is unchanged.

Every command row compares two *replays*: runs that each start with a reset and answer the states
by phases timed from start_ns (preload, test command, silence, ...), with accelerations fitted over
the same stamp window of each.  Both runs start from the same held pose, so a preload dynamics that
is itself unstable (the simulated joint drifts off under preload) shows the same in both and
cancels: only what the commands changed remains.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

from pam_conformance import checks
from pam_core import durable, results_folder
from pam_core.params import quote
from pam_core.trial_lifecycle import arm_plant_facts

MALFORMED = ("names", "length_short", "length_long", "inf", "nan")



class Conformance:
    def __init__(self, args):
        import rclpy
        from rclpy.experimental import EventsExecutor
        from sensor_msgs.msg import JointState
        from std_srvs.srv import Trigger

        from pam_contract import contract

        self.contract, self.rclpy, self.args, self.JointState, self.Trigger = contract, rclpy, args, JointState, Trigger
        self.context = rclpy.Context()
        rclpy.init(context=self.context, args=["pam_conformance", *args.ros_args])
        self.node = rclpy.create_node("pam_conformance", context=self.context)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.samples = []
        self.answer = None          # stamp_ns -> JointState to publish in answer, or None
        self.cmd_pub = self.node.create_publisher(JointState, contract.VALVE_COMMAND, contract.LOOP_QOS)
        # the reset client's reply reader before the state reader: a state received (discovery) proves the plant
        # has discovered both (a participant announces its readers in order), and its reset answer is not lost
        self.reset_client = self.node.create_client(Trigger, contract.PLANT_RESET)
        self.node.create_subscription(JointState, contract.JOINT_STATE, self._on_state, contract.LOOP_QOS)
        self.trial_id = contract.NO_TRIAL   # the last reset's (request_reset): what the commands carry
        self.joints, self.arm = (contract.JOINT_NAME,), None     # an arm's: set_joints
        self.arm_u_o = None             # an arm's u_o per joint, from the reset answer (preloads)
        from pam_core.plant.model import PamParameters

        self.u_o = PamParameters.u_o if args.preload_v is None else args.preload_v     # one joint's preload
        if args.realtime_priority:
            from pam_ros.params import apply_realtime_priority

            apply_realtime_priority(self.node, args.realtime_priority)

    def _on_state(self, msg) -> None:
        arrival = time.monotonic_ns()
        stamp = self.contract.from_time(msg.header.stamp)
        x1 = float(msg.position[0]) if len(msg.position) else float("nan")
        x2 = float(msg.velocity[0]) if len(msg.velocity) else float("nan")
        self.samples.append(checks.Sample(arrival, stamp, tuple(msg.name), len(msg.position), len(msg.velocity),
                                          x1, x2, tuple(msg.position), tuple(msg.velocity)))
        if self.answer is not None:
            cmd = self.answer(stamp)
            if cmd is not None:
                self.contract.publish(self.node, self.cmd_pub, cmd)

    # -- spinning ---------------------------------------------------------------------------------
    def spin_until(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def record(self, seconds: float, answer=None):
        """The states received during ``seconds`` while answering each with ``answer(stamp)``."""
        self.answer = answer
        start = len(self.samples)
        self.spin_until(lambda: False, seconds)
        self.answer = None
        return self.samples[start:]

    def replay(self, phases):
        """Reset the plant, then answer its states phase by phase: ``phases`` = [(seconds, answer or
        None for silence)], timed by the stamps from the reset's start_ns.  Returns (samples stamped
        from start_ns, phase ends in ns after start_ns, the longest gap between this check's
        commands in the commanded phases in s), or None when the reset failed.  Repeated (up to 3
        times) while this check itself stalled for half a command_timeout in a commanded phase: the
        plant then rightly went to preload mid-phase."""
        ends, total = [], 0
        for seconds, _ in phases:
            total += int(round(seconds * 1e9))
            ends.append(total)
        commanded_until = max((end for end, (_, fn) in zip(ends, phases) if fn is not None), default=0)
        limit = 0.5 * self.args.command_timeout
        for _ in range(3):
            _, reply, _ = self.request_reset()
            if reply is None:
                return None
            start_ns, sent = reply["start_ns"], []

            def answer(stamp):
                if stamp < start_ns:
                    return None
                elapsed = stamp - start_ns
                for end, (_, fn) in zip(ends, phases):
                    if elapsed < end:
                        if fn is None:
                            return None
                        if elapsed < commanded_until:
                            sent.append(time.monotonic_ns())
                        return fn(stamp)
                return None

            first = len(self.samples)
            self.answer = answer
            self.spin_until(lambda: any(s.stamp_ns >= start_ns + total for s in self.samples[first:]),
                            total * 1e-9 + 2.0)
            self.answer = None
            seg = sorted({s.stamp_ns: s for s in self.samples[first:] if s.stamp_ns >= start_ns}.values(),
                         key=lambda s: s.stamp_ns)
            gap = max((b - a for a, b in zip(sent, sent[1:])), default=0) * 1e-9
            if sent and gap <= limit:
                break
        return [dataclasses.replace(s, stamp_ns=s.stamp_ns - start_ns) for s in seg], ends, gap

    # -- commands ---------------------------------------------------------------------------------
    def preloads(self) -> list:
        """An arm's preload voltage per joint: ``--preload-v`` for every joint when given, else the
        plant's u_o per joint from its reset answer (PamParameters.u_o before one)."""
        if self.args.preload_v is not None or self.arm_u_o is None:
            return [self.u_o] * len(self.joints)
        return list(self.arm_u_o)

    def preload(self, stamp):
        if self.arm is not None:
            u_o = self.preloads()
            return self.arm.command_msg(stamp, u_o, u_o, self.trial_id)
        return self.contract.valve_command_msg(stamp, self.u_o, self.u_o, self.trial_id)

    def _pushed(self, j):
        """(u_l, u_r) of the test command: joint j (an arm's; None: the one joint) pushed, every other at preload."""
        du = self.args.push_v
        if j is None:
            return self.u_o + du, self.u_o - du
        u_l, u_r = self.preloads(), self.preloads()
        u_l[j], u_r[j] = u_l[j] + du, u_r[j] - du
        return u_l, u_r

    def push(self, j=None):
        def build(stamp):
            if j is None:
                return self.contract.valve_command_msg(stamp, *self._pushed(None), self.trial_id)
            return self.arm.command_msg(stamp, *self._pushed(j), self.trial_id)
        return build

    def malformed(self, kind, j=None):
        """The test command made malformed in one way; obeyed, it would push like ``push`` (an arm:
        joint j's valves are the ones made malformed)."""
        contract = self.contract
        u_l, u_r = self._pushed(j)
        left = 0 if j is None else 2 * j          # joint j's left valve among the names and efforts

        def build(stamp):
            if j is None:
                msg = contract.valve_command_msg(stamp, u_l, u_r, self.trial_id)
            else:
                msg = self.arm.command_msg(stamp, u_l, u_r, self.trial_id)
            effort = list(msg.effort)
            if kind == "names":
                names = list(msg.name)
                names[left:left + 2] = ["left", "right"]
                msg.name = names
            elif kind == "length_short":
                msg.effort = effort[:-1]
            elif kind == "length_long":
                msg.effort = effort + [effort[left]]
            elif kind == "inf":
                effort[left] = math.inf
                msg.effort = effort
            elif kind == "nan":
                effort[left + 1] = math.nan
                msg.effort = effort
            return msg
        return build

    # -- steps ------------------------------------------------------------------------------------
    def discovery(self) -> checks.Row:
        n, contract = self.node, self.contract
        ok = self.spin_until(lambda: n.count_publishers(contract.JOINT_STATE) >= 1
                             and n.count_subscribers(contract.VALVE_COMMAND) >= 1
                             and self.reset_client.service_is_ready() and len(self.samples) > 0,
                             self.args.discovery_timeout)
        detail = (f"publishers on {contract.JOINT_STATE}: {n.count_publishers(contract.JOINT_STATE)}, subscribers on "
                  f"{contract.VALVE_COMMAND}: {n.count_subscribers(contract.VALVE_COMMAND)}, reset service "
                  f"{'ready' if self.reset_client.service_is_ready() else 'absent'}, states received: "
                  f"{len(self.samples)}")
        if ok and n.count_publishers(contract.VALVE_COMMAND) > 1:
            return checks.Row("discovery", False,
                              detail + f"; another node publishes {contract.VALVE_COMMAND}: stop it first")
        return checks.Row("discovery", ok, detail)

    def request_reset(self):
        """Call the plant reset: (seconds to the answer, the reply {x1_0, start_ns, trial_id} or None,
        what was wrong with the answer or ""); the commands from now on carry that trial id."""
        fut = self.reset_client.call_async(self.Trigger.Request())
        t0 = time.monotonic()
        self.spin_until(fut.done, self.args.reset_timeout)
        answer_s = time.monotonic() - t0
        if not fut.done():
            return answer_s, None, f"no answer within {self.args.reset_timeout} s"
        res = fut.result()
        if not res.success:
            return answer_s, None, f"refused: {quote(res.message, 200)}"
        try:
            reply = self.contract.json_from(res.message)
            if not self.contract.is_trial_id(reply.get("trial_id")):
                raise ValueError(f"trial_id {reply.get('trial_id')!r} is not a trial id")
            if self.arm is None:
                x1_0, u_o = float(reply["x1_0"]), None
            else:                           # an arm: its joints, and x1(0), u_o, the valve range per joint
                # the plant's own dt: its rate is what the timing rows check (stamp_period names it)
                facts, refusal = arm_plant_facts(reply, float(reply.get("dt", 1.0 / self.args.rate_hz)), self.joints)
                if refusal is not None:
                    return answer_s, None, f"refused the answer: {quote(refusal, 300)}"
                x1_0, u_o = facts["x1_0"], facts["u_o"]
            start_ns = int(reply["start_ns"])
            self.trial_id = reply["trial_id"]
            if u_o is not None:
                self.arm_u_o = u_o
            return answer_s, {"x1_0": x1_0, "start_ns": start_ns, "trial_id": self.trial_id}, ""
        except (ValueError, KeyError, TypeError) as exc:
            return answer_s, None, f"answer without JSON x1_0/start_ns/trial_id: {quote(res.message)} ({quote(str(exc))})"

    def reset(self):
        """(row, reply): call the plant reset, then watch the held start without commanding."""
        a = self.args
        answer_s, reply, error = self.request_reset()
        if reply is None:
            return checks.held_start_row(answer_s, a.reset_timeout, None, [], a.pose_tol, a.velocity_tol, error), None
        start = len(self.samples)
        self.spin_until(lambda: any(s.stamp_ns >= reply["start_ns"] for s in self.samples[start:]), 2.0)
        held = [s for s in self.record(a.hold_s) + self.samples[start:] if s.stamp_ns >= reply["start_ns"]]
        held = sorted({s.stamp_ns: s for s in held}.values(), key=lambda s: s.stamp_ns)
        if self.arm is None:
            return checks.held_start_row(answer_s, a.reset_timeout, reply, held, a.pose_tol, a.velocity_tol), reply
        rows = [checks.held_start_row(answer_s, a.reset_timeout, {**reply, "x1_0": reply["x1_0"][j]},
                                      checks.joint_samples(held, j), a.pose_tol, a.velocity_tol)
                for j in range(len(self.joints))]
        return checks.Row("reset", all(r.ok for r in rows), "; ".join(
            f"{name}: {r.detail}" for name, r in zip(self.joints, rows))), reply

    def set_joints(self) -> None:
        """The joints checked: ``--joints``, else the names of the first state received; more than one
        is an arm (pam_contract.contract.ArmContract: its messages, a command row per joint)."""
        given = self.args.joints
        names = tuple(n.strip() for n in given.split(",")) if given else (self.samples[0].names if self.samples else ())
        if len(names) > 1:
            self.joints, self.arm = names, self.contract.ArmContract(names)

    def run(self) -> list:
        a = self.args
        rows = [self.discovery()]
        if not rows[0].ok:
            return rows
        self.set_joints()
        stream = self.record(a.duration)
        rows += [checks.rate_row(stream, a.rate_hz, a.rate_tolerance),
                 checks.stamp_period_row(stream, a.rate_hz, a.max_lost),
                 None, checks.jitter_row(stream, a.rate_hz, a.max_jitter_ms), None]
        reset_row, reply = self.reset()
        rows[5] = checks.names_units_row(self.samples, a.angle_limit, a.velocity_limit, self.joints)   # before any push
        rows.append(reset_row)
        joints = [None] if self.arm is None else list(range(len(self.joints)))
        if reply is None:
            rows += [checks.Row(n, False, "not run: the reset failed") for j in joints for n in self.row_names(j)]
        else:
            P = a.settle_s + a.window_s
            base = self.replay([(P, self.preload), (P, self.preload)])      # the preload baseline, every joint
            for j in joints:
                more = self.joint_rows(base, j)
                rows += more
                if base is None or any(r.detail == "not run: a reset before a replay failed" for r in more):
                    rows[3] = checks.monotonic_row(self.samples)
                    return rows
            self.record(0.1, self.preload)          # leave the valves at preload
        rows[3] = checks.monotonic_row(self.samples)          # over everything received, resets included
        return rows

    def row_names(self, j) -> list:
        """The command rows of joint j (None: the one joint's, unsuffixed; an arm's: ``<row>.<joint>``)."""
        names = ("commands_obeyed", "stale_command_preload", *(f"malformed_{k}" for k in MALFORMED))
        return list(names) if j is None else [f"{n}.{self.joints[j]}" for n in names]

    def joint_rows(self, base, j) -> list:
        """The command rows of joint j: the test command on it (every other joint at preload), then
        silence, then held to the timeout, then each malformed test command: replays from the held pose."""
        a, T = self.args, self.args.command_timeout
        P = a.settle_s + a.window_s                 # one phase: the transient, then the fit window
        names = self.row_names(j)

        def accel(run, phase):          # the last window_s of a phase (its first settle_s: transients)
            seg, ends, _ = run
            hi = ends[phase]
            lo = hi - int(round(a.window_s * 1e9))
            return checks.acceleration([s for s in (seg if j is None else checks.joint_samples(seg, j))
                                        if lo <= s.stamp_ns < hi])

        # the test command (then silence), the test command held to the timeout (then preload)
        pushed = self.replay([(P, self.preload), (P, self.push(j)), (T + P, None)])
        timed_out = self.replay([(P, self.preload), (P + T, self.push(j)), (P, self.preload)])
        if base is None or pushed is None or timed_out is None:
            return [checks.Row(n, False, "not run: a reset before a replay failed") for n in names]
        a_pre, a_push = accel(base, 1), accel(pushed, 1)
        gap = max(base[2], pushed[2])
        row = checks.obeyed_row(a_pre, a_push, a.min_effect)
        if gap > 0.5 * T:
            row = checks.Row(row.name, False, f"inconclusive: this check stalled {gap * 1e3:.0f} ms between its "
                                              f"commands (machine overloaded); {row.detail}")
        else:
            row.detail += (f"; the preload replays agree to {abs(accel(pushed, 0) - accel(base, 0)):.3f} before "
                           f"it; longest gap between this check's commands {gap * 1e3:.1f} ms")
        rows = [row]
        effect = a_push - a_pre
        rows.append(checks.like_preload_row("stale_command_preload", accel(timed_out, 2), effect, accel(pushed, 2),
                                            a.fraction, f"{T + a.settle_s:g} s after the last command"))
        for kind in MALFORMED:
            run = self.replay([(P, self.preload), (P, self.malformed(kind, j))])
            name = f"malformed_{kind}"
            if run is None:
                rows.append(checks.Row(name, False, "not run: the reset before its replay failed"))
                continue
            finite = all(math.isfinite(s.x1) and math.isfinite(s.x2) and all(map(math.isfinite, s.x1s + s.x2s))
                         for s in run[0])
            row = checks.like_preload_row(name, a_pre, effect, accel(run, 1), a.fraction, "while refused")
            if not finite:
                row = checks.Row(name, False, "the plant reported a non-finite state: the command reached the valves")
            rows.append(row)
        for row, name in zip(rows, names):
            row.name = name
        return rows

    def close(self) -> None:
        from pam_ros import graph
        graph.leave(self.executor, self.node, self.rclpy, self.context)


def parse(argv):
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = []
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i:]
    from pam_core.ilc.safety import StateLimits
    from pam_core.plant.model import PamParameters

    ap = argparse.ArgumentParser(prog="pam_conformance", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="the state rate the plant side should hold")
    ap.add_argument("--duration", type=float, default=2.0, help="seconds of state stream for the rate rows")
    ap.add_argument("--rate-tolerance", type=float, default=0.05, help="state_rate: allowed relative error")
    ap.add_argument("--max-lost", type=float, default=0.02, help="stamp_period: allowed fraction of lost periods")
    ap.add_argument("--max-jitter-ms", type=float, default=2.0, help="period_jitter: allowed p99 (ms)")
    ap.add_argument("--angle-limit", type=float, default=StateLimits.angle, help="names_units: |x1| bound (rad)")
    ap.add_argument("--velocity-limit", type=float, default=StateLimits.velocity,
                    help="names_units: |x2| bound (rad/s)")
    ap.add_argument("--reset-timeout", type=float, default=5.0, help="reset: the answer's time-out (s)")
    ap.add_argument("--hold-s", type=float, default=0.1, help="reset: watch the held start this long (s)")
    ap.add_argument("--pose-tol", type=float, default=1e-3, help="reset: |x1 - x1_0| allowed (rad)")
    ap.add_argument("--velocity-tol", type=float, default=0.05, help="reset: |x2| allowed (rad/s)")
    ap.add_argument("--preload-v", type=float, default=None,
                    help=f"the preload voltage u_o (V); default: {PamParameters.u_o} for one joint, an arm's u_o per "
                         "joint from the plant's reset answer")
    ap.add_argument("--push-v", type=float, default=2.0,
                    help="test command: u_l = u_o + push_v, u_r = u_o - push_v (V); keep it safe for the rig")
    ap.add_argument("--command-timeout", type=float, default=0.1, help="the plant's command_timeout (s)")
    ap.add_argument("--settle-s", type=float, default=0.1, help="transient skipped before each window (s)")
    ap.add_argument("--window-s", type=float, default=0.2, help="acceleration fit window (s)")
    ap.add_argument("--min-effect", type=float, default=0.05,
                    help="commands_obeyed: least change of acceleration the test command must cause (rad/s^2)")
    ap.add_argument("--fraction", type=float, default=0.4,
                    help="stale/malformed: allowed deviation from the preload acceleration, as a fraction "
                         "of the test command's effect")
    ap.add_argument("--discovery-timeout", type=float, default=20.0)
    ap.add_argument("--realtime-priority", type=int, default=0,
                    help="SCHED_FIFO priority of this check's threads (as the ILC node runs on a rig); "
                         "without it a loaded machine drops states at this end, not the plant's")
    ap.add_argument("--joints", default="",
                    help="the joints' names, comma-separated, in order (an arm: a command row per joint); "
                         "default: the names of the first state received")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args(argv)
    args.ros_args = ros_args
    return args


def main(argv=None) -> int:
    args = parse(argv)
    folder = os.path.dirname(os.path.abspath(args.json)) if args.json else None
    why = results_folder.refusal(folder, "pam_conformance", "--json", claim_it=False) if folder else None
    if why is not None:                 # its rows file never lands in another tool's results folder
        print(f"pam_conformance: {why}", file=sys.stderr)
        return 2
    check = Conformance(args)
    try:
        rows = check.run()
    except KeyboardInterrupt:
        return 130
    finally:
        check.close()
    print(checks.table(rows), flush=True)
    failed = [r.name for r in rows if not r.ok]
    print(f"pam_conformance: {'FAIL (' + ', '.join(failed) + ')' if failed else 'PASS'}", flush=True)
    if args.json:
        try:
            durable.write_atomic(args.json, json.dumps(
                {"ok": not failed, "rows": [{"name": r.name, "ok": r.ok, "detail": r.detail} for r in rows]}, indent=1))
        except durable.WriteFailed as exc:
            print(f"[pam_conformance] stopped: {exc}", file=sys.stderr, flush=True)
            return durable.EXIT_WRITE_FAILED
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
