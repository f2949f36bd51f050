"""The rules of a run of trials (pam_core.trial_run, the logic of the action pam/run_trials), without
processes: a TrialLifecycle over the paper's trajectories whose clocks the test moves, the plant's
answers and the controller's summaries and signals as the records the nodes give."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pam_core.ilc.controllers import TrialSpec
from pam_core.ilc.metrics import trial_metrics
from pam_core.ilc.trial import make_trace
from pam_core.reference.trajectories import load_set
from pam_core.trial_lifecycle import PHASES, TrialLifecycle
from pam_core.trial_run import (ABORT, CANCELLED, FEEDBACK_EVERY_S, PHASE_CODE, RESET, RESET_RETRY_S,
                                SUMMARY_WAIT_S, TrialFigures, TrialRun, goal_refusal, reset_refusal)

S, MS = 1_000_000_000, 1_000_000
T, DT, T_DELTA, MARGIN = 2.0, 1e-3, 1.0, 1.0
N = 2000
TRIAL = "0123456789abcdef"


class Bench:
    """A lifecycle, a run over it, and the shell's part: what TrialRun.next asks is done here."""

    def __init__(self, trials=2, first_k=-1, loop_due=False, first_trial=0):
        self.clock_ns, self.wall_s = 10 * S, 100.0
        self.logs = []
        self.life = TrialLifecycle(load_set("paper"), T, DT, first_trial, MARGIN, plant_service="/pam/plant/reset",
                                   clock=lambda: self.clock_ns, wall=lambda: self.wall_s,
                                   log=lambda level, text: self.logs.append((level, text)))
        self.published = []
        self.run = None
        if trials is not None:
            self.goal(trials, first_k, loop_due)

    def goal(self, trials, first_k=-1, loop_due=False):
        assert goal_refusal(trials, first_k, self.life, self.run) is None
        first = self.life.k + 1 if first_k < 0 else first_k
        if first_k >= 0:
            self.life.advance_to(first_k)
        self.run = TrialRun(trials, first, N, DT, T_DELTA, loop_due)
        return self.run

    def do(self, step):
        for status in step.statuses:
            self.published.append(status)
            self.run.status(status, self.wall_s)
        return step

    def step(self, plant_ready=True):
        """The shell's turn: what the run asks next, done; returns what it asked."""
        action = self.run.next(self.wall_s)
        if action == RESET:
            step = self.do(self.life.trial_reset(plant_ready))
            ok, message = step.answer
            self.run.reset_answered(ok, message, json.loads(message)["k"] if ok else None, self.wall_s)
        elif action == ABORT:
            self.do(self.life.cancel(CANCELLED))
        return action

    def plant_answers(self):
        k = self.life.pending.k
        self.do(self.life.plant_reset_answered(k, {"x1_0": 0.7, "start_ns": self.clock_ns + 5 * MS,
                                                   "trial_id": TRIAL, "dt": DT}))
        return k

    def summary(self, k, status="ok", reason="", J=0.01):
        record = {"k": k, "x1_0": 0.7, "J": J, "status": status, "reason": reason, "reference": "r"}
        self.run.summary(record)
        self.do(self.life.summary(record))

    def trial(self, status="ok"):
        """One trial from its reset to its summary."""
        assert self.step() == RESET
        k = self.plant_answers()
        self.summary(k, status)
        return k


def test_a_run_of_two_trials_resets_each_in_turn_and_ends_with_their_two_entries_and_no_reason():
    b = Bench(trials=2)
    assert b.trial() == 0
    assert b.trial() == 1
    assert b.run.next(b.wall_s) is None and b.run.finished and b.run.reason == ""
    assert [e["k"] for e in b.run.entries] == [0, 1]
    assert all(e["status"] == "ok" and e["lifecycle_status"] == "ended" and e["controller_status"] == "ok"
               for e in b.run.entries)


def test_a_goal_is_rejected_while_a_run_is_under_way_and_a_reset_call_is_refused_naming_it():
    b = Bench(trials=3)
    b.trial()
    why = goal_refusal(1, -1, b.life, b.run)
    assert why.startswith("a run of trials is under way (trial 0, 0 of 3 trials done from k=0)")
    assert "one goal at a time" in why
    assert reset_refusal(b.run).startswith("refused: a run of trials (pam/run_trials) is under way")
    b.trial(), b.trial()
    b.run.next(b.wall_s)
    assert b.run.finished and reset_refusal(b.run) is None and goal_refusal(1, -1, b.life, b.run) is None


