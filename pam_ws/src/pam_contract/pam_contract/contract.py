"""The topic contract between the plant (or a rig's sensor/valve drivers), the reference node and
the ILC node: names, standard message types, QoS, and message <-> number conversion.

Every node builds its messages and reads them through these functions only, so the contract
lives in one place (documented in docs/interfaces.md).  Names are relative: in the root
namespace they resolve to ``/pam/...``; ``--ros-args -r __ns:=/rig1`` moves a whole stack and
``-r pam/joint_state:=/other`` remaps one name.  Stamps are integers in nanoseconds of the
node clock (system time in realtime mode, ``/clock`` in lockstep mode).
"""
from __future__ import annotations

import array
import json
import math
import struct
from itertools import chain

import numpy as np
from builtin_interfaces.msg import Duration, Time
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from pam_interfaces.msg import PlantLoop, TrialStatus, TrialSummary

from pam_contract import cdr
from pam_core import strict_json
from pam_core.trial_lifecycle import ARM_FACTS, PHASES, status_record   # the trial status record: one builder, ROS-free
from pam_core.trial_lifecycle import NO_TRIAL, TRIAL_ID_LEN, is_trial_id, new_trial_id   # noqa: F401 (the contract's)

# -- names ---------------------------------------------------------------------------------
JOINT_STATE = "pam/joint_state"          # sensor_msgs/JointState, plant -> ILC, reference
VALVE_COMMAND = "pam/valve_command"      # sensor_msgs/JointState, ILC -> plant
PLANT_RESET = "pam/plant/reset"          # std_srvs/Trigger, on the plant
TRIAL_RESET = "pam/trial/reset"          # std_srvs/Trigger, on the reference node
REFERENCE = "pam/reference"              # trajectory_msgs/JointTrajectory, latched
TRIAL_STATUS = "pam/trial/status"        # pam_interfaces/TrialStatus, latched (pam_contract.records)
ILC_STATE = "pam/ilc/state"              # sensor_msgs/JointState, decimated, named fields (x1d, x2d too)
TRIAL_SUMMARY = "pam/trial/summary"      # pam_interfaces/TrialSummary, one per trial
ARM_SUMMARY = "pam/trial/arm_summary"    # std_msgs/String (strict JSON), an arm's whole entry per trial; RECORD_QOS
TRIAL_TRACE = "pam/ilc/trace"            # std_msgs/Float64MultiArray, one per trial
ILC_SIGNALS = "pam/ilc/signals"          # std_msgs/Float64MultiArray, every sample's signals in blocks
PLANT_LOOP = "pam/plant/loop"            # pam_interfaces/PlantLoop, loop figures per trial
CLOCK = "/clock"                         # rosgraph_msgs/Clock, lockstep only (from the plant)

JOINT_NAME = "pam_joint"
VALVE_NAMES = ("valve_left", "valve_right")
TRACE_SIGNALS = ("x1", "x2", "u", "u_l", "u_r", "x1d", "x2d", "dx2d")
ARM_REFERENCE_FACTS = ARM_FACTS       # per joint, in an arm's reference (the reset answer's)

TYPES = {JOINT_STATE: JointState, VALVE_COMMAND: JointState, REFERENCE: JointTrajectory,
         TRIAL_STATUS: TrialStatus, ILC_STATE: JointState, TRIAL_SUMMARY: TrialSummary,
         ILC_SIGNALS: Float64MultiArray,
         TRIAL_TRACE: Float64MultiArray, PLANT_LOOP: PlantLoop, CLOCK: Clock}
SERVICES = {PLANT_RESET: Trigger, TRIAL_RESET: Trigger}

# -- QoS -----------------------------------------------------------------------------------
# The loop: newest sample only, never a retransmission that arrives after the next one.
LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)
# State of the experiment (reference of trial k, trial status): late joiners get the last one.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Per-trial records (summary, loop figures): none lost, the last 100 kept for late joiners.
RECORD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Per-trial traces (hundreds of kB each): reliable, not kept.
TRACE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)


def trace_qos(joints: int = 1) -> QoSProfile:
    """The trace topic's QoS for a stack of ``joints`` joints: TRACE_QOS, its depth at least two
    trials' traces (an arm publishes one per joint at each trial's end: none may be pushed out of a
    writer's or reader's history before it was taken)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(TRACE_QOS.depth, 2 * int(joints)),
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)


# -- stamps --------------------------------------------------------------------------------
def to_time(ns: int) -> Time:
    ns = int(ns)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def from_time(t) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def sample_index(stamp_ns: int, start_ns: int, dt_ns: int) -> int:
    """Which control sample i of the trial started at ``start_ns`` a stamp belongs to."""
    return int(round((stamp_ns - start_ns) / dt_ns))


def period_ns(dt: float) -> int:
    return int(round(dt * 1e9))


# -- joint state and valve command ---------------------------------------------------------
def joint_state_msg(stamp_ns: int, x1: float, x2: float) -> JointState:
    """x1 = angle (rad) in position, x2 = angular velocity (rad/s) in velocity; effort is
    filled (0) because Fast DDS pads empty float64 arrays (platform notes, bags)."""
    msg = JointState()
    msg.header.stamp = to_time(stamp_ns)
    msg.name = [JOINT_NAME]
    msg.position = [float(x1)]
    msg.velocity = [float(x2)]
    msg.effort = [0.0]
    return msg


class _PeriodSlots:
    """The two per-period messages and where their two values go: the joint state's position[0]
    and velocity[0] (x1, x2), the valve command's effort[0] and effort[1] (u_l, u_r)."""

    __slots__ = ()

    @classmethod
    def joint_state(cls):
        return cls(joint_state_msg(0, 0.0, 0.0), "position", 0, "velocity", 0)

    @classmethod
    def valve_command(cls):
        return cls(valve_command_msg(0, 0.0, 0.0, NO_TRIAL), "effort", 0, "effort", 1)


