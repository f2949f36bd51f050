"""Every tool refuses an ``--out`` that holds another tool's results (pam_core.results_folder): a
folder is marked with the tool that made it, a folder made before markers is told by the files
only one tool writes, and each tool's main() (in this process, no ROS) refuses another's folder in
one line naming what it found and the tool, exit status 2, before anything runs or is written;
``--force`` keeps its meaning for the tool's own folder only."""
from __future__ import annotations

import json
import os

import pytest

from pam_core import results_folder
from pam_core.results_folder import MARKER, ForeignResults, claim, made_by

QUICK = "trials: 1\ntrial: {T: 1.0, t_delta: 0.5}\n"
STUDY = """
name: tiny
base: {trial: {T: 1.0, rate_hz: 1000.0, t_delta: 0.5, b_eps: 0.15}}
controllers: [pid]
trials: 1
seeds: {start: 0, count: 1}
"""


def one_line_refusal(capsys, code, *needles) -> str:
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def listing(path) -> dict:
    """Every file under ``path`` with its bytes: what a refusal must leave as it was."""
    out = {}
    for root, _, files in os.walk(path):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, path)] = fh.read()
    return out


@pytest.fixture(scope="module")
def offline_results(tmp_path_factory):
    """A folder pam_offline wrote (one short trial), marked by it."""
    from pam_offline.cli import main as offline_main
    d = tmp_path_factory.mktemp("offline")
    cfg = d / "cfg.yaml"
    cfg.write_text(QUICK)
    assert offline_main(["--config", str(cfg), "--out", str(d / "out"), "--quiet"]) == 0
    return str(d / "out"), str(cfg)


def experiment_folder(path) -> str:
    """A pam_experiment results folder made before markers (its files, by hand)."""
    os.makedirs(os.path.join(path, "traces"))
    for name in ("node_params.yaml", "summary.json"):
        with open(os.path.join(path, name), "w") as fh:
            fh.write("{}\n")
    return str(path)


# -- the rule ---------------------------------------------------------------------------------------
def test_a_marked_folder_names_its_tool_and_a_folder_before_markers_is_told_by_its_files(tmp_path, offline_results):
    assert made_by(offline_results[0]) == ("pam_offline", f"its marker {MARKER}")
    with open(os.path.join(offline_results[0], MARKER)) as fh:
        assert json.load(fh) == {"tool": "pam_offline"}
    signatures = {"pam_experiment": ["node_params.yaml", "summary.json"], "pam_study": ["study.json", "results.csv"],
                  "pam_offline": ["summary.json"], "pam_bench_law": ["comparison.json"],
                  "pam_report": ["index.html", "fig.png"], "pam_loop_bench": ["floor_one-core/x"],
                  "pam_soak": ["lockstep/params.yaml"]}
    for tool, files in signatures.items():
        d = tmp_path / tool
        for f in files:
            (d / f).parent.mkdir(parents=True, exist_ok=True)
            (d / f).write_text("x")
        assert made_by(str(d))[0] == tool, (tool, made_by(str(d)))
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("x")
    assert made_by(str(tmp_path / "empty")) is None and made_by(str(tmp_path / "notes")) is None
    assert made_by(str(tmp_path / "absent")) is None


def test_claim_marks_a_new_folder_passes_the_tools_own_and_refuses_anothers(tmp_path):
    claim(str(tmp_path / "a"), "pam_study")
    assert made_by(str(tmp_path / "a"))[0] == "pam_study"
    claim(str(tmp_path / "a"), "pam_study")                          # its own: passes
    with pytest.raises(ForeignResults, match=r"--out .*/a: holds the results of pam_study \(its marker "
                                             r"\.pam_results\.json\); pam_offline does not write into"):
        claim(str(tmp_path / "a"), "pam_offline")


@pytest.mark.parametrize("text, why", [("{not json", "not a readable results marker"),
                                       ('{"tool": "pam_elsewhere"}', "names 'pam_elsewhere', not one of"),
                                       ('["pam_offline"]', "not a readable results marker"),
                                       ("x" * 5000, "not a readable results marker")])