@pytest.mark.parametrize("trials, first_k, words", [(0, -1, "trials=0"), (True, -1, "trials=True"),
                                                    (2, -2, "first_k=-2"), (1, 0, "trial 0 ran already here"),
                                                    (1, 2 ** 63 - 1, "k <= 1000000000"), (10 ** 6, -1, "1 to 100000")])
def test_a_goal_with_bad_numbers_or_a_trial_that_ran_is_rejected_with_the_reason(trials, first_k, words):
    b = Bench(trials=1)
    b.trial()
    b.run.next(b.wall_s)
    assert words in goal_refusal(trials, first_k, b.life, b.run)


def test_a_goal_is_rejected_while_a_trial_started_by_the_reset_service_runs_or_is_being_reset():
    b = Bench(trials=None)
    b.life.trial_reset(True)
    assert "being reset" in goal_refusal(1, -1, b.life, None)
    b.life.plant_reset_answered(0, {"x1_0": 0.7, "start_ns": b.clock_ns, "trial_id": TRIAL})
    assert "trial 0 is running (started by pam/trial/reset)" in goal_refusal(1, -1, b.life, None)


def test_first_k_makes_that_trial_the_next_and_the_lifecycle_never_goes_back():
    b = Bench(trials=1, first_k=5)
    assert b.trial() == 5
    with pytest.raises(ValueError, match="trial 3 cannot be next"):
        b.life.advance_to(3)


def test_cancel_mid_trial_aborts_it_cancelled_once_and_the_run_ends_with_its_entry_as_aborted():
    b = Bench(trials=3)
    b.trial()
    assert b.step() == RESET
    k = b.plant_answers()
    b.run.cancel()
    assert b.step() == ABORT
    assert b.published[-1]["phase"] == "aborted" and b.published[-1]["reason"] == CANCELLED
    assert b.step() is None                          # the abort is asked once
    # the controller ends the trial on that status: its summary says aborted
    b.summary(k, "aborted", "trial reset during the trial: cancelled")
    b.run.next(b.wall_s)
    assert b.run.finished and b.run.reason == CANCELLED
    last = b.run.entries[-1]
    assert (last["k"], last["status"], last["lifecycle_status"], last["lifecycle_reason"]) == (1, "aborted",
                                                                                              "aborted", CANCELLED)
    assert len(b.run.entries) == 2


def test_cancel_while_the_plant_resets_drops_the_reset_and_the_late_plant_answer_changes_nothing():
    b = Bench(trials=2)
    assert b.step() == RESET
    b.run.cancel()
    assert b.step() == ABORT
    assert b.life.pending is None and b.life.status["phase"] == "aborted" and b.life.status["reason"] == CANCELLED
    assert b.life.plant_reset_answered(0, {"x1_0": 0.7, "start_ns": b.clock_ns, "trial_id": TRIAL}).statuses == []
    assert b.run.next(b.wall_s) is None and not b.run.finished     # its summary may still come
    b.wall_s += SUMMARY_WAIT_S
    b.run.next(b.wall_s)
    assert b.run.finished and b.run.reason == CANCELLED
    entry = b.run.entries[0]
    assert entry["status"] == "aborted" and entry["controller_status"] is None
    assert entry["lifecycle_reason"] == CANCELLED


def test_the_entry_of_a_trial_the_controller_never_armed_builds_its_typed_summary_with_no_figures():
    from pam_contract import records

    b = Bench(trials=1)
    b.step()
    b.run.cancel()
    b.step()
    b.wall_s += SUMMARY_WAIT_S
    b.run.next(b.wall_s)
    msg = records.summary_msg(b.run.entries[0])
    assert (msg.k, msg.status, msg.saturated, msg.constraint_ok) == (0, "aborted", 0, False)
    assert math.isnan(msg.j) and msg.verdict[0].lifecycle_reason == CANCELLED and not msg.controller_loop


def test_cancel_between_trials_ends_the_run_without_another_reset():
    b = Bench(trials=3)
    b.trial()
    b.run.cancel()
    assert b.step() is None and b.run.finished and b.run.reason == CANCELLED and len(b.run.entries) == 1


def test_a_trial_without_a_summary_is_over_summary_wait_after_its_end_and_aborted():
    b = Bench(trials=1)
    b.step()
    k = b.plant_answers()
    b.do(b.life.cancel("plant gone"))            # an end without the controller's summary
    b.wall_s += SUMMARY_WAIT_S - 0.01
    assert b.run.next(b.wall_s) is None and not b.run.entries
    b.wall_s += 0.01
    b.run.next(b.wall_s)
    assert b.run.entries[0]["k"] == k and b.run.entries[0]["status"] == "aborted"


