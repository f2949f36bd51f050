"""Hostile or careless input, one test per case: it is refused in one line with exit
status 2 (no traceback), nothing learned is overwritten or mixed, nothing is written outside
its folder, no reader hangs, and the verdict tells the truth about diverged trials."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from pam_core import durable
from pam_core.ilc.weights_store import WeightsError, WeightStore, file_name
from pam_core.reference.trajectories import TrajectoryError, load_set
from pam_offline.cli import final_summary, main as offline_main

QUICK = "trials: 1\ntrial: {T: 1.0, t_delta: 0.5}\n"


def run_cli(args, timeout=120):
    """A command as the user runs it: (exit status, stderr)."""
    proc = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    return proc.returncode, proc.stderr


def assert_one_line_refusal(code, err, *needles):
    assert code == 2, err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip() and "[rcl]" not in ln]
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], lines[0]


def quick_config(tmp_path, text=""):
    path = tmp_path / "cfg.yaml"
    path.write_text(QUICK + text)
    return str(path)


# -- weights: never overwritten, never mixed --------------------------------------------------
def _memory(v):
    return {"eta": np.full((2, 5), float(v)), "varpi": np.arange(5.0) + v}


def test_fresh_start_on_a_folder_holding_weights_is_refused_and_archive_moves_them_aside(tmp_path):
    first = WeightStore(tmp_path)
    for k in range(3):
        first.save(k, "pid", {}, _memory(k))
    before = {p: open(p, "rb").read() for p in first.list()}
    store = WeightStore(tmp_path)
    with pytest.raises(WeightsError, match="holds 3 weights file.*would write over them"):
        store.start_fresh()
    with pytest.raises(WeightsError, match="earlier run"):
        store.save(0, "pid", {}, _memory(9))                 # no silent trial_000000 over the old one
    assert {p: open(p, "rb").read() for p in store.list()} == before
    archive = store.start_fresh(archive=True)
    assert os.path.basename(archive) == f"archive-{first.run}" and store.list() == []
    assert sorted(os.listdir(archive)) == [file_name(k) for k in range(3)]
    for path, data in before.items():                       # moved, byte for byte, never deleted
        assert open(os.path.join(archive, os.path.basename(path)), "rb").read() == data
    store.save(0, "pid", {}, _memory(9))
    rec = WeightStore(tmp_path).load_latest("pid", {}, {"eta": (2, 5), "varpi": (5,)})
    assert rec.k == 0 and rec.run == store.run != first.run and rec.memory["eta"][0, 0] == 9.0


def test_load_latest_never_resumes_across_runs(tmp_path):
    a, b = WeightStore(tmp_path / "a"), WeightStore(tmp_path / "b")
    for k in range(5):
        a.save(k, "pid", {}, _memory(k))
    b.save(0, "pid", {}, _memory(100))
    shutil.copy(b.list()[0], a.list()[0])                  # what the old fresh start did: trial 0 replaced
    with pytest.raises(WeightsError, match="weights of 2 runs.*would mix them"):
        WeightStore(tmp_path / "a").load_latest("pid", {}, {"eta": (2, 5), "varpi": (5,)})


def test_a_fifo_named_like_a_weights_file_is_refused_without_blocking(tmp_path):
    os.mkfifo(tmp_path / file_name(1))
    store = WeightStore(tmp_path)
    with pytest.raises(WeightsError, match="not a regular file"):
        store.load_latest("pid", {}, {})                   # returns at once (no writer ever opens it)


def _crafted(path, header_shape, entries=None):
    """A weights file whose array entry's .npy header claims ``header_shape``."""
    store = WeightStore(os.path.dirname(path))
    store.save(0, "pid", {}, {"eta": np.zeros(4)})
    with zipfile.ZipFile(path) as z:
        raw = {n: z.read(n) for n in z.namelist()}
    hdr = {"descr": "<f8", "fortran_order": False, "shape": header_shape}
    import io
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, hdr)
    raw["memory.eta.npy"] = buf.getvalue() + b"\0" * 32
    raw.update(entries or {})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for n, data in raw.items():
            z.writestr(n, data)