class PeriodMessage(_PeriodSlots):
    """One preallocated message of a per-period topic, filled again each period: building a
    JointState costs several times more than filling one, and ``publish()`` serializes the message
    at once, so the same object can be filled and published again right after.  The content is
    what :func:`joint_state_msg` / :func:`valve_command_msg` build; only stamp and values change.

        state = PeriodMessage.joint_state();   pub.publish(state.fill(stamp_ns, x1, x2))
        cmd = PeriodMessage.valve_command();   pub.publish(cmd.fill(stamp_ns, u_l, u_r))
    """

    __slots__ = ("msg", "_stamp", "_a", "_b", "_ia", "_ib")

    def __init__(self, msg: JointState, a: str, ia: int, b: str, ib: int):
        self.msg, self._stamp = msg, msg.header.stamp
        self._a, self._b, self._ia, self._ib = getattr(msg, a), getattr(msg, b), ia, ib

    def fill(self, stamp_ns: int, a: float, b: float) -> JointState:
        st = self._stamp
        st.sec, st.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self._a[self._ia] = a
        self._b[self._ib] = b
        return self.msg

    def trial(self, trial_id: str) -> None:
        """The valve command's trial id (header.frame_id), from now on."""
        self.msg.header.frame_id = _checked_trial_id(trial_id)


class _SerializedJointState:
    """A JointState serialized once (pam_contract.cdr), whose stamp and float64 values are then
    written in place: what goes out each time is ``bytes`` for ``publish()`` (no message object
    converted, nothing serialized)."""

    __slots__ = ("_buf", "_offsets")

    def __init__(self, msg: JointState, free_frame: bool = False):
        st = msg.header.stamp
        self._buf, self._offsets = cdr.write_joint_state(st.sec, st.nanosec, msg.header.frame_id, msg.name,
                                                         msg.position, msg.velocity, msg.effort, free_frame)

    def _stamped(self, stamp_ns: int) -> bytearray:
        buf = self._buf
        cdr.STAMP.pack_into(buf, cdr.STAMP_OFFSET, *divmod(int(stamp_ns), 1_000_000_000))
        return buf


class PeriodCdr(_SerializedJointState, _PeriodSlots):
    """:class:`PeriodMessage` as the bytes on the wire: the content of :func:`joint_state_msg` /
    :func:`valve_command_msg`, stamp and two values written in place each period.

        state = PeriodCdr.joint_state();   pub.publish(state.fill(stamp_ns, x1, x2))
        cmd = PeriodCdr.valve_command();   pub.publish(cmd.fill(stamp_ns, u_l, u_r))
    """

    __slots__ = ("_ia", "_ib")
    _F64 = struct.Struct("<d")

    def __init__(self, msg: JointState, a: str, ia: int, b: str, ib: int):
        super().__init__(msg, free_frame=msg.name == _VALVE_ORDER)    # the valve command's trial id
        self._ia, self._ib = self._offsets[a] + 8 * ia, self._offsets[b] + 8 * ib

    def trial(self, trial_id: str) -> None:
        """The valve command's trial id (header.frame_id), written in place, from now on."""
        at = self._offsets["frame_id"]
        self._buf[at:at + TRIAL_ID_LEN] = _checked_trial_id(trial_id).encode("ascii")

    def fill(self, stamp_ns: int, a: float, b: float) -> bytes:
        buf = self._buf                 # _stamped's write, here in line: every period's message
        cdr.STAMP.pack_into(buf, cdr.STAMP_OFFSET, *divmod(int(stamp_ns), 1_000_000_000))
        pack = self._F64.pack_into
        pack(buf, self._ia, a)
        pack(buf, self._ib, b)
        return bytes(buf)


class BadMessage(ValueError):
    """A message refused by the contract; ``kind`` (one of BAD_KINDS) is what the nodes count."""

    def __init__(self, kind: str, reason: str):
        super().__init__(reason)
        self.kind = kind


# why a message is refused (docs/interfaces.md, "Faults and safe behaviour")
# "record": a record that is not one: a reset answer that is not a strict JSON object, a field its
# reader needs missing, a typed record (status, summary, loop figures: pam_contract.records) with a
# phase outside its constants or an oversize text; the trial identity (docs/hardware-contract.md):
# "foreign_trial" a command, status or reference of a trial that is not the current one (another
# id, none, or a source other than the stack's reference node: "foreign_source"),
# "previous_trial" a late command of the trial just ended, "outside_window" a command stamped
# outside the current trial's window, "ahead_of_clock" one stamped more than a period ahead of
# the plant's clock
BAD_KINDS = ("names", "length", "non_finite", "stamp_backwards", "reference_grid", "encoding", "record",
             "foreign_trial", "foreign_source", "previous_trial", "outside_window", "ahead_of_clock")


def _checked_trial_id(trial_id: str) -> str:
    """``trial_id`` when it is a trial id or NO_TRIAL (the wire layout's length), else ValueError."""
    if trial_id != NO_TRIAL and not is_trial_id(trial_id):
        raise ValueError(f"trial id {trial_id!r} is not {TRIAL_ID_LEN} lowercase hex characters")
    return trial_id


def joint_state_from(msg: JointState):
    """(stamp_ns, x1, x2); BadMessage unless ``name`` is exactly the pam joint, position and
    velocity hold one value per name, and both are finite."""
    st = msg.header.stamp
    return _joint_state_values(st.sec, st.nanosec, msg.name, msg.position, msg.velocity)


