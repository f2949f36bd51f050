"""An ILC node whose weights folder fails from trial 2 on (ENOSPC injected at the write layer by
``PAM_WRITE_FAULTS`` in the environment every process of the run inherits), in a whole lockstep
``pam_experiment``: trials 0 and 1 are ok and stored, trial 2 is ``not_stored`` with the file and
the cause, the node asks for no trial 3 and logs one error line, pam_experiment stops after trial 2
with one line and exit status 4, and its summary.json holds the three trials.  A ``--resume``
afterwards starts at trial 2 (the last stored trial is 1) and runs it as an uninterrupted run
does: what trial 2 learned the first time was never taken for stored."""
from __future__ import annotations

import json
import os
import subprocess

import pytest

from pam_bringup.processes import executable, leftover_nodes
from pam_core import durable
from pam_core.ilc.controllers import TrialSpec
from pam_core.ilc.weights_store import file_name
from pam_offline.config import load_config
from pam_offline.runner import run_experiment

pytestmark = pytest.mark.ros

METRICS = ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u")
SEED = 17


def experiment(out, *args, faults=None):
    env = dict(os.environ)
    env.pop(durable.FAULTS_ENV, None)
    if faults:
        env[durable.FAULTS_ENV] = faults
    cmd = [executable("pam_bringup", "pam_experiment"), "--mode", "lockstep", "--T", "2.0", "--seed", str(SEED),
           "--no-record", "--quiet", "--out", out, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, stdin=subprocess.DEVNULL)


def trials_of(out):
    with open(os.path.join(out, "summary.json")) as fh:
        return json.load(fh)["trials"]


def test_weights_folder_failing_from_trial_2_stops_the_run_with_exit_4_and_a_resume_runs_trial_2_again(
        tmp_path, ros_domain_id):
    out = str(tmp_path / "exp")
    wdir = os.path.join(out, "weights")
    first = experiment(out, "--trials", "4", faults="*/weights/trial_*.weights.npz#3+=ENOSPC")
    assert first.returncode == durable.EXIT_WRITE_FAILED, first.stderr[-3000:]
    final2 = os.path.realpath(os.path.join(wdir, file_name(2)))
    reason = f"weights not stored: cannot write {final2}: No space left on device"
    errors = [line for line in first.stderr.splitlines() if "pam_experiment" in line]
    assert errors == [f"[pam_experiment] stopped: trial 2: {reason}; the run stops here (--resume runs trial 2 "
                      f"again from the weights stored)"], first.stderr[-3000:]
    trials = trials_of(out)
    assert [(t["k"], t["status"]) for t in trials] == [(0, "ok"), (1, "ok"), (2, "not_stored")]
    assert trials[2]["reason"] == reason and "weights" not in trials[2]
    assert sorted(os.listdir(wdir)) == [file_name(0), file_name(1)]           # no trial 2, no temporary file
    with open(os.path.join(out, "logs", "ilc_node.log")) as fh:
        ilc_log = fh.read()
    lines = [line for line in ilc_log.splitlines() if "not_stored" in line]
    assert len(lines) == 1 and "ERROR" in lines[0] and reason in lines[0], ilc_log[-3000:]
    assert "a restart resumes at trial 2" in lines[0] and "trial 3 " not in ilc_log
    assert leftover_nodes(ros_domain_id) == []

    again = experiment(out, "--trials", "1", "--resume")
    assert again.returncode == 0, again.stderr[-3000:]
    resumed = trials_of(out)
    assert [(t["k"], t["status"]) for t in resumed] == [(2, "ok")]
    assert sorted(os.listdir(wdir)) == [file_name(0), file_name(1), file_name(2)]
    cfg = load_config(None, controller="barrier", trials=3, seed=SEED)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    offline, _, _ = run_experiment(cfg)
    for m in METRICS:
        assert resumed[0][m] == pytest.approx(offline["trials"][2][m], rel=1e-9, abs=1e-12), m
    assert leftover_nodes(ros_domain_id) == []