def test_a_marker_that_cannot_be_read_is_refused_as_whose_results_are_unknown(tmp_path, text, why):
    (tmp_path / MARKER).write_text(text)
    with pytest.raises(ForeignResults, match=why):
        results_folder.check(str(tmp_path), "pam_offline")


# -- each tool refuses another's folder ---------------------------------------------------------------
def test_pam_offline_refuses_an_experiments_folder_even_with_force(tmp_path, capsys, offline_results):
    from pam_offline.cli import main
    out = experiment_folder(tmp_path / "exp")
    before = listing(out)
    for extra in ([], ["--force"]):
        code = main(["--config", offline_results[1], "--out", out, "--quiet", *extra])
        one_line_refusal(capsys, code, "pam_offline:", "holds the results of pam_experiment (node_params.yaml)")
    assert listing(out) == before


def test_pam_offline_force_still_replaces_its_own_folder(tmp_path, capsys, offline_results):
    from pam_offline.cli import main
    out = str(tmp_path / "own")
    assert main(["--config", offline_results[1], "--out", out, "--quiet"]) == 0
    one_line_refusal(capsys, main(["--config", offline_results[1], "--out", out, "--quiet"]), "already holds results")
    assert main(["--config", offline_results[1], "--out", out, "--quiet", "--force"]) == 0
    assert made_by(out)[0] == "pam_offline"


@pytest.mark.parametrize("extra", [["--force"], ["--resume"]])
def test_pam_experiment_refuses_an_offline_folder_before_any_node_starts(capsys, offline_results, extra):
    from pam_bringup.experiment import main
    out = offline_results[0]
    before = listing(out)
    code = main(["--config", offline_results[1], "--out", out, "--mode", "lockstep", *extra])
    one_line_refusal(capsys, code, "pam_experiment:", "holds the results of pam_offline (its marker")
    assert listing(out) == before


def test_pam_study_refuses_an_offline_folder(tmp_path, capsys, offline_results):
    from pam_study.cli import main
    study = tmp_path / "study.yaml"
    study.write_text(STUDY)
    before = listing(offline_results[0])
    code = main([str(study), "--out", offline_results[0], "--quiet"])
    one_line_refusal(capsys, code, "pam_study:", "holds the results of pam_offline")
    assert listing(offline_results[0]) == before


def test_pam_report_refuses_an_out_that_is_another_tools_folder_and_marks_its_own(tmp_path, capsys, offline_results):
    from pam_report.cli import main
    exp = experiment_folder(tmp_path / "exp")
    code = main([offline_results[0], "--out", exp, "--quiet"])
    one_line_refusal(capsys, code, "pam_report:", "holds the results of pam_experiment")
    assert not os.path.exists(os.path.join(exp, "index.html"))
    code = main([offline_results[0], "--out", offline_results[0], "--quiet"])      # the results folder itself
    one_line_refusal(capsys, code, "pam_report:", "holds the results of pam_offline")
    out = str(tmp_path / "report")
    assert main([offline_results[0], "--out", out, "--quiet", "--trials", "all"]) == 0
    assert made_by(out)[0] == "pam_report"


@pytest.mark.parametrize("module, prog", [("pam_bringup.bench", "pam_loop_bench"), ("pam_bringup.soak", "pam_soak"),
                                          ("pam_offline.bench_law", "pam_bench_law")])
def test_the_bench_and_soak_scripts_refuse_another_tools_folder_before_they_run(capsys, offline_results, module, prog):
    import importlib
    main = importlib.import_module(module).main
    before = listing(offline_results[0])
    one_line_refusal(capsys, main(["--out", offline_results[0]]), f"{prog}:", "holds the results of pam_offline")
    assert listing(offline_results[0]) == before


def test_pam_conformance_writes_no_rows_file_into_another_tools_folder(capsys, offline_results):
    from pam_conformance.cli import main
    rows = os.path.join(offline_results[0], "rows.json")
    one_line_refusal(capsys, main(["--json", rows]), "pam_conformance:", "--json", "holds the results of pam_offline")
    assert not os.path.exists(rows)
