"""Every rule of the trial lifecycle (pam_core.trial_lifecycle: TrialLifecycle, TrialSupervisor,
plant_facts, status_record), once, without processes: the node clock (ns) and the wall time (s)
are numbers the test moves, the trajectories are the paper's set, the plant's answers are the
records a plant side gives (decoded by the contract's decoder where a test feeds text)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pam_contract import contract, records
from pam_interfaces.msg import TrialSummary
from pam_core.reference.trajectories import load_set
from pam_core.trial_lifecycle import PHASES, TrialLifecycle, TrialSupervisor, plant_facts, status_record

S = 1_000_000_000
MS = 1_000_000
T, DT, MARGIN, TIMEOUT = 2.0, 1e-3, 1.0, 5.0
N = 2000
SERVICE = "/pam/plant/reset"
FACTS = {"dt": 0.001, "u_o": 2.5, "valve_v_min": 0.5, "valve_v_max": 9.5}
TRIAL = "0123456789abcdef"          # the trial id the plant issued


class Trials:
    """One TrialLifecycle over the paper's trajectories, its clocks and its log."""

    def __init__(self, first_trial: int = 0):
        self.clock_ns, self.wall_s = 10 * S, 100.0
        self.logs = []
        self.paper = load_set("paper")
        self.life = TrialLifecycle(self.paper, T, DT, first_trial, MARGIN, plant_service=SERVICE,
                                   clock=lambda: self.clock_ns, wall=lambda: self.wall_s,
                                   log=lambda level, text: self.logs.append((level, text)))

    def advance(self, clock_s: float = 0.0, wall_s: float = 0.0) -> None:
        self.clock_ns += int(round(clock_s * S))
        self.wall_s += wall_s

    def log_text(self) -> str:
        return "\n".join(f"{level}: {text}" for level, text in self.logs)

    def answer(self, **changes) -> dict:
        """The plant's reset answer: sample 0 due 5 ms from now, and the plant's facts."""
        return {"x1_0": 0.7, "x2_0": 0.0, "start_ns": self.clock_ns + 5 * MS, "reset_index": 1, "trial_id": TRIAL,
                **FACTS, **changes}

    def tick(self, plant_ready: bool = True, margin_s: float = MARGIN):
        return self.life.tick(plant_ready, TIMEOUT, margin_s)

    def start(self):
        """A trial reset answered, and the plant's answer to it: the trial runs."""
        step = self.life.trial_reset(True)
        assert step.answer[0], step.answer
        return self.life.plant_reset_answered(step.reset_plant, self.answer())


# -- phases: idle -> resetting -> running ---------------------------------------------------------
def test_the_first_reset_starts_first_trial_and_the_plant_answer_makes_it_running_with_its_reference():
    t = Trials(first_trial=3)
    assert t.life.status == status_record(2, "idle", T=T, dt=DT) and t.life.phase == "idle"
    step = t.life.trial_reset(True)
    odd = t.paper.samples(3, T, DT)
    assert step.answer == (True, json.dumps({"k": 3, "reference": odd.name}))
    assert step.reset_plant == 3 and step.statuses == [] and step.reference is None
    assert t.life.phase == "resetting" and t.life.pending.k == 3 and t.life.pending.requested_s == 100.0
    answer = t.answer()
    step = t.life.plant_reset_answered(3, answer)
    # the reference of trial 3 (odd: cos(0.2 pi t)), published stamped with the plant's start_ns
    np.testing.assert_array_equal(step.reference.x1d, odd.x1d)
    assert step.start_ns == answer["start_ns"] and step.trial_id == TRIAL and step.reset_plant is None
    assert step.answer is None
    assert step.statuses == [t.life.status]
    assert t.life.status == {"k": 3, "phase": "running", "reason": "", "start_ns": answer["start_ns"], "T": T,
                             "dt": DT, "reference": odd.name, "x1_0": 0.7, "trial_id": TRIAL, "u_o": 2.5,
                             "valve_v_min": 0.5, "valve_v_max": 9.5}
    assert t.life.phase == "running" and t.life.pending is None and t.life.supervisor.k == 3
    assert ("info", f"trial 3 running: {odd.name}, x1(0) = 0.700000 rad, trial id {TRIAL}") in t.logs


def test_the_reference_is_the_shells_encoding_of_the_trials_samples():
    t = Trials()
    encoded = []
    t.life.encode_reference = lambda k, samples: encoded.append((k, samples.name)) or f"message of {k}"
    step = t.start()
    assert encoded == [(0, t.paper.samples(0, T, DT).name)] and step.reference == "message of 0"


