"""pam_experiment stopped from outside (SIGTERM from a supervisor, SIGINT to a background job)
stops its three nodes cleanly, leaves no process behind and keeps the trials it completed."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest

from pam_bringup.processes import executable, leftover_nodes

pytestmark = pytest.mark.ros


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_to_pam_experiment_stops_every_node_and_keeps_completed_trials(tmp_path, ros_domain_id, sig):
    out = tmp_path / "run"
    log = open(tmp_path / "experiment.log", "w")
    cmd = [executable("pam_bringup", "pam_experiment"), "--trials", "30", "--mode", "lockstep", "--T", "2.0",
           "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 90.0
        while "trial   1/30" not in (tmp_path / "experiment.log").read_text():
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "experiment.log").read_text()
            time.sleep(0.05)
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
    text = (tmp_path / "experiment.log").read_text()
    assert "interrupted; every node stopped" in text
    assert leftover_nodes(ros_domain_id) == []
    with open(out / "summary.json") as fh:
        summary = json.load(fh)
    assert summary["stopped_early"].startswith("KeyboardInterrupt")
    assert len(summary["trials"]) >= 1 and summary["trials"][0]["k"] == 0
    assert all(p["exit"] == 0 and p["stopped_by"] == "SIGINT" for p in summary["processes"].values())
