"""pam_study on an arm (docs/arm.md, docs/study.md): a study whose base is a 2-joint arm varies one
joint's parameter; every joint's row and the arm's row of results.csv equal pam_offline's run of the
same configuration bit for bit; a point's arm is the arm the YAML with those values gives; its
report holds the per-joint figures and table; a bad per-joint or arm-wide name is one line with the
closest name, exit status 2, before anything runs."""
from __future__ import annotations

import csv
import json
import math

import pytest

from pam_offline import cli as offline_cli
from pam_offline.arm_config import load_arm_config
from pam_study.arm_study import ARM_ROW, configure_arm
from pam_study.cli import main as study_main
from pam_study.spec import load_study
from test_arm_report import TWO_JOINTS

ARM = TWO_JOINTS.replace("J: 9.0", "J: ELBOW_J")         # the elbow's J varies
STUDY = """
name: arm2
base: arm.yaml
trials: 3
seeds: [3, 4]
grid:
  joints.elbow.plant.J: [8.0, 10.0]
chunk: 1
"""
NAMES = ["shoulder", "elbow"]
FLOATS = ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u")


def _write(path, text):
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def arm_study(tmp_path_factory):
    root = tmp_path_factory.mktemp("arm_study")
    _write(root / "arm.yaml", ARM.replace("ELBOW_J", "9.0"))
    out = root / "out"
    assert study_main([_write(root / "study.yaml", STUDY), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    return {"root": root, "out": out, "rows": rows}


def _offline(root, elbow_j: float, seed: int, capsys) -> dict:
    """pam_offline's summary.json of the arm with the elbow's J, on ``seed``, 3 trials."""
    config = _write(root / f"arm_{elbow_j}.yaml", ARM.replace("ELBOW_J", repr(elbow_j)))
    out = root / f"offline_{elbow_j}_{seed}"
    assert offline_cli.main(["--config", config, "--seed", str(seed), "--trials", "3", "--out", str(out),
                             "--quiet"]) == 0
    capsys.readouterr()
    return json.loads((out / "summary.json").read_text())


def _same(row: dict, entry: dict) -> None:
    for key in FLOATS:
        if key in entry:
            assert float(row[key]) == entry[key] or (math.isnan(float(row[key])) and entry[key] is None), key
    assert row["constraint_ok"] == ("1" if entry["constraint_ok"] else "0")
    assert (row["status"], row["reason"], int(row["saturated"])) == (entry["status"], entry["reason"],
                                                                     entry["saturated"])
    assert row["reference"] == entry.get("reference", "")


def test_an_arm_studys_rows_per_joint_and_for_the_arm_equal_pam_offline_bit_for_bit(arm_study, tmp_path, capsys):
    rows = arm_study["rows"]
    assert len(rows) == 2 * 2 * 3 * 3          # points x seeds x trials x (2 joints + the arm)
    assert list(rows[0])[:5] == ["controller", "point", "joints.elbow.plant.J", "joint", "seed"]
    for point, elbow_j in enumerate((8.0, 10.0)):
        for seed in (3, 4):
            summary = _offline(tmp_path, elbow_j, seed, capsys)
            mine = [r for r in rows if r["point"] == str(point) and r["seed"] == str(seed)]
            assert {float(r["joints.elbow.plant.J"]) for r in mine} == {elbow_j}
            for t in summary["trials"]:
                of_trial = [r for r in mine if r["k"] == str(t["k"])]
                assert [r["joint"] for r in of_trial] == [*NAMES, ARM_ROW]
                for r, entry in zip(of_trial, [*t["joints"], t]):
                    _same(r, entry)


def test_a_spread_of_one_joints_and_the_arms_value_runs_the_arm_its_yaml_gives_bit_for_bit(tmp_path, capsys):
    _write(tmp_path / "arm.yaml", ARM.replace("ELBOW_J", "9.0"))
    study = ("base: arm.yaml\ntrials: 2\nseeds: [3]\nchunk: 1\n"
             "spread: {joints.elbow.disturbance.a_sin: 0.3, arm.coupling_stiffness: 0.5}\n")
    out = tmp_path / "out"
    assert study_main([_write(tmp_path / "study.yaml", study), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    a_sin, k_c = float(rows[0]["joints.elbow.disturbance.a_sin"]), float(rows[0]["arm.coupling_stiffness"])
    assert k_c != 0.5 and {(r["joints.elbow.disturbance.a_sin"], r["arm.coupling_stiffness"]) for r in rows} == \
        {(repr(a_sin), repr(k_c))}
    edited = ARM.replace("ELBOW_J", "9.0").replace("coupling_stiffness: 0.5", f"coupling_stiffness: {k_c!r}") \
        .replace("controller: {params: {c: 4.0}}}", f"controller: {{params: {{c: 4.0}}}}, disturbance: {{a_sin: {a_sin!r}}}}}")
    config = _write(tmp_path / "edited.yaml", edited)
    assert offline_cli.main(["--config", config, "--seed", "3", "--trials", "2", "--out", str(tmp_path / "off"),
                             "--quiet"]) == 0
    capsys.readouterr()
    summary = json.loads((tmp_path / "off" / "summary.json").read_text())
    assert summary["config"]["joints"][1]["disturbance"]["a_sin"] == a_sin
    for t in summary["trials"]:
        for r, entry in zip([r for r in rows if r["k"] == str(t["k"])], [*t["joints"], t]):
            _same(r, entry)


def test_a_point_of_an_arm_study_is_the_arm_its_yaml_gives(tmp_path):
    base = load_arm_config(_write(tmp_path / "arm.yaml", ARM.replace("ELBOW_J", "9.0")))
    point = {"joints.elbow.plant.J": 11.0, "joints.shoulder.controller.c": 3.0, "arm.coupling_stiffness": 0.2,
             "disturbance.a_rand": 0.3}
    edited = ARM.replace("ELBOW_J", "11.0").replace("{J: 14.0}", "{J: 14.0}, controller: {params: {c: 3.0}}") \
        .replace("coupling_stiffness: 0.5", "coupling_stiffness: 0.2") + "disturbance: {a_rand: 0.3}\n"
    want = load_arm_config(_write(tmp_path / "edited.yaml", edited))
    assert configure_arm(base, base.controller, point).describe() == want.describe()
    pid = configure_arm(base, "pid", {})
    assert [c.controller for c in pid.joints] == ["pid", "pid"] and pid.joints[1].controller_params == {}


def test_the_arm_studys_report_shows_each_joints_figures_and_table_from_the_rows(arm_study):
    out = arm_study["out"]
    page = (out / "index.html").read_text()
    for png in ("box_joints_max_e1.png", "learning_joints.png", "learning.png", "box_max_e1.png"):
        assert f"src='{png}'" in page and (out / png).read_bytes().startswith(b"\x89PNG")
    assert "Every point, per joint" in page and "An arm of 2 joints (shoulder, elbow)" in page
    found = json.loads((out / "aggregate.json").read_text())
    assert list(found["joints"]) == NAMES
    for name in [*NAMES, ARM_ROW]:
        groups = found["joints"][name] if name != ARM_ROW else found["groups"]
        for group in groups:
            last = sorted(float(r["max_e1"]) for r in arm_study["rows"]
                          if r["joint"] == name and r["point"] == str(group["point"]) and r["k"] == "2")
            assert group["max_e1_median"] == pytest.approx(sum(last) / 2, rel=1e-15), (name, group["point"])
            assert group["seeds"] == 2


def test_a_one_joint_study_keeps_its_columns_without_a_joint(tmp_path):
    study = load_study(_write(tmp_path / "one.yaml", "base: {trial: {T: 1.0, t_delta: 0.5}}\nseeds: 1\ntrials: 1\n"))
    from pam_study.run import ENTRY_COLUMNS, columns
    assert columns(study) == ["controller", "point", *ENTRY_COLUMNS]


@pytest.mark.parametrize("change, needle", [
    (("joints.elbow.plant.J", "joints.elbo.plant.J"), "unknown joint 'elbo' in 'joints.elbo.plant.J' (did you mean "
                                                      "'elbow'?); joints: shoulder, elbow"),
    (("joints.elbow.plant.J", "joints.elbow.plant.JJ"), "unknown parameter 'joints.elbow.plant.JJ' of joint 1 "
                                                        "(elbow) (did you mean 'joints.elbow.plant.J'?)"),
    (("joints.elbow.plant.J", "joints.elbow.controller.cc"), "(did you mean 'joints.elbow.controller.c'?)"),
    (("joints.elbow.plant.J", "arm.coupling_stifness"), "unknown parameter 'arm.coupling_stifness' (did you mean "
                                                        "'arm.coupling_stiffness'?)"),
    (("joints.elbow.plant.J", "joints.elbow.valves.v_max"), "renamed joints.elbow.valve_v_max"),
    (("[8.0, 10.0]", "[8.0, -1.0]"), "point 1 {'joints.elbow.plant.J': -1.0} with barrier: joint 1 (elbow): "),
    (("  joints.elbow.plant.J: [8.0, 10.0]", "  arm.coupling_stiffness: [0.5, 2.0e+6]"), "arm.coupling_stiffness"),
    (("chunk: 1", "chunk: 1\nspread: {plant.J: 0.1}"), "'plant.J' is every joint's and the joints' values differ"),
    (("chunk: 1", "chunk: 1\nspread: {joints.elbow.controller.rbf_m: 0.1}"), "cannot be spread"),
    (("seeds: [3, 4]", "seeds: 100000000"), "seeds: 100000000 seeds, over the limit of 1000000"),
    (("chunk: 1", "chunk: 1\nbudget: {max_hours: 0.0001}"), "12 trials of 2 joints at 5 joint-trials/s (the exact path)"),
])
def test_a_bad_arm_study_is_one_line_with_the_closest_name_and_exit_2_before_anything_runs(tmp_path, capsys, change,
                                                                                          needle):
    _write(tmp_path / "arm.yaml", ARM.replace("ELBOW_J", "9.0"))
    path = _write(tmp_path / "study.yaml", STUDY.replace(*change))
    out = tmp_path / "out"
    assert study_main([path, "--out", str(out), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pam_study: ") and needle in lines[0], lines
    assert not out.exists()
