"""pam_core.loop_slot.LoopSlot: a loop node's periodic status runs at the loop's quiet moments (right
after a period's output), one step a period, while the loop runs; whole from its timer while it does
not; never twice for one due, and never left unfinished past the next due."""
from pam_core.loop_slot import LoopSlot


def slot_and_log(steps=3):
    log = []

    def job():
        n = sum(1 for e in log if e == "done")
        for s in range(steps):
            log.append((n, s))
            if s < steps - 1:
                yield
        log.append("done")
    return LoopSlot(job), log


def test_without_a_loop_the_job_runs_whole_at_every_due():
    s, log = slot_and_log()
    for _ in range(2):
        s.due()
    assert log == [(0, 0), (0, 1), (0, 2), "done", (1, 0), (1, 1), (1, 2), "done"] and s.deferred == 0


def test_while_the_loop_runs_a_due_job_takes_one_step_per_slot_and_runs_once():
    s, log = slot_and_log()
    s.slot()                        # the loop is running
    s.due()
    assert log == [] and s.pending is not None
    s.slot()
    assert log == [(0, 0)]
    s.slot()
    assert log == [(0, 0), (0, 1)]
    s.slot()
    assert log[-2:] == [(0, 2), "done"] and s.deferred == 1 and s.pending is None
    for _ in range(5):              # no second run for the same due
        s.slot()
    assert log.count("done") == 1
    s.due()                         # the next due, loop still running: in its slots again
    s.slot(), s.slot(), s.slot()
    assert log.count("done") == 2 and s.deferred == 2


def test_a_job_the_loop_left_unfinished_is_finished_at_the_next_due_and_then_runs_whole():
    s, log = slot_and_log()
    s.slot()
    s.due()                         # in the slots: the loop ran since the previous due ...
    s.slot()                        # ... one step, then the loop stopped
    s.due()                         # finished now, from the timer
    assert log == [(0, 0), (0, 1), (0, 2), "done"] and s.pending is None and s.deferred == 0
    s.due()                         # still no loop: whole, at once
    assert log.count("done") == 2


def test_a_job_of_one_step_runs_in_the_first_slot():
    s, log = slot_and_log(steps=1)
    s.slot()
    s.due()
    s.slot()
    assert log == [(0, 0), "done"] and s.deferred == 1
