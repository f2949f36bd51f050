"""The contract's message codec without processes: a reused per-period message carries exactly what
the builders build, and the signals blocks round-trip."""
from __future__ import annotations

import numpy as np
import pytest

from pam_contract import contract as C


def fields(msg):
    return (msg.header.stamp.sec, msg.header.stamp.nanosec, list(msg.name), list(msg.position),
            list(msg.velocity), list(msg.effort))


def test_a_reused_period_message_equals_the_built_one_at_every_fill():
    state, cmd = C.PeriodMessage.joint_state(), C.PeriodMessage.valve_command()
    for stamp, a, b in [(0, 0.0, 0.0), (1_700_000_000_999_999_999, 0.731, -2.5), (5, -1e-300, 1e300)]:
        assert fields(state.fill(stamp, a, b)) == fields(C.joint_state_msg(stamp, a, b))
        assert C.joint_state_from(state.msg) == (stamp, a, b)
        assert fields(cmd.fill(stamp, a, b)) == fields(C.valve_command_msg(stamp, a, b))
        assert C.valve_command_from(cmd.msg) == (stamp, a, b)
    assert state.fill(1, 2.0, 3.0) is state.msg          # one object, filled again


def test_a_named_values_record_filled_again_equals_a_new_one():
    names = ("i", "k", "x1", "margin")
    record = C.NamedValuesMessage(names)
    for stamp, values in ((5, [0, 3, 0.7, 0.1]), (1_000_000_007, [10, 3, 0.71, 0.09])):
        msg = record.fill(stamp, values)
        assert msg is record.msg
        assert fields(msg) == fields(C.named_values_msg(stamp, names, values))
        assert C.named_values_from(msg) == dict(zip(names, map(float, values)))
    with pytest.raises(ValueError):
        record.fill(1, [1.0, 2.0])


def test_signals_blocks_round_trip_rows_of_named_fields():
    names = ("i", "eps1", "u", "valve_left", "valve_right")
    rows = [[i, 0.01 * i, -0.5 * i, 2.5, 2.5 - i] for i in range(37)]
    k, cols = C.signals_block_from(C.signals_block_msg(12, names, rows))
    assert k == 12 and list(cols) == list(names)
    np.testing.assert_array_equal(np.column_stack([cols[n] for n in names]), np.asarray(rows, dtype=float))
