"""pam_experiment on an arm YAML (three joints of the shipped arm4, coupled, 2 trials of T = 2 s) in
lockstep: its summary.json and each joint's equal pam_offline's on the same YAML bit for bit (every
figure of every joint's entry and the aggregates, the same layout: header with ``joints``,
OUT/joints/<joint>/summary.json, every joint's traces OUT/joints/<joint>/traces/trial_KKK.npz,
summary.json's ``traces`` saying so); pam_report makes every joint's figures from the folder; a
run stopped after trial 0 and resumed equals the unbroken run bit for bit; a short realtime run
of two joints completes with the whole folder (a rig's arm: tests/test_arm_external_plant.py)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import yaml

from cli_run import run
from test_arm_reference import ARM4, NAMES

pytestmark = pytest.mark.ros
JOINTS = NAMES[:3]


def three_joint_arm(tmp_path, joints=JOINTS, T=2.0) -> str:
    data = yaml.safe_load(open(ARM4))
    data["joints"] = [j for j in data["joints"] if j["name"] in joints]
    for j in data["joints"]:          # its inline sets stay; a file named relative to arm4 is made absolute
        if isinstance(j.get("trajectories"), str) and j["trajectories"] != "paper":
            j["trajectories"] = os.path.join(os.path.dirname(ARM4), j["trajectories"])
    data["trial"].update(T=T)
    data.update(trials=2, seed=3)
    path = tmp_path / "arm3.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def load(*parts) -> dict:
    with open(os.path.join(*parts)) as fh:
        return json.load(fh)


@pytest.fixture(scope="module")
def experiment_and_offline(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("arm_experiment")
    config = three_joint_arm(tmp)
    node_out, offline_out = str(tmp / "nodes"), str(tmp / "offline")
    done = run("pam_experiment", "--config", config, "--mode", "lockstep", "--out", node_out, "--no-record",
               timeout=240.0)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    off = run("pam_offline", "--config", config, "--engine", "exact", "--out", offline_out, timeout=120.0)
    assert off.returncode == 0, off.stderr[-2000:]
    return node_out, offline_out


def test_an_arm_in_lockstep_equals_pam_offline_bit_for_bit_per_joint_and_in_aggregate(experiment_and_offline):
    node_out, offline_out = experiment_and_offline
    nodes, offline = load(node_out, "summary.json"), load(offline_out, "summary.json")
    assert [t["k"] for t in nodes["trials"]] == [0, 1]
    for got, want in zip(nodes["trials"], offline["trials"]):
        assert got["status"] == want["status"] == "ok"
        assert {key: got[key] for key in want if key != "joints"} == {k: v for k, v in want.items() if k != "joints"}
        assert [e["joint"] for e in got["joints"]] == list(JOINTS)
        for g, w in zip(got["joints"], want["joints"]):
            assert {key: g[key] for key in w} == w, (got["k"], w["joint"])
    # learning happened: trial 1 is not trial 0 again
    assert nodes["trials"][0]["joints"][0]["J"] != nodes["trials"][1]["joints"][0]["J"]


def assert_traces_equal(got_dir, want_dir, ks=(0, 1)):
    """Every joint's trace of every trial in ``got_dir`` equals ``want_dir``'s bit for bit."""
    from pam_offline.runner import load_trace

    for name in JOINTS:
        for k in ks:
            got = load_trace(os.path.join(got_dir, "joints", name, "traces", f"trial_{k:03d}.npz"))
            want = load_trace(os.path.join(want_dir, "joints", name, "traces", f"trial_{k:03d}.npz"))
            assert set(got) == set(want) and len(want["x1"]) == 2001, (name, k)
            for f in want:
                assert got[f].dtype == want[f].dtype and got[f].tobytes() == want[f].tobytes(), (name, k, f)


def test_an_arms_results_folder_has_pam_offlines_layout_with_every_joints_traces(experiment_and_offline):
    node_out, offline_out = experiment_and_offline
    nodes, offline = load(node_out, "summary.json"), load(offline_out, "summary.json")
    assert set(offline) - {"wall_s"} <= set(nodes)
    assert nodes["joints"] == offline["joints"] == list(JOINTS) and nodes["config"] == offline["config"]
    assert nodes["engine"] == offline["engine"] == "exact"
    assert nodes["traces"]["path"] == "joints/<joint>/traces/trial_KKK.npz"
    assert nodes["traces"]["joints"] == list(JOINTS)
    for name in JOINTS:
        got, want = load(node_out, "joints", name, "summary.json"), load(offline_out, "joints", name, "summary.json")
        assert set(want) <= set(got) and got["joint"] == name and got["config"] == want["config"]
        assert [{key: g[key] for key in w} for g, w in zip(got["trials"], want["trials"])] == want["trials"]
        traces = sorted(os.listdir(os.path.join(node_out, "joints", name, "traces")))
        assert traces == ["trial_000.npz", "trial_001.npz"], name
    assert_traces_equal(node_out, offline_out)


def figures(report_dir) -> dict:
    return {name: sorted(f for f in os.listdir(os.path.join(report_dir, "joints", name)) if f.endswith(".png"))
            for name in JOINTS}


def test_pam_report_makes_every_joints_figures_from_the_arms_run_as_from_pam_offlines(experiment_and_offline,
                                                                                      tmp_path):
    node_out, offline_out = experiment_and_offline
    done = run("pam_report", node_out, "--out", str(tmp_path / "report"), timeout=180.0)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "no traces" not in done.stderr and "skipped" not in done.stderr, done.stderr
    assert os.path.isfile(tmp_path / "report" / "index.html")
    assert all(os.path.isfile(tmp_path / "report" / "joints" / name / "index.html") for name in JOINTS)
    off = run("pam_report", offline_out, "--out", str(tmp_path / "offline_report"), timeout=180.0)
    assert off.returncode == 0, off.stderr[-2000:]
    got = figures(tmp_path / "report")
    assert got == figures(tmp_path / "offline_report") and all(len(f) > 4 for f in got.values()), got


def test_an_arm_stopped_after_trial_0_and_resumed_equals_the_unbroken_run_bit_for_bit(experiment_and_offline,
                                                                                     tmp_path):
    node_out, _ = experiment_and_offline
    config, out = three_joint_arm(tmp_path), str(tmp_path / "out")
    common = ["--config", config, "--mode", "lockstep", "--out", out, "--no-record", "--quiet"]
    first = run("pam_experiment", *common, "--trials", "1", timeout=240.0)
    assert first.returncode == 0, first.stderr[-2000:]
    second = run("pam_experiment", *common, "--trials", "1", "--resume", timeout=240.0)
    assert second.returncode == 0, second.stderr[-2000:]
    got, want = load(out, "summary.json"), load(node_out, "summary.json")
    assert [t["k"] for t in got["trials"]] == [0, 1]
    keep = ("k", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u", "constraint_ok", "status", "saturated", "joints")
    assert [{key: t[key] for key in keep} for t in got["trials"]] == [{key: t[key] for key in keep}
                                                                     for t in want["trials"]]
    for name in JOINTS:
        resumed, unbroken = (load(d, "joints", name, "summary.json")["trials"] for d in (out, node_out))
        assert [{key: t[key] for key in keep[:-1]} for t in resumed] == [{key: t[key] for key in keep[:-1]}
                                                                        for t in unbroken], name
        stored = sorted(os.listdir(os.path.join(out, "weights", name)))
        assert [f for f in stored if f.endswith(".npz")] == ["trial_000000.weights.npz", "trial_000001.weights.npz"]
    assert_traces_equal(out, node_out)


def test_an_arms_resume_on_another_arms_folder_is_refused_in_one_line(experiment_and_offline, tmp_path):
    node_out, _ = experiment_and_offline
    import shutil

    out = str(tmp_path / "copy")
    shutil.copytree(node_out, out)
    other = three_joint_arm(tmp_path, T=1.5)
    done = run("pam_experiment", "--config", other, "--mode", "lockstep", "--out", out, "--resume", "--trials", "1",
               timeout=60.0)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "another run's" in done.stderr and load(out, "summary.json") == load(node_out, "summary.json")


def test_an_arm_via_the_run_trials_action_equals_the_reset_services_run_bit_for_bit(experiment_and_offline,
                                                                                   tmp_path):
    node_out, _ = experiment_and_offline
    out = str(tmp_path / "action")
    done = run("pam_experiment", "--config", three_joint_arm(tmp_path), "--mode", "lockstep", "--via-action",
               "--out", out, "--no-record", timeout=240.0)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    feedback = [line for line in done.stdout.splitlines() if "feedback: trial" in line]
    moving = [line for line in feedback if " running sample " in line and " sample -1/" not in line]
    assert moving and all("nan" not in line for line in moving), feedback[:5]     # J and margin: the worst joint's
    got, want = load(out, "summary.json"), load(node_out, "summary.json")
    keep = ("k", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u", "constraint_ok", "status", "saturated", "joints")
    assert [{key: t[key] for key in keep} for t in got["trials"]] == [{key: t[key] for key in keep}
                                                                     for t in want["trials"]]
    assert_traces_equal(out, node_out)
    assert "signals block refused" not in open(os.path.join(out, "logs", "reference_node.log")).read()


def test_a_joints_summary_that_cannot_be_written_stops_the_arm_with_every_summary_at_the_trials_before(tmp_path):
    import subprocess

    out = tmp_path / "out"
    env = {**os.environ, "PAM_WRITE_FAULTS": f"{out}/joints/{JOINTS[1]}/summary.json#2+=ENOSPC"}
    done = subprocess.run(["pam_experiment", "--config", three_joint_arm(tmp_path), "--mode", "lockstep",
                           "--out", str(out), "--no-record", "--quiet"], capture_output=True, text=True,
                          timeout=240.0, stdin=subprocess.DEVNULL, env=env)
    assert done.returncode == 4, done.stderr[-2000:]
    assert done.stderr.strip().splitlines()[-1] == (f"[pam_experiment] stopped: cannot write {out}/joints/{JOINTS[1]}"
                                                    "/summary.json: No space left on device")
    arm = load(str(out), "summary.json")
    assert [t["k"] for t in arm["trials"]] == [0] and arm["stopped_early"].startswith("WriteFailed")
    for name in JOINTS:         # the joint written before the failing one went back to trial 0 too
        assert [t["k"] for t in load(str(out), "joints", name, "summary.json")["trials"]] == [0], name


def test_a_short_realtime_run_of_two_joints_completes_with_the_whole_folder(tmp_path):
    """The host's timing figures are not asserted: only that the trials ran and the folder is whole."""
    from pam_offline.runner import load_trace

    joints = JOINTS[:2]
    out = tmp_path / "rt"
    done = run("pam_experiment", "--config", three_joint_arm(tmp_path, joints, T=1.5), "--mode", "realtime",
               "--out", str(out), "--no-record", "--quiet", timeout=240.0)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    arm = load(str(out), "summary.json")
    assert arm["mode"] == "realtime" and [t["k"] for t in arm["trials"]] == [0, 1]
    for t in arm["trials"]:
        assert t["status"] == "ok", t["reason"]
        assert t["loop"] is not None and 0.0 <= t["loop"]["on_time"] <= 1.0 and "latency_p99_ms" in t["loop"]
    for name in joints:
        own = load(str(out), "joints", name, "summary.json")
        assert own["joint"] == name and [t["k"] for t in own["trials"]] == [0, 1]
        for k in (0, 1):
            trace = load_trace(str(out / "joints" / name / "traces" / f"trial_{k:03d}.npz"))
            assert len(trace["x1"]) == 1501 and np.all(np.isfinite(trace["x1"]))


def test_an_arm_from_first_trial_1_gets_trial_1s_draws_and_references_with_fresh_weights(experiment_and_offline,
                                                                                         tmp_path):
    _, offline_out = experiment_and_offline
    out = str(tmp_path / "from1")
    done = run("pam_experiment", "--config", three_joint_arm(tmp_path), "--mode", "lockstep", "--first-trial", "1",
               "--trials", "1", "--out", out, "--no-record", "--quiet", timeout=240.0)
    assert done.returncode == 0, done.stderr[-2000:]
    got, unbroken = load(out, "summary.json")["trials"], load(offline_out, "summary.json")["trials"]
    assert [t["k"] for t in got] == [1] and got[0]["status"] == "ok"
    for g, w, first in zip(got[0]["joints"], unbroken[1]["joints"], unbroken[0]["joints"]):
        assert (g["x1_0"], g["reference"]) == (w["x1_0"], w["reference"]), g["joint"]   # reset 1's draws, trial 1's
        assert g["J"] != w["J"] and g["J"] != first["J"], g["joint"]        # nothing learned before it
    assert sorted(os.listdir(os.path.join(out, "joints", JOINTS[0], "traces"))) == ["trial_001.npz"]