def test_a_reset_while_the_plant_resets_is_refused_with_the_reason():
    t = Trials()
    assert t.life.trial_reset(True).answer[0]
    step = t.life.trial_reset(True)
    assert step.answer == (False, "trial 0 is still being reset; try again")
    assert step.reset_plant is None and step.statuses == [] and t.life.pending.k == 0


def test_a_reset_without_the_plants_reset_service_is_refused_and_changes_nothing():
    t = Trials()
    step = t.life.trial_reset(False)
    assert step.answer == (False, f"plant reset service {SERVICE} is not available")
    assert step.reset_plant is None and t.life.pending is None and t.life.k == -1
    assert t.life.trial_reset(True).answer == (True, json.dumps({"k": 0, "reference": t.paper.samples(0, T, DT).name}))


# -- the plant's facts ----------------------------------------------------------------------------
def test_a_plant_with_another_dt_is_refused_until_its_reset_service_goes_away():
    t = Trials()
    step = t.life.trial_reset(True)
    step = t.life.plant_reset_answered(0, t.answer(dt=0.0005))
    [status] = step.statuses
    assert status["phase"] == "aborted" and status["k"] == 0 and step.reference is None
    assert status["reason"].startswith("trial refused: the plant runs dt=0.0005 s (2000 Hz) but the trials have "
                                       "dt=0.001 s (1000 Hz): start the plant with rate_hz=1000"), status
    assert status["reference"] == t.paper.samples(0, T, DT).name and "u_o" not in status
    assert t.log_text().startswith("error: trial 0 refused: the plant runs dt=0.0005 s")
    assert t.life.supervisor.k is None                     # never running, never supervised
    assert ("error", f"trials refused: {t.life.plant_refusal}") in t.life.problems()
    # every later reset is refused with the reason, and never reaches the plant, while that plant is there
    for _ in range(2):
        step = t.life.trial_reset(True)
        assert step.answer == (False, f"trial refused: {t.life.plant_refusal}") and step.reset_plant is None
        assert t.tick(plant_ready=True).statuses == []
    assert t.life.plant_refusal is not None
    # its reset service went away: the next plant's answer is judged afresh
    t.tick(plant_ready=False)
    assert t.life.plant_refusal is None
    step = t.life.trial_reset(True)
    assert step.answer[0] and step.reset_plant == 1
    assert t.life.plant_reset_answered(1, t.answer()).statuses[0]["phase"] == "running"


def test_a_plant_that_states_no_facts_is_taken_as_it_is():
    t = Trials()
    t.life.trial_reset(True)
    [status] = t.life.plant_reset_answered(0, {"x1_0": 0.69, "start_ns": 12 * S, "trial_id": TRIAL}).statuses
    assert status["phase"] == "running" and status["x1_0"] == 0.69 and status["start_ns"] == 12 * S
    assert not {"u_o", "valve_v_min", "valve_v_max"} & set(status)


def test_plant_facts_refuse_another_dt_and_copy_the_others():
    facts, refusal = plant_facts({"x1_0": 0.1, "start_ns": 5, "dt": 0.001, "u_o": 2.5, "valve_v_min": 0.0,
                                  "valve_v_max": 10.0}, 0.001)
    assert refusal is None and facts == {"dt": 0.001, "u_o": 2.5, "valve_v_min": 0.0, "valve_v_max": 10.0}
    facts, refusal = plant_facts({"dt": 0.0005, "u_o": 2.5}, 0.001)
    assert "dt=0.0005 s (2000 Hz)" in refusal and "rate_hz=1000" in refusal
    assert plant_facts({"x1_0": 0.1, "start_ns": 5}, 0.001) == ({}, None)       # a plant that states nothing
    assert "not a number" in plant_facts({"dt": "fast"}, 0.001)[1]
    assert "is empty" in plant_facts({"valve_v_min": 5.0, "valve_v_max": 5.0}, 0.001)[1]
    assert "not a period" in plant_facts({"dt": 0.0}, 0.001)[1]


# -- the plant's answer fails ---------------------------------------------------------------------
def test_a_failed_plant_reset_aborts_the_trial_with_the_plants_message_and_counts_no_refusal():
    t = Trials()
    t.life.trial_reset(True)
    [status] = t.life.plant_reset_answered(0, RuntimeError("homing did not settle within 5 s")).statuses
    assert (status["k"], status["phase"], status["reason"]) == (0, "aborted", "plant reset failed: homing did not "
                                                                               "settle within 5 s")
    assert status["reference"] == t.paper.samples(0, T, DT).name and status["start_ns"] == 0
    assert t.life.refusals.counts == {"record": 0} and t.life.k == 0 and t.life.pending is None
    assert t.life.trial_reset(True).reset_plant == 1                 # the next reset starts the next trial


