"""A ROS domain of one's own: what keeps two experiments (or test runs) on one machine or one lab
network from hearing each other.

:func:`claim_domain` picks a ``ROS_DOMAIN_ID`` that no other claimant on this machine holds (an
``flock`` on a file per id, held as long as the returned object lives) and
:func:`isolated_env` returns an environment with that id and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``.  No rclpy import: child processes get the
environment before they start ROS.
"""
from __future__ import annotations

import fcntl
import os
import random
import tempfile

# 0 is everybody's default domain; stay clear of it and of the low ids labs use by hand.
DOMAIN_RANGE = (101, 232)


class DomainClaim:
    def __init__(self, domain_id: int, handle):
        self.domain_id = domain_id
        self._handle = handle

    def release(self) -> None:
        if self._handle is not None:
            try:
                fcntl.flock(self._handle, fcntl.LOCK_UN)
            finally:
                self._handle.close()
                self._handle = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def claim_domain(preferred: int | None = None, lock_dir: str | None = None) -> DomainClaim:
    """Claim a free domain id (``preferred`` first, when given)."""
    lock_dir = lock_dir or os.path.join(tempfile.gettempdir(), "pam_ws_domains")
    os.makedirs(lock_dir, exist_ok=True)
    lo, hi = DOMAIN_RANGE
    ids = list(range(lo, hi + 1))
    random.SystemRandom().shuffle(ids)
    if preferred is not None:
        ids = [int(preferred)] + [i for i in ids if i != int(preferred)]
    for domain_id in ids:
        handle = open(os.path.join(lock_dir, f"domain_{domain_id}.lock"), "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return DomainClaim(domain_id, handle)
    raise RuntimeError(f"no free ROS domain id in {DOMAIN_RANGE}")


def isolated_env(domain_id: int, base: dict | None = None) -> dict:
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env
