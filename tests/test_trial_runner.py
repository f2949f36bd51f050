"""The ROS-free trial runner and the controller-side rules, without processes: gap filling, the
frozen-sensor rule, state limits, guard faults, the preload answer after a trial's end, the
late-join, stale-sensor and shared-facts rules, and the controller side's loop figures.  The ILC
node and pam_offline.runner.run_trial drive this very object (tests/test_experiment_lockstep.py
shows the two equal bit for bit across processes)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pam_core.actuation import ValveLimits, ValveStage
from pam_core.ilc.controller_loop import ControllerLoopFigures
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.safety import (HELD_ANGLE, SensorWatchdog, StateLimits, late_join_refusal,
                                 trial_facts_mismatch)
from pam_core.ilc.trial_runner import TrialRunner
from pam_core.mathops import SCALAR
from pam_core.reference.trajectories import paper_pair
from pam_offline.config import load_config
from pam_offline.runner import build, run_trial

SPEC = TrialSpec(T=1.0, dt=1e-3, t_delta=0.5, b_eps=0.15)
REF = paper_pair().samples(0, SPEC.T, SPEC.dt)


def make(frozen_limit=0, controller="barrier", params=None):
    ctrl = make_controller(controller, params or {}, SPEC)
    valves = ValveStage(2.5, 1.0, ValveLimits(), SPEC.dt)
    return TrialRunner(ctrl, valves, SPEC, StateLimits(), frozen_limit), ctrl, valves


def states(n, x1_0=0.74):
    """A smooth, never-repeating joint path near the reference."""
    i = np.arange(n)
    return x1_0 + 0.01 * np.sin(0.01 * i), 0.1 * np.cos(0.01 * i)


def test_a_sample_that_never_arrived_is_computed_with_the_state_interpolated_and_counted():
    runner, ctrl, _ = make()
    x1, x2 = states(50)
    runner.begin(0, REF, x1[0])
    for i in (0, 1, 2, 6, 7, 10):            # 3-5 and 8-9 never arrived
        runner.sample(i, x1[i], x2[i])
    assert runner.filled == 5 and runner.longest_gap == 3 and runner.next_i == 11
    # the same controller stepped by hand: sample j of a gap between measured samples a and b gets
    # the state a + (j - a) / (b - a) (b - a), in the runner's arithmetic
    def between(a, b, j, x):
        w = (j - a) / (b - a)
        return x[a] + w * (x[b] - x[a])
    given = [(x1[j], x2[j]) for j in (0, 1, 2)] + [(between(2, 6, j, x1), between(2, 6, j, x2)) for j in (3, 4, 5)] \
        + [(x1[j], x2[j]) for j in (6, 7)] + [(between(7, 10, j, x1), between(7, 10, j, x2)) for j in (8, 9)] \
        + [(x1[10], x2[10])]
    ref_ctrl = make_controller("barrier", {}, SPEC)
    ref_ctrl.begin_trial(0, REF, x1[0])
    u = [ref_ctrl.step(j, a, b) for j, (a, b) in enumerate(given)]
    assert runner.U == u
    assert runner.X1 == [a for a, _ in given] and runner.X2 == [b for _, b in given]
    # the interpolated angles are within O(dt^2) of the path's own; the held state would be off
    # by about x2 dt per sample of the gap
    assert max(abs(runner.X1[j] - x1[j]) for j in (3, 4, 5, 8, 9)) < 1e-5
    assert abs(x1[6] - x1[3]) > 2e-4


def test_a_gap_before_the_first_measured_state_takes_that_state():
    runner, _, _ = make()
    x1, x2 = states(10)
    runner.begin(0, REF, x1[0])
    runner.sample(3, x1[3], x2[3])          # samples 0-2 never arrived: nothing to interpolate from
    assert runner.filled == 3 and runner.X1 == [x1[3]] * 4 and runner.X2 == [x2[3]] * 4


def test_filling_keeps_a_gap_from_inventing_tracking_error():
    """The error a gap leaves in the record: a 20-sample gap at the references' speed was 12 mrad
    with the state held (the next state fed to the earlier indices), it is the path's curvature
    only when interpolated."""
    runner, _, _ = make()
    i = np.arange(SPEC.samples)
    x1 = REF.x1d + 1e-5 * np.sin(0.02 * i)          # a path 10 urad from the reference
    x2 = REF.x2d
    runner.begin(0, REF, x1[0])
    measured = [j for j in range(SPEC.samples) if not 600 <= j < 620]
    for j in measured:
        runner.sample(j, x1[j], x2[j])
    e1 = np.abs(np.array(runner.X1) - REF.x1d)
    curvature = np.abs(REF.dx2d).max() * (20 * SPEC.dt) ** 2 / 8      # chord vs arc over the gap
    assert runner.filled == 20 and e1.max() < 1e-5 + curvature < 1e-4, (e1.max(), curvature)
    held = np.abs(x1[620] - REF.x1d[600:620]).max()
    assert held > 5e-3, held                         # what the old rule would have recorded


def test_frozen_sensor_aborts_without_computing_and_teaches_nothing():
    runner, ctrl, valves = make(frozen_limit=5)
    x1, x2 = states(10)
    runner.begin(0, REF, x1[0])
    for i in range(3):
        runner.sample(i, x1[i], x2[i])
    before = len(runner.U)
    assert runner.sample(3, 0.8, 0.0) != (valves.u_o, valves.u_o)       # run of 1
    for i in range(4, 7):
        runner.sample(i, 0.8, 0.0)                                     # runs 2, 3, 4
    assert runner.outcome is None
    u_l, u_r = runner.sample(7, 0.8, 0.0)                               # run 5: the limit
    assert runner.outcome[0] == "aborted" and "frozen sensor" in runner.outcome[1]
    assert (u_l, u_r) == (valves.u_o, valves.u_o)
    assert len(runner.U) == before + 4                                 # sample 7 never computed
    memory_before = {k: v.copy() for k, v in ctrl.memory().items()}
    rec = runner.finish()
    assert rec.status == "aborted" and not rec.taught
    for k, v in ctrl.memory().items():
        np.testing.assert_array_equal(v, memory_before[k])


def test_a_gap_counts_for_each_of_its_samples_in_the_frozen_sensor_run():
    runner, _, _ = make(frozen_limit=5)
    runner.begin(0, REF, 0.74)
    runner.sample(0, 0.74, 0.0)
    runner.sample(4, 0.74, 0.0)         # one state standing for samples 1-4: a run of 5
    assert runner.outcome[0] == "aborted"


def test_a_long_gap_ending_in_a_new_state_is_not_a_frozen_sensor():
    """A 341-sample gap (a process stalled for 0.34 s under load) ended by a new state is filled,
    not counted as repeats of the state that ended it: no 'frozen sensor' abort."""
    runner, _, _ = make(frozen_limit=250)
    i = np.arange(400)
    x1, x2 = REF.x1d[:400] + 1e-4 * np.sin(0.01 * i), REF.x2d[:400]    # a path near the reference
    runner.begin(0, REF, x1[0])
    runner.sample(0, x1[0], x2[0])
    runner.sample(341, x1[341], x2[341])
    assert runner.outcome is None and runner.filled == 340
    for i in range(342, 400):
        runner.sample(i, x1[i], x2[i])
    assert runner.outcome is None


def test_a_state_beyond_the_limits_stops_the_trial_diverged_unrecorded_but_sample_0_is_not_checked():
    runner, _, valves = make()
    runner.begin(0, REF, 3.0)
    runner.sample(0, 3.0, 0.0)          # sample 0 is the reset pose: run_trial does not check it either
    assert runner.outcome is None
    assert runner.sample(1, 3.0, 0.0) == (valves.u_o, valves.u_o)
    assert runner.outcome[0] == "diverged" and "angle" in runner.outcome[1]
    assert len(runner.X1) == 1
    runner2, _, _ = make()
    runner2.begin(0, REF, 0.7)
    runner2.sample(0, 0.7, 0.0)
    runner2.sample(1, float("nan"), 0.0)
    assert runner2.outcome[0] == "diverged" and "non-finite" in runner2.outcome[1]


def test_a_guard_fault_aborts_with_the_preload_voltage_and_every_later_sample_answers_preload():
    runner, ctrl, valves = make()
    runner.begin(0, REF, REF.x1d[0])
    x1 = REF.x1d[0]
    i = 0
    while runner.outcome is None:       # push eps1 towards the bound until the guard (40) fires
        runner.sample(i, x1 + 0.001 * i, 0.0)
        i += 1
    assert runner.outcome[0] == "aborted" and "guard_margin" in runner.outcome[1]
    assert (runner.UL[-1], runner.UR[-1]) == (valves.u_o, valves.u_o) and runner.U[-1] == 0.0
    assert runner.sample(i + 5, 0.7, 0.0) == (valves.u_o, valves.u_o)


def test_the_last_sample_ends_the_trial_ok_and_the_record_matches_the_offline_runner():
    cfg = load_config(None)
    cfg.spec = SPEC
    plant, ctrl, valves = build(cfg)
    res = run_trial(cfg, plant, ctrl, valves, 0)
    assert res.status == "ok" and len(res.trace["t"]) == SPEC.samples
    # the same trial driven by hand through a fresh runner, fed the recorded states
    runner, _, _ = make()
    runner.begin(0, REF, res.x1_0)
    for i in range(SPEC.samples):
        runner.sample(i, float(res.trace["x1"][i]), float(res.trace["x2"][i]))
    rec = runner.finish()
    assert rec.status == "ok" and rec.taught and rec.samples == SPEC.samples
    np.testing.assert_array_equal(rec.trace["u"], res.trace["u"])
    assert rec.metrics == res.metrics
    assert rec.entry["filled_samples"] == 0 and rec.entry["reference"] == REF.name


def test_finish_needs_a_reason_unless_the_trial_is_over_and_an_outside_abort_teaches_nothing():
    runner, ctrl, _ = make()
    runner.begin(0, REF, 0.74)
    runner.sample(0, 0.74, 0.0)
    with pytest.raises(ValueError, match="not over"):
        runner.finish()
    rec = runner.finish("aborted", "stale sensor")
    assert (rec.status, rec.reason, rec.taught, rec.begun) == ("aborted", "stale sensor", False, True)
    runner.prepare(1, REF, None)                     # a trial refused before its first state
    rec = runner.finish("aborted", "facts differ")
    assert not rec.begun and math.isnan(rec.entry["x1_0"]) and rec.samples == 0


def test_a_prepared_trial_begins_again_when_the_measured_x1_0_differs_from_the_announced_one():
    a, _, _ = make()
    a.prepare(0, REF, 0.70)            # announced by the plant
    a.sample(0, 0.75, 0.0)             # measured (e.g. a sensor offset)
    b, _, _ = make()
    b.begin(0, REF, 0.75)
    b.sample(0, 0.75, 0.0)
    assert a.U == b.U and a.x1_0 == 0.75


def test_late_join_is_refused_unless_the_plant_still_holds_the_start_pose():
    assert late_join_refusal(0.74, 0.0, 0.74) is None
    assert late_join_refusal(0.74 + HELD_ANGLE / 2, 0.0, 0.74) is None
    assert late_join_refusal(0.74, 0.0, None) is None
    assert "not the held start pose" in late_join_refusal(0.74, 0.5, 0.74)
    assert late_join_refusal(0.80, 0.0, 0.74) is not None


def test_sensor_watchdog_expires_only_after_the_timeout_without_a_state():
    w = SensorWatchdog(0.5)
    assert w.expired(100.0) is None          # not armed yet
    w.seen(10.0)
    assert w.expired(10.4) is None and w.age(10.4) == pytest.approx(0.4)
    assert "stale sensor" in w.expired(10.6)
    w.seen(10.6)
    assert w.expired(10.7) is None
    with pytest.raises(ValueError):
        SensorWatchdog(0.0)


def test_shared_trial_facts_must_agree_or_the_trial_is_refused_with_the_reason():
    s = {"k": 3, "dt": 1e-3, "T": 7.0}
    args = (1e-3, 7.0, 7001, 7001, 2.5, -20.0, 25.0)
    assert trial_facts_mismatch(s, *args) is None
    assert "dt=0.0005" in trial_facts_mismatch({**s, "dt": 5e-4}, *args)
    assert "T=6.0" in trial_facts_mismatch({**s, "T": 6.0}, *args)
    assert trial_facts_mismatch(s, 1e-3, 7.0, 7001, 7000, 2.5, -20.0, 25.0) is not None
    assert trial_facts_mismatch({**s, "u_o": 2.5, "valve_v_min": -20.0, "valve_v_max": 25.0}, *args) is None
    why = trial_facts_mismatch({**s, "u_o": 3.0, "valve_v_max": 10.0}, *args)
    assert "u_o=3.0 (plant) vs 2.5 (controller)" in why and "valve_v_max=10.0" in why


def test_controller_loop_figures_from_arrival_and_send_times():
    f = ControllerLoopFigures(1e-3)
    t = 0
    i = 0
    for n, period in enumerate([1_000_000] * 198 + [3_000_000]):
        f.record(t, t + 200_000 + (n == 50) * 800_000, i)
        t += period
        i += 1
    f.record(t, t + 200_000, i)
    g = ControllerLoopFigures(1e-3)        # a state that never arrived: 2 dt between two computed ones
    for i, t in enumerate([0, 1_000_000, 3_000_000, 4_000_000]):
        g.record(t, t + 100_000, i + (i >= 2))
    assert g.figures()["ilc_state_period_jitter_p99_ms"] == pytest.approx(0.0)
    out = f.figures(longest_gap=2)
    assert out["ilc_states"] == 200 and out["ilc_longest_gap"] == 2 and "ilc_states_missed" not in out
    assert out["ilc_state_period_max_ms"] == pytest.approx(3.0)
    assert out["ilc_state_period_jitter_p99_ms"] == pytest.approx(0.0)      # 1 of 199 periods is late: p99 = 0
    assert out["ilc_compute_p50_ms"] == pytest.approx(0.2) and out["ilc_compute_max_ms"] == pytest.approx(1.0)
    assert math.isnan(ControllerLoopFigures(1e-3).figures()["ilc_compute_p99_ms"])


def test_the_runner_applies_the_valve_stage_1_and_counts_clipped_voltages():
    runner, ctrl, _ = make(controller="pid", params={"lambda_p": 1e4, "lambda_i": 0.0, "lambda_d": 0.0})
    runner.begin(0, REF, 0.0)
    u_l, u_r = runner.sample(0, 0.0, 0.0)
    stage = ValveStage(2.5, 1.0, ValveLimits(), SPEC.dt)
    assert (u_l, u_r) == stage.apply(runner.U[0], SCALAR)[:2]
    assert runner.saturated == 1


def test_signal_rows_give_every_computed_sample_once_gaps_included():
    runner, ctrl, _ = make()
    x1, x2 = states(40)
    runner.begin(3, REF, x1[0])
    names = ("i", "k", "x1", "x2") + tuple(ctrl.SIGNALS) + ("valve_left", "valve_right")
    for i in (0, 1, 2, 6, 7):                 # 3-5 never arrived
        runner.sample(i, x1[i], x2[i])
    end, first = runner.signal_rows(0, names)
    for i in (8, 9, 12):                      # 10-11 never arrived
        runner.sample(i, x1[i], x2[i])
    end2, second = runner.signal_rows(end, names)
    assert end == 8 and end2 == 13 and runner.signal_rows(end2, names)[1].shape == (0, len(names))
    rows = np.vstack([first, second])
    col = {n: rows[:, j] for j, n in enumerate(names)}
    np.testing.assert_array_equal(col["i"], np.arange(13))
    assert set(col["k"]) == {3.0}
    np.testing.assert_array_equal(col["x1"], runner.X1)
    np.testing.assert_array_equal(col["valve_left"], runner.UL)
    for n in ctrl.SIGNALS:
        np.testing.assert_array_equal(col[n], ctrl.signals()[n])
