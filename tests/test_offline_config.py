"""Experiment YAML: every section overlays the paper's defaults; unknown keys are refused."""
import json
import subprocess

import pytest

from pam_offline.config import load_config


@pytest.mark.ros
def test_yaml_overlays_defaults_and_builds_the_user_trajectory_set(tmp_path):
    (tmp_path / "ref.csv").write_text("t,x1d\n" + "\n".join(f"{i * 0.1:.1f},{0.2 * (i * 0.1) ** 0.5:.6f}" for i in range(0, 31)))
    cfg_file = tmp_path / "exp.yaml"
    cfg_file.write_text(
        "trial: {T: 2.0}\n"
        "plant: {units: paper, b_v: 3.0}\n"
        "disturbance: {use_rand: false}\n"
        "valves: {valve_v_min: 0.0, valve_v_max: 10.0}\n"
        "controller: {name: pid, params: {lambda_p: 10.0}}\n"
        "trajectories:\n"
        "  trajectories:\n"
        "    - {type: sinusoids, name: s1, terms: [{amplitude: 0.3, frequency_hz: 0.5}]}\n"
        "    - {type: table, name: tab, file: ref.csv}\n"
        "trials: 3\nseed: 9\n")
    cfg = load_config(str(cfg_file))
    assert (cfg.spec.T, cfg.plant.b_v, cfg.disturbance.use_rand, cfg.valves.v_max) == (2.0, 3.0, False, 10.0)
    assert (cfg.controller, cfg.controller_params, cfg.trials, cfg.seed) == ("pid", {"lambda_p": 10.0}, 3, 9)
    assert [t.name for t in cfg.trajectories.trajectories] == ["s1", "tab"]
    out = tmp_path / "out"
    proc = subprocess.run(["pam_offline", "--config", str(cfg_file), "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert [t["reference"] for t in s["trials"]] == ["s1", "tab", "s1"]
    assert s["T"] == 2.0 and s["config"]["valves"]["valve_v_max"] == 10.0


@pytest.mark.parametrize("text, message", [
    ("plant: {radius: 3}\n", "unknown key"),
    ("trial: {T: 7.0, horizon: 3}\n", "unknown key"),
    ("gains: {}\n", "unknown section"),
    ("plant: {units: imperial}\n", "units must be one of"),
    ("controller: {name: barrier, params: {b_eps: 0.1}}\n", "unknown parameter"),
    # a key of the former vocabulary: the whole line is the name that replaced it
    ("trial: {dt: 0.001}\n", "^trial.dt: renamed rate_hz \\(Hz\\)$"),
    ("simulation: {x1_0_base: 0.7}\n", "^simulation.x1_0_base: renamed start_pose_rad$"),
    ("valves: {v_max: 10.0}\n", "^valves.v_max: renamed valve_v_max$"),
    ("valves: {rate_limit: 1.0}\n", "^valves.rate_limit: renamed valve_rate_limit$"),
    ("limits: {angle: 2.0}\n", "^limits.angle: renamed angle_limit$"),
])
def test_bad_yaml_is_refused_with_a_reason(tmp_path, text, message):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_config(str(f))
