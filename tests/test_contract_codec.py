"""The contract's message codec without processes: a reused per-period message, as an object or as
the bytes the loop nodes publish (pam_contract.cdr), carries exactly what the builders build, and
the signals blocks round-trip."""
from __future__ import annotations

import numpy as np
import pytest

from pam_contract import cdr, contract

TRIAL = "0123456789abcdef"


def valve_command(stamp, a, b):
    return contract.valve_command_msg(stamp, a, b, TRIAL)


def fields(msg):
    return (msg.header.stamp.sec, msg.header.stamp.nanosec, list(msg.name), list(msg.position),
            list(msg.velocity), list(msg.effort))


def test_a_reused_period_message_equals_the_built_one_at_every_fill():
    state, cmd = contract.PeriodMessage.joint_state(), contract.PeriodMessage.valve_command()
    cmd.trial(TRIAL)
    for stamp, a, b in [(0, 0.0, 0.0), (1_700_000_000_999_999_999, 0.731, -2.5), (5, -1e-300, 1e300)]:
        assert fields(state.fill(stamp, a, b)) == fields(contract.joint_state_msg(stamp, a, b))
        assert contract.joint_state_from(state.msg) == (stamp, a, b)
        assert fields(cmd.fill(stamp, a, b)) == fields(valve_command(stamp, a, b))
        assert cmd.msg.header.frame_id == TRIAL
        assert contract.valve_command_from(cmd.msg) == (stamp, a, b, TRIAL.encode())
    assert state.fill(1, 2.0, 3.0) is state.msg          # one object, filled again


def test_the_serialized_period_messages_are_what_rclpy_reads_as_the_built_ones_at_every_fill():
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    state, cmd = contract.PeriodCdr.joint_state(), contract.PeriodCdr.valve_command()
    cmd.trial(TRIAL)                            # the trial id written in place: the same bytes as built
    for stamp, a, b in [(0, 0.0, 0.0), (1_700_000_000_999_999_999, 0.731, -2.5), (5, -1e-300, 1e300)]:
        for period, built in ((state, contract.joint_state_msg), (cmd, valve_command)):
            data = period.fill(stamp, a, b)
            assert fields(deserialize_message(data, JointState)) == fields(built(stamp, a, b))
            # rclpy's serializer writes the same bytes, but for its padding (not zeroed there)
            want = serialize_message(built(stamp, a, b))
            assert len(data) == len(want) and cdr.read_joint_state(data) == cdr.read_joint_state(want)
        assert contract.joint_state_from_cdr(state.fill(stamp, a, b)) == (stamp, a, b)
        assert contract.valve_command_from_cdr(cmd.fill(stamp, a, b)) == (stamp, a, b, TRIAL.encode())
        assert deserialize_message(cmd.fill(stamp, a, b), JointState).header.frame_id == TRIAL


def test_the_nodes_own_period_bytes_with_a_value_not_finite_are_refused_as_the_message_path_refuses_them():
    state, cmd = contract.PeriodCdr.joint_state(), contract.PeriodCdr.valve_command()
    cmd.trial(TRIAL)
    for a, b in [(float("nan"), 0.0), (0.5, float("inf")), (-float("inf"), float("nan"))]:
        for read, period, read_msg, built in ((contract.joint_state_from_cdr, state, contract.joint_state_from,
                                               contract.joint_state_msg),
                                              (contract.valve_command_from_cdr, cmd, contract.valve_command_from,
                                               valve_command)):
            with pytest.raises(contract.BadMessage) as by_bytes:
                read(period.fill(7, a, b))
            with pytest.raises(contract.BadMessage) as by_message:
                read_msg(built(7, a, b))
            assert by_bytes.value.kind == by_message.value.kind == "non_finite"
            assert str(by_bytes.value) == str(by_message.value)


def test_the_cdr_reader_takes_what_rclpy_writes_and_hands_other_encodings_back():
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    msg = JointState(name=["é", "", "abcd", "abcde"], position=[1.5], velocity=[], effort=[-0.0, 2.0, 3.0])
    msg.header.frame_id = "base_link"
    msg.header.stamp.sec, msg.header.stamp.nanosec = -3, 999_999_999
    assert cdr.read_joint_state(serialize_message(msg)) == (-3, 999_999_999, ["é", "", "abcd", "abcde"], (1.5,), (),
                                                            (-0.0, 2.0, 3.0))
    data = serialize_message(contract.joint_state_msg(12, 0.25, 0.5))
    for other in (b"\x00\x00" + data[2:], data[:-1], b""):        # big-endian, truncated, empty
        with pytest.raises(cdr.NotThisEncoding):
            cdr.read_joint_state(other)
    with pytest.raises(contract.BadMessage) as exc:
        contract.joint_state_from_cdr(data[:-3])          # neither reader takes it: refused, counted
    assert exc.value.kind == "encoding"


