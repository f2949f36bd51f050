"""One truth per trial (docs/safety.md, "One truth per trial"): the rule that joins the controller's
summary and the lifecycle's end of a trial (pam_core.trial_lifecycle.trial_verdict), for every
pair of verdicts; how the lifecycle's end is found among the statuses heard (end_of); the
lifecycle's own record of a summary that came after it aborted the trial; and, over real
processes, a reference node paused across the end of a trial (SIGSTOP, SIGCONT): the entry
pam_experiment builds (pam_bringup.experiment.trial_entry) and the lifecycle agree, and the entry
shows both sides."""
from __future__ import annotations

import itertools
import json
import os
import signal
import time

import pytest

from pam_core.trial_lifecycle import (END_PHASES, NOT_HEARD, SUMMARY_STATUSES, TrialLifecycle, end_of,
                                      trial_verdict)

S = 1_000_000_000
MS = 1_000_000
SIDES = ("status", "reason", "controller_status", "controller_reason", "lifecycle_status", "lifecycle_reason")

CONTROLLER = (None,) + SUMMARY_STATUSES          # None: no summary came
LIFECYCLE = (None,) + END_PHASES                 # None: its end was not heard


def summary_of(status):
    return None if status is None else {"k": 3, "status": status, "reason": "" if status == "ok" else f"why {status}"}


def end_by(phase):
    reason = "" if phase == "ended" else "controller silent: x"
    return None if phase is None else {"k": 3, "phase": phase, "reason": reason}


# -- the rule, every pair -------------------------------------------------------------------------
@pytest.mark.parametrize("controller, lifecycle", list(itertools.product(CONTROLLER, LIFECYCLE)))
def test_every_pair_of_verdicts_is_ok_only_when_both_say_ok_and_the_record_keeps_both(controller, lifecycle):
    v = trial_verdict(summary_of(controller), end_by(lifecycle))
    assert tuple(v) == SIDES
    assert (v["controller_status"], v["lifecycle_status"]) == (controller, lifecycle)
    assert (v["status"] == "ok") == (controller == "ok" and lifecycle == "ended")
    if controller not in (None, "ok"):           # the controller's own end holds as it is
        assert (v["status"], v["reason"]) == (controller, f"why {controller}")
    elif controller == "ok" and lifecycle != "ended":
        assert v["status"] == "aborted" and v["reason"].startswith("lifecycle: ")
    elif controller is None:
        assert v["status"] == "aborted" and v["reason"].startswith("controller: no summary of this trial")
    assert v["controller_reason"] == (summary_of(controller)["reason"] if controller else "no summary of this trial")
    assert v["lifecycle_reason"] == (end_by(lifecycle)["reason"] if lifecycle else "no end of this trial heard")


def test_an_ok_summary_of_a_trial_the_lifecycle_aborted_is_aborted_with_the_lifecycles_reason():
    v = trial_verdict({"k": 0, "status": "ok", "reason": ""},
                      {"k": 0, "phase": "aborted", "reason": "controller silent: no summary of trial 0 7.1 s"})
    assert v == {"status": "aborted", "reason": "lifecycle: controller silent: no summary of trial 0 7.1 s",
                 "controller_status": "ok", "controller_reason": "",
                 "lifecycle_status": "aborted", "lifecycle_reason": "controller silent: no summary of trial 0 7.1 s"}


def test_a_status_word_that_is_not_one_of_the_stack_stays_not_ok_and_short():
    v = trial_verdict({"status": "x" * 1000, "reason": ""}, {"phase": "ended", "reason": ""})
    assert v["status"] == "x" * 40 and v["status"] != "ok"
    v = trial_verdict({"status": "ok"}, {"phase": "running", "reason": ""})
    assert v["status"] == "aborted" and "'running' is not the end of a trial" in v["reason"]