def test_a_plant_answer_that_is_not_json_aborts_the_trial_and_is_counted_as_a_record_refusal():
    t = Trials()
    t.life.trial_reset(True)
    with pytest.raises(contract.BadMessage) as bad:
        contract.json_from("x1_0=0.7")                  # what the shell's decoder says of the answer
    [status] = t.life.plant_reset_answered(0, bad.value).statuses
    assert status["phase"] == "aborted"
    assert status["reason"] == "plant reset failed: record is not strict JSON: JSONDecodeError"
    assert t.life.refusals.counts == {"record": 1}
    assert "plant reset answer refused [record] (1 so far): record is not strict JSON" in t.log_text()


@pytest.mark.parametrize("answer, why", [({"x1_0": 0.7}, "'start_ns'"), ({"start_ns": 5}, "'x1_0'"),
                                         ({"x1_0": "home", "start_ns": 5}, "could not convert string to float"),
                                         ({"x1_0": 0.7, "start_ns": None}, "int() argument must be"),
                                         ({"x1_0": 0.7, "start_ns": 5}, "'trial_id'"),
                                         ({"x1_0": 0.7, "start_ns": 5, "trial_id": "0" * 16}, "trial_id '0000"),
                                         ({"x1_0": 0.7, "start_ns": 5, "trial_id": 7}, "trial_id 7 is not")])
def test_a_plant_answer_without_start_ns_x1_0_or_a_trial_id_aborts_the_trial_and_is_a_record_refusal(answer, why):
    t = Trials()
    t.life.trial_reset(True)
    [status] = t.life.plant_reset_answered(0, answer).statuses
    assert status["phase"] == "aborted" and status["reason"].startswith(f"plant reset failed: {why}"), status
    assert t.life.refusals.counts == {"record": 1} and t.life.supervisor.k is None
    assert "plant reset answer refused [record] (1 so far)" in t.log_text()


def test_no_plant_answer_within_the_time_out_aborts_the_trial_and_a_late_answer_is_ignored():
    t = Trials()
    t.life.trial_reset(True)
    t.advance(wall_s=TIMEOUT - 0.01)
    assert t.tick().statuses == [] and t.life.phase == "resetting"
    t.advance(wall_s=0.02)
    [status] = t.tick().statuses
    assert status == status_record(0, "aborted", "plant reset timed out", T=T, dt=DT)
    assert t.life.pending is None and t.life.k == 0
    assert t.life.plant_reset_answered(0, t.answer()).statuses == []          # timed out meanwhile
    assert t.life.status["phase"] == "aborted" and t.life.supervisor.k is None
    assert t.life.trial_reset(True).reset_plant == 1


def test_a_plant_answer_to_another_trials_reset_is_ignored():
    t = Trials()
    t.life.trial_reset(True)
    assert t.life.plant_reset_answered(5, t.answer()).statuses == [] and t.life.pending.k == 0


# -- the summary ends the trial ---------------------------------------------------------------------
def test_an_ok_summary_of_the_running_trial_ends_it_and_stops_its_supervision():
    t = Trials()
    running = t.start().statuses[0]
    [status] = t.life.summary({"k": 0, "status": "ok", "reason": "", "J": 0.1}).statuses
    assert status == {**running, "phase": "ended", "reason": ""}
    assert t.life.supervisor.k is None and t.life.problems() == []
    t.advance(clock_s=10.0, wall_s=10.0)
    assert t.tick().statuses == [] and t.life.supervised_aborts == 0


def test_a_summary_of_another_status_aborts_the_trial_with_its_reason():
    t = Trials()
    t.start()
    [status] = t.life.summary({"k": 0, "status": "diverged", "reason": "|e1| > b_eps at sample 812"}).statuses
    assert (status["phase"], status["reason"]) == ("aborted", "diverged: |e1| > b_eps at sample 812")
    assert t.life.problems() == [("warning", "trial 0 aborted: diverged: |e1| > b_eps at sample 812")]


def test_a_summary_of_another_trial_or_of_no_running_trial_is_ignored():
    t = Trials()
    assert t.life.summary({"k": -1, "status": "ok"}).statuses == []           # idle
    t.start()
    assert t.life.summary({"k": 1, "status": "ok"}).statuses == []
    assert t.life.summary({"status": "ok"}).statuses == []
    assert t.life.status["phase"] == "running" and t.life.supervisor.k == 0
    t.life.summary({"k": 0, "status": "ok"})
    assert t.life.summary({"k": 0, "status": "aborted", "reason": "late"}).statuses == []   # ended already
    assert t.life.status["phase"] == "ended"


