"""pam_experiment --plant external on an arm: a rig's 2-joint plant already running (pam_fake_device
--params-file on a pty, plant_node over ``serial_line`` on it, both started here with the arm's plant
parameters) runs the arm's trials with reference_node and ilc_node only, in realtime: both trials ok
on the device's own reset draws per joint, every joint's summary.json and traces written, the
plant's loop figures in each entry.  A plant of the arm's joints in another order (plant_node on the
simulated arm) is refused in one line, exit status 2, before trial 0, and so are a one-joint plant
for an arm and an arm's plant for one joint (the line: pam_bringup.arm_experiment's
plant_joints_refusal).  No host timing figure is asserted."""
from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from cli_run import run
from pam_bringup.experiment import write_params_file
from pam_bringup.processes import NodeProcess, leftover_nodes, ros_args, stop_all
from pam_hardware.fake_device import simulated_arm
from pam_offline.arm_config import load_arm_config
from test_arm_experiment import JOINTS, three_joint_arm
from test_plant_side_serial import RIG_EXECUTABLES, start_rig

SEED = 7                # the fake device's
NAMES = JOINTS[:2]      # shoulder, upper_arm


def arm_and_plant(tmp_path, **plant):
    """(the 2-joint arm YAML with T = 1.5 s, its config, plant_node's params file of that arm with ``plant``
    over its parameters)."""
    config = three_joint_arm(tmp_path, NAMES, T=1.5)
    cfg = load_arm_config(config)
    values = {**cfg.plant_parameter_values(), "realtime_priority": 50, **plant}
    return config, cfg, write_params_file(str(tmp_path / "plant.yaml"), {"plant_node": values}, sim_time=False)


def test_a_plant_of_other_joints_is_refused_in_one_line_naming_both_and_the_runs_own_pass(tmp_path):
    from pam_bringup.arm_experiment import plant_joints_refusal, run_joints

    arm = run_joints(load_arm_config(three_joint_arm(tmp_path, NAMES)))
    one = run_joints(load_arm_config(None))
    assert (arm, one) == (list(NAMES), ["pam_joint"])
    assert plant_joints_refusal(arm, arm) is None and plant_joints_refusal(one, one) is None
    assert plant_joints_refusal(one, arm, "/plant_node").startswith(
        "the plant /plant_node drives one joint (pam_joint); this run's are 2 joints (shoulder,upper_arm), ")
    assert plant_joints_refusal(arm, one).startswith(
        "the plant on pam/joint_state drives 2 joints (shoulder,upper_arm); this run's are one joint (pam_joint), ")
    assert "drives one joint (a\\nb)" in plant_joints_refusal(["a\nb"], one)        # escaped: one line
    assert "drives 40 joints (j0,j1," in plant_joints_refusal([f"j{i}" for i in range(40)], one)


def load(path) -> dict:
    return json.loads(path.read_text())


def test_a_plant_of_other_joints_at_the_reset_gives_the_reference_nodes_reason_as_a_refusal_not_a_missing_summary():
    """A plant swapped after check_plant_joints: the reference node's lifecycle refuses its reset answer
    (trial 0 aborted, never running, so no summary comes); the status records the run hears, through the
    contract's codec, give pam_experiment the reason as PlantRefused (exit status 2) naming the joints."""
    from pam_bringup.arm_experiment import PlantRefused, refused_at_reset
    from pam_contract.records import status_from, status_msg
    from test_arm_reference import NAMES as ARM4, ArmTrials

    trials = ArmTrials()
    swapped = trials.start(joints=["wrist", "shoulder", "upper_arm", "elbow"])       # the plant's at the reset
    heard = [status_from(status_msg(st)) for st in swapped.statuses]
    assert [st["phase"] for st in heard] == ["aborted"]
    refusal = refused_at_reset(heard, 0)
    assert isinstance(refusal, PlantRefused)
    line = str(refusal)
    assert "\n" not in line and line.startswith("trial 0 not run: the reference node refused the plant's reset: ")
    assert "joints=['wrist', 'shoulder', 'upper_arm', 'elbow']" in line and all(j in line for j in ARM4)
    assert refused_at_reset(heard, 1) is None                  # another trial's
    ran = ArmTrials()
    ok = [status_from(status_msg(st)) for st in ran.start().statuses]
    ended = ok + [dict(ok[0], phase="aborted", reason="trial refused: superseded")]   # refused after it ran: not this
    assert ok[0]["phase"] == "running" and refused_at_reset(ok, 0) is None and refused_at_reset(ended, 0) is None