def joint_state_from_cdr(data: bytes):
    """:func:`joint_state_from` of a serialized JointState (a ``raw=True`` subscription's bytes):
    bytes of the layout the plant writes (the contract's name, one position and velocity) in one
    unpack, any others (and a value that is not finite: its refusal) by the general reader."""
    v = _JOINT_STATE_LAYOUT.unpack(data)
    if v is not None:
        x1, x2 = v[_X1_AT], v[_X2_AT]
        if math.isfinite(x1) and math.isfinite(x2):
            return v[1] * 1_000_000_000 + v[2], x1, x2
    sec, nanosec, names, pos, vel, _ = _serialized_fields(data, _JOINT_STATE_LAYOUT)
    return _joint_state_values(sec, nanosec, names, pos, vel)


def _joint_state_values(sec, nanosec, names, pos, vel):
    if len(names) != 1 or names[0] != JOINT_NAME:
        raise BadMessage("names", f"joint state names {list(names)}, expected exactly {[JOINT_NAME]}")
    if len(pos) != 1 or len(vel) != 1:
        raise BadMessage("length", f"joint state has {len(pos)} positions and {len(vel)} velocities for 1 name")
    x1, x2 = float(pos[0]), float(vel[0])
    if not (math.isfinite(x1) and math.isfinite(x2)):
        raise BadMessage("non_finite", f"joint state not finite: x1={x1}, x2={x2}")
    return sec * 1_000_000_000 + nanosec, x1, x2


def _layout_of(msg: JointState) -> cdr.Layout:
    return cdr.Layout(msg.header.frame_id, msg.name, (len(msg.position), len(msg.velocity), len(msg.effort)))


def _serialized_fields(data: bytes, layout: cdr.Layout) -> tuple:
    """(sec, nanosec, names, position, velocity, effort) of a serialized JointState: read by
    :mod:`pam_contract.cdr`, first as the ``layout`` the loop nodes write (one unpack), else in
    general, or, for bytes it does not read (another encapsulation), by rclpy's deserializer;
    BadMessage("encoding") when that cannot read them either."""
    fast = layout.read(data)
    if fast is not None:
        sec, nanosec, pos, vel, effort = fast
        return sec, nanosec, layout.names, pos, vel, effort
    f = _serialized_framed(data)
    return f[:2] + f[3:]


def _serialized_framed(data: bytes) -> tuple:
    """(sec, nanosec, frame_id bytes, names, position, velocity, effort) of a serialized
    JointState by the general reader, else by rclpy's deserializer; BadMessage("encoding")."""
    try:
        return cdr.read_joint_state_framed(data)
    except cdr.NotThisEncoding:
        pass
    from rclpy.serialization import deserialize_message

    try:
        msg = deserialize_message(bytes(data), JointState)
    except Exception as exc:    # the rmw's error for bytes that are no JointState
        raise BadMessage("encoding", f"{len(data)} bytes that are not a JointState: {exc}") from exc
    st = msg.header.stamp
    return st.sec, st.nanosec, msg.header.frame_id.encode("utf-8"), msg.name, msg.position, msg.velocity, msg.effort


def valve_command_msg(stamp_ns: int, u_l: float, u_r: float, trial_id: str) -> JointState:
    """The valve voltages of (1), volts, in effort; stamped with the state sample it answers and,
    in header.frame_id, the id of the trial it belongs to (the plant applies no other trial's)."""
    msg = JointState()
    msg.header.stamp = to_time(stamp_ns)
    msg.header.frame_id = _checked_trial_id(trial_id)
    msg.name = list(VALVE_NAMES)
    msg.position = [0.0, 0.0]
    msg.velocity = [0.0, 0.0]
    msg.effort = [float(u_l), float(u_r)]
    return msg


_VALVE_ORDER = list(VALVE_NAMES)
# the layouts of the two per-period messages as this package writes them (the fast path of the readers)
_JOINT_STATE_LAYOUT = _layout_of(joint_state_msg(0, 0.0, 0.0))
_VALVE_COMMAND_LAYOUT = cdr.Layout(NO_TRIAL, VALVE_NAMES, (2, 2, 2), free_frame=True)   # any trial id
_X1_AT, _X2_AT = _JOINT_STATE_LAYOUT.at("position"), _JOINT_STATE_LAYOUT.at("velocity")
_U_AT, _TRIAL_AT = _VALVE_COMMAND_LAYOUT.at("effort"), _VALVE_COMMAND_LAYOUT.at("frame_id")  # u_l, u_r in order


def valve_command_from(msg: JointState):
    """(stamp_ns, u_l, u_r, trial), channels found by name, ``trial`` the header.frame_id as
    bytes (the trial id's ASCII characters, compared by the plant as they are).  Refused as a
    whole (BadMessage), never one channel applied, unless ``name`` holds each valve channel exactly
    once and nothing else, ``effort`` has one value per name and both values are finite
    (docs/hardware-contract.md); which trial it belongs to is the plant's rule (PlantSide.command)."""
    st = msg.header.stamp
    return _valve_command_values(st.sec, st.nanosec, msg.name, msg.effort, msg.header.frame_id.encode("utf-8"))


def valve_command_from_cdr(data: bytes):
    """:func:`valve_command_from` of a serialized JointState (a ``raw=True`` subscription's bytes):
    bytes of the layout the ILC node writes (any trial id) in one unpack, any others (and a value
    that is not finite: its refusal) by the general readers."""
    v = _VALVE_COMMAND_LAYOUT.unpack(data)
    if v is not None:
        u_l, u_r = v[_U_AT], v[_U_AT + 1]
        if math.isfinite(u_l) and math.isfinite(u_r):
            return v[1] * 1_000_000_000 + v[2], u_l, u_r, v[_TRIAL_AT]
    fast = _VALVE_COMMAND_LAYOUT.read_framed(data)
    if fast is not None:
        sec, nanosec, trial, _, _, effort = fast
        names = _VALVE_ORDER
    else:
        sec, nanosec, trial, names, _, _, effort = _serialized_framed(data)
    return _valve_command_values(sec, nanosec, names, effort, trial)


