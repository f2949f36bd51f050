"""What pam_live forwards, ROS-free: the decimated per-sample record of the loop and the loop
health drawn from /diagnostics (the bridge node is a shell over these).

The loop record of sample i joins what two messages say about it: the ILC's state (``i``, the
measured angle x1 it was given, eps1, u and the valve voltages, pam/ilc/state) and the reference
x1d(i) of the running trial (pam/reference); for an ILC state without x1, the measured angle of
the same stamp (pam/joint_state: :attr:`LiveLoop.wants_joint_state`).  One sample in
``decimate`` is forwarded (100 Hz of a 1 kHz loop by default): a plot needs no more, and the
bridge must never load the machine that runs the loop.

An arm's ILC state names every joint's fields (``i``, ``k``, ``<joint>.x1``, ``<joint>.x1d``,
``<joint>.eps1``, ..., ``<joint>.valve_left``: pam_core.ilc.arm_controller_side), so each
forwarded sample gives a record per joint, of a lone joint's fields, from that one message
(:class:`ArmLoopRecords`).  :class:`LiveLoop` serves either: one joint's records on
``/pam/live/loop``, an arm's on ``/pam/live/loop/<joint>`` (:func:`loop_channel`), once it knows
the stack's joints, and refuses a record of other joints or of missing fields whole.
"""
from __future__ import annotations

import math

import numpy as np

from pam_contract import cdr

LOOP_FIELDS = ("k", "i", "t", "x1", "x1d", "e1", "eps1", "b_eps", "neg_b_eps", "u", "u_l", "u_r")
LOOP_CHANNEL = "/pam/live/loop"
ARM_NEEDS = ("x1", "x1d", "valve_left", "valve_right")     # what an arm's record must carry of every joint
ARM_FIELDS = ARM_NEEDS + ("eps1", "u")                      # what a joint's record is built from


def loop_channel(joint: str | None) -> str:
    """The channel of a joint's loop records: ``/pam/live/loop`` for one joint (None)."""
    return LOOP_CHANNEL if joint is None else f"{LOOP_CHANNEL}/{joint}"


class NotALoopRecord(ValueError):
    """An ILC state that does not fit the stack's joints; ``kind`` as pam_contract's refusals."""

    def __init__(self, kind: str, reason: str):
        super().__init__(reason)
        self.kind = kind


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


class LoopRecords:
    """Joins and decimates the per-sample messages of the running trial."""

    def __init__(self, decimate: int, b_eps: float | None = None, keep: int = 512):
        if decimate < 1:
            raise ValueError(f"decimate={decimate}: must be >= 1")
        self.decimate, self.b_eps, self.keep = int(decimate), b_eps, keep
        self.k, self.dt_ns = None, None
        self._x1 = {}                    # stamp -> x1 of the most recent states
        self._held = []                  # (k, i, x1, fields) waiting for the reference of their trial
        self.seen = self.sent = 0

    def on_status(self, status: dict) -> None:
        if status.get("phase") == "running":
            self.k = int(status["k"])
            self.dt_ns = int(round(float(status["dt"]) * 1e9))

    def on_reference(self, k: int, x1d, t=None) -> list:
        """The reference of trial k; returns the records of k held back until it arrived (a reliable
        latched message can reach this process after the first best-effort states of its trial)."""
        self.reference = (int(k), np.asarray(x1d, dtype=float), None if t is None else np.asarray(t, dtype=float))
        held, self._held = [f for f in self._held if f[0] == int(k)], [f for f in self._held if f[0] > int(k)]
        return [rec for rec in (self._complete(*h) for h in held) if rec is not None]

    def on_joint_state(self, stamp_ns: int, x1: float) -> None:
        # every recent state, by stamp: the controller's sample index counts from the first state at or
        # after start_ns, which need not be start_ns itself, so the join is by stamp, not by index
        self._x1[stamp_ns] = x1
        if len(self._x1) > self.keep:
            self._x1.pop(next(iter(self._x1)))

    def on_controller_state(self, stamp_ns: int, fields: dict) -> dict | None:
        """The record of this sample when it is one of the forwarded ones, else None."""
        self.seen += 1
        i = int(fields.get("i", -1))
        # the ILC's record names its trial and the state it was given; a record without "k" leans on
        # the status and on the joint state of the same stamp (which may arrive after it)
        k = int(fields["k"]) if "k" in fields else self.k
        if i < 0 or i % self.decimate or k is None:
            return None
        x1 = self._x1.pop(stamp_ns, None)
        if "x1" in fields:
            x1 = fields["x1"]
        ref = getattr(self, "reference", None)
        if ref is None or ref[0] < k:
            if len(self._held) < self.keep:
                self._held.append((k, i, x1, fields))
            return None
        return self._complete(k, i, x1, fields)

    def _complete(self, k: int, i: int, x1, fields: dict) -> dict | None:
        ref = getattr(self, "reference", None)
        if ref is None or ref[0] != k:
            return None
        x1d = float(ref[1][i]) if i < len(ref[1]) else None
        if ref[2] is not None and i < len(ref[2]):
            t = float(ref[2][i])
        else:
            t = i * self.dt_ns * 1e-9 if self.dt_ns else None
        self.sent += 1
        return loop_record(k, i, t, x1, x1d, fields.get("eps1"), self.b_eps, fields.get("u"),
                           fields.get("valve_left"), fields.get("valve_right"))