# -- the lifecycle's end among the statuses heard ---------------------------------------------------
def test_end_of_is_the_end_of_that_trial_not_heard_once_a_later_trial_came_and_none_while_neither():
    running = {"k": 2, "phase": "running", "reason": ""}
    ended = {"k": 2, "phase": "ended", "reason": ""}
    later = {"k": 3, "phase": "running", "reason": ""}
    assert end_of([], 2) is None and end_of([running], 2) is None
    assert end_of([running, ended, later], 2) is ended
    assert end_of([running, later], 2) == NOT_HEARD
    assert end_of([{"k": 1, "phase": "aborted"}, running], 2) is None      # an earlier trial's end is not it
    assert end_of([{"k": True, "phase": "running"}, running], 2) is None   # (a bool is no trial index)


# -- the lifecycle's record -------------------------------------------------------------------------
class Lifecycle:
    def __init__(self):
        from pam_core.reference.trajectories import load_set
        self.clock_ns, self.wall_s, self.logs = 10 * S, 100.0, []
        self.life = TrialLifecycle(load_set("paper"), 1.0, 1e-3, 0, 0.5, plant_service="/pam/plant/reset",
                                   clock=lambda: self.clock_ns, wall=lambda: self.wall_s,
                                   log=lambda level, text: self.logs.append((level, text)))

    def start(self):
        step = self.life.trial_reset(True)
        self.life.plant_reset_answered(step.reset_plant, {"x1_0": 0.7, "start_ns": self.clock_ns + 5 * MS,
                                                               "trial_id": "0123456789abcdef"})

    def advance(self, s: float):
        self.clock_ns += int(s * S)
        self.wall_s += s


def test_the_lifecycle_records_both_sides_of_a_trial_its_summary_ended():
    t = Lifecycle()
    t.start()
    [status] = t.life.summary({"k": 0, "status": "ok", "reason": ""}).statuses
    assert status["phase"] == "ended"
    assert t.life.verdicts[0] == trial_verdict({"status": "ok", "reason": ""}, status)
    assert t.life.verdicts[0]["status"] == "ok" and t.life.late_summaries == 0


def test_a_summary_after_the_controller_silent_abort_is_recorded_beside_it_and_the_trial_stays_aborted():
    t = Lifecycle()
    t.start()
    t.advance(2.0)
    [aborted] = t.life.tick(True, 5.0, 0.5).statuses
    assert aborted["phase"] == "aborted" and aborted["reason"].startswith("controller silent")
    assert t.life.verdicts[0]["controller_status"] is None and t.life.verdicts[0]["status"] == "aborted"
    assert t.life.summary({"k": 0, "status": "ok", "reason": ""}).statuses == []     # nothing published
    v = t.life.verdicts[0]
    assert (v["status"], v["controller_status"], v["lifecycle_status"]) == ("aborted", "ok", "aborted")
    assert v["lifecycle_reason"] == aborted["reason"] and t.life.status["phase"] == "aborted"
    assert t.life.late_summaries == 1 and t.life.diagnostic_values()["late_summaries"] == 1
    assert any(level == "warning" and "trial 0: the controller's summary (ok) came after the trial was aborted"
               in text for level, text in t.logs), t.logs
    t.life.summary({"k": 0, "status": "ok", "reason": ""})                 # a second copy: settled already
    assert t.life.late_summaries == 1


def test_a_summary_after_a_superseding_reset_is_recorded_beside_that_end_while_the_next_trial_resets():
    t = Lifecycle()
    t.start()
    t.advance(1.1)
    step = t.life.trial_reset(True)                     # the next trial's reset before trial 0's summary
    assert step.statuses[0]["reason"].startswith("superseded by a trial reset after its last sample")
    t.life.summary({"k": 0, "status": "ok", "reason": ""})
    assert t.life.verdicts[0]["controller_status"] == "ok" and t.life.verdicts[0]["status"] == "aborted"
    assert t.life.phase == "resetting"                  # the next trial goes on


