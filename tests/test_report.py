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


@pytest.mark.ros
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


@pytest.mark.ros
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


@pytest.mark.ros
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


@pytest.mark.ros
def test_learning_at_a_glance_equals_the_runners_final_summary(report):
    rows = {r["_key"]: r for r in report["html"].tables["glance"]}
    assert set(rows) == {"barrier", "pid", "pd_ilc"}
    for name, glance in report["comparison"].items():
        row = rows[name]
        assert _same(row["constraint_held_every_trial"], glance["constraint_held_every_trial"])
        for f in ("J_max", "best_max_e1", "last_max_e1", "last_rms_e1"):
            assert _same(row[f], glance[f]), (name, f)


@pytest.mark.ros
def test_report_prints_one_progress_line_per_figure(report):
    n = len(report["html"].images)
    lines = [ln for ln in report["stdout"].splitlines() if "figure " in ln and f"/{n}" in ln]
    assert [int(ln.split("figure")[1].split("/")[0]) for ln in lines] == list(range(1, n + 1))
    assert "constraint held in every trial" in report["stdout"].splitlines()[-2]


@pytest.mark.ros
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


# -- loop health ---------------------------------------------------------------------------------

def _loop_entry(k, on_time, p99, samples=1001, overruns=0, missed=None):
    loop = {"on_time": on_time, "latency_p50_ms": p99 / 2 if p99 is not None else None, "latency_p99_ms": p99,
            "overruns": overruns, "samples": samples}
    if missed is not None:
        loop["missed"] = missed
    return {"k": k, "loop": loop}


def test_loop_verdict_holds_only_at_999_per_mille_on_time_over_the_run_and_p99_below_1_ms_in_every_trial():
    from pam_report.loop_health import trial_loop, verdict

    held = verdict([_loop_entry(0, 1.0, 0.4), _loop_entry(1, 0.999, 0.9)])
    assert held["held"] and held["on_time"] == pytest.approx(0.9995) and held["trials_below_on_time"] == []
    # one trial at 99.8 % pulls the run (two equal trials) to 99.9 %: held, but the trial is named
    edge = verdict([_loop_entry(0, 1.0, 0.4), _loop_entry(1, 0.998, 0.5)])
    assert edge["held"] and edge["trials_below_on_time"] == [1]
    late = verdict([_loop_entry(0, 0.999, 0.4), _loop_entry(1, 0.997, 0.5)])
    assert not late["held"] and late["on_time"] == pytest.approx(0.998)
    slow = verdict([_loop_entry(0, 1.0, 0.4), _loop_entry(1, 1.0, 1.2)])
    assert not slow["held"] and slow["trials_p99_over"] == [1] and slow["latency_p99_ms_worst"] == 1.2
    silent = verdict([_loop_entry(0, 1.0, None)])            # no latency at all (null): not held
    assert not silent["held"] and silent["trials_p99_over"] == [0]
    assert verdict([{"k": 0}, {"k": 1, "loop": None}]) is None          # lockstep / offline
    assert trial_loop(_loop_entry(3, 0.998, 0.4, samples=1000))["missed"] == 2     # derived when not recorded
    assert trial_loop(_loop_entry(3, 0.998, 0.4, missed=5))["missed"] == 5