@pytest.mark.ros
def test_an_arm_runs_its_trials_on_a_rigs_serial_plant_with_every_joints_folder_and_loop_figures(tmp_path,
                                                                                                ros_domain_id):
    from pam_offline.runner import load_trace

    # io_timeout_s 0.05: a read answered late on this shared machine is no device fault (test_plant_side_serial)
    config, cfg, plant_file = arm_and_plant(tmp_path, backend="serial_line", io_timeout_s=0.05)
    procs = start_rig(tmp_path, dict(os.environ), seed=SEED, params_file=plant_file,
                      device_args=("--params-file", plant_file))
    out = tmp_path / "exp"
    try:
        done = run("pam_experiment", "--config", config, "--plant", "external", "--mode", "realtime", "--trials", "2",
                   "--rt-priority", "50", "--no-record", "--quiet", "--out", str(out), timeout=300.0)
        assert procs[0].alive() and procs[1].alive(), procs[1].log_text()[-2000:]
    finally:
        stop_all(procs)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    assert "joints shoulder,upper_arm" in procs[1].log_text()
    summary = load(out / "summary.json")
    assert summary["plant"] == "external" and set(summary["processes"]) == {"reference_node", "ilc_node"}
    assert summary["joints"] == list(cfg.names) and [t["k"] for t in summary["trials"]] == [0, 1]
    # the device spent its reset draw 0 at start-up: the trials ran on its draws 1 and 2 of every joint
    twin = simulated_arm(",".join(cfg.names), cfg.plant_parameter_values(), 1e-3, SEED)[0]
    draws = [twin.reset() for _ in range(3)][1:]
    for t, x1_0 in zip(summary["trials"], draws):
        assert t["status"] == "ok", (t["status"], t["reason"])
        assert [e["joint"] for e in t["joints"]] == list(cfg.names)
        assert [e["x1_0"] for e in t["joints"]] == pytest.approx(x1_0, abs=5e-9)       # %.9g on the wire
        assert t["loop"] is not None and {"samples", "on_time", "latency_p99_ms"} <= set(t["loop"]), t["loop"]
    for name in cfg.names:
        own = load(out / "joints" / name / "summary.json")
        assert own["joint"] == name and [t["k"] for t in own["trials"]] == [0, 1]
        for k in (0, 1):
            trace = load_trace(str(out / "joints" / name / "traces" / f"trial_{k:03d}.npz"))
            assert len(trace["x1"]) == 1501 and np.all(np.isfinite(trace["x1"])), (name, k)
    assert leftover_nodes(ros_domain_id, RIG_EXECUTABLES) == []


@pytest.mark.ros
def test_a_rigs_plant_of_the_arms_joints_in_another_order_is_refused_in_one_line_before_trial_0(tmp_path,
                                                                                               ros_domain_id):
    config, cfg, plant_file = arm_and_plant(tmp_path, joints=",".join(reversed(NAMES)))
    plant = NodeProcess("pam_plant", "plant_node", ros_args(plant_file), env=dict(os.environ),
                        log_path=str(tmp_path / "plant_node.log"))
    out = tmp_path / "exp"
    try:
        done = run("pam_experiment", "--config", config, "--plant", "external", "--mode", "realtime",
                   "--no-record", "--quiet", "--out", str(out), timeout=180.0)
        assert plant.alive(), plant.log_text()[-2000:]
    finally:
        plant.stop()
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr[-3000:]
    assert lines[0] == ("pam_experiment: the plant /plant_node drives 2 joints (upper_arm,shoulder); this run's are "
                        "2 joints (shoulder,upper_arm), the same names in the same order: give the rig's plant node "
                        "these joints, or run the YAML of the rig's joints")
    assert load(out / "summary.json")["trials"] == []
    reference_log = (out / "logs" / "reference_node.log").read_text()
    assert not re.search(r"trial 0 (running|refused|aborted)", reference_log), reference_log    # never reset
    assert leftover_nodes(ros_domain_id, RIG_EXECUTABLES) == []

