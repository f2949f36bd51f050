"""pam_report on an arm's results folder (docs/arm.md): a real pam_offline run of a 2-joint arm,
then pam_report on it, index.html parsed back: every joint's figures and tables present and equal
to summary.json, each joint's own report exactly the lone report of DIR/joints/<joint>/, the
trial's verdict naming the joint that ended it; an arm's summary.json or joint folder that is not
what pam_offline writes is refused in one line, and every string is escaped."""
from __future__ import annotations

import json
import os
import re
from html.parser import HTMLParser

import pytest

from pam_offline import cli as offline_cli
from pam_report.cli import main as report_main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NAMES = ["shoulder", "elbow"]
TWO_JOINTS = """
trial: {rate_hz: 1000.0, T: 1.0, t_delta: 0.5, b_eps: 0.15}
trials: 3
seed: 2
arm: {coupling_stiffness: 0.5, coupling_damping: 0.05}
joints:
  - {name: shoulder, plant: {J: 14.0}}
  - {name: elbow, plant: {J: 9.0, delta_0: 0.1}, controller: {params: {c: 4.0}}}
"""
# trial 1 of the elbow follows a reference it cannot: its barrier guard ends the trial for both at
# 0.85 s, after t_delta (a trial ended before t_delta has no max|e1|: null, which pam_report refuses)
FAULT_ON_ELBOW = """
trial: {rate_hz: 1000.0, T: 2.0, t_delta: 0.5, b_eps: 0.15}
trials: 3
joints:
  - {name: shoulder}
  - name: elbow
    plant: {J: 8.0}
    trajectories:
      trajectories:
        - {type: sinusoids, name: calm, terms: [{amplitude: 0.5, frequency_hz: 0.2}]}
        - {type: sinusoids, name: too_fast, terms: [{amplitude: 1.0, omega: 3.4}]}
      schedule: [0, 1, 0]
"""


class ArmReportParser(HTMLParser):
    """Images, links, and every table's rows (keyed by data-k or data-joint) of data-field/data-value cells."""

    def __init__(self):
        super().__init__()
        self.images, self.links, self.tables = [], [], {}
        self._table = self._row = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        elif tag == "a":
            self.links.append(a["href"])
        elif tag == "table":
            self._table = a.get("id")
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None and ("data-k" in a or "data-joint" in a):
            self._row = {"_key": a.get("data-k", a.get("data-joint"))}
            self.tables[self._table].append(self._row)
        elif tag == "td" and self._row is not None and "data-value" in a:
            self._row[a["data-field"]] = a["data-value"]

    def handle_endtag(self, tag):
        if tag == "table":
            self._table = self._row = None
        elif tag == "tr":
            self._row = None


def _parse(path) -> ArmReportParser:
    parser = ArmReportParser()
    parser.feed(path.read_text(encoding="utf-8"))
    return parser


