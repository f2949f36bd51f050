"""Running one of the stack's command-line tools (pam_topic, pam_ros2) in a test: once, or again
until its output shows what discovery will eventually show (each run discovers the graph afresh
within its --spin-time window, which a loaded machine can overrun)."""
from __future__ import annotations

import subprocess
import time


def run(exe: str, *args, timeout: float = 90.0) -> subprocess.CompletedProcess:
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def run_until(exe: str, args, ok, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """The first run that exits 0 with ``ok(stdout)``, or the last run after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        out = run(exe, *args)
        if (out.returncode == 0 and ok(out.stdout)) or time.monotonic() > deadline:
            return out
