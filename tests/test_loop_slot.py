"""pam_core.loop_slot.LoopSlot: a loop node's periodic status runs at the loop's quiet moment (right
after a period's output) while the loop runs, at once from its timer while it does not, and never
twice for one due."""
from pam_core.loop_slot import LoopSlot


def slot_and_runs():
    runs = []
    return LoopSlot(lambda: runs.append(len(runs))), runs


def test_without_a_loop_the_job_runs_at_once_at_every_due():
    s, runs = slot_and_runs()
    for _ in range(3):
        s.due()
    assert len(runs) == 3 and s.deferred == 0 and not s.pending


def test_while_the_loop_runs_a_due_job_waits_for_the_next_slot_and_runs_there_once():
    s, runs = slot_and_runs()
    s.slot()                        # the loop is running
    s.due()
    assert runs == [] and s.pending
    s.slot()
    assert runs == [0] and s.deferred == 1 and not s.pending
    for _ in range(5):              # no second run for the same due
        s.slot()
    assert runs == [0]
    s.due()                         # the next due, loop still running: deferred again
    assert runs == [0]
    s.slot()
    assert runs == [0, 1] and s.deferred == 2


def test_a_loop_that_stopped_delays_the_job_by_at_most_one_due():
    s, runs = slot_and_runs()
    s.slot()
    s.due()                         # deferred: the loop ran since the previous due ...
    assert runs == []
    s.due()                         # ... but no slot came: run now, from the timer
    assert runs == [0] and not s.pending and s.deferred == 0
    s.due()                         # still no loop: at once
    assert runs == [0, 1]