def _arm_results(root, name, text):
    config = root / f"{name}.yaml"
    config.write_text(text)
    out = root / name
    assert offline_cli.main(["--config", str(config), "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def arm_report(tmp_path_factory):
    root = tmp_path_factory.mktemp("arm_report")
    results = _arm_results(root, "arm", TWO_JOINTS)
    out = root / "report"
    code = report_main([str(results), "--trials", "last1", "--out", str(out), "--quiet"])
    assert code == 0
    return {"results": results, "out": out, "html": _parse(out / "index.html"),
            "summary": json.loads((results / "summary.json").read_text())}


def _value(v) -> str:
    """A summary.json value as a report's data-value holds it."""
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else ("" if v is None else str(v))


def test_the_arm_report_shows_every_joints_learning_on_one_figure_and_a_panel_per_joint(arm_report):
    images = arm_report["html"].images
    assert images == ["arm_learning.png", "arm_joints.png"]
    for name in images:
        data = (arm_report["out"] / name).read_bytes()
        assert data.startswith(PNG_SIGNATURE) and len(data) > 10_000, name
    assert [f"joints/{n}/index.html" for n in NAMES] == [link for link in arm_report["html"].links
                                                         if link.startswith("joints/")][:2]


def test_the_arm_reports_tables_equal_the_arm_summary_json_per_trial_and_per_joint(arm_report):
    tables, trials = arm_report["html"].tables, arm_report["summary"]["trials"]
    arm_rows = tables["trials"]
    assert [row["_key"] for row in arm_rows] == [str(t["k"]) for t in trials]
    for row, t in zip(arm_rows, trials):
        for key in ("J", "max_e1", "rms_e1", "max_e2", "max_u", "saturated", "constraint_ok", "status", "reason"):
            assert row[key] == _value(t[key]), (t["k"], key)
        assert row["ended_by"] == ""                   # every trial ok: no joint ended one
    for j, name in enumerate(NAMES):
        rows = tables[f"trials-{name}"]
        for row, t in zip(rows, trials):
            entry = t["joints"][j]
            for key in ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "status", "reference"):
                assert row[key] == _value(entry[key]), (name, t["k"], key)
    glance = {row["_key"]: row for row in tables["joints"]}
    for j, name in enumerate(NAMES):
        assert glance[name]["J_max"] == repr(max(t["joints"][j]["J"] for t in trials))
        assert glance[name]["last_max_e1"] == repr(trials[-1]["joints"][j]["max_e1"])
        assert glance[name]["completed"] == str(len(trials))


def test_each_joints_report_is_the_lone_report_of_its_folder(arm_report, tmp_path, capsys):
    def without_time(text):
        return re.sub(r"report made \d{4}-\d\d-\d\d \d\d:\d\d UTC", "report made", text)
    for name in NAMES:
        alone = tmp_path / name
        assert report_main([str(arm_report["results"] / "joints" / name), "--trials", "last1", "--out", str(alone),
                            "--quiet"]) == 0
        inside = arm_report["out"] / "joints" / name
        assert sorted(os.listdir(inside)) == sorted(os.listdir(alone))
        assert without_time((inside / "index.html").read_text()) == without_time((alone / "index.html").read_text())
        for png in (p for p in os.listdir(alone) if p.endswith(".png")):
            assert (inside / png).read_bytes() == (alone / png).read_bytes(), (name, png)
    capsys.readouterr()


def test_an_aborted_trial_shows_the_arms_verdict_and_the_joint_that_ended_it(tmp_path, capsys):
    results = _arm_results(tmp_path, "fault", FAULT_ON_ELBOW)
    trials = json.loads((results / "summary.json").read_text())["trials"]
    assert [t["status"] for t in trials] == ["ok", "aborted", "ok"]
    assert report_main([str(results), "--trials", "1", "--quiet"]) == 0
    page = (results / "report" / "index.html").read_text()
    rows = _parse(results / "report" / "index.html").tables["trials"]
    assert [(r["status"], r["ended_by"]) for r in rows] == [("ok", ""), ("aborted", "joint 1 (elbow)"), ("ok", "")]
    assert rows[1]["reason"] == trials[1]["reason"] and trials[1]["reason"].startswith("joint 1 (elbow): ")
    assert "was NOT held in every trial on every joint" in page
    capsys.readouterr()


# -- hostile input ------------------------------------------------------------------------------------
def _edited(arm_report, tmp_path, edit, joints_too=False):
    """A copy of the arm's results with ``edit(summary)`` applied to its summary.json (and, with
    ``joints_too``, each joint's summary.json given the edited entries of that joint)."""
    import shutil
    results = tmp_path / "results"
    shutil.copytree(arm_report["results"], results, ignore=shutil.ignore_patterns("report"))
    summary = json.loads((results / "summary.json").read_text())
    edit(summary)
    (results / "summary.json").write_text(json.dumps(summary))
    for j, name in enumerate(NAMES if joints_too else []):
        path = results / "joints" / name / "summary.json"
        entries = [{k: v for k, v in t["joints"][j].items() if k != "joint"} for t in summary["trials"]]
        path.write_text(json.dumps({**json.loads(path.read_text()), "trials": entries}))
    return results


@pytest.mark.parametrize("edit, needle", [
    (lambda s: s.update(joints=["../../etc", "elbow"]), "joint 0: name='../../etc': must be a letter"),
    (lambda s: s.update(joints="shoulder"), "joints must be a list of joint names"),
    (lambda s: s["trials"][1]["joints"].reverse(), "trials[1].joints[0] must be the entry of joint 0 (shoulder)"),
    (lambda s: s["trials"][0]["joints"].pop(), "trials[0].joints must list one entry per joint (2)"),
    (lambda s: s["trials"][2]["joints"][1].update(J="big"), "joint 1 (elbow): trials[2].J='big' must be a number"),
    (lambda s: s["trials"][0]["joints"][0].update(k=7), "trials[0].joints[0].k=7 is not the trial's k=0"),
])
def test_an_arm_summary_json_not_as_pam_offline_writes_it_is_refused_in_one_line(arm_report, tmp_path, capsys,
                                                                                    edit, needle):
    results = _edited(arm_report, tmp_path, edit)
    assert report_main([str(results), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines
    assert not (results / "report").exists()


def test_a_joint_folder_linked_out_or_naming_another_joint_or_holding_other_trials_is_refused(arm_report, tmp_path, capsys):
    results = _edited(arm_report, tmp_path / "a", lambda s: None)
    import shutil
    elsewhere = tmp_path / "elsewhere"
    shutil.move(str(results / "joints" / "elbow"), elsewhere)
    os.symlink(elsewhere, results / "joints" / "elbow")
    assert report_main([str(results), "--quiet"]) == 2
    assert "resolves outside" in capsys.readouterr().err
    other = _edited(arm_report, tmp_path / "b", lambda s: None)
    joint = json.loads((other / "joints" / "elbow" / "summary.json").read_text())
    (other / "joints" / "elbow" / "summary.json").write_text(json.dumps({**joint, "joint": "shoulder"}))
    assert report_main([str(other), "--quiet"]) == 2
    assert "joint='shoulder', not 'elbow'" in capsys.readouterr().err
    (other / "joints" / "elbow" / "summary.json").write_text(json.dumps({**joint, "trials": joint["trials"][:2]}))
    assert report_main([str(other), "--quiet"]) == 2
    assert "its trials are not the entries of joint 1 (elbow)" in capsys.readouterr().err
    out = tmp_path / "report"
    (out / "joints").mkdir(parents=True)
    os.symlink(tmp_path / "elsewhere", out / "joints" / "shoulder")       # a report folder linked out
    assert report_main([str(_edited(arm_report, tmp_path / "c", lambda s: None)), "--out", str(out), "--quiet"]) == 2
    assert "resolves outside" in capsys.readouterr().err


def test_a_missing_joint_folder_leaves_the_arms_report_and_exits_1(arm_report, tmp_path, capsys):
    import shutil
    results = _edited(arm_report, tmp_path, lambda s: None)
    shutil.rmtree(results / "joints" / "elbow")
    assert report_main([str(results), "--trials", "last1", "--quiet"]) == 1
    assert "joints/elbow: no such folder" in capsys.readouterr().err
    page = (results / "report" / "index.html").read_text()
    assert 'href="joints/shoulder/index.html"' in page and "joints/elbow/index.html" not in page
    assert (results / "report" / "joints" / "shoulder" / "index.html").is_file()


def test_every_string_of_an_arms_summary_is_escaped(arm_report, tmp_path, capsys):
    def edit(s):
        s["trials"][0]["reason"] = "<script>alert(1)</script>"
        s["seed"] = "<b>seed</b>"
        s["trials"][0]["joints"][1]["reason"] = "<img src=x onerror=alert(2)>"
    results = _edited(arm_report, tmp_path, edit, joints_too=True)
    assert report_main([str(results), "--trials", "last1", "--quiet"]) == 0
    page = (results / "report" / "index.html").read_text()
    assert "<script>" not in page and "<img src=x" not in page and "<b>seed" not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page and "&lt;img src=x onerror=alert(2)&gt;" in page
    capsys.readouterr()