def test_a_header_claiming_a_huge_shape_is_refused_before_allocating(tmp_path):
    path = str(tmp_path / file_name(0))
    _crafted(path, (10 ** 6, 10 ** 6))
    with pytest.raises(WeightsError, match=r"array 'eta' is <f8\[1000000, 1000000\], the header says <f8\[4\]"):
        WeightStore(tmp_path).load(path)


def test_a_zip_bomb_of_2_gb_is_refused_from_its_directory_without_reading_it(tmp_path):
    path = str(tmp_path / file_name(0))
    store = WeightStore(tmp_path)
    store.save(0, "pid", {}, {"eta": np.zeros(4)})
    # deflate level 1: 2 GiB of zeros in about 9 MB, compressed in a quarter of level 6's time
    with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        with z.open("memory.bomb.npy", "w", force_zip64=True) as f:
            block = bytes(1 << 24)
            for _ in range(128):                          # 2 GiB of zeros
                f.write(block)
    assert os.path.getsize(path) < 10 << 20
    with pytest.raises(WeightsError, match="unpacks to 2147.* bytes, more than the budget"):
        store.load(path)


def test_unwritable_or_odd_weights_dirs_are_refused_at_start(tmp_path):
    (tmp_path / "a_file").write_text("x")
    for bad, why in ((tmp_path / "a_file", "not a directory"), ("/proc", "not writable")):
        with pytest.raises(WeightsError, match=why):
            WeightStore(bad)
    assert os.listdir(tmp_path) == ["a_file"]              # the probe leaves nothing behind
    WeightStore(tmp_path / "ok")
    assert os.listdir(tmp_path / "ok") == []


# -- the ILC node's start ---------------------------------------------------------------------
@pytest.mark.ros
@pytest.mark.parametrize("args, needles", [
    (["-p", "wieghts_dir:=/x"], ["unknown parameter 'wieghts_dir'", "did you mean 'weights_dir'"]),
    (["-p", "controller:=5"], ["controller"]),
    (["-p", "weights_dir:=/proc"], ["/proc", "not writable"]),
    (["-p", "weights_dir:=FILE"], ["not a directory"]),
    (["--params-file", "BADYAML"], ["Couldn't parse params file"]),
    (["--params-file", "UNKNOWN"], ["unknown parameter 'fresh_strat'", "did you mean 'fresh_start'"]),
    (["-p", "weights_dir:=WEIGHTS", "-p", "fresh_start:=true"], ["holds 1 weights file", "archive_weights"]),
    (["-p", "T:=100000.0", "-p", "barrier.rbf_m:=1000"], ["100000001 samples", "GiB, over the budget"]),
])
def test_ilc_node_refuses_bad_parameters_in_one_line_exit_2(tmp_path, args, needles):
    (tmp_path / "file").write_text("x")
    (tmp_path / "bad.yaml").write_text("ilc_node:\n  ros__parameters:\n    T: [1\n")
    (tmp_path / "unknown.yaml").write_text("ilc_node:\n  ros__parameters:\n    fresh_strat: true\n")
    WeightStore(tmp_path / "w").save(0, "barrier", {}, {})
    subst = {"weights_dir:=FILE": f"weights_dir:={tmp_path / 'file'}", "BADYAML": str(tmp_path / "bad.yaml"),
             "UNKNOWN": str(tmp_path / "unknown.yaml"), "weights_dir:=WEIGHTS": f"weights_dir:={tmp_path / 'w'}"}
    code, err = run_cli(["ilc_node", "--ros-args", *[subst.get(a, a) for a in args]], timeout=60)
    assert_one_line_refusal(code, err, *needles)
    assert os.listdir(tmp_path / "w") == [file_name(0)]    # nothing moved without archive_weights


