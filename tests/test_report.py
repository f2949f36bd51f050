"""pam_report end to end: a real `pam_offline --compare` run, then the installed `pam_report`
command, then index.html parsed back: every figure present and a valid PNG, the paper's
Figs. 2-26 all there, the tables equal to summary.json."""
from __future__ import annotations

import json
import math
import os
import re
import struct
import subprocess
from html.parser import HTMLParser

import pytest

from pam_bringup.processes import executable
from pam_report.results import select_trials

TRIALS = 4
SEED = 7
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class ReportParser(HTMLParser):
    """Collects image sources, figure captions and the tables' data-field/data-value cells."""

    def __init__(self):
        super().__init__()
        self.images, self.captions, self.tables = [], [], {}
        self._table = self._row = None
        self._in_caption = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        elif tag == "figcaption":
            self._in_caption = True
            self.captions.append("")
        elif tag == "table":
            self._table = a.get("id")
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None and ("data-k" in a or "data-controller" in a):
            self._row = {"_key": a.get("data-k", a.get("data-controller"))}
            self.tables[self._table].append(self._row)
        elif tag == "td" and self._row is not None and "data-value" in a:
            self._row[a["data-field"]] = a["data-value"]

    def handle_endtag(self, tag):
        if tag == "figcaption":
            self._in_caption = False
        elif tag == "table":
            self._table = self._row = None
        elif tag == "tr":
            self._row = None

    def handle_data(self, data):
        if self._in_caption:
            self.captions[-1] += data


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    results = root / "results"
    run = subprocess.run([executable("pam_offline", "pam_offline"), "--compare", "--trials", str(TRIALS), "--seed", str(SEED),
                          "--out", str(results), "--quiet"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    out = root / "report"
    rep = subprocess.run([executable("pam_report", "pam_report"), str(results), "--trials", "last2", "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    parser = ReportParser()
    parser.feed((out / "index.html").read_text(encoding="utf-8"))
    summaries = {"trials": json.loads((results / "summary.json").read_text())}
    for name in ("pid", "pd_ilc"):
        summaries[f"trials-{name}"] = json.loads((results / name / "summary.json").read_text())
    comparison = json.loads((results / "comparison.json").read_text())
    return {"results": results, "out": out, "html": parser, "stdout": rep.stdout, "summaries": summaries,
            "comparison": comparison}


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_SIGNATURE, "not a PNG signature"
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    return struct.unpack(">II", data[16:24])


def test_every_figure_referenced_by_the_report_is_a_nonempty_valid_png(report):
    images = report["html"].images
    assert len(images) == len(set(images)) >= 30
    for src in images:
        assert not os.path.isabs(src) and "/" not in src, f"figure not referenced relatively: {src}"
        data = (report["out"] / src).read_bytes()
        width, height = _png_size(data)
        assert width >= 400 and height >= 200, (src, width, height)
        assert len(data) > 10_000, f"{src}: {len(data)} bytes, too small to hold a plot"
        assert data.endswith(b"IEND\xaeB`\x82"), f"{src}: truncated PNG"


def test_report_holds_every_paper_figure_2_to_26_for_the_two_chosen_trials(report):
    captions = " ".join(report["html"].captions)
    cited = {int(n) for n in re.findall(r"paper Fig\. (\d+)", captions)}
    assert cited == set(range(2, 27)), sorted(set(range(2, 27)) ^ cited)
    images = set(report["html"].images)
    for k in (TRIALS - 2, TRIALS - 1):
        for kind in ("x1", "x2", "e1", "e2", "eps1", "eps2", "u"):
            assert f"barrier_trial_{k:03d}_{kind}.png" in images
        for kind in ("x1", "x2"):
            assert f"pd_ilc_trial_{k:03d}_{kind}.png" in images
        for kind in ("x1", "x2", "e1", "e2", "abs_e1"):
            assert f"pid_trial_{k:03d}_{kind}.png" in images
    assert {"learning_curve.png", "barrier_J_history.png", "pd_ilc_Je_history.png"} <= images


def _same(cell: str, value) -> bool:
    if isinstance(value, bool):
        return cell == ("true" if value else "false")
    if isinstance(value, float):
        return (math.isnan(value) and cell == "nan") or float(cell) == value
    if isinstance(value, int):
        return int(cell) == value
    return cell == ("" if value is None else str(value))


@pytest.mark.parametrize("table", ["trials", "trials-pid", "trials-pd_ilc"])
def test_trial_table_rows_equal_summary_json_values(report, table):
    rows = report["html"].tables[table]
    trials = report["summaries"][table]["trials"]
    assert [int(r["_key"]) for r in rows] == [t["k"] for t in trials] == list(range(TRIALS))
    fields = ("k", "x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "saturated", "constraint_ok",
              "status", "reason", "reference")
    for row, trial in zip(rows, trials):
        for f in fields:
            assert _same(row[f], trial[f]), (table, trial["k"], f, row[f], trial[f])


def test_learning_at_a_glance_equals_the_runners_final_summary(report):
    rows = {r["_key"]: r for r in report["html"].tables["glance"]}
    assert set(rows) == {"barrier", "pid", "pd_ilc"}
    for name, glance in report["comparison"].items():
        row = rows[name]
        assert _same(row["constraint_held_every_trial"], glance["constraint_held_every_trial"])
        for f in ("J_max", "best_max_e1", "last_max_e1", "last_rms_e1"):
            assert _same(row[f], glance[f]), (name, f)


def test_report_prints_one_progress_line_per_figure(report):
    n = len(report["html"].images)
    lines = [ln for ln in report["stdout"].splitlines() if "figure " in ln and f"/{n}" in ln]
    assert [int(ln.split("figure")[1].split("/")[0]) for ln in lines] == list(range(1, n + 1))
    assert "constraint held in every trial" in report["stdout"].splitlines()[-2]


def test_report_refuses_a_trial_that_is_not_in_the_results(report, tmp_path):
    rep = subprocess.run([executable("pam_report", "pam_report"), str(report["results"]), "--trials", "99",
                          "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=120)
    assert rep.returncode == 2
    assert "no trial [99]" in rep.stderr
    assert not (tmp_path / "r" / "index.html").exists()


def test_trial_selection_understands_lists_ranges_and_last_n():
    ks = list(range(30))
    assert select_trials("last2", ks) == [28, 29]
    assert select_trials("28,29", ks) == [28, 29]
    assert select_trials("0-2,5,2", ks) == [0, 1, 2, 5]
    assert select_trials("first3", ks) == [0, 1, 2]
    assert select_trials("all", ks) == ks
    with pytest.raises(ValueError):
        select_trials("30", ks)
    with pytest.raises(ValueError):
        select_trials("x", ks)