@pytest.fixture(scope="module")
def realtime_report(tmp_path_factory):
    """A short realtime run over the three nodes (loop figures from the plant), then pam_report."""
    from pam_bringup.experiment import run as run_experiment
    from pam_core.ilc.controllers import TrialSpec
    from pam_offline.config import load_config

    root = tmp_path_factory.mktemp("rt_report")
    cfg = load_config(None, trials=2, seed=1)
    cfg.spec = TrialSpec(T=1.0, dt=1e-3, t_delta=0.5, b_eps=0.15)
    results = root / "results"
    run_experiment(cfg, "realtime", str(results), quiet=True)
    out = root / "report"
    rep = subprocess.run([executable("pam_report", "pam_report"), str(results), "--trials", "last1", "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    text = (out / "index.html").read_text(encoding="utf-8")
    parser = ReportParser()
    parser.feed(text)
    return {"summary": json.loads((results / "summary.json").read_text()), "html": parser, "text": text, "out": out}


@pytest.mark.ros
def test_realtime_report_has_loop_columns_equal_to_summary_json_and_a_loop_health_figure(realtime_report):
    rows = realtime_report["html"].tables["trials"]
    trials = realtime_report["summary"]["trials"]
    assert len(rows) == len(trials) == 2
    for row, trial in zip(rows, trials):
        loop = trial["loop"]
        assert loop is not None and loop["samples"] > 0
        for f in ("on_time", "latency_p50_ms", "latency_p99_ms", "overruns", "missed"):
            assert _same(row[f"loop.{f}"], loop[f]), (trial["k"], f, row[f"loop.{f}"], loop[f])
        assert int(row["loop.missed"]) == loop["samples"] - round(loop["on_time"] * loop["samples"])
    fig = [c for c in realtime_report["html"].captions if c.startswith("Loop health per trial")]
    assert len(fig) == 1
    src = [s for s in realtime_report["html"].images if s.endswith("_loop_health.png")]
    assert len(src) == 1 and (realtime_report["out"] / src[0]).read_bytes()[:8] == PNG_SIGNATURE


@pytest.mark.ros
def test_realtime_report_says_whether_the_loop_held_its_target(realtime_report):
    loops = [t["loop"] for t in realtime_report["summary"]["trials"]]
    on_time = sum(lp["on_time"] * lp["samples"] for lp in loops) / sum(lp["samples"] for lp in loops)
    held = on_time >= 0.999 and all(lp["latency_p99_ms"] is not None and lp["latency_p99_ms"] < 1.0 for lp in loops)
    m = re.search(r'<span id="loop-verdict" data-held="(true|false)">(.*?)</span>', realtime_report["text"])
    assert m, "no loop verdict in the learning summary"
    assert (m.group(1) == "true") == held
    assert ("held its target" if held else "did NOT hold its target") in m.group(2)
    assert f"{on_time * 100:.3f} % on time over the run" in m.group(2)


@pytest.mark.ros
def test_offline_report_says_it_has_no_loop_figures(report):
    text = (report["out"] / "index.html").read_text(encoding="utf-8")
    assert "Loop: no realtime loop figures in this run" in text and "loop-verdict" not in text
    assert not any(f.startswith("loop.") for row in report["html"].tables["trials"] for f in row)


# -- statuses the stack does not write, strings of any length -------------------------------------------
def _offline_results(tmp_path, **entry_changes):
    """A pam_offline folder of one short trial whose summary.json entry is changed as given."""
    from pam_offline.cli import main as offline_main
    tmp_path.mkdir(parents=True, exist_ok=True)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("trials: 1\ntrial: {T: 1.0, t_delta: 0.5}\n")
    out = tmp_path / "res"
    assert offline_main(["--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    summary["trials"][0].update(entry_changes)
    (out / "summary.json").write_text(json.dumps(summary))
    return out


def _index(results) -> str:
    """index.html of ``results`` as pam_report builds it (every figure planned, none drawn)."""
    from pam_report.figures import plan
    from pam_report.html_report import render_index
    from pam_report.results import load_results
    main, baselines = load_results(str(results))
    return render_index(main, baselines, main.ks, plan(main, baselines, main.ks), str(results))


def test_shown_cuts_a_long_string_with_an_ellipsis_and_its_length():
    from pam_report.results import MAX_SHOWN_CHARS, shown
    assert shown("abc") == "abc" and shown(12.5) == "12.5" and shown("x" * MAX_SHOWN_CHARS) == "x" * MAX_SHOWN_CHARS
    assert shown("y" * (10 << 20)) == "y" * MAX_SHOWN_CHARS + f"… ({10 << 20} characters)"


def test_a_10_mb_string_in_summary_json_is_shown_cut_once_per_place_and_the_page_stays_small(tmp_path):
    from pam_report.results import MAX_SHOWN_CHARS
    results = _offline_results(tmp_path, reason="<" * (10 << 20), reference="r" * (10 << 20))
    summary = json.loads((results / "summary.json").read_text())
    summary["controller"] = "c" * (10 << 20)
    summary["seed"] = "s" * (10 << 20)
    (results / "summary.json").write_text(json.dumps(summary))
    page = _index(results)
    assert len(page) < 64 << 10, len(page)                   # 40 MB of strings in, a page of kilobytes out
    assert f"… ({10 << 20} characters)" in page
    assert "&lt;" * MAX_SHOWN_CHARS + f"… ({10 << 20} characters)" in page    # cut, then escaped
    assert "<" * 2 not in page.replace("<" + "/", "")        # never raw


def test_a_status_the_stack_does_not_write_is_flagged_and_not_stored_is_one_it_writes(tmp_path):
    from pam_report.results import load_run
    weird = _offline_results(tmp_path / "a", status="weird", lifecycle_status="finished", controller_status="ok")
    page = _index(weird)
    assert load_run(str(weird)).unknown_statuses() == [(0, "status", "weird"), (0, "lifecycle_status", "finished")]
    assert 'id="unknown-statuses"' in page and "k=0 status=weird" in page and "lifecycle_status=finished" in page
    assert re.search(r'<td data-field="status" data-value="weird" class="text unknown">', page), page[:3000]
    assert re.search(r'<td data-field="lifecycle_status" data-value="finished" class="text unknown">', page)
    stored = _offline_results(tmp_path / "b", status="not_stored", controller_status="not_stored",
                              lifecycle_status="aborted", lifecycle_reason="not_stored: weights not stored")
    page = _index(stored)
    assert load_run(str(stored)).unknown_statuses() == [] and 'id="unknown-statuses"' not in page
    assert '<td data-field="lifecycle_reason" data-value="not_stored: weights not stored" class="text">' in page


def test_pam_report_flags_an_unknown_status_on_stderr_and_exits_1_with_the_report_written(tmp_path, capsys):
    from pam_report.cli import main
    results = _offline_results(tmp_path, status="z" * 100_000)
    code = main([str(results), "--trials", "0", "--quiet"])
    cap = capsys.readouterr()
    assert code == 1, cap.err
    [line] = [ln for ln in cap.err.splitlines() if "does not write" in ln]
    assert "1 trial statuses the stack does not write (k=0 status='zzz" in line and "(100000 characters)" in line
    assert len(line) < 1000 and len(cap.out) < 5000
    assert (results / "report" / "index.html").stat().st_size < 64 << 10