def _valve_command_values(sec, nanosec, names, effort, trial):
    if names == _VALVE_ORDER and len(effort) == 2:        # the contract's own order (every period)
        u_l, u_r = float(effort[0]), float(effort[1])
    else:
        names = list(names)
        if sorted(names) != sorted(VALVE_NAMES):
            raise BadMessage("names", f"valve command names {names}, expected exactly {list(VALVE_NAMES)}")
        if len(effort) != len(names):
            raise BadMessage("length", f"valve command has {len(effort)} efforts for {len(names)} names")
        u_l, u_r = float(effort[names.index(VALVE_NAMES[0])]), float(effort[names.index(VALVE_NAMES[1])])
    if not (math.isfinite(u_l) and math.isfinite(u_r)):
        raise BadMessage("non_finite", f"valve command not finite: {VALVE_NAMES[0]}={u_l}, {VALVE_NAMES[1]}={u_r}")
    return sec * 1_000_000_000 + nanosec, u_l, u_r, trial


# -- an arm: N named joints, 2N named valves ---------------------------------------------------
def arm_valve_names(joints) -> tuple:
    """The valve channels of the joints ``joints`` (in order): ``<joint>_left``, ``<joint>_right``
    per joint; the one pam joint's are today's VALVE_NAMES."""
    joints = tuple(joints)
    if joints == (JOINT_NAME,):
        return VALVE_NAMES
    return tuple(f"{j}_{side}" for j in joints for side in ("left", "right"))


class ArmCdr(_SerializedJointState):
    """A per-period message of an arm as the bytes on the wire, stamp and 2N values written in
    place: the joint state (x1_j in position[j], x2_j in velocity[j]) or the valve command (u_l_j
    in effort[2j], u_r_j in effort[2j+1], the trial id in header.frame_id).  For the one pam joint
    its bytes are :class:`PeriodCdr`'s."""

    __slots__ = ("_a", "_b")

    def __init__(self, msg: JointState, a: str, b: str, stride: int):
        super().__init__(msg, free_frame=b == "effort")
        n = len(msg.name)                   # a value per name in ``a`` (and in ``b`` when it is another array)
        self._a = (struct.Struct(f"<{n}d"), self._offsets[a])
        self._b = (struct.Struct(f"<{n}d"), self._offsets[b]) if stride == 1 else None

    def trial(self, trial_id: str) -> None:
        """The valve command's trial id (header.frame_id), written in place, from now on."""
        at = self._offsets["frame_id"]
        self._buf[at:at + TRIAL_ID_LEN] = _checked_trial_id(trial_id).encode("ascii")

    def fill(self, stamp_ns: int, a, b) -> bytes:
        buf = self._buf                 # _stamped's write, here in line: every period's message
        cdr.STAMP.pack_into(buf, cdr.STAMP_OFFSET, *divmod(int(stamp_ns), 1_000_000_000))
        packer, at = self._a
        if self._b is None:             # the command: left and right interleaved per joint
            packer.pack_into(buf, at, *chain.from_iterable(zip(a, b)))
        else:
            packer.pack_into(buf, at, *a)
            self._b[0].pack_into(buf, self._b[1], *b)
        return bytes(buf)