def loop_record(k, i, t, x1, x1d, eps1, b_eps, u, u_l, u_r) -> dict:
    """The record of LOOP_FIELDS: e1 = x1 - x1d, the band ±b_eps; a float that is not finite is None."""
    rec = {"k": k, "i": i, "t": t, "x1": x1, "x1d": x1d,
           "e1": x1 - x1d if x1 is not None and x1d is not None else None,
           "eps1": eps1, "b_eps": b_eps, "neg_b_eps": -b_eps if b_eps is not None else None,
           "u": u, "u_l": u_l, "u_r": u_r}
    return {key: (_num(v) if isinstance(v, float) else v) for key, v in rec.items()}


def _count(fields: dict, name: str) -> int:
    """The field ``name`` (a sample index or trial) as an int >= 0; NotALoopRecord otherwise."""
    v = fields.get(name)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0 or v != int(v):
        raise NotALoopRecord("record", f"{name}={v!r}: not a count")
    return int(v)


class ArmLoopRecords:
    """The records per joint of an arm's ILC states: ``joints`` the stack's, in order; the trial's
    period, b_eps, the decimation and the counts are ``lone``'s (a :class:`LoopRecords`)."""

    def __init__(self, joints, lone: LoopRecords):
        self.joints, self.lone = tuple(joints), lone
        self._names = {j: {f: f"{j}.{f}" for f in ARM_FIELDS} for j in self.joints}
        self._fits = None                   # the field names of the last state that fitted

    def records(self, fields: dict) -> list:
        """[(joint, record)] of this sample when it is one of the forwarded ones, else [];
        NotALoopRecord for a state that is not one of these joints' (nothing of it forwarded)."""
        lone = self.lone
        lone.seen += 1
        i = _count(fields, "i")
        if i % lone.decimate:
            return []
        self._check(fields)
        k = _count(fields, "k")
        t = i * lone.dt_ns * 1e-9 if lone.dt_ns else None
        out = []
        for joint in self.joints:
            n = self._names[joint]
            out.append((joint, loop_record(k, i, t, fields[n["x1"]], fields[n["x1d"]], fields.get(n["eps1"]),
                                           lone.b_eps, fields.get(n["u"]), fields[n["valve_left"]],
                                           fields[n["valve_right"]])))
        lone.sent += 1                      # a sample sent (a record on each joint's channel)
        return out

    def _check(self, fields: dict) -> None:
        keys = tuple(fields)
        if keys == self._fits:              # (the stack's states name the same fields every time)
            return
        named = list(dict.fromkeys(key.split(".", 1)[0] for key in keys if "." in key))
        if not named:
            raise NotALoopRecord("names", f"a lone joint's ILC state, the stack's joints are {list(self.joints)}")
        if named != list(self.joints):
            raise NotALoopRecord("names", f"an ILC state of the joints {named}, the stack's are {list(self.joints)}")
        for joint in self.joints:
            missing = [f for f in ARM_NEEDS if self._names[joint][f] not in fields]
            if missing:
                raise NotALoopRecord("names", f"an ILC state without {', '.join(f'{joint}.{f}' for f in missing)}")
        self._fits = keys