def test_the_record_of_recent_trials_is_bounded():
    from pam_core import trial_lifecycle
    t = Lifecycle()
    for k in range(trial_lifecycle.VERDICTS_KEPT + 5):
        t.start()
        t.life.summary({"k": k, "status": "ok", "reason": ""})
        t.advance(1.5)
    assert len(t.life.verdicts) == trial_lifecycle.VERDICTS_KEPT and min(t.life.verdicts) == 5


# -- over processes: the reference node paused across the end of a trial -----------------------------
@pytest.mark.ros
def test_a_reference_node_paused_across_a_trials_end_leaves_an_entry_that_agrees_with_the_lifecycle(
        tmp_path, ros_domain_id, ros_stack):
    from pam_bringup.experiment import node_parameters, trial_entry
    from pam_bringup.processes import leftover_nodes
    from pam_offline.config import load_config
    from pam_offline.runner import summary_header, write_summary

    T, margin = 1.0, 0.5            # two short realtime trials; the reference node gives up T + margin after a start
    (tmp_path / "cfg.yaml").write_text(f"trials: 2\nseed: 5\ntrial: {{T: {T}, t_delta: 0.5}}\n")
    cfg = load_config(str(tmp_path / "cfg.yaml"))
    params = node_parameters(cfg, "realtime", 1.0 / cfg.spec.dt, str(tmp_path), first_trial=0, fresh=False)
    params["reference_node"].update(supervision_margin_s=margin)
    stack = ros_stack(params, mode="realtime")
    try:
        driver = stack.up("one_truth_test", peers=True, follow_samples=True)
        procs = stack.procs
        ref = stack.node("reference_node")
        stack.trial_until_sample(0, 100)              # trial 0 runs: the controller has its status and reference
        start_ns = [s for s in driver.statuses if s["k"] == 0 and s["phase"] == "running"][-1]["start_ns"]
        os.killpg(ref.pid, signal.SIGSTOP)
        try:
            # the controller ends trial 0 and asks for trial 1 while the reference node stands still ...
            assert driver.spin_until(lambda: 0 in driver.summaries, 30.0, procs)
            assert driver.summaries[0]["status"] == "ok", driver.summaries[0]
            # ... until trial 0 is older than T + margin on the node's clock (realtime: the system time)
            overdue_ns = start_ns + int((T + margin + 0.5) * S)
            driver.spin_until(lambda: time.time_ns() > overdue_ns, 30.0, procs)
        finally:
            os.killpg(ref.pid, signal.SIGCONT)
        entry = trial_entry(driver, 0, 30.0, procs)
        assert driver.spin_until(lambda: 1 in driver.summaries, 30.0, procs)   # the stack goes on
        entry_1 = trial_entry(driver, 1, 30.0, procs)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    end = end_of(driver.statuses, 0)
    assert end != NOT_HEARD and end is not None, driver.statuses
    # one truth: the entry is the rule over what the two sides said, and shows both
    assert entry["controller_status"] == "ok" and entry["lifecycle_status"] == end["phase"]
    assert entry["lifecycle_reason"] == end["reason"]
    assert {k: entry[k] for k in SIDES} == trial_verdict(driver.summaries[0], end)
    assert entry["status"] == ("ok" if end["phase"] == "ended" else "aborted")
    log = ref.log_text()
    if end["phase"] == "aborted":                   # the summary came to the reference node after its verdict
        assert entry["reason"] == f"lifecycle: {end['reason']}"
        assert "trial 0: the controller's summary (ok) came after the trial was aborted" in log, log[-3000:]
    assert (entry_1["status"], entry_1["lifecycle_status"]) == ("ok", "ended"), entry_1
    summary = summary_header(cfg)
    summary["trials"] = [entry, entry_1]
    write_summary(str(tmp_path), summary)
    with open(tmp_path / "summary.json") as fh:
        on_disk = json.load(fh)["trials"][0]
    assert on_disk["status"] == entry["status"] and on_disk["lifecycle_status"] == end["phase"]
    assert on_disk["controller_status"] == "ok"