def test_a_named_values_record_filled_again_is_what_rclpy_reads_as_a_new_one():
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    names = ("i", "k", "x1", "margin")
    record = contract.NamedValuesCdr(names)
    for stamp, values in ((5, [0, 3, 0.7, 0.1]), (1_000_000_007, [10, 3, 0.71, 0.09])):
        msg = deserialize_message(record.fill(stamp, values), JointState)
        assert fields(msg) == fields(contract.named_values_msg(stamp, names, values))
        assert contract.named_values_from(msg) == dict(zip(names, map(float, values)))
    with pytest.raises(ValueError):
        record.fill(1, [1.0, 2.0])


def test_a_signals_block_is_the_bytes_rclpy_writes_for_its_float64_multi_array_and_reads_back_as_its_rows():
    import array

    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    for names, n, k in ((("i", "eps1", "u", "valve_left", "valve_right"), 37, 12),   # odd labels: padding
                        (("i", "é.x1"), 100, 0), (("i",), 1, 7), (("i", "u"), 0, 3)):
        rows = np.arange(n * len(names), dtype=float).reshape(n, len(names)) * 0.37 - 2.0
        want = Float64MultiArray()          # the record as contract.signals_block_cdr's docstring defines it
        want.layout.dim = [MultiArrayDimension(label=f"trial:{k}", size=n, stride=n * len(names)),
                           MultiArrayDimension(label="fields:" + ",".join(names), size=len(names), stride=len(names))]
        want.data = array.array("d", rows.tobytes())
        data, theirs = contract.signals_block_cdr(k, names, rows), bytes(serialize_message(want))
        # rclpy's serializer writes the same bytes but for its padding (not zeroed there; zeros here)
        assert len(data) == len(theirs) and all(a == b or a == 0 for a, b in zip(data, theirs))
        assert deserialize_message(data, Float64MultiArray) == want
        got_k, cols = contract.signals_block_from(deserialize_message(data, Float64MultiArray))
        assert got_k == k and list(cols) == list(names)
        np.testing.assert_array_equal(np.column_stack([cols[m] for m in names]).reshape(n, len(names)), rows)


@pytest.mark.ros
def test_publish_sends_while_the_context_is_up_raises_its_errors_and_says_false_once_it_is_shut_down():
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import JointState

    ctx = Context()
    rclpy.init(context=ctx, domain_id=0)
    node = rclpy.create_node("codec_publish_test", context=ctx, start_parameter_services=False)
    try:
        pub = node.create_publisher(JointState, "codec_publish_test", contract.LOOP_QOS)
        data = contract.PeriodCdr.joint_state().fill(1, 0.5, 0.0)
        assert contract.publish(node, pub, data) is True
        with pytest.raises(TypeError):          # a caller's error is not hidden while the context is up
            contract.publish(node, pub, "not a message")
        ctx.shutdown()                          # a signal's shutdown mid-callback: nothing sent, no error
        assert contract.publish(node, pub, data) is False
    finally:
        rclpy.try_shutdown(context=ctx)


def test_the_serialized_reference_is_what_rclpy_reads_as_the_built_one_at_either_alignment_of_its_points():
    from rclpy.serialization import deserialize_message, serialize_message
    from trajectory_msgs.msg import JointTrajectory

    def fields(m):
        return (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, list(m.joint_names),
                [(list(p.positions), list(p.velocities), list(p.accelerations), list(p.effort),
                  p.time_from_start.sec, p.time_from_start.nanosec) for p in m.points])

    rng = np.random.default_rng(3)
    x1d, x2d, dx2d = rng.standard_normal((3, 2001))
    phases = set()
    for name in ("", "a", "ab", "abc", "abcd", "abcde", "abcdef", "abcdefg"):   # every header length mod 8
        for start in (0, 1_700_000_000_123_456_789):
            data = contract.stamp_reference(contract.reference_cdr(4, name, 0, 1e-3, x1d, x2d, dx2d), start, TRIAL)
            built = contract.reference_msg(4, name, start, 1e-3, x1d, x2d, dx2d, TRIAL)
            assert fields(deserialize_message(data, JointTrajectory)) == fields(built)
            want = contract.reference_from(built)
            for got in (contract.reference_from_cdr(data), contract.reference_from_cdr(serialize_message(built))):
                assert got.keys() == want.keys()
                for key, value in want.items():
                    assert np.array_equal(got[key], value) if isinstance(value, np.ndarray) else got[key] == value
        *_, o = cdr._header_and_names(data)
        phases.add((o - 4 + 3) // 4 * 4 % 8)         # where the points' count sits: 0 or 4 past a boundary
    assert phases == {0, 4}                     # both alignments of the first point were taken


def test_a_reference_whose_period_is_absurd_is_refused_not_raised():
    # 1e300 s in ns overflowed the grid check (OverflowError out of the ILC's callback): now refused
    from rclpy.serialization import serialize_message

    for dt in (1e300, 2e6):
        msg = contract.reference_msg(0, "p", 0, 1e-3, [0.1], [0.0], [0.0])
        msg.header.frame_id = contract._reference_frame_id(0, "p", dt)
        for decode, arg in ((contract.reference_from, msg), (contract.reference_from_cdr, serialize_message(msg))):
            with pytest.raises(contract.BadMessage) as exc:
                decode(arg)
            assert exc.value.kind == "reference_grid"
