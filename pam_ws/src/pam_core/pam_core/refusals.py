"""One refusal log for every input a PAM object refuses (no ROS).

Every refused message, record or call is counted by kind and logged, at most once per interval per
kind, with the count so far: the plant side (valve commands), the controller side (states,
references, trial statuses), the trial lifecycle (summaries, the plant's reset answers) and every
decoder of a record (typed or JSON) use this one object, so that nothing refused is dropped silently and the
counts reach ``/diagnostics`` the same way (``bad_messages.<kind>``).

``log(level, text)`` takes level "info" | "warning" | "error" (pam_ros.params.node_log gives one
for a node); ``clock()`` is monotonic ns.
"""
from __future__ import annotations

import time


def quiet(level: str, text: str) -> None:
    """A log that says nothing (the default of the ROS-free objects)."""


class RefusalLog:
    """Refusals counted by kind (``counts``, every kind of ``kinds`` from 0), each kind logged at
    most once per ``interval_s`` as ``<what> refused [<kind>] (<n> so far): <reason>``."""

    def __init__(self, kinds=(), log=quiet, clock=time.monotonic_ns, interval_s: float = 1.0,
                 level: str = "warning"):
        self.counts = dict.fromkeys(kinds, 0)
        self.log, self.clock, self.level = log, clock, level
        self.interval_ns = int(interval_s * 1e9)
        self._logged = {}               # kind -> clock of its last log line

    def refuse(self, what: str, kind: str, reason: str) -> None:
        """Count one refusal of ``kind``; log it unless this kind was logged within the interval."""
        n = self.counts[kind] = self.counts.get(kind, 0) + 1
        now = self.clock()
        last = self._logged.get(kind)
        if last is None or now - last >= self.interval_ns:
            self._logged[kind] = now
            self.log(self.level, f"{what} refused [{kind}] ({n} so far): {reason}")

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def nonzero(self) -> dict:
        """{kind: count} of the kinds refused at least once."""
        return {k: n for k, n in self.counts.items() if n}
