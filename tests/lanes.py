"""What each lane of the suite runs (tests/conftest.py sets ``fast_lane`` before any test module is
imported).

The fast lane (``bash scripts/test.sh -m "not ros"``) is the quick check while working: it runs every
property test with a tenth of its examples (at least 30).  The whole suite (``bash scripts/test.sh``,
what CI runs) runs every example count as written.
"""
from __future__ import annotations

FAST_LANE_MARKEXPR = "not ros"
FAST_LANE_SHARE = 10
FAST_LANE_MIN_EXAMPLES = 30

fast_lane = False


def examples(n: int) -> int:
    """A property test's example count in this lane: ``n`` in the whole suite."""
    return max(FAST_LANE_MIN_EXAMPLES, n // FAST_LANE_SHARE) if fast_lane else n