def test_a_refused_reset_is_asked_again_then_the_run_ends_with_the_refusal():
    b = Bench(trials=1)
    assert b.step(plant_ready=False) == RESET
    assert b.step(plant_ready=False) is None                       # not before RESET_RETRY_EVERY_S
    while not b.run.finished:
        b.wall_s += 0.5
        b.step(plant_ready=False)
    assert b.run.reason.startswith("trial reset refused: plant reset service /pam/plant/reset is not available")
    assert b.wall_s - 100.0 >= RESET_RETRY_S and b.run.entries == []


def test_the_run_stops_after_a_trial_whose_learning_was_not_stored():
    b = Bench(trials=3)
    b.trial("not_stored")
    b.run.next(b.wall_s)
    assert b.run.finished and "trial 0" in b.run.reason and len(b.run.entries) == 1


def test_in_realtime_a_trial_waits_for_the_plants_loop_figures_and_on_time_is_weighted_by_samples():
    b = Bench(trials=2, loop_due=True)
    b.trial()
    assert b.run.next(b.wall_s) is None and not b.run.entries          # the loop figures are due
    b.run.loop({"k": 0, "on_time": 1.0, "samples": 1000, "overruns": 0})
    assert b.step() == RESET and b.run.entries[0]["loop"]["on_time"] == 1.0
    k = b.plant_answers()
    b.run.feedback(b.wall_s)
    b.run.loop({"k": k, "on_time": 0.5, "samples": 3000})
    assert b.run.feedback_due(b.wall_s)                                # the loop figures are news
    assert b.run.feedback(b.wall_s)["on_time"] == pytest.approx((1000 + 1500) / 4000)


def test_feedback_is_due_at_each_change_of_phase_and_at_blocks_at_most_every_feedback_period():
    b = Bench(trials=1)
    b.step()
    assert b.run.feedback_due(b.wall_s)
    first = b.run.feedback(b.wall_s)
    assert first["phase"] == PHASE_CODE["idle"] and first["sample"] == -1 and first["samples"] == N
    assert math.isnan(first["j"]) and math.isnan(first["on_time"]) and first["trials_done"] == 0
    assert not b.run.feedback_due(b.wall_s)
    k = b.plant_answers()
    assert b.run.feedback_due(b.wall_s) and b.run.feedback(b.wall_s)["phase"] == PHASE_CODE["running"]
    block = {"i": np.arange(0, 100.0), "x1": np.full(100, 0.7), "x1d": np.full(100, 0.6), "margin": np.full(100, 0.1)}
    b.run.signals(k, block, b.wall_s + 0.01)
    assert not b.run.feedback_due(b.wall_s + 0.01)
    later = b.wall_s + 2 * FEEDBACK_EVERY_S
    assert b.run.feedback_due(later)
    fb = b.run.feedback(later)
    assert fb["sample"] == 99 and fb["margin"] == 0.1 and fb["phase"] == PHASE_CODE["running"]
    b.summary(k, J=0.0123)
    fb = b.run.feedback(b.wall_s + 1.0)
    assert fb["phase"] == PHASE_CODE["ended"] and fb["j"] == 0.0123


def test_the_running_j_of_the_signals_blocks_is_the_trials_j_as_make_trace_and_the_metrics_give_it():
    spec = TrialSpec(T=T, dt=DT, t_delta=T_DELTA, b_eps=0.15)
    ref = load_set("paper").samples(0, T, DT)
    rng = np.random.default_rng(1)
    x1 = ref.x1d + 0.02 + 0.01 * rng.standard_normal(N + 1)
    trace = make_trace(spec, ref, x1[0], x1, np.zeros(N + 1), np.zeros(N + 1), np.zeros(N + 1), np.zeros(N + 1))
    J = trial_metrics(trace["t"], trace["e1"], trace["e2"], trace["eps1"], trace["u"], T_DELTA, 0.15)["J"]
    figures = TrialFigures(0, DT, T_DELTA)
    for start in range(0, N + 1, 300):                   # blocks of 300 rows, the last one shorter
        rows = np.arange(start, min(start + 300, N + 1))
        figures.block({"i": rows.astype(float), "x1": x1[rows], "x1d": ref.x1d[rows]})
    assert figures.sample == N and math.isnan(figures.margin)
    assert figures.j == pytest.approx(J, rel=1e-12)


def test_the_feedback_phase_codes_are_those_of_the_trial_status_message_in_order():
    assert [PHASE_CODE[p] for p in PHASES] == [0, 1, 2, 3]
