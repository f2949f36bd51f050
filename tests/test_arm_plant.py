"""The plant side of an arm, ROS-free: the N-joint contract (pam_contract.contract.ArmContract: a
one-joint stack's bytes are today's, an N-joint message not of the configured joints is refused
by kind), the backend's array form (a one-joint backend refuses an arm at start; serial_line and modbus_tcp drive an arm), the simulated
arm through PlantSide equal to pam_core.arm's ArmPlant bit for bit for the same commands, every
valve at preload from the watchdog, the fault injector hitting one joint, and the joints read from
the same YAML as pam_offline's (pam_offline.arm_config -> pam_hardware.arm_side)."""
from __future__ import annotations

import os

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from pam_contract import contract
from pam_contract.contract import ArmContract, BadMessage
from pam_core import sections
from pam_core.arm import ArmPlant
from pam_hardware import arm_side
from pam_hardware.backend import DeviceBackend
from pam_hardware.backends import backend_class
from pam_hardware.faults import FaultInjector, Faults
from pam_hardware.plant_side import PlantConfig, PlantSide
from pam_hardware.sim_backend import ArmSimBackend, SimBackend
from pam_offline.arm_config import load_arm_config

ARM4 = os.path.join(os.environ.get("PAM_WS", os.path.join(os.path.dirname(__file__), "..", "pam_ws")),
                    "install", "pam_offline", "share", "pam_offline", "config", "arm4.yaml")
NAMES = ("shoulder", "upper_arm", "elbow", "wrist")
DT_NS = 1_000_000
ORIGIN = 10_000_000_000
TRIAL = "0123456789abcdef"


# -- the contract ----------------------------------------------------------------------------------
def test_one_joint_arm_contract_is_todays_contract_byte_for_byte_through_the_serialized_path():
    one = ArmContract([contract.JOINT_NAME])
    assert one.valves == contract.VALVE_NAMES
    for stamp, a, b in ((0, 0.0, 0.0), (1_234_567_890_123, 0.6123, -1.5e-3), (5, -0.0, 1e300)):
        today = contract.PeriodCdr.joint_state().fill(stamp, a, b)
        assert one.state_cdr().fill(stamp, [a], [b]) == today
        assert one.state_from_cdr(today) == (stamp, (a,), (b,))
        assert contract.joint_state_from_cdr(today) == (stamp, a, b)
        cmd_today = contract.PeriodCdr.valve_command()
        cmd_today.trial(TRIAL)
        mine = one.command_cdr()
        mine.trial(TRIAL)
        assert mine.fill(stamp, [a], [b]) == cmd_today.fill(stamp, a, b)
        assert one.command_from_cdr(cmd_today.fill(stamp, a, b)) == (stamp, (a,), (b,), TRIAL.encode())
        assert deserialize_message(mine.fill(stamp, [a], [b]), JointState) == contract.valve_command_msg(
            stamp, a, b, TRIAL)


def test_an_arms_messages_name_every_joint_and_every_valve_in_order_and_read_back_the_same_values():
    arm = ArmContract(NAMES)
    assert arm.valves == ("shoulder_left", "shoulder_right", "upper_arm_left", "upper_arm_right", "elbow_left",
                          "elbow_right", "wrist_left", "wrist_right")
    x1, x2, ul, ur = (0.1, 0.2, 0.3, 0.4), (-1.0, -2.0, -3.0, -4.0), (1.0, 2.0, 3.0, 4.0), (5.0, 6.0, 7.0, 8.0)
    state = arm.state_cdr().fill(77, x1, x2)
    msg = deserialize_message(state, JointState)
    assert list(msg.name) == list(NAMES) and tuple(msg.position) == x1 and tuple(msg.velocity) == x2
    assert arm.state_from_cdr(state) == (77, x1, x2)
    assert arm.state_from_cdr(serialize_message(arm.state_msg(77, x1, x2))) == (77, x1, x2)
    cmd = arm.command_cdr()
    cmd.trial(TRIAL)
    data = cmd.fill(78, ul, ur)
    assert list(deserialize_message(data, JointState).effort) == [1.0, 5.0, 2.0, 6.0, 3.0, 7.0, 4.0, 8.0]
    assert arm.command_from_cdr(data) == (78, ul, ur, TRIAL.encode())
    shuffled = arm.command_msg(78, ul, ur, TRIAL)       # the valves in another order: found by name
    order = [7, 0, 3, 1, 6, 2, 5, 4]
    shuffled.name = [shuffled.name[i] for i in order]
    shuffled.effort = [shuffled.effort[i] for i in order]
    assert arm.command_from_cdr(serialize_message(shuffled)) == (78, ul, ur, TRIAL.encode())


