"""pam_experiment on an arm YAML (three joints of the shipped arm4, coupled, 2 trials of T = 2 s) in
lockstep: its summary.json and each joint's equal pam_offline's on the same YAML bit for bit (every
figure of every joint's entry and the aggregates, the same layout: header with ``joints``,
OUT/joints/<joint>/summary.json), with no traces and summary.json saying so; pam_report reads the
folder; a rig's arm, --resume and --via-action are refused in one line before anything starts."""
from __future__ import annotations

import json
import os

import pytest
import yaml

from cli_run import run
from test_arm_reference import ARM4, NAMES

pytestmark = pytest.mark.ros
JOINTS = NAMES[:3]


def three_joint_arm(tmp_path) -> str:
    data = yaml.safe_load(open(ARM4))
    data["joints"] = [j for j in data["joints"] if j["name"] in JOINTS]
    for j in data["joints"]:          # its inline sets stay; a file named relative to arm4 is made absolute
        if isinstance(j.get("trajectories"), str) and j["trajectories"] != "paper":
            j["trajectories"] = os.path.join(os.path.dirname(ARM4), j["trajectories"])
    data["trial"].update(T=2.0)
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


def test_an_arms_results_folder_has_pam_offlines_layout_and_says_it_holds_no_traces(experiment_and_offline):
    node_out, offline_out = experiment_and_offline
    nodes, offline = load(node_out, "summary.json"), load(offline_out, "summary.json")
    assert set(offline) - {"wall_s"} <= set(nodes)
    assert nodes["joints"] == offline["joints"] == list(JOINTS) and nodes["config"] == offline["config"]
    assert nodes["engine"] == offline["engine"] == "exact" and nodes["traces"].startswith("none")
    for name in JOINTS:
        got, want = load(node_out, "joints", name, "summary.json"), load(offline_out, "joints", name, "summary.json")
        assert set(want) <= set(got) and got["joint"] == name and got["config"] == want["config"]
        assert [{key: g[key] for key in w} for g, w in zip(got["trials"], want["trials"])] == want["trials"]
        assert not os.path.exists(os.path.join(node_out, "joints", name, "traces"))


def test_pam_report_reads_an_arms_folder_without_traces(experiment_and_offline, tmp_path):
    node_out, _ = experiment_and_offline
    done = run("pam_report", node_out, "--out", str(tmp_path / "report"), timeout=120.0)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "no traces (none" in done.stderr and "skipped" not in done.stderr
    assert os.path.isfile(tmp_path / "report" / "index.html")
    assert all(os.path.isfile(tmp_path / "report" / "joints" / name / "index.html") for name in JOINTS)


@pytest.mark.parametrize("extra", [["--plant", "external"], ["--mode", "lockstep", "--resume"],
                                   ["--mode", "lockstep", "--via-action"]])
def test_what_pam_experiment_does_not_run_on_an_arm_is_refused_in_one_line(tmp_path, extra):
    out = tmp_path / "out"
    done = run("pam_experiment", "--config", three_joint_arm(tmp_path), *extra, "--out", str(out), timeout=60.0)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "an arm" in done.stderr and not out.exists()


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
