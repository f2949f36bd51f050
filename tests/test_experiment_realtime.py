"""A realtime trial (wall clock, 1 kHz, three processes) lands close to the offline trial with the
same seed, and its summary entry carries the loop figures the plant measured.  Closeness, not
equality: late or lost samples are part of realtime (thresholds are loose because the test
machine is shared; the benchmark script reports the real figures)."""
from __future__ import annotations

import json
import os

import pytest

from pam_bringup.experiment import run
from pam_bringup.processes import leftover_nodes
from pam_ilc.controllers import TrialSpec
from pam_offline.config import load_config
from pam_offline.runner import run_experiment


def config():
    cfg = load_config(None, controller="barrier", trials=1, seed=5)
    cfg.spec = TrialSpec(T=3.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    return cfg


def test_realtime_trial_is_close_to_offline_and_reports_its_loop(tmp_path):
    # SCHED_FIFO for plant and ILC as a rig runs them (where permitted; else normal scheduling)
    summary = run(config(), "realtime", str(tmp_path), quiet=True, priority=50)
    offline, _, _ = run_experiment(config())
    node, off = summary["trials"][0], offline["trials"][0]
    assert node["status"] == "ok", node          # e.g. a barrier-margin abort after a long stall
    assert node["x1_0"] == pytest.approx(off["x1_0"], abs=1e-12)       # same reset draw
    assert node["constraint_ok"]
    assert node["J"] == pytest.approx(off["J"], rel=0.15)
    assert node["max_e1"] == pytest.approx(off["max_e1"], rel=0.25, abs=2e-3)
    assert node["rms_e1"] == pytest.approx(off["rms_e1"], rel=0.25, abs=1e-3)
    loop = node["loop"]
    assert loop["samples"] == config().spec.samples
    assert 0.5 < loop["on_time"] <= 1.0
    assert 0.0 < loop["latency_p50_ms"] <= loop["latency_p99_ms"]
    assert loop["overruns"] >= 0
    with open(os.path.join(tmp_path, "summary.json")) as fh:
        assert json.load(fh)["trials"][0]["loop"] == loop
    assert summary["mode"] == "realtime"
    assert leftover_nodes(summary["domain_id"]) == []