def _refusal(read, msg) -> str:
    with pytest.raises(BadMessage) as exc:
        read(serialize_message(msg))
    return exc.value.kind


def test_an_arm_message_not_of_the_configured_joints_is_refused_whole_by_kind():
    arm = ArmContract(NAMES)
    good = arm.command_msg(5, [1.0] * 4, [2.0] * 4, TRIAL)
    for names in (list(good.name[:-2]), list(good.name[:-1]) + ["wrist_middle"],
                  contract.VALVE_NAMES, list(good.name) + ["extra_left"]):
        msg = arm.command_msg(5, [1.0] * 4, [2.0] * 4, TRIAL)
        msg.name = list(names)
        msg.effort = [1.0] * len(names)
        assert _refusal(arm.command_from_cdr, msg) == "names"
    short = arm.command_msg(5, [1.0] * 4, [2.0] * 4, TRIAL)
    short.effort = [1.0] * 7
    assert _refusal(arm.command_from_cdr, short) == "length"
    nan = arm.command_msg(5, [1.0, 1.0, float("nan"), 1.0], [2.0] * 4, TRIAL)
    assert _refusal(arm.command_from_cdr, nan) == "non_finite"
    with pytest.raises(BadMessage) as exc:
        arm.command_from_cdr(b"\x00\x01\x00\x00" + b"\xff" * 9)
    assert exc.value.kind == "encoding"
    # a one-joint command is not an arm's, nor an arm's command a one-joint plant's
    assert _refusal(arm.command_from_cdr, contract.valve_command_msg(5, 1.0, 2.0, TRIAL)) == "names"
    with pytest.raises(BadMessage) as exc:
        contract.valve_command_from_cdr(serialize_message(good))
    assert exc.value.kind == "names"
    # the state: every joint once, in the list's order, one value each, finite
    swapped = arm.state_msg(5, [0.0] * 4, [0.0] * 4)
    swapped.name = [NAMES[1], NAMES[0], *NAMES[2:]]
    assert _refusal(arm.state_from_cdr, swapped) == "names"
    short_state = arm.state_msg(5, [0.0] * 4, [0.0] * 4)
    short_state.velocity = [0.0] * 3
    assert _refusal(arm.state_from_cdr, short_state) == "length"
    assert _refusal(arm.state_from_cdr, arm.state_msg(5, [0.0, float("inf"), 0.0, 0.0], [0.0] * 4)) == "non_finite"


# -- the arm from the YAML, the backend's array form -----------------------------------------------
def arm4_values():
    cfg = load_arm_config(ARM4)
    values = cfg.plant_parameter_values()
    names = arm_side.joint_names(values["joints"])
    table = arm_side.arm_params(names)
    assert set(values) - {"joints"} == {s.name for s in table}       # every key of the node's table, no other
    return cfg, names, {**sections.defaults(table), **values}


def arm4_side(lockstep=True, seed=7, clock=None, log=None, inner=None):
    cfg, names, values = arm4_values()
    joints, coupling, settings = arm_side.arm_of(names, values)
    backend = inner or backend_class("sim").for_arm(joints, coupling, values, 1e-3, seed, 0)
    config = PlantConfig(dt=1e-3, u_o=2.5, valve_v_min=0.0, valve_v_max=10.0, command_timeout_s=0.1,
                         lockstep=lockstep, joints=settings)
    ticks = [0]
    side = PlantSide(backend, config, wall=lambda: ORIGIN + ticks[0] * DT_NS, clock=clock or (lambda: 0),
                     log=log or (lambda level, text: None), bad_kinds=contract.BAD_KINDS)
    return cfg, side, backend, settings


