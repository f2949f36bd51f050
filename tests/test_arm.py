"""The multi-joint arm offline (pam_core.arm, pam_offline.arm_config, pam_offline.arm_runner): one joint
is today's experiment bit for bit, uncoupled joints are independent lone joints bit for bit, the
coupling pulls as its equation says, a fault on one joint ends the trial for all with nothing
learned, bad arm configs are one-line refusals naming the joint, and the shipped arm4 learns."""
import json
import math
import os

import numpy as np
import pytest

from pam_core.arm import MAX_JOINTS, Arm, ArmPlant, Coupling, Joint
from pam_core.ilc.controllers import TrialSpec
from pam_core.ilc.safety import StateLimits
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator
from pam_offline import cli
from pam_offline.arm_config import ArmConfig, load_arm_config
from pam_offline.arm_runner import run_arm_experiment
from pam_offline.config import ConfigError, load_config
from pam_offline.runner import build, load_trace, run_experiment, run_trial

ARM4 = os.path.join(os.environ.get("PAM_ROOT", os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                    "pam_ws", "install", "pam_offline", "share", "pam_offline", "config", "arm4.yaml")

THREE_JOINTS = """
trials: 3
seed: 5
joints:
  - {name: shoulder, plant: {J: 14.0, b_v: 2.5}}
  - {name: upper_arm, plant: {J: 12.0}, simulation: {start_pose_rad: 0.6}}
  - name: elbow
    plant: {J: 8.0, delta_0: 0.1}
    trajectories:
      trajectories:
        - {type: sinusoids, name: calm, terms: [{amplitude: 0.5, frequency_hz: 0.2}]}
        - {type: sinusoids, name: slow, terms: [{amplitude: 0.8, frequency_hz: 0.1}]}
"""


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def _without(entry, *keys):
    return {k: v for k, v in entry.items() if k not in keys}


def _offline_summary(tmp_path, capsys, name, config, *extra):
    out = tmp_path / name
    assert cli.main(["--config", config, "--trials", "2", "--out", str(out), "--quiet", *extra]) == 0
    capsys.readouterr()
    return json.loads((out / "summary.json").read_text())


# -- one joint: today's experiment -------------------------------------------------------------------
@pytest.mark.parametrize("engine", ["exact", "kernel"])
def test_a_config_of_one_joint_gives_todays_summary_json_bit_for_bit(tmp_path, capsys, engine):
    flat = _write(tmp_path, "flat.yaml", "seed: 3\nplant: {J: 12.0}\n")
    one = _write(tmp_path, "one.yaml", "seed: 3\njoints: [{name: only, plant: {J: 12.0}}]\n")
    bare = _write(tmp_path, "bare.yaml", "seed: 3\nplant: {J: 12.0}\njoints: [{name: only}]\n")
    today = _offline_summary(tmp_path, capsys, "flat", flat, "--engine", engine)
    for name, path in (("one", one), ("bare", bare)):
        got = _offline_summary(tmp_path, capsys, name, path, "--engine", engine)
        assert "joints" not in got
        assert _without(got, "wall_s") == _without(today, "wall_s"), name


def test_an_arm_of_one_joint_runs_exactly_what_run_experiment_runs():
    cfg = load_config(None, trials=3, seed=2)
    today, _, _ = run_experiment(cfg)
    summary, _, _ = run_arm_experiment(ArmConfig(["only"], [cfg], Coupling()))
    got = [_without(t["joints"][0], "joint") for t in summary["trials"]]
    assert got == today["trials"]
    assert [t["J"] for t in summary["trials"]] == [t["J"] for t in today["trials"]]


def test_stream_0_draws_todays_numbers_and_each_other_stream_its_own():
    draws = {s: PlantSimulator(seed=4, stream=s).reset() for s in (0, 1, 2)}
    assert draws[0] == PlantSimulator(seed=4).reset()
    assert len(set(draws.values())) == 3


# -- uncoupled joints: independent lone joints ------------------------------------------------------
def test_an_uncoupled_arm_equals_each_joint_run_alone_on_its_stream_bit_for_bit(tmp_path):
    cfg = load_arm_config(_write(tmp_path, "arm.yaml", THREE_JOINTS))
    assert isinstance(cfg, ArmConfig) and not cfg.coupling.active
    summary, _, _ = run_arm_experiment(cfg, out_dir=str(tmp_path / "arm"))
    for j, joint_cfg in enumerate(cfg.joints):
        plant, ctrl, valves = build(joint_cfg, stream=j)
        alone = [run_trial(joint_cfg, plant, ctrl, valves, k) for k in range(cfg.trials)]
        assert [_without(t["joints"][j], "joint") for t in summary["trials"]] == [r.summary_entry() for r in alone]
        for k, res in enumerate(alone):
            trace = load_trace(str(tmp_path / "arm" / "joints" / cfg.names[j] / "traces" / f"trial_{k:03d}.npz"))
            assert all(np.array_equal(trace[f], res.trace[f]) for f in trace), (cfg.names[j], k)
    # joint 0's folder is the lone experiment of its own config, seed and all, as run_experiment writes it
    run_experiment(cfg.joints[0], out_dir=str(tmp_path / "alone"))
    alone = json.loads((tmp_path / "alone" / "summary.json").read_text())
    joint0 = json.loads((tmp_path / "arm" / "joints" / "shoulder" / "summary.json").read_text())
    assert _without(joint0, "wall_s", "engine", "joint") == _without(alone, "wall_s")


def test_a_joint_inherits_the_top_level_sections_and_overrides_only_what_it_gives(tmp_path):
    cfg = load_arm_config(_write(tmp_path, "arm.yaml", "plant: {b_v: 3.0}\ncontroller: {name: barrier, params: "
                                 "{c: 4.0}}\n" + THREE_JOINTS))
    shoulder, upper, elbow = cfg.joints
    assert (shoulder.plant.J, shoulder.plant.b_v) == (14.0, 2.5)
    assert (upper.plant.J, upper.plant.b_v, upper.start_pose_rad) == (12.0, 3.0, 0.6)
    assert elbow.plant.delta_0 == 0.1 and elbow.plant.r == PamParameters().r
    assert all(c.controller_params == {"c": 4.0} for c in cfg.joints)
    assert [t.name for t in elbow.trajectories.trajectories] == ["calm", "slow"]
    assert shoulder.trajectories.for_trial(1).name == "paper_odd_cos(0.2pi t)"
    # the command line's controller and gains apply to every joint, its trials and seed to the arm
    cli_cfg = load_arm_config(_write(tmp_path, "arm2.yaml", THREE_JOINTS), controller="pid",
                              controller_params={"lambda_p": 50.0}, trials=2, seed=9)
    got = [(c.controller, c.controller_params, c.trials, c.seed) for c in cli_cfg.joints]
    assert got == [("pid", {"lambda_p": 50.0}, 2, 9)] * 3


# -- the coupling ----------------------------------------------------------------------------------
def test_the_coupling_adds_its_torque_over_the_inertia_pulling_each_joint_toward_its_neighbour():
    k_c, d_c = 2.0, 0.5
    joints = [Joint("a", plant=PamParameters(J=10.0), disturbance=Disturbance.off()),
              Joint("b", plant=PamParameters(J=5.0), disturbance=Disturbance.off())]
    state = ([0.3, -0.2], [0.1, 0.0])
    tau = -(k_c * (0.3 - -0.2) + d_c * (0.1 - 0.0))          # on joint a; -tau on joint b
    coupled, free = ArmPlant(joints, Coupling(k_c, d_c), 1e-3), ArmPlant(joints, Coupling(), 1e-3)
    assert coupled.coupling_accelerations(*state) == pytest.approx([tau / 10.0, -tau / 5.0], rel=1e-15)
    for plant in (coupled, free):
        plant.reset()
        for sim, x1, x2 in zip(plant.sims, *state):
            sim.set_state(x1, x2)
    u_o = PamParameters().u_o
    _, v_coupled = coupled.step([u_o, u_o], [u_o, u_o])
    _, v_free = free.step([u_o, u_o], [u_o, u_o])
    pulled = [vc - vf for vc, vf in zip(v_coupled, v_free)]
    # held over dt: the velocity gains dt tau / J (to O(dt^2) through the joint's own dynamics)
    assert pulled[0] == pytest.approx(1e-3 * tau / 10.0, rel=1e-3) and pulled[0] < 0.0   # a (above b) pulled down
    assert pulled[1] == pytest.approx(-1e-3 * tau / 5.0, rel=1e-3) and pulled[1] > 0.0   # b pulled up


def test_a_coupled_arm_moves_differently_and_an_uncoupled_one_is_independent_of_its_neighbours(tmp_path):
    text = THREE_JOINTS.replace("trials: 3", "trials: 1")
    free = run_arm_experiment(load_arm_config(_write(tmp_path, "free.yaml", text)))[0]
    coupled = run_arm_experiment(load_arm_config(_write(tmp_path, "coupled.yaml", text + "arm: {coupling_stiffness: "
                                                        "5.0, coupling_damping: 0.5}\n")))[0]
    for j in range(3):
        assert coupled["trials"][0]["joints"][j]["J"] != free["trials"][0]["joints"][j]["J"]
        assert coupled["trials"][0]["joints"][j]["x1_0"] == free["trials"][0]["joints"][j]["x1_0"]


# -- one trial for all joints ------------------------------------------------------------------------
FAULT_ON_ELBOW = """
trials: 4
joints:
  - {name: shoulder}
  - {name: upper_arm, plant: {J: 12.0}}
  - name: elbow
    plant: {J: 8.0}
    trajectories:
      trajectories:
        - {type: sinusoids, name: calm, terms: [{amplitude: 0.5, frequency_hz: 0.2}]}
        - {type: sinusoids, name: too_fast, terms: [{amplitude: 1.0, omega: 4.0}]}
      schedule: [0, 1, 0, 0]
"""


def test_a_guard_fault_on_one_joint_ends_the_trial_for_all_at_preload_and_nothing_is_learned(tmp_path):
    cfg = load_arm_config(_write(tmp_path, "fault.yaml", FAULT_ON_ELBOW))
    arm = cfg.arm()
    records = [arm.run_trial(k) for k in range(4)]
    bad = records[1]
    assert [r.status for r in records] == ["ok", "aborted", "ok", "ok"]
    assert bad.reason.startswith("joint 2 (elbow): barrier margin"), bad.reason
    assert [j.status for j in bad.joints] == ["aborted"] * 3
    assert all("joint 2 (elbow)" in j.reason for j in bad.joints[:2])
    assert len({j.samples for j in bad.joints}) == 1 and bad.joints[0].samples < cfg.spec.samples
    assert bad.taught == [False, False, False] and records[0].taught == [True] * 3
    assert bad.commands == [(c.plant.u_o, c.plant.u_o) for c in cfg.joints]
    entry = bad.entry()
    assert (entry["status"], entry["reason"]) == ("aborted", bad.reason) and not entry["constraint_ok"]
    # the run where trial 1 was homed and never run: the trials after it are the same, bit for bit
    skipped = cfg.arm()
    skipped.run_trial(0)
    skipped.plant.reset()
    for k in (2, 3):
        assert skipped.run_trial(k).entry() == records[k].entry(), k


def test_a_joint_beyond_its_limits_ends_the_trial_for_all_as_diverged_naming_it():
    spec = TrialSpec(T=0.5, t_delta=0.2)
    joints = [Joint("a"), Joint("b", limits=StateLimits(angle=0.6)), Joint("c")]   # b starts at 0.7 + 0.1 rand
    rec = Arm(joints, spec).run_trial(0)
    assert rec.status == "diverged" and rec.reason.startswith("joint 1 (b): angle |x1|=")
    assert [j.status for j in rec.joints] == ["aborted", "diverged", "aborted"]
    assert not any(rec.taught) and rec.commands == [(2.5, 2.5)] * 3


def test_a_stop_from_outside_overrules_an_ok_reached_at_the_same_sample_and_teaches_nothing():
    spec = TrialSpec(T=0.3, t_delta=0.1)
    arm = Arm([Joint("a", controller="pid"), Joint("b", controller="pid")], spec)
    runner, plant = arm.runners[0], arm.plant.sims[0]
    x1 = plant.reset()
    runner.begin(0, Joint("a").trajectories.samples(0, spec.T, spec.dt), x1)
    x2 = 0.0
    for i in range(spec.samples):
        u_l, u_r = runner.sample(i, x1, x2)
        if runner.outcome is not None:
            break
        x1, x2 = plant.step(u_l, u_r)
    assert runner.outcome == ("ok", "")
    runner.stop("aborted", "joint 1 (b): its guard")
    record = runner.finish()
    assert (record.status, record.reason, record.taught) == ("aborted", "joint 1 (b): its guard", False)
    assert runner.sample(spec.samples - 1, x1, x2) == (2.5, 2.5)


# -- refusals: one line naming the joint and the key -------------------------------------------------
@pytest.mark.parametrize("text, needle", [
    ("joints: [{name: a}, {name: b, plnat: {J: 3.0}}]", "joint 1 (b): unknown key 'plnat' (did you mean 'plant'?)"),
    ("joints: [{name: a}, {name: b, plant: {J: heavy}}]", "joint 1 (b): plant.J='heavy': must be a number"),
    ("joints: [{name: a}, {name: b, plant: {Jay: 3.0}}]", "joint 1 (b): section 'plant': unknown key(s) ['Jay']"),
    ("joints: [{name: a}, {name: b, plant: {J: -1.0}}]", "joint 1 (b): J must be > 0"),
    ("joints: [{name: a}, {name: b, trial: {T: 2.0}}]", "joint 1 (b).trial: shared by every joint"),
    ("joints: [{name: a}, {name: a}]", "joint 1: name='a': names a joint already"),
    ("joints: [{name: a}, {name: 'b/../c'}]", "joint 1: name='b/../c': must be a letter"),
    ("joints: [{name: a}, {plant: {}}]", "joint 1: needs a name"),
    ("joints: [{name: a}, 3]", "joint 1: must be a mapping"),
    ("joints: []", "joints: 0 joints; an arm has 1 to 16"),
    ("controller: 3\njoints: [{name: a}, {name: b, controller: {name: pid}}]",
     "section 'controller': must be a mapping"),
    ("joints: {name: a}", "joints: must be a list"),
    ("joints: [" + ", ".join(f"{{name: j{i}}}" for i in range(MAX_JOINTS + 1)) + "]", "17 joints; an arm has 1 to 16"),
    ("arm: {coupling_stifness: 1.0}\njoints: [{name: a}, {name: b}]",
     "arm: unknown key 'coupling_stifness' (did you mean 'coupling_stiffness'?)"),
    ("arm: {coupling_stiffness: -1.0}\njoints: [{name: a}, {name: b}]", "arm.coupling_stiffness=-1.0: must be"),
    ("trial: {T: 150.0}\ncontroller: {params: {rbf_m: 1000}}\njoints: [{name: a}, {name: b}]",
     "joints: 2 joints need about 2.3 GiB together (the largest, joint 0 (a), 1.1 GiB), over the budget of 2.0 GiB"),
    ("joints: [{name: a}, {name: b, trajectories: {trajectories: [{type: sinusoids, name: far, terms: "
     "[{amplitude: 2.6, frequency_hz: 0.1}]}]}}]", "joint 1 (b): reference 'far'"),
])
def test_a_bad_arm_config_is_refused_in_one_line_naming_the_joint_and_key(tmp_path, capsys, text, needle):
    path = _write(tmp_path, "bad.yaml", text + "\n")
    with pytest.raises(ValueError) as err:
        load_arm_config(path).check_reach()
    assert needle in str(err.value) and "\n" not in str(err.value), str(err.value)
    assert cli.main(["--config", path, "--out", str(tmp_path / "out"), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines
    assert not (tmp_path / "out").exists()


def test_the_one_joint_tools_refuse_an_arm_of_several_joints(tmp_path):
    path = _write(tmp_path, "arm.yaml", THREE_JOINTS)
    with pytest.raises(ConfigError, match="an arm of 3 joints: pam_offline runs it"):
        load_config(path)


def test_pam_offline_refuses_compare_for_an_arm_and_the_kernel_for_a_joint_law_it_does_not_cover(tmp_path, capsys):
    path = _write(tmp_path, "arm.yaml", THREE_JOINTS)
    assert cli.main(["--config", path, "--quiet", "--compare"]) == 2
    assert "not for an arm of 3 joints" in capsys.readouterr().err
    pd = _write(tmp_path, "pd.yaml", THREE_JOINTS.replace("{name: upper_arm,", "{name: upper_arm, controller: {name: pd_ilc},"))
    assert cli.main(["--config", pd, "--quiet", "--engine", "kernel"]) == 2
    assert "an arm of 3 joints" in capsys.readouterr().err


# -- the shipped 4-joint arm ------------------------------------------------------------------------
def test_pam_offline_runs_the_installed_arm4_and_writes_each_joints_entry_and_traces(tmp_path, capfd):
    out = tmp_path / "arm4"
    assert cli.main(["--config", ARM4, "--trials", "2", "--out", str(out)]) == 0
    printed = capfd.readouterr().out
    assert "J per joint (mrad): shoulder" in printed and "== barrier: 2/2 trials completed" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["joints"] == ["shoulder", "upper_arm", "elbow", "wrist"] and summary["engine"] == "kernel"
    for t in summary["trials"]:
        assert [e["joint"] for e in t["joints"]] == summary["joints"]
        assert t["J"] == max(e["J"] for e in t["joints"])
        assert t["rms_e1"] == pytest.approx(math.sqrt(sum(e["rms_e1"] ** 2 for e in t["joints"]) / 4), rel=1e-15)
        assert t["status"] == "ok" and t["constraint_ok"] == all(e["constraint_ok"] for e in t["joints"])
    for j, name in enumerate(summary["joints"]):
        trace = load_trace(str(out / "joints" / name / "traces" / "trial_001.npz"))
        assert len(trace["x1"]) == 7001
        joint = json.loads((out / "joints" / name / "summary.json").read_text())
        assert joint["joint"] == name
        assert joint["trials"] == [_without(t["joints"][j], "joint") for t in summary["trials"]]
    assert summary["config"]["arm"] == {"coupling_stiffness": 0.5, "coupling_damping": 0.05}


def test_the_shipped_arm4_learns_on_every_joint():
    cfg = load_arm_config(ARM4, trials=10)
    assert cfg.coupling.active and len({c.plant.J for c in cfg.joints}) == 4
    summary, _, _ = run_arm_experiment(cfg)
    trials = summary["trials"]
    assert all(t["status"] == "ok" and t["constraint_ok"] for t in trials)
    figures = {name: [round(t["joints"][j]["J"] * 1e3, 2) for t in trials] for j, name in enumerate(cfg.names)}
    for j, name in enumerate(cfg.names):
        first, last = trials[0]["joints"][j]["J"], trials[-1]["joints"][j]["J"]
        assert last < 0.8 * first, f"J per trial (mrad): {figures}"