class ArmContract:
    """The joint state and valve command of the joints ``joints`` (names, in order): what the
    plant and every node of an arm build and read.  ``pam/joint_state`` names every joint once, in
    this order, position and velocity one value per joint; ``pam/valve_command`` names every valve
    of :func:`arm_valve_names` once, in any order (found by name), effort one value per name.
    A message whose names or lengths are not these is refused whole (BadMessage: ``names``,
    ``length``, ``non_finite``, ``encoding``), never one joint applied.  For ``[JOINT_NAME]``
    every message is byte for byte the one-joint contract's."""

    def __init__(self, joints):
        self.joints = tuple(joints)
        self.valves = arm_valve_names(self.joints)
        n = len(self.joints)
        self._state_layout = _layout_of(self.state_msg(0, [0.0] * n, [0.0] * n))
        self._command_layout = cdr.Layout(NO_TRIAL, self.valves, (2 * n,) * 3, free_frame=True)
        at = self._command_layout.at("effort")         # the efforts and the trial id in its one unpack
        self._effort, self._trial_at = slice(at, at + 2 * n), self._command_layout.at("frame_id")

    def state_msg(self, stamp_ns: int, x1, x2) -> JointState:
        msg = JointState()
        msg.header.stamp = to_time(stamp_ns)
        msg.name = list(self.joints)
        msg.position = [float(v) for v in x1]
        msg.velocity = [float(v) for v in x2]
        msg.effort = [0.0] * len(self.joints)
        return msg

    def command_msg(self, stamp_ns: int, u_l, u_r, trial_id: str) -> JointState:
        msg = JointState()
        msg.header.stamp = to_time(stamp_ns)
        msg.header.frame_id = _checked_trial_id(trial_id)
        msg.name = list(self.valves)
        msg.position = [0.0] * len(self.valves)
        msg.velocity = [0.0] * len(self.valves)
        msg.effort = [float(v) for pair in zip(u_l, u_r) for v in pair]
        return msg

    def state_cdr(self) -> ArmCdr:
        n = len(self.joints)
        return ArmCdr(self.state_msg(0, [0.0] * n, [0.0] * n), "position", "velocity", 1)

    def command_cdr(self) -> ArmCdr:
        n = len(self.joints)
        return ArmCdr(self.command_msg(0, [0.0] * n, [0.0] * n, NO_TRIAL), "effort", "effort", 2)

    def state_from(self, msg: JointState):
        st = msg.header.stamp
        return self._state_values(st.sec, st.nanosec, msg.name, msg.position, msg.velocity)

    def state_from_cdr(self, data: bytes):
        """(stamp_ns, x1 per joint, x2 per joint) of a serialized joint state; BadMessage."""
        sec, nanosec, names, pos, vel, _ = _serialized_fields(data, self._state_layout)
        return self._state_values(sec, nanosec, names, pos, vel)

    def _state_values(self, sec, nanosec, names, pos, vel):
        n = len(self.joints)
        if tuple(names) != self.joints:
            raise BadMessage("names", f"joint state names {list(names)}, expected exactly {list(self.joints)}")
        if len(pos) != n or len(vel) != n:
            raise BadMessage("length", f"joint state has {len(pos)} positions and {len(vel)} velocities for "
                                       f"{n} names")
        x1, x2 = tuple(float(v) for v in pos), tuple(float(v) for v in vel)
        if not all(math.isfinite(v) for v in x1 + x2):
            raise BadMessage("non_finite", f"joint state not finite: x1={list(x1)}, x2={list(x2)}")
        return sec * 1_000_000_000 + nanosec, x1, x2

    def command_from(self, msg: JointState):
        st = msg.header.stamp
        return self._command_values(st.sec, st.nanosec, msg.name, msg.effort, msg.header.frame_id.encode("utf-8"))

    def command_from_cdr(self, data: bytes):
        """(stamp_ns, u_l per joint, u_r per joint, trial bytes) of a serialized valve command; BadMessage.
        Bytes of the layout the ILC node writes (any trial id) with finite values in one unpack, any
        others (and a value that is not finite: its refusal) by the general readers."""
        v = self._command_layout.unpack(data)
        if v is not None:
            u = v[self._effort]
            if all(map(math.isfinite, u)):
                return v[1] * 1_000_000_000 + v[2], u[0::2], u[1::2], v[self._trial_at]
            return self._command_values(v[1], v[2], self.valves, u, v[self._trial_at])
        sec, nanosec, trial, names, _, _, effort = _serialized_framed(data)
        return self._command_values(sec, nanosec, names, effort, trial)

    def _command_values(self, sec, nanosec, names, effort, trial):
        names = tuple(names)
        if names != self.valves:
            if sorted(names) != sorted(self.valves):
                raise BadMessage("names", f"valve command names {list(names)}, expected exactly {list(self.valves)}")
            if len(effort) != len(names):
                raise BadMessage("length", f"valve command has {len(effort)} efforts for {len(names)} names")
            at = {name: i for i, name in enumerate(names)}
            effort = [effort[at[v]] for v in self.valves]
        elif len(effort) != len(names):
            raise BadMessage("length", f"valve command has {len(effort)} efforts for {len(names)} names")
        u = [float(v) for v in effort]
        if not all(math.isfinite(v) for v in u):
            bad = [name for name, v in zip(self.valves, u) if not math.isfinite(v)]
            raise BadMessage("non_finite", f"valve command not finite: {', '.join(bad)}")
        return sec * 1_000_000_000 + nanosec, tuple(u[0::2]), tuple(u[1::2]), trial

    # the arm's reference: one JointTrajectory, joint_names = the joints, every point one position,
    # velocity and acceleration per joint; its header.frame_id carries per joint the name of the
    # reference and the plant's facts of the trial (ARM_REFERENCE_FACTS), which the typed trial
    # status carries for one joint only (an arm's status has NaN there)
    def reference_cdr(self, k: int, names, start_ns: int, dt: float, x1d, x2d, dx2d, trial_id: str,
                      facts: dict) -> bytes:
        """The reference of trial k of the arm as the bytes on the wire: ``names`` the reference of
        each joint, x1d, x2d, dx2d of shape (samples, joints), ``facts`` {name: [per joint]} of
        ARM_REFERENCE_FACTS, stamped with ``start_ns`` (sample 0 due) and the plant's ``trial_id``."""
        x1d, x2d, dx2d = (np.asarray(v, dtype=float) for v in (x1d, x2d, dx2d))
        if x1d.ndim != 2 or x1d.shape[1] != len(self.joints) or len(names) != len(self.joints):
            raise ValueError(f"an arm's reference has a column per joint ({len(self.joints)}), got {x1d.shape}")
        info = {"k": int(k), "reference": [str(n) for n in names], "dt": float(dt),
                **{f: [float(v) for v in facts[f]] for f in ARM_REFERENCE_FACTS},
                "trial_id": _checked_trial_id(trial_id)}
        ns = np.arange(len(x1d), dtype=np.int64) * period_ns(dt)
        sec, nanosec = divmod(int(start_ns), 1_000_000_000)
        return cdr.write_trajectory(sec, nanosec, json.dumps(info), list(self.joints), x1d, x2d, dx2d,
                                    ns // 1_000_000_000, ns % 1_000_000_000)

    def reference_from_cdr(self, data: bytes) -> dict:
        """{"k", "reference" (a name per joint), "dt", "trial_id", "t", "x1d", "x2d", "dx2d" (of
        shape (samples, joints)), "facts" ({name: [per joint]})} of a serialized arm reference;
        BadMessage (``names`` for other joints or a header that is not the arm's, ``length``,
        ``reference_grid``, ``non_finite``, ``encoding``), never one joint taken."""
        try:
            fast = cdr.read_trajectory(data)
        except cdr.NotThisEncoding as exc:
            raise BadMessage("encoding", f"{len(data)} bytes that are not a JointTrajectory: {exc}") from exc
        if fast is None:
            from rclpy.serialization import deserialize_message
            try:
                msg = deserialize_message(bytes(data), JointTrajectory)
            except Exception as exc:    # the rmw's error for bytes that are no JointTrajectory
                raise BadMessage("encoding", f"{len(data)} bytes that are not a JointTrajectory: {exc}") from exc
            n = len(self.joints)
            for i, p in enumerate(msg.points):
                if not len(p.positions) == len(p.velocities) == len(p.accelerations) == n:
                    raise BadMessage("length", f"reference point {i} has {len(p.positions)}/{len(p.velocities)}/"
                                               f"{len(p.accelerations)} positions/velocities/accelerations, "
                                               f"expected {n} each")
            raise BadMessage("names", f"reference joint_names {list(msg.joint_names)}, expected exactly "
                                      f"{list(self.joints)}")
        _, _, frame_id, joint_names, x1d, x2d, dx2d, sec, nanosec = fast
        if list(joint_names) != list(self.joints):
            raise BadMessage("names", f"reference joint_names {list(joint_names)}, expected exactly {list(self.joints)}")
        k, dt, info = _reference_head(frame_id, [JOINT_NAME])
        facts = self._reference_facts(info)
        dt_ns = period_ns(dt)
        ns = sec * 1_000_000_000 + nanosec
        off = np.flatnonzero(ns != np.arange(len(ns), dtype=np.int64) * dt_ns)
        if len(off):
            raise _off_grid(int(off[0]), int(ns[off[0]]), dt_ns)
        record = _reference_record(k, dt, info, sec.astype(float) + nanosec.astype(float) * 1e-9, x1d, x2d, dx2d)
        record["facts"] = facts
        return record

    def _reference_facts(self, info: dict) -> dict:
        n = len(self.joints)
        names = info.get("reference")
        if not (isinstance(names, list) and len(names) == n and all(isinstance(v, str) for v in names)):
            raise BadMessage("names", f"an arm's reference names a reference per joint ({n}), got {names!r}")
        facts = {}
        for f in ARM_REFERENCE_FACTS:
            values = info.get(f)
            if not (isinstance(values, list) and len(values) == n
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)):
                raise BadMessage("record", f"an arm's reference has {f}={values!r}, not a number per joint ({n})")
            if not all(math.isfinite(v) for v in values):
                raise BadMessage("non_finite", f"an arm's reference has {f}={values!r}")
            facts[f] = [float(v) for v in values]
        return facts