def test_the_arm_of_the_plant_is_the_arm_pam_offline_runs_from_the_same_yaml():
    cfg, names, values = arm4_values()
    joints, coupling, settings = arm_side.arm_of(names, values)
    offline = cfg.arm()
    assert names == tuple(offline.names) == NAMES and coupling == offline.coupling
    for mine, theirs, s in zip(joints, offline.joints, settings):
        assert (mine.plant, mine.disturbance, mine.start_pose_rad, mine.x1_0_spread, mine.substeps) == (
            theirs.plant, theirs.disturbance, theirs.start_pose_rad, theirs.x1_0_spread, theirs.substeps)
        assert (s.u_o, s.valve_v_min, s.valve_v_max) == (theirs.plant.u_o, theirs.valves.v_min, theirs.valves.v_max)


def test_simulated_arm_through_the_plant_side_equals_pam_core_arm_plant_bit_for_bit():
    cfg, side, backend, settings = arm4_side(seed=7)
    offline = cfg.arm()
    twin = ArmPlant(offline.joints, offline.coupling, 1e-3, seed=7)
    rng = np.random.default_rng(3)
    for reset in range(2):                                       # two resets: each its own draws, per joint
        answer, state = side.reset()
        x1 = twin.reset()
        assert answer["x1_0"] == x1 and answer["x2_0"] == [0.0] * 4 and answer["reset_index"] == reset
        assert answer["joints"] == list(NAMES) and answer["u_o"] == [s.u_o for s in settings]
        assert state == (answer["start_ns"], tuple(x1), (0.0,) * 4)
        for i in range(300):
            u_l, u_r = rng.uniform(0.0, 5.0, 4).tolist(), rng.uniform(0.0, 5.0, 4).tolist()
            state = side.command(state[0], u_l, u_r, side.command_trial)
            x1, x2 = twin.step(u_l, u_r)
            assert state == (answer["start_ns"] + (i + 1) * DT_NS, tuple(x1), tuple(x2))     # bit for bit
    assert max(abs(v) for v in x2) > 0.05         # the arm moved


def test_each_joints_voltages_are_clamped_to_its_own_valve_range():
    cfg, side, backend, settings = arm4_side()
    answer, state = side.reset()
    side.command(state[0], [-100.0] * 4, [100.0] * 4, side.command_trial)
    assert backend.u == (tuple(s.valve_v_min for s in settings), tuple(s.valve_v_max for s in settings))


EDGES = (-1.0, -0.0, 0.0, 0.5, 2.5, 5.0, 7.5, 10.0, 12.0, float("nan"), float("inf"), -float("inf"), 3, np.float64(4.0))


def test_the_clamp_is_min_of_max_for_every_value_signed_zeros_ties_infinities_and_nan_included():
    from pam_hardware.plant_side import _clamp

    lows, highs = (0.0, -0.0, 0.5, 2.5, 3), (5.0, 7.5, 10.0, 3)
    for u in EDGES:
        for lo in lows:
            for hi in highs:
                assert _clamp(u, lo, hi) is min(max(u, lo), hi), (u, lo, hi)    # the very same object
    cfg, side, backend, settings = arm4_side()
    rng = np.random.default_rng(5)
    for _ in range(50):
        u_l, u_r = rng.choice(np.array(EDGES, dtype=object), (2, 4)).tolist()
        mine = side._clamped(u_l, u_r)
        theirs = tuple(tuple(min(max(u, s.valve_v_min), s.valve_v_max) for u, s in zip(us, settings))
                       for us in (u_l, u_r))
        assert all(a is b for m, t in zip(mine, theirs) for a, b in zip(m, t)) and len(mine[0]) == 4