@contextlib.contextmanager
def ilc_node_up(*params):
    """An ilc_node with ``params`` (``name:=value``), once it said "ilc up": (the process, the lines
    it printed until then); stopped by SIGINT on the way out."""
    proc = subprocess.Popen(["ilc_node", "--ros-args", *[a for p in params for a in ("-p", p)]],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "ilc up" in line:
                break
        yield proc, lines
    finally:
        proc.send_signal(2)
        proc.wait(timeout=30)
        proc.stdout.close()


@pytest.mark.ros
def test_ilc_node_takes_an_integer_for_a_float_parameter_and_archives_on_request(tmp_path):
    """rate_hz:=1000 (an integer) is the float 1000.0; with fresh_start and archive_weights the
    earlier run's file is moved aside, then the node comes up (stopped by SIGINT)."""
    WeightStore(tmp_path / "w").save(0, "barrier", {}, {})
    with ilc_node_up("rate_hz:=1000", f"weights_dir:={tmp_path / 'w'}", "fresh_start:=true",
                     "archive_weights:=true") as (_, lines):
        assert any("dt=0.001 s; fresh start (explicit)" in ln for ln in lines), lines
        assert any("earlier weights moved to" in ln for ln in lines), lines
    entries = os.listdir(tmp_path / "w")
    assert len(entries) == 1 and entries[0].startswith("archive-")
    assert os.listdir(tmp_path / "w" / entries[0]) == [file_name(0)]


@pytest.mark.ros
def test_a_second_ilc_node_on_the_weights_folder_of_a_running_one_exits_2_naming_the_holder(tmp_path):
    weights = f"weights_dir:={tmp_path / 'w'}"
    with ilc_node_up(weights) as (first, lines):
        code, err = run_cli(["ilc_node", "--ros-args", "-p", weights], timeout=60)
        assert first.poll() is None, lines             # the owner runs on
    assert_one_line_refusal(code, err, f"weights_dir='{tmp_path / 'w'}'",
                            f"in use by pid {first.pid} (ilc_node) on host {socket.gethostname()} since ")
    assert first.returncode == 0


# -- pam_offline: one line, exit 2, before any trial -------------------------------------------
@pytest.mark.parametrize("extra, config, needles", [
    (["--seed", "-1"], "", ["seed=-1", "[0,"]),
    (["--set", "c=[1,2"], "", ["--set", "not valid YAML"]),
    ([], "trial: {T: 7.0, rate_hz: 1.0e+9}\n", ["7000000001 samples", "GiB, over the budget"]),
    ([], "trial: {T: 1.0e+5}\ncontroller: {params: {rbf_m: 1000}}\n", ["1000 RBF centres", "757.0 GiB"]),
    ([], "disturbance: {a_rand: .inf}\n", ["disturbance.a_rand=inf", "finite"]),
    ([], "simulation: {substeps: 1.0e+9}\n", ["substeps=1000000000"]),
    ([], "trajectories: {trajectories: [{type: table, file: short.csv}]}\n", ["covers [0.0, 0.3] s"]),
    ([], "trajectories: {trajectories: [{type: table, file: missing_cell.csv}]}\n", ["line 4: 1 cells"]),
    (["--trajectories", "EMPTY"], "", ["empty"]),
])
def test_pam_offline_refuses_bad_input_in_one_line_before_trial_0(tmp_path, capsys, extra, config, needles):
    (tmp_path / "short.csv").write_text("t,x1d\n0,0\n0.1,0.1\n0.2,0.2\n0.3,0.1\n")
    (tmp_path / "missing_cell.csv").write_text("t,x1d\n0,0\n0.2,0.1\n0.4\n0.6,0.1\n0.8,0\n")
    (tmp_path / "empty.yaml").write_text("")
    cfg = quick_config(tmp_path, config.replace("trial: {T: 7.0", "trial: {t_delta: 1.0, T: 7.0")
                       .replace("trial: {T: 1.0e+5}", "trial: {T: 1.0e+5, t_delta: 1.0}"))
    extra = [str(tmp_path / "empty.yaml") if a == "EMPTY" else a for a in extra]
    out = tmp_path / "out"
    code = offline_main(["--config", cfg, "--out", str(out), "--quiet", *extra])
    err = capsys.readouterr().err
    assert_one_line_refusal(code, err, *needles)
    assert not out.exists()                                  # refused before anything ran or was written


def test_yaml_1_1_floats_are_read_as_floats(tmp_path, capsys):
    cfg = quick_config(tmp_path, "").replace("T: 1.0", "T: 1.0, rate_hz: 1e3")
    assert offline_main(["--config", cfg, "--quiet"]) == 0
    assert "1/1 trials completed" in capsys.readouterr().out


def test_compare_with_controller_params_runs_the_baselines_on_their_own_gains(tmp_path, capsys):
    cfg = quick_config(tmp_path, "controller: {name: barrier, params: {c: 6.0}}\n")
    out = tmp_path / "out"
    assert offline_main(["--config", cfg, "--out", str(out), "--quiet", "--compare"]) == 0
    assert sorted(json.load(open(out / "comparison.json"))) == ["barrier", "pd_ilc", "pid"]
    assert json.load(open(out / "summary.json"))["config"]["controller_params"] == {"c": 6.0}


def test_out_at_a_file_is_refused_and_an_unwritable_folder_stops_as_a_failed_write_before_trial_0(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    code = offline_main(["--config", quick_config(tmp_path), "--out", str(tmp_path / "f"), "--quiet"])
    cap = capsys.readouterr()
    assert_one_line_refusal(code, cap.err, "exists and is not a folder")
    assert "trial" not in cap.out
    code = offline_main(["--config", quick_config(tmp_path), "--out", "/proc/pam_out", "--quiet"])
    cap = capsys.readouterr()
    assert code == durable.EXIT_WRITE_FAILED and "Traceback" not in cap.err, cap.err
    assert cap.err.strip().splitlines() == [cap.err.strip()] and "cannot write /proc/pam_out: " in cap.err
    assert "trial" not in cap.out


def test_out_holding_results_is_refused_and_force_replaces_it_whole(tmp_path, capsys):
    cfg = quick_config(tmp_path, "trials: 2\n")                                      # the later key wins
    out = tmp_path / "out"
    assert offline_main(["--config", cfg, "--out", str(out), "--quiet"]) == 0
    assert sorted(os.listdir(out / "traces")) == ["trial_000.npz", "trial_001.npz"]
    code = offline_main(["--config", quick_config(tmp_path), "--out", str(out), "--quiet"])
    assert_one_line_refusal(code, capsys.readouterr().err, "already holds results", "--force")
    assert offline_main(["--config", quick_config(tmp_path), "--out", str(out), "--quiet", "--force"]) == 0
    assert os.listdir(out / "traces") == ["trial_000.npz"]   # no trace of the old run beside the new
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "thesis.tex").write_text("years")
    code = offline_main(["--config", quick_config(tmp_path), "--out", str(tmp_path / "home"), "--quiet", "--force"])
    assert_one_line_refusal(code, capsys.readouterr().err, "not a results folder")
    assert (tmp_path / "home" / "thesis.tex").read_text() == "years"


@pytest.mark.ros
def test_pam_experiment_refuses_an_out_holding_results_without_resume_or_force(tmp_path):
    out = tmp_path / "exp"
    WeightStore(out / "weights").save(0, "barrier", {}, {})
    code, err = run_cli(["pam_experiment", "--out", str(out), "--trials", "1", "--mode", "lockstep"])
    assert_one_line_refusal(code, err, "already holds results", "--force")
    assert os.listdir(out / "weights") == [file_name(0)]


@pytest.mark.ros
def test_pam_experiment_and_the_bench_refuse_a_negative_cpu_latency_request(tmp_path):
    code, err = run_cli(["pam_experiment", "--out", str(tmp_path / "exp"), "--cpu-latency-us", "-1"])
    assert_one_line_refusal(code, err, "--cpu-latency-us must be >= 0", "-1")
    assert not (tmp_path / "exp").exists()
    code, err = run_cli(["pam_loop_bench", "--cpu-latency-us", "-1", "--log", "-"])
    assert code == 2 and "--cpu-latency-us must be >= 0" in err


@pytest.mark.ros
def test_the_bench_refuses_a_baseline_tree_without_the_engine_target_or_that_is_no_checkout_and_rounds_below_one(tmp_path):
    code, err = run_cli(["pam_loop_bench", "--baseline-tree", str(tmp_path), "--log", "-"])
    assert code == 2 and "--baseline-tree needs --engine-target" in err
    code, err = run_cli(["pam_loop_bench", "--engine-target", "arm4.yaml", "--baseline-tree", str(tmp_path), "--log", "-"])
    assert code == 2 and f"--baseline-tree {tmp_path}: no scripts/setup.sh there" in err
    for rounds, extra in (("0", ["--engine-target", "arm4.yaml"]), ("2", [])):
        code, err = run_cli(["pam_loop_bench", "--rounds", rounds, *extra, "--log", "-"])
        assert code == 2 and f"--rounds {rounds}: at least 1, and more only with --engine-target" in err


@pytest.mark.ros
def test_pam_experiment_force_archives_the_weights_and_replaces_the_rest(tmp_path):
    out = tmp_path / "exp"
    old = WeightStore(out / "weights")
    old.save(0, "barrier", {}, {})
    (out / "stale.txt").write_text("old run")
    (out / "summary.json").write_text("{}")
    code, err = run_cli(["pam_experiment", "--out", str(out), "--config", quick_config(tmp_path), "--mode", "lockstep",
                         "--no-record", "--quiet", "--force"], timeout=240)
    assert code == 0, err
    assert not (out / "stale.txt").exists() and json.load(open(out / "summary.json"))["trials"]
    archive = out / "weights" / f"archive-{old.run}"
    assert os.listdir(archive) == [file_name(0)]          # the earlier run's learning, moved aside
    rec = WeightStore(out / "weights").load(file_name(0))
    assert rec.run != old.run and rec.controller == "barrier" and rec.memory


# -- verdicts ------------------------------------------------------------------------------------
def test_every_trial_diverged_is_never_a_constraint_held(tmp_path, capsys):
    cfg = quick_config(tmp_path, "simulation: {start_pose_rad: 1.0e+10}\ntrials: 2\n")    # the later key wins
    assert offline_main(["--config", cfg, "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "no trial completed (0/2 trials)" in out and "held in every trial: NO (2 diverged of 2 trials)" in out
    aborted = {"controller": "x", "trials": [{"k": 0, "status": "aborted", "constraint_ok": True, "J": 0.0,
                                              "max_e1": 0.1, "rms_e1": 0.1}]}
    assert final_summary(aborted)["constraint_held_every_trial"] is False


def test_an_empty_trajectories_file_is_refused(tmp_path):
    (tmp_path / "t.yaml").write_text("\n")
    with pytest.raises(TrajectoryError, match="empty"):
        load_set(str(tmp_path / "t.yaml"))


# -- pam_report ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("res") / "run"
    base = tmp_path_factory.mktemp("cfg")
    assert offline_main(["--config", quick_config(base), "--out", str(out), "--quiet"]) == 0
    return out


@pytest.mark.ros
def test_report_confines_figure_names_and_escapes_every_value(tmp_path, results):
    res = tmp_path / "res"
    shutil.copytree(results, res)
    s = json.load(open(res / "summary.json"))
    s["controller"], s["seed"] = "../../../x/pwned", "<script>alert(1)</script>"
    json.dump(s, open(res / "summary.json", "w"))
    code, err = run_cli([sys.executable, "-m", "pam_report.cli", str(res), "--trials", "0", "--quiet"], timeout=300)
    assert code == 0, err
    written = {os.path.relpath(os.path.join(d, f), tmp_path) for d, _, fs in os.walk(tmp_path) for f in fs}
    assert all(p.startswith("res" + os.sep) for p in written), written
    assert not (tmp_path.parent / "x").exists()
    page = open(res / "report" / "index.html").read()
    assert "<script>" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page


@pytest.mark.ros
@pytest.mark.parametrize("spoil, needle", [
    (lambda res: (res / "summary.json").write_text('{"controller": "b", "b_eps": 0.1, "t_delta": 1, "trials": 3}'),
     "trials must be a list"),
    (lambda res: (res / "summary.json").write_text('{"format": "something else"}'), "not a pam summary.json"),
    (lambda res: (res / "traces" / "trial_000.npz").write_bytes(b"PK\x03\x04 not a zip"), "not a readable trace"),
])
def test_report_refuses_another_schema_or_a_corrupt_trace_before_writing(tmp_path, results, spoil, needle):
    res = tmp_path / "res"
    shutil.copytree(results, res)
    spoil(res)
    code, err = run_cli([sys.executable, "-m", "pam_report.cli", str(res), "--trials", "all", "--quiet"],
                        timeout=300)
    assert_one_line_refusal(code, err, needle)
    assert not (res / "report").exists()