def test_a_summary_that_is_no_record_is_counted_and_logged_once_a_second():
    t = Trials()
    t.start()
    for field in ("reason", "reference"):
        msg = TrialSummary(k=0, status="ok", reference="paper")
        setattr(msg, field, "x" * (records.TEXT_MAX + 1))
        with pytest.raises(contract.BadMessage) as bad:
            records.summary_from(msg)                   # what the shell's decoder says of the summary
        t.life.refuse("trial summary", bad.value.kind, str(bad.value))
    assert t.life.refusals.counts == {"record": 2} and t.life.status["phase"] == "running"
    assert t.logs == [t.logs[0], ("warning", f"trial summary refused [record] (1 so far): trial summary reason holds "
                                             f"{records.TEXT_MAX + 1} characters, more than {records.TEXT_MAX}")]
    t.advance(wall_s=1.0)
    t.life.refuse("trial summary", "record", "trial summary lacks ['k']")
    assert t.logs[-1] == ("warning", "trial summary refused [record] (3 so far): trial summary lacks ['k']")


# -- a superseding trial reset ----------------------------------------------------------------------
def test_a_reset_during_a_trial_aborts_it_at_its_sample_by_the_clock_and_starts_the_next():
    t = Trials()
    running = t.start().statuses[0]
    t.advance(clock_s=0.005 + 0.3005, wall_s=0.3)          # 300.5 ms past sample 0
    assert t.life.sample_now() == 300
    step = t.life.trial_reset(True)
    assert step.statuses == [{**running, "phase": "aborted", "reason": "superseded by a trial reset at sample 300/2000"}]
    assert step.reset_plant == 1 and step.answer[0] and json.loads(step.answer[1])["k"] == 1
    assert t.life.supervisor.k is None and t.life.pending.k == 1
    assert t.life.pending.reference.name == t.paper.samples(1, T, DT).name


def test_a_reset_before_sample_0_or_after_the_last_sample_says_so():
    t = Trials()
    t.start()                                           # sample 0 is due 5 ms from now
    assert t.life.sample_now() == -1
    assert t.life.trial_reset(True).statuses[0]["reason"] == f"superseded by a trial reset at sample -1/{N}"
    t.life.plant_reset_answered(1, t.answer())
    t.advance(clock_s=T + 0.5, wall_s=T + 0.5)
    assert t.life.sample_now() == N
    assert t.life.trial_reset(True).statuses[0]["reason"] == ("superseded by a trial reset after its last sample, "
                                                             "before the controller's summary")


# -- supervision ------------------------------------------------------------------------------------
def test_a_trial_without_a_summary_T_plus_margin_of_clock_time_after_its_start_is_aborted_once():
    t = Trials()
    t.start()
    for _ in range(29):                                 # lockstep at 3x real time: 2.9 s of /clock in 1 s
        t.advance(clock_s=0.1, wall_s=1 / 30)
        assert t.tick().statuses == []
    t.advance(clock_s=0.2, wall_s=1 / 30)
    [status] = t.tick().statuses
    assert status["phase"] == "aborted" and status["k"] == 0
    assert status["reason"] == ("controller silent: no summary of trial 0 3.1 s after its start "
                                "(T = 2 s + supervision margin 1 s)")
    assert t.life.supervised_aborts == 1 and t.life.supervisor.k is None
    assert f"error: trial 0 aborted: {status['reason']}" in t.log_text()
    assert t.life.problems() == [("error", f"trial 0 aborted: {status['reason']}")]
    t.advance(clock_s=5.0, wall_s=5.0)
    assert t.tick().statuses == [] and t.life.supervised_aborts == 1       # said once
    assert t.life.trial_reset(True).reset_plant == 1                        # the next reset starts the next trial


def test_supervision_runs_on_wall_time_while_the_clock_stands_still():
    """In lockstep a dead controller stops /clock (the plant steps on commands only)."""
    t = Trials()
    t.start()
    t.advance(clock_s=0.5, wall_s=0.2)
    assert t.tick().statuses == []
    for _ in range(24):                                 # then the clock stops: 2.4 s of wall time
        t.advance(wall_s=0.1)
        assert t.tick().statuses == []
    assert t.life.supervisor.age_s == pytest.approx(2.9)
    t.advance(wall_s=0.2)
    assert t.tick().statuses[0]["reason"].startswith("controller silent: no summary of trial 0 3.1 s")


def test_the_supervision_margin_is_the_one_given_at_each_check():
    t = Trials()
    t.start()
    t.advance(clock_s=3.5, wall_s=3.5)
    assert t.tick(margin_s=5.0).statuses == [] and t.life.supervisor.margin_s == 5.0
    assert t.tick(margin_s=1.0).statuses[0]["reason"].endswith("(T = 2 s + supervision margin 1 s)")


