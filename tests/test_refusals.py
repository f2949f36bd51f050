"""pam_core.refusals.RefusalLog: the one counter and rate-limited log of every refused input."""
from __future__ import annotations

from pam_core.refusals import RefusalLog


class FakeClock:
    def __init__(self):
        self.ns = 0

    def __call__(self):
        return self.ns


def test_every_refusal_is_counted_by_kind_and_each_kind_is_logged_at_most_once_a_second_with_its_count():
    lines, clock = [], FakeClock()
    log = RefusalLog(("names", "length"), log=lambda level, text: lines.append((level, text)), clock=clock)
    assert log.counts == {"names": 0, "length": 0} and log.total == 0
    for _ in range(5):
        log.refuse("joint state", "names", "wrong joint")
        clock.ns += 100_000_000                                   # 0.1 s apart
    log.refuse("reference", "length", "short")
    assert log.counts == {"names": 5, "length": 1} and log.total == 6
    assert lines == [("warning", "joint state refused [names] (1 so far): wrong joint"),
                     ("warning", "reference refused [length] (1 so far): short")]
    clock.ns = 1_000_000_000                                      # 1 s after the first line of 'names'
    log.refuse("joint state", "names", "wrong joint")
    assert lines[-1] == ("warning", "joint state refused [names] (6 so far): wrong joint")


def test_a_kind_not_listed_is_counted_too_and_nonzero_names_only_the_refused_kinds():
    log = RefusalLog(("names",))
    log.refuse("trial status", "record", "not strict JSON")
    assert log.counts == {"names": 0, "record": 1} and log.nonzero() == {"record": 1}