# -- reference -----------------------------------------------------------------------------
def reference_msg(k: int, name: str, start_ns: int, dt: float, x1d, x2d, dx2d,
                  trial_id: str = NO_TRIAL) -> JointTrajectory:
    """The whole reference of trial k: x1d, x2d, dx2d of every sample i at time_from_start = i dt.

    header.frame_id carries JSON {"k": k, "reference": name, "dt": dt, "trial_id": trial_id};
    header.stamp is the time the trial's sample 0 is due (0 while not known), trial_id the id the
    plant issued at the trial's reset (NO_TRIAL while not known)."""
    msg = JointTrajectory()
    msg.header.stamp = to_time(start_ns)
    msg.header.frame_id = _reference_frame_id(k, name, dt, trial_id)
    msg.joint_names = [JOINT_NAME]
    dt_ns = period_ns(dt)
    points = []
    for i, (p, v, a) in enumerate(zip(np.asarray(x1d, float).tolist(), np.asarray(x2d, float).tolist(),
                                      np.asarray(dx2d, float).tolist())):
        ns = i * dt_ns
        points.append(JointTrajectoryPoint(positions=[p], velocities=[v], accelerations=[a],
                                           time_from_start=Duration(sec=ns // 1_000_000_000,
                                                                    nanosec=ns % 1_000_000_000)))
    msg.points = points
    return msg