def test_the_supervisor_aborts_only_after_T_plus_margin_of_clock_time():
    sup = TrialSupervisor(T=2.0, margin_s=1.0)
    sup.start(0, clock_ns=10 * S, wall_s=100.0)
    # lockstep at 3x real time: 2.9 s of /clock in 1 s of wall time is not yet T + margin
    for j in range(1, 30):
        assert sup.check(10 * S + j * S // 10, 100.0 + j / 30) is None
    assert sup.age_s == pytest.approx(2.9)
    reason = sup.check(13 * S + 1, 101.0)
    assert reason is not None and reason.startswith("controller silent") and "trial 0" in reason
    assert sup.check(14 * S, 102.0) is None            # said once; the trial is no longer watched
    assert sup.k is None


def test_the_supervisor_counts_wall_time_while_the_clock_stands_still():
    sup = TrialSupervisor(T=2.0, margin_s=1.0)
    sup.start(3, clock_ns=5 * S, wall_s=0.0)
    assert sup.check(5 * S + S // 2, 0.2) is None      # 0.5 s of /clock
    for j in range(1, 25):                             # then the clock stops: 2.4 s of wall time
        assert sup.check(5 * S + S // 2, 0.2 + j * 0.1) is None
    assert sup.age_s == pytest.approx(2.9)
    assert "trial 3" in sup.check(5 * S + S // 2, 2.8)  # 0.5 + 2.6 > 3


def test_the_supervisor_stopped_by_a_summary_never_aborts_and_a_restarted_clock_counts_wall_time():
    sup = TrialSupervisor(T=1.0, margin_s=0.5)
    sup.start(1, clock_ns=50 * S, wall_s=0.0)
    sup.stop()
    assert sup.check(60 * S, 10.0) is None
    sup.start(2, clock_ns=60 * S, wall_s=10.0)
    assert sup.check(1 * S, 11.0) is None               # the plant restarted: its /clock went back to 1 s
    assert sup.age_s == pytest.approx(1.0)
    assert sup.check(1 * S, 11.6) is not None


def test_the_supervisor_refuses_a_margin_or_trial_length_that_is_not_positive():
    with pytest.raises(ValueError, match="margin_s=0"):
        TrialSupervisor(T=1.0, margin_s=0.0)
    with pytest.raises(ValueError, match="margin_s=0"):
        TrialLifecycle(load_set("paper"), T, DT, 0, 0.0, plant_service=SERVICE)


# -- the status record and /diagnostics --------------------------------------------------------------
def test_the_status_record_is_built_by_one_builder_with_the_plants_stated_facts():
    assert contract.status_record is status_record and contract.PHASES == PHASES
    assert status_record(4, "running", start_ns=7, T=T, dt=DT, reference="r", x1_0=0.7, facts=FACTS) == {
        "k": 4, "phase": "running", "reason": "", "start_ns": 7, "T": T, "dt": DT, "reference": "r", "x1_0": 0.7,
        "trial_id": "", "u_o": 2.5, "valve_v_min": 0.5, "valve_v_max": 9.5}          # the plant's dt is not the status's
    assert "u_o" not in status_record(4, "aborted", "why", facts={"dt": 0.001})
    with pytest.raises(ValueError, match="phase must be one of"):
        status_record(0, "resetting")


def test_diagnostic_values_say_the_phase_the_sample_by_the_clock_and_the_trials_age():
    t = Trials()
    values = t.life.diagnostic_values()
    assert values == {"phase": "idle", "k": -1, "reason": "none", "reference": "none", "sample": None, "N": N,
                      "plant_reset_pending": False, "supervised_aborts": 0, "late_summaries": 0,
                      "trial_age_s": None}
    t.life.trial_reset(True)
    assert t.life.diagnostic_values()["plant_reset_pending"] is True
    t.life.plant_reset_answered(0, t.answer())
    t.advance(clock_s=1.0, wall_s=1.0)
    t.tick()
    values = t.life.diagnostic_values()
    assert (values["phase"], values["k"], values["sample"]) == ("running", 0, 995)
    assert values["reference"] == t.paper.samples(0, T, DT).name and values["trial_age_s"] == pytest.approx(1.0)


def test_a_trajectory_set_that_cannot_sample_the_first_trial_is_refused():
    with pytest.raises(ValueError, match="not a whole number of periods"):
        TrialLifecycle(load_set("paper"), 7.0005, DT, 0, MARGIN, plant_service=SERVICE)