class LiveLoop:
    """The loop records of a stack of one joint or an arm, as ``[(channel, record)]``.  ``joints``:
    the stack's (``()`` one joint), or None until :meth:`learn` gives them; one joint's records go
    through :class:`LoopRecords` meanwhile, an arm's wait (up to ``keep``).  A record that does not
    fit the joints is refused through ``refuse(what, kind, reason)`` and not forwarded."""

    WHAT = "record on pam/ilc/state"

    def __init__(self, decimate: int, b_eps: float | None = None, joints=None, refuse=None, keep: int = 512):
        self.lone = LoopRecords(decimate, b_eps, keep)
        self.refuse = refuse or (lambda what, kind, reason: None)
        self.joints, self.arm, self._waiting = None, None, []
        self.wants_joint_state = False      # a lone joint's ILC state without x1 came: x1 by stamp from the plant's
        if joints is not None:
            self.learn(joints)

    def learn(self, joints) -> list:
        """The stack's joints (``()``: one joint); returns the records of the arm's states that waited."""
        if self.joints is not None:
            return []
        self.joints = tuple(joints)
        self.arm = ArmLoopRecords(self.joints, self.lone) if self.joints else None
        self._channels = {j: loop_channel(j) for j in self.joints}
        waiting, self._waiting = self._waiting, []
        return [out for stamp, fields in waiting for out in self.on_controller_state(stamp, fields)]

    def channels(self) -> list:
        """The loop channels of the stack's joints (the one-joint channel while they are not known)."""
        return [loop_channel(j) for j in self.joints] if self.joints else [LOOP_CHANNEL]

    def on_controller_state(self, stamp_ns: int, fields: dict) -> list:
        if self.arm is not None:
            try:
                return [(self._channels[j], rec) for j, rec in self.arm.records(fields)]
            except NotALoopRecord as exc:
                self.refuse(self.WHAT, exc.kind, str(exc))
                return []
        per_joint = any("." in key for key in fields)
        if self.joints is None and per_joint:
            if len(self._waiting) < self.lone.keep:
                self._waiting.append((stamp_ns, fields))
            return []
        if per_joint:
            names = list(dict.fromkeys(key.split(".", 1)[0] for key in fields if "." in key))
            self.refuse(self.WHAT, "names", f"an ILC state of the joints {names}, the stack has one joint")
            return []
        if "i" in fields:                    # (LoopRecords drops a state without one: not a sample)
            try:
                _count(fields, "i")
                if "k" in fields:
                    _count(fields, "k")
            except NotALoopRecord as exc:
                self.refuse(self.WHAT, exc.kind, str(exc))
                return []
        if "x1" not in fields:
            self.wants_joint_state = True
        rec = self.lone.on_controller_state(stamp_ns, fields)
        return [] if rec is None else [(LOOP_CHANNEL, rec)]

    def on_reference(self, k: int, x1d, t=None) -> list:
        return [(LOOP_CHANNEL, rec) for rec in self.lone.on_reference(k, x1d, t)]

    def on_joint_state(self, stamp_ns: int, x1: float) -> None:
        self.lone.on_joint_state(stamp_ns, x1)


def _value(text: str):
    try:
        v = float(text)
    except ValueError:
        return text
    return v if math.isfinite(v) else None


def health_record(statuses) -> dict:
    """{node: {"level", "message", <key>: value}} from /diagnostics statuses
    ``(name, level, message, {key: text})`` named ``"<node>: <task>"``: numbers as numbers."""
    out = {}
    for name, level, message, values in statuses:
        node = name.split(":", 1)[0].strip() or name
        out[node] = {"level": int(level), "message": message, **{k: _value(v) for k, v in values.items()}}
    return out


def check_arm_summary(entry: dict, joints) -> None:
    """NotALoopRecord unless ``entry`` (pam/trial/arm_summary's JSON object) is a trial of ``joints``:
    ``k`` a count and ``joints`` an entry per joint, in their order, each naming its joint and
    giving its J as a number or null (a trial that stopped before t_delta)."""
    _count(entry, "k")
    per_joint = entry.get("joints")
    named = None
    if isinstance(per_joint, list):
        named = [e.get("joint") if isinstance(e, dict) else None for e in per_joint]
    if named != list(joints):
        raise NotALoopRecord("names", f"an arm summary of the joints {named}, the stack's are {list(joints)}")
    for e in per_joint:
        if not (e.get("J") is None or (isinstance(e["J"], (int, float)) and not isinstance(e["J"], bool))):
            raise NotALoopRecord("record", f"an arm summary with joint {e['joint']}'s J={e['J']!r}, not a number")


class NamedValuesReader:
    """(stamp_ns, {name: value}) of a serialized named-values JointState (pam/ilc/state: name[j]
    the field, position[j] its value), read in one unpack while the names stay those of the last
    state (pam_contract.cdr.Layout), else read whole (pam_contract.cdr.read_joint_state); None for
    bytes that encoding does not read (the caller's rclpy deserializer then)."""

    def __init__(self):
        self._layout, self._names = None, ()

    def read(self, data):
        fast = self._layout.read(data) if self._layout is not None else None
        if fast is not None:
            sec, nanosec, position = fast[0], fast[1], fast[2]
            names = self._names
        else:
            try:
                sec, nanosec, names, position, velocity, effort = cdr.read_joint_state(data)
            except cdr.NotThisEncoding:
                return None
            if len(position) != len(names):
                return None
            self._names = tuple(names)
            self._layout = cdr.Layout("", self._names, (len(position), len(velocity), len(effort)))
        return sec * 1_000_000_000 + nanosec, dict(zip(names, position))