def test_an_arm_command_read_in_one_unpack_gives_the_general_readers_values_and_refuses_a_non_finite_one():
    arm = ArmContract(NAMES)
    rng = np.random.default_rng(9)
    cdr = arm.command_cdr()
    cdr.trial(TRIAL)
    for i in range(20):
        u_l, u_r = rng.uniform(-3.0, 13.0, 4).tolist(), rng.uniform(-3.0, 13.0, 4).tolist()
        u_l[i % 4] = -0.0
        msg = arm.command_msg(ORIGIN + i * DT_NS, u_l, u_r, TRIAL)
        data = serialize_message(msg)
        fast, general = arm.command_from_cdr(data), arm.command_from(msg)
        assert fast == general == (ORIGIN + i * DT_NS, tuple(u_l), tuple(u_r), TRIAL.encode("ascii"))
        assert arm.command_from_cdr(cdr.fill(ORIGIN + i * DT_NS, u_l, u_r)) == fast     # the ILC's bytes
        assert [np.signbit(v) for v in fast[1]] == [np.signbit(v) for v in u_l]    # -0.0 stays -0.0
        assert all(type(v) is tuple for v in fast[1:3])
    for j, bad in enumerate((float("nan"), float("inf"), -float("inf"), float("nan"))):
        u_r = [1.0] * 4
        u_r[j] = bad
        with pytest.raises(BadMessage, match=f"valve command not finite: {NAMES[j]}_right") as exc:
            arm.command_from_cdr(cdr.fill(ORIGIN, [1.0] * 4, u_r))
        assert exc.value.kind == "non_finite"


def test_the_compiled_arm_reads_several_periods_as_period_by_period_and_its_simulators_follow():
    cfg, names, values = arm4_values()
    joints, coupling, _ = arm_side.arm_of(names, values)
    late, steady = (ArmSimBackend(joints, coupling, seed=3, engine="compiled") for _ in range(2))
    for b in (late, steady):
        b.home_joints([j.start_pose_rad for j in joints], 1.0)
        b.write_joints([4.0, 3.0, 2.0, 1.0], [1.0, 2.0, 3.0, 4.0])
    for _ in range(4):
        a = late.read_joints(3)
        for _ in range(3):
            b = steady.read_joints(1)
        assert a == b and type(a[0]) is list
        assert a == late.read_joints(0) == ([s.x1 for s in late.plant.sims], [s.x2 for s in late.plant.sims])
    assert max(abs(v) for v in a[1]) > 0.0          # the arm moved


def test_the_watchdog_puts_every_valve_of_the_arm_at_its_preload():
    t = [0]
    logs = []
    cfg, side, backend, settings = arm4_side(lockstep=False, clock=lambda: t[0],
                                            log=lambda level, text: logs.append(text))
    side.reset()
    state = side.tick(ORIGIN + DT_NS * 1)
    side.command(state[0], [8.0] * 4, [1.0] * 4, side.command_trial)
    assert backend.u == ((8.0,) * 4, (1.0,) * 4)
    for n in range(2, 200):
        t[0] += DT_NS
        side.tick(ORIGIN + DT_NS * n)
    u_o = tuple(s.u_o for s in settings)
    assert backend.u == (u_o, u_o) and side.stale_commands == 1
    assert any("stale command" in line and "shoulder 2.5 V" in line for line in logs)


def test_shutdown_and_a_device_error_preload_every_valve():
    cfg, side, backend, settings = arm4_side()
    injector = FaultInjector(backend, Faults(write_errors=1.0))
    cfg, side, _, settings = arm4_side(inner=injector)
    answer, state = side.reset()
    backend.write_joints([9.0] * 4, [9.0] * 4)                   # the valves somewhere else
    assert side.command(state[0], [1.0] * 4, [1.0] * 4, side.command_trial) is not None
    u_o = tuple(s.u_o for s in settings)
    assert backend.u == (u_o, u_o) and side.device_errors["write"] == 1
    backend.write_joints([9.0] * 4, [9.0] * 4)
    side.shutdown()
    assert backend.u == (u_o, u_o)


