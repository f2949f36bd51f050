"""Missed deadlines are accounted, not hidden: per trial the periods the valves ran on the previous
command, the longest run of them and where it started (pam_core.loop_stats.TrialLoop), a warning
past a threshold (miss_burst), and what the run did to the trial (pam_experiment's e1 there)."""
from __future__ import annotations

import numpy as np

from pam_bringup.experiment import e1_at_missed_run
from pam_core.loop_stats import TrialLoop, miss_burst

DT = 1_000_000


def loop_with_misses(missed: set, n: int = 100) -> dict:
    loop = TrialLoop(DT)
    for i in range(n):
        loop.tick(i * DT, i * DT)
        if i not in missed:
            loop.answer(i * DT, i * DT + DT // 2)          # before the next tick: on time
        else:
            loop.answer(i * DT, i * DT + 3 * DT // 2)      # after it: the valves ran on the old command
    return loop.figures(0, 0, n - 1)


def test_the_longest_run_of_missed_periods_and_its_start_are_counted():
    rec = loop_with_misses({5, 6, 20, 21, 22, 23, 60})
    assert rec["missed"] == 7 and rec["missed_run_max"] == 4 and rec["missed_run_start"] == 20
    assert rec["on_time"] == 93 / 100
    clean = loop_with_misses(set())
    assert clean["missed_run_max"] == 0 and clean["missed_run_start"] is None


def test_a_burst_over_the_threshold_is_a_warning_and_zero_turns_it_off():
    rec = loop_with_misses(set(range(30, 42)))
    warning = miss_burst(rec, 10)
    assert "12 periods in a row" in warning and "from sample 30" in warning
    assert miss_burst(rec, 13) is None and miss_burst(rec, 0) is None


def test_what_the_run_did_is_the_error_over_it_and_the_samples_after():
    e1 = np.zeros(200)
    e1[35] = -0.004          # inside the run
    e1[95] = 0.009           # 50 samples after its end: outside
    trace = {"e1": e1}
    assert e1_at_missed_run(trace, {"missed_run_start": 30, "missed_run_max": 12}) == 0.004
    assert e1_at_missed_run(trace, {"missed_run_start": None, "missed_run_max": 0}) is None
