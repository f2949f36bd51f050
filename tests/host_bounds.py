"""How near a realtime trial lands on pam_offline's, by the share of periods the host dropped.

J equals offline's within 5 % when every period ran.  A period the host dropped (the plant's tick
late, the valves on the previous command) moves it: a few % of the periods dropped move J by about
6 % (docs/results-log.md), so the bound grows with the share dropped: 15 % up to 5 % of the
periods, 35 % up to 25 % (a CI host dropped 14.5 % of a Modbus trial's periods at 200 Hz and J came
19 % under offline).  Beyond a quarter dropped (a CI host once delivered only 18 % of a serial
trial's states at 1 kHz) J says nothing of the path it went through: None.  A plumbing fault (units,
scaling, a swapped valve) is far outside every bound; the lockstep trials are the host-independent
check of the numbers."""
from __future__ import annotations


def j_tolerance(dropped: int, samples: int):
    """The relative tolerance of a realtime trial's J against offline's with ``dropped`` of its
    ``samples`` periods lost to the host, or None when too many were lost for J to be compared."""
    if dropped > 0.25 * samples:
        return None
    return 0.05 if dropped == 0 else 0.15 if dropped <= 0.05 * samples else 0.35