def test_the_fault_injector_hits_one_joint_of_the_arm():
    cfg, names, values = arm4_values()
    joints, coupling, _ = arm_side.arm_of(names, values)
    clean, faulty = ArmSimBackend(joints, coupling, seed=1), ArmSimBackend(joints, coupling, seed=1)
    inj = FaultInjector(faulty, Faults(sensor_offset=0.25, joint=2))
    for b in (clean, inj):
        b.home_joints([j.start_pose_rad for j in joints], 1.0)
        b.write_joints([3.0] * 4, [2.0] * 4)
    a, b = clean.read_joints(5), inj.read_joints(5)
    assert b[0][2] == a[0][2] + 0.25 and [b[0][j] for j in (0, 1, 3)] == [a[0][j] for j in (0, 1, 3)]
    inj.set(sensor_offset=0.0, drop_commands=1.0)
    inj.write_joints([4.0] * 4, [1.0] * 4)                      # joint 2's write lost: it keeps 3 V / 2 V
    assert faulty.u == ((4.0, 4.0, 3.0, 4.0), (1.0, 1.0, 2.0, 1.0))
    with pytest.raises(ValueError, match="fault.joint=4: the backend drives 4 joint"):
        inj.set(joint=4)
    with pytest.raises(ValueError, match="fault.joint=1: the backend drives 1 joint"):
        FaultInjector(SimBackend(), Faults(joint=1))


def test_a_backend_that_drives_one_joint_keeps_its_interface_and_refuses_an_arm_in_one_line():
    cfg, names, values = arm4_values()
    joints, coupling, settings = arm_side.arm_of(names, values)

    class OneJoint(DeviceBackend):                              # a rig owner's backend of one joint
        pass

    with pytest.raises(ValueError, match=r"^OneJoint drives one joint: an arm of 4 joints needs a backend with "
                                         r"the joints capability \(sim, serial_line, modbus_tcp\)$"):
        OneJoint.for_arm(joints, coupling, {}, 1e-3)
    for kind in ("serial_line", "modbus_tcp"):                  # the rig backends drive an arm too
        cls = backend_class(kind)
        own = {**sections.defaults(cls.parameters), "port": 5020 if kind == "modbus_tcp" else "/dev/null"}
        assert cls.capabilities.joints == 1 and cls.for_arm(joints, coupling, own, 1e-3).capabilities.joints == 4
    one = SimBackend(seed=2)                                    # the one-joint form of the array calls
    assert one.capabilities.joints == 1 and DeviceBackend.read_joints is SimBackend.read_joints
    x1, x2 = one.home_joints([0.7], 1.0)
    assert (x1, x2) == ([one.sim.x1], [0.0])
    with pytest.raises(ValueError, match="drives 1 joint.*configured for 4"):
        PlantSide(one, PlantConfig(dt=1e-3, u_o=2.5, valve_v_min=0.0, valve_v_max=10.0, joints=settings))


def test_the_joints_parameter_refuses_a_bad_list_in_one_line():
    assert arm_side.joint_names("") == () and arm_side.joint_names("a, b") == ("a", "b")
    for text, why in (("a,a", "names a joint already"), ("a,1b", "must be a letter"),
                      ("solo", "one joint is the plant's own parameters"), (",".join(f"j{i}" for i in range(17)),
                                                                             "an arm has 1 to 16")):
        with pytest.raises(ValueError, match=why):
            arm_side.joint_names(text)
    cfg, names, values = arm4_values()
    with pytest.raises(ValueError, match=r"joint 1 \(upper_arm\): .*J"):
        arm_side.arm_of(names, {**values, "joints.upper_arm.J": -1.0})


def test_the_plant_period_bench_runs_plant_nodes_period_on_the_arm4_every_command_applied_every_state_sent():
    from pam_bringup.plant_period_bench import PeriodLoop

    arm = ArmContract(NAMES)
    for yaml, periods in ((ARM4, 300), (None, 100)):
        loop = PeriodLoop(yaml, "compiled", periods)
        assert loop.run(keep=True) >= 0.0
        side = loop.side
        assert len(loop.sent) == periods and side.refusals.nonzero() == {} and side.stale_commands == 0
        assert side.first_answer == side.start_ns and side.stamp == side.start_ns + (periods - 1) * side.dt_ns
        if yaml:
            stamp, x1, x2 = arm.state_from_cdr(loop.sent[-1])
            assert stamp == side.stamp and max(abs(v) for v in x2) > 0.0      # the arm moved on the commands
        else:
            assert contract.joint_state_from_cdr(loop.sent[-1])[0] == side.stamp