def reference_cdr(k: int, name: str, start_ns: int, dt: float, x1d, x2d, dx2d) -> bytearray:
    """:func:`reference_msg` as the bytes on the wire (pam_contract.cdr.write_trajectory), built
    from the arrays at once rather than through 7001 message objects for a 7-s reference at 1 kHz
    (what each way costs: docs/results-log.md).  A bytearray: :func:`stamp_reference` writes the
    stamp and the trial id in place once they are known."""
    x1d, x2d, dx2d = (np.asarray(v, dtype=float) for v in (x1d, x2d, dx2d))
    ns = np.arange(len(x1d), dtype=np.int64) * period_ns(dt)
    sec, nanosec = divmod(int(start_ns), 1_000_000_000)
    return bytearray(cdr.write_trajectory(sec, nanosec, _reference_frame_id(k, name, dt), [JOINT_NAME],
                                          x1d, x2d, dx2d, ns // 1_000_000_000, ns % 1_000_000_000))


def stamp_reference(data: bytearray, start_ns: int, trial_id: str) -> bytes:
    """The serialized reference with header.stamp = ``start_ns`` (the time its sample 0 is due)
    and the trial id of its frame_id = ``trial_id`` (the last field of that JSON, of fixed length)."""
    cdr.STAMP.pack_into(data, cdr.STAMP_OFFSET, *divmod(int(start_ns), 1_000_000_000))
    (length,) = struct.unpack_from("<I", data, cdr.STAMP_OFFSET + 8)     # frame_id's, with its NUL
    at = cdr.STAMP_OFFSET + 12 + length - 1 - len('"}') - TRIAL_ID_LEN
    data[at:at + TRIAL_ID_LEN] = _checked_trial_id(trial_id).encode("ascii")
    return bytes(data)


def _reference_frame_id(k: int, name: str, dt: float, trial_id: str = NO_TRIAL) -> str:
    # trial_id last: stamp_reference finds it at the end of the JSON
    return json.dumps({"k": int(k), "reference": name, "dt": float(dt), "trial_id": _checked_trial_id(trial_id)})


def _reference_head(frame_id: str, joint_names):
    """(k, dt, the frame_id's JSON) of a reference, or BadMessage: its header and joint names."""
    try:
        info = json.loads(frame_id)
        k, dt = int(info["k"]), float(info["dt"])
    except (ValueError, KeyError, TypeError, OverflowError) as exc:
        raise BadMessage("names", f"reference header.frame_id is not {{\"k\", \"reference\", \"dt\", \"trial_id\"}}: "
                                  f"{exc}") from exc
    if list(joint_names) != [JOINT_NAME]:
        raise BadMessage("names", f"reference joint_names {list(joint_names)}, expected exactly {[JOINT_NAME]}")
    if not (math.isfinite(dt) and 0.0 < dt <= _DT_MAX):
        raise BadMessage("reference_grid", f"reference dt={dt} is not a positive period of at most {_DT_MAX} s")
    return k, dt, info


_DT_MAX = 1e6     # s: a larger "period" is refused as reference_grid (in ns it could overflow the grid check)


def _off_grid(i: int, ns: int, dt_ns: int) -> BadMessage:
    return BadMessage("reference_grid", f"reference point {i} at {ns} ns, expected i dt = {i * dt_ns} ns")


def _reference_record(k, dt, info, t, x1d, x2d, dx2d) -> dict:
    if not (np.isfinite(x1d).all() and np.isfinite(x2d).all() and np.isfinite(dx2d).all()):
        raise BadMessage("non_finite", "reference holds NaN or infinite values")
    trial_id = info.get("trial_id", "")
    return {"k": k, "reference": info.get("reference", ""), "dt": dt,
            "trial_id": trial_id if isinstance(trial_id, str) else "", "t": t, "x1d": x1d, "x2d": x2d, "dx2d": dx2d}


def reference_from(msg: JointTrajectory) -> dict:
    """{"k", "reference", "dt", "t", "x1d", "x2d", "dx2d"} (arrays) from a reference message."""
    k, dt, info = _reference_head(msg.header.frame_id, msg.joint_names)
    pts = msg.points
    n = len(pts)
    x1d, x2d, dx2d, t = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    dt_ns = period_ns(dt)
    for i, p in enumerate(pts):
        if len(p.positions) != 1 or len(p.velocities) != 1 or len(p.accelerations) != 1:
            raise BadMessage("length", f"reference point {i} has {len(p.positions)}/{len(p.velocities)}/"
                                       f"{len(p.accelerations)} positions/velocities/accelerations, expected 1 each")
        x1d[i], x2d[i], dx2d[i] = p.positions[0], p.velocities[0], p.accelerations[0]
        ns = from_time(p.time_from_start)
        if ns != i * dt_ns:
            raise _off_grid(i, ns, dt_ns)
        t[i] = p.time_from_start.sec + p.time_from_start.nanosec * 1e-9
    return _reference_record(k, dt, info, t, x1d, x2d, dx2d)


def reference_from_cdr(data: bytes) -> dict:
    """:func:`reference_from` of a serialized reference (a ``raw=True`` subscription's bytes): its
    points read at once when each holds one position, velocity and acceleration and no effort
    (pam_contract.cdr.read_trajectory), else by rclpy's deserializer and :func:`reference_from`;
    BadMessage("encoding") for bytes neither reads.  The same record, or the same refusal."""
    try:
        fast = cdr.read_trajectory(data)
    except cdr.NotThisEncoding:
        fast = None
    if fast is not None:
        _, _, frame_id, joint_names, x1d, x2d, dx2d, sec, nanosec = fast
        k, dt, info = _reference_head(frame_id, joint_names)
        dt_ns = period_ns(dt)
        if (len(sec) - 1) * dt_ns < 2 ** 62:      # the grid in int64 ns (else checked exactly by reference_from)
            ns = sec * 1_000_000_000 + nanosec
            off = np.flatnonzero(ns != np.arange(len(ns), dtype=np.int64) * dt_ns)
            if len(off):
                i = int(off[0])
                raise _off_grid(i, int(ns[i]), dt_ns)
            return _reference_record(k, dt, info, sec.astype(float) + nanosec.astype(float) * 1e-9, x1d, x2d, dx2d)
    from rclpy.serialization import deserialize_message

    try:
        msg = deserialize_message(bytes(data), JointTrajectory)
    except Exception as exc:    # the rmw's error for bytes that are no JointTrajectory
        raise BadMessage("encoding", f"{len(data)} bytes that are not a JointTrajectory: {exc}") from exc
    return reference_from(msg)


# -- named per-period values (controller state) ----------------------------------------------
def named_values_msg(stamp_ns: int, names, values) -> JointState:
    """Self-describing record: name[j] is the field, position[j] its value."""
    msg = JointState()
    msg.header.stamp = to_time(stamp_ns)
    msg.name = list(names)
    msg.position = [float(v) for v in values]
    msg.velocity = [0.0] * len(msg.name)
    msg.effort = [0.0] * len(msg.name)
    return msg


class NamedValuesCdr(_SerializedJointState):
    """:func:`named_values_msg` of fixed field names as the bytes on the wire, stamp and values
    written in place each time it goes out (pam/ilc/state)."""

    __slots__ = ("_values",)

    def __init__(self, names):
        super().__init__(named_values_msg(0, names, [0.0] * len(names)))
        self._values = struct.Struct(f"<{len(names)}d")

    def fill(self, stamp_ns: int, values) -> bytes:
        if len(values) != self._values.size // 8:
            raise ValueError(f"{len(values)} values for {self._values.size // 8} names")
        buf = self._stamped(stamp_ns)
        if len(values):
            self._values.pack_into(buf, self._offsets["position"], *values)
        return bytes(buf)


def named_values_from(msg: JointState) -> dict:
    return dict(zip(msg.name, (float(v) for v in msg.position)))


# -- JSON records (the plant's reset answer, pam_live's health) ----------------------------------
def json_msg(record: dict) -> String:
    """Strict JSON (pam_core.strict_json): a missing or non-finite value is ``null``, never NaN."""
    return String(data=strict_json.dumps(record))


def json_from(msg_or_text) -> dict:
    """The JSON object of a record; BadMessage (a ValueError) unless it is strict JSON (no NaN or
    Infinity) and an object."""
    text = msg_or_text.data if hasattr(msg_or_text, "data") else msg_or_text
    try:
        record = strict_json.loads(text)
    except (ValueError, TypeError, RecursionError) as exc:
        raise BadMessage("record", f"record is not strict JSON: {type(exc).__name__}") from None
    if not isinstance(record, dict):
        raise BadMessage("record", f"record is a JSON {type(record).__name__}, not an object")
    return record


# -- the per-trial trace ---------------------------------------------------------------------
def trace_msg(k: int, columns: dict, joint: str | None = None) -> Float64MultiArray:
    """The samples of trial k as the controller computed them: rows TRACE_SIGNALS, one column per
    sample: the measured x1, x2 it was given, its u and valve voltages, and the reference x1d, x2d,
    dx2d of those samples (with the summary's x1_0, all a replay needs: pam_core.ilc.replay).

    layout.dim[0].label = "fields:x1,x2,u,u_l,u_r,x1d,x2d,dx2d", layout.dim[1].label = "trial:<k>".
    An arm's joint (``joint``, its name): one message per joint, its rows named as the signals name
    them, "fields:<joint>.x1,<joint>.x2,...,<joint>.dx2d" (joint_trace_from)."""
    rows = [np.asarray(columns[f], dtype=float) for f in TRACE_SIGNALS]
    n = len(rows[0])
    names = TRACE_SIGNALS if joint is None else [f"{joint}.{f}" for f in TRACE_SIGNALS]
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label="fields:" + ",".join(names), size=len(rows), stride=len(rows) * n),
        MultiArrayDimension(label=f"trial:{int(k)}", size=n, stride=n),
    ]
    # the message's own sequence type (array.array of double): taken whole, where a list of floats
    # is checked and converted value by value (what each costs: docs/results-log.md)
    msg.data = array.array("d", np.concatenate(rows).tobytes()) if n else []
    return msg


