"""A periodic job that shares a realtime loop's thread, run where it costs the loop least.

A loop node's /diagnostics status takes about half a millisecond of its one thread.  Run by its own
timer it lands at any phase of the loop's period: when it starts just before a state arrives, that
period's command goes out half a millisecond late, and at 1 kHz a late command is a missed period
(measured: in a quiet run of the one-joint stack 7 of its 42 missed periods came 1.3-1.4 ms after the
ILC node's status, one a second; docs/results-log.md).  :class:`LoopSlot` keeps the timer for *when*
the job is due and lets the loop say *where* it runs: the loop calls :meth:`LoopSlot.slot` right
after a period's output (the ILC node after its command, the plant node after applying one), the
moment with the most time left before the next period's input.  No rclpy.
"""
from __future__ import annotations


class LoopSlot:
    """``job()`` due at every :meth:`due` (its timer's callback), run at the loop's next
    :meth:`slot`; at once instead while the loop is not running (no slot since the previous due,
    or the job still pending from it), so a stopped loop delays it by at most one timer period.
    ``deferred``: the jobs run in a slot."""

    __slots__ = ("job", "pending", "deferred", "_slots", "_seen")

    def __init__(self, job):
        self.job = job
        self.pending = False
        self.deferred = 0
        self._slots = 0
        self._seen = 0

    def due(self) -> None:
        looping = self._slots != self._seen
        self._seen = self._slots
        if looping and not self.pending:
            self.pending = True
            return
        self.pending = False
        self.job()

    def slot(self) -> None:
        """The loop's quiet moment (once a period): the job if it is due."""
        self._slots += 1
        if self.pending:
            self.pending = False
            self.deferred += 1
            self.job()
