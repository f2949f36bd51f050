"""A periodic job that shares a realtime loop's thread, run where and in pieces as it costs the loop least.

A loop node's /diagnostics status took 0.6-1.9 ms of its thread in a running stack (median 1.2 ms
in the ILC node, 0.9 ms in the plant node; 0.16-0.24 ms in a node without a loop: the loop's
window and a cold cache).  The loop's processes share one core, so a status run by its own timer
holds the whole loop for that long at a phase fixed for the run (its 1 s period is a whole number of
the loop's): in a run where that phase was a bad one, the ILC node's status cost a missed period
every second (docs/results-log.md).  :class:`LoopSlot` keeps the timer for *when* the job is due and
lets the loop say *where* it runs: the loop calls :meth:`LoopSlot.slot` right after a period's
output (the ILC node after its command, the plant node after applying one), the moment with the
most time left before the next period's input, and a job given as steps (a generator) runs one step
per slot, so no period carries more than one step.  No rclpy.
"""
from __future__ import annotations


class LoopSlot:
    """``steps()`` (a new iterator of the job's steps each time it is due) due at every
    :meth:`due` (its timer's callback) and stepped once per :meth:`slot`; run whole at once instead
    while the loop is not running (no slot since the previous due), and a job still unfinished at
    the next due is finished then, so a stopped loop delays it by at most one timer period.
    ``deferred``: the jobs finished in slots."""

    __slots__ = ("steps", "pending", "deferred", "_slots", "_seen")

    def __init__(self, steps):
        self.steps = steps
        self.pending = None          # the iterator of the job under way in the loop's slots
        self.deferred = 0
        self._slots = 0
        self._seen = 0

    def due(self) -> None:
        looping = self._slots != self._seen
        self._seen = self._slots
        if self.pending is not None:             # the loop stopped under way: finish it now
            job, self.pending = self.pending, None
            for _ in job:
                pass
        elif looping:
            self.pending = iter(self.steps())
        else:
            for _ in self.steps():
                pass

    def slot(self) -> None:
        """The loop's quiet moment (once a period): the next step of a due job."""
        self._slots += 1
        if self.pending is not None:
            try:
                next(self.pending)
            except StopIteration:
                self.pending = None
                self.deferred += 1
