"""pam_experiment --via-action: the trials run as one goal of the reference node's action
pam/run_trials, its feedback printed as it comes, and summary.json holds what the reset service
path writes (two lockstep runs of 2 short trials: the per-trial entries alike, their figures equal
to each other and to pam_offline)."""
from __future__ import annotations

import io
import json

import pytest

from pam_bringup.experiment import run
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config
from pam_offline.runner import run_experiment

pytestmark = pytest.mark.ros

METRICS = ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u", "saturated", "reference", "status",
           "reason", "controller_status", "lifecycle_status", "lifecycle_reason", "filled_samples")


def short_config():
    cfg = load_config(None, trials=2, seed=5)
    cfg.spec = TrialSpec(T=1.0, dt=1e-3, t_delta=0.5, b_eps=0.15)
    cfg.validate()
    return cfg


def test_via_action_the_summary_json_is_the_reset_services_and_the_feedback_is_printed(tmp_path):
    printed = io.StringIO()
    run(short_config(), "lockstep", str(tmp_path / "action"), stream=printed, via_action=True)
    run(short_config(), "lockstep", str(tmp_path / "reset"), quiet=True)
    offline, _, _ = run_experiment(short_config())
    with open(tmp_path / "action" / "summary.json") as fh:
        action = json.load(fh)
    with open(tmp_path / "reset" / "summary.json") as fh:
        reset = json.load(fh)
    assert set(action) == set(reset) and action["config"] == reset["config"]
    assert [t["k"] for t in action["trials"]] == [t["k"] for t in reset["trials"]] == [0, 1]
    for a, r, off in zip(action["trials"], reset["trials"], offline["trials"]):
        assert set(a) == set(r)
        for key in METRICS:
            assert a[key] == r[key], (a["k"], key)
        for key in ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u"):
            assert a[key] == pytest.approx(off[key], rel=1e-9, abs=1e-12), (a["k"], key)
    lines = printed.getvalue().splitlines()
    for k in (0, 1):
        assert any(f"feedback: trial k={k} running" in line for line in lines), lines
        assert any(f"feedback: trial k={k} ended" in line for line in lines), lines