def trace_from(msg: Float64MultiArray):
    """(k, {field: array}) from a trace message."""
    try:
        d0, d1 = msg.layout.dim[0], msg.layout.dim[1]
        names = d0.label.split(":", 1)[1].split(",")
        k = int(d1.label.split(":", 1)[1])
        data = np.asarray(msg.data, dtype=float).reshape(d0.size, d1.size)
    except (IndexError, ValueError) as exc:
        raise BadMessage("length", f"trace layout does not describe its data: {exc}") from None
    if len(names) != d0.size or len(set(names)) != len(names):
        raise BadMessage("names", f"trace names {names} do not match its {d0.size} rows")
    return k, {name: data[j] for j, name in enumerate(names)}


def joint_trace_from(msg: Float64MultiArray):
    """(k, joint, {field: array}) from a trace message: ``joint`` None for one joint's (fields
    TRACE_SIGNALS), an arm's joint's name for one whose rows are all "<joint>.<field>" of one
    joint (trace_msg's ``joint``), its fields without the prefix; BadMessage otherwise."""
    k, cols = trace_from(msg)
    joints = {name.rpartition(".")[0] for name in cols}
    fields = {name.rpartition(".")[2] for name in cols}
    if len(joints) != 1 or fields != set(TRACE_SIGNALS) or len(cols) != len(TRACE_SIGNALS):
        raise BadMessage("names", f"trace fields {sorted(cols)} are not {','.join(TRACE_SIGNALS)} of one joint")
    joint = joints.pop()
    return k, joint or None, {name.rpartition(".")[2]: v for name, v in cols.items()}


# -- the controller's signals of every sample, in blocks ------------------------------------------
def signals_block_cdr(k: int, names, rows) -> bytes:
    """Consecutive samples of trial k as the controller computed them: one row per sample, one
    column per field (``names``: "i" first, then k, the state, the setpoint x1d/x2d, the
    controller's SIGNALS and the valve voltages), as the serialized std_msgs/Float64MultiArray
    (pam_contract.cdr: written at once, where rclpy's conversion of an arm's block of 100 samples
    takes a third of a control period).
    Published every few dozen samples, after the commands went out: the complete per-sample record
    leaves the per-period path (a live view reads the decimated pam/ilc/state).

    layout.dim[0].label = "trial:<k>" (size: samples), layout.dim[1].label = "fields:i,..." ."""
    names = list(names)
    data = np.asarray(rows, dtype=np.float64).reshape(-1, len(names))
    n = len(data)
    return cdr.write_float64_multi_array(((f"trial:{int(k)}", n, n * len(names)),
                                          ("fields:" + ",".join(names), len(names), len(names))), data)


def signals_block_from(msg: Float64MultiArray):
    """(k, {field: array over the block's samples}) from a signals block."""
    d0, d1 = msg.layout.dim[0], msg.layout.dim[1]
    k = int(d0.label.split(":", 1)[1])
    names = d1.label.split(":", 1)[1].split(",")
    data = np.asarray(msg.data, dtype=float).reshape(d0.size, d1.size)
    return k, {name: data[:, j] for j, name in enumerate(names)}


# -- publishing while the process may be stopping ---------------------------------------------
def publish(node, publisher, msg) -> bool:
    """Publish unless the node's context is shutting down (a signal arrived mid-callback: the
    platform notes' "publisher's context is invalid"); returns whether it was sent.  The context
    is asked only when publishing failed, so that a period's publish does not pay for the question."""
    try:
        publisher.publish(msg)
        return True
    except Exception:
        if node.context.ok():
            raise
        return False
