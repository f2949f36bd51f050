"""Every write of the tools can fail without losing what was written before: a failed write (an
injected ``OSError`` through pam_core.durable, or a real full tmpfs) stops each command with one
line naming the file and exit status 4, and every file left on disk is whole: no temporary file, no
empty file, a summary.json that holds exactly the trials written before the failure."""
from __future__ import annotations

import csv
import errno
import json
import os
import shutil
import subprocess
import uuid

import pytest

from pam_core import durable
from pam_offline.runner import add_trial, load_trace

SHORT = "trial: {rate_hz: 1000.0, T: 1.0, t_delta: 0.5, b_eps: 0.15}\n"


def short_config(tmp_path) -> str:
    path = tmp_path / "short.yaml"
    path.write_text(SHORT)
    return str(path)


def leftovers(root) -> list[str]:
    """Temporary files of the write layer and empty files anywhere under ``root``."""
    bad = []
    for folder, _, files in os.walk(root):
        for name in files:
            path = os.path.join(folder, name)
            if ".tmp" in name or os.path.getsize(path) == 0:
                bad.append(path)
    return bad


def stopped_lines(text: str, tool: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(f"[{tool}] stopped: ")]


# -- pam_offline ---------------------------------------------------------------------------------
@pytest.mark.parametrize("engine", ["exact", "kernel"])
def test_pam_offline_stops_at_a_trace_it_cannot_write_with_exit_4_and_the_summary_of_the_trials_before(
        tmp_path, capsys, engine):
    from pam_offline.cli import main

    out = tmp_path / "out"
    with durable.inject("*/traces/trial_002.npz"):
        code = main(["--config", short_config(tmp_path), "--trials", "4", "--out", str(out), "--quiet",
                     "--engine", engine])
    err = capsys.readouterr().err
    assert code == durable.EXIT_WRITE_FAILED == 4
    trace = out / "traces" / "trial_002.npz"
    assert stopped_lines(err, "pam_offline") == [f"[pam_offline] stopped: cannot write {trace}: No space left on device"]
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert [t["k"] for t in summary["trials"]] == [0, 1]
    assert summary["stopped_early"] == f"WriteFailed: cannot write {trace}: No space left on device"
    assert sorted(os.listdir(out / "traces")) == ["trial_000.npz", "trial_001.npz"]
    for k in (0, 1):
        assert len(load_trace(str(out / "traces" / f"trial_{k:03d}.npz"))["t"]) == 1001
    assert leftovers(out) == []


def test_pam_offline_whose_summary_cannot_be_written_exits_4_and_leaves_no_half_summary(tmp_path, capsys):
    from pam_offline.cli import main

    out = tmp_path / "out"
    with durable.inject("*/summary.json", errno.EIO):
        code = main(["--config", short_config(tmp_path), "--trials", "2", "--out", str(out), "--quiet"])
    assert code == 4
    assert stopped_lines(capsys.readouterr().err, "pam_offline") == [
        f"[pam_offline] stopped: cannot write {out / 'summary.json'}: Input/output error"]
    assert not (out / "summary.json").exists()
    assert sorted(os.listdir(out / "traces")) == ["trial_000.npz", "trial_001.npz"]
    assert leftovers(out) == []


def test_csv_traces_go_through_the_write_layer_too(tmp_path, capsys):
    from pam_offline.cli import main

    out = tmp_path / "out"
    with durable.inject("*/traces/trial_001.csv"):
        assert main(["--config", short_config(tmp_path), "--trials", "3", "--out", str(out), "--quiet",
                     "--trace-format", "csv"]) == 4
    assert os.listdir(out / "traces") == ["trial_000.csv"]
    assert len(load_trace(str(out / "traces" / "trial_000.csv"))["t"]) == 1001
    assert leftovers(out) == []


def test_add_trial_keeps_the_summary_and_the_file_of_the_trials_before_when_its_write_fails(tmp_path):
    summary = {"controller": "barrier", "trials": [{"k": 0}]}
    add_trial(str(tmp_path), summary, {"k": 1})
    with durable.inject("*/summary.json"), pytest.raises(durable.WriteFailed):
        add_trial(str(tmp_path), summary, {"k": 2})
    assert [t["k"] for t in summary["trials"]] == [0, 1]
    assert [t["k"] for t in json.loads((tmp_path / "summary.json").read_text())["trials"]] == [0, 1]
    assert leftovers(tmp_path) == []


def test_an_interrupt_inside_a_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "summary.json"
    durable.write_atomic(str(path), "old")

    def interrupted(fh):          # pam_experiment's SIGINT handler raises between two writes
        fh.write(b"half")
        raise KeyboardInterrupt("SIGINT")
    with pytest.raises(KeyboardInterrupt):
        durable.write_atomic(str(path), interrupted)
    assert os.listdir(tmp_path) == ["summary.json"] and path.read_text() == "old"


# -- pam_experiment's files, without processes ----------------------------------------------------
def test_a_params_file_that_cannot_be_written_leaves_the_old_one_whole(tmp_path):
    from pam_bringup.experiment import write_params_file

    path = str(tmp_path / "node_params.yaml")
    write_params_file(path, {"plant_node": {"mode": "lockstep"}}, sim_time=True)
    before = open(path).read()
    with durable.inject("*/node_params.yaml"), pytest.raises(durable.WriteFailed, match="cannot write .*node_params"):
        write_params_file(path, {"plant_node": {"mode": "realtime"}}, sim_time=True)
    assert open(path).read() == before
    assert leftovers(tmp_path) == []


def test_the_last_summary_failing_is_raised_unless_the_run_is_already_stopping(tmp_path):
    from pam_bringup.experiment import write_last_summary

    with durable.inject("*/summary.json"):
        with pytest.raises(durable.WriteFailed):
            write_last_summary(str(tmp_path), {"trials": []})
        write_last_summary(str(tmp_path), {"trials": [], "stopped_early": "WriteFailed: cannot write x: y"})
    assert os.listdir(tmp_path) == []


def test_a_node_log_that_cannot_be_created_stops_the_start_before_any_process(tmp_path):
    from pam_bringup.processes import NodeProcess

    log = tmp_path / "logs" / "pam_record.log"
    log.parent.mkdir()
    with durable.inject("*/logs/pam_record.log"), pytest.raises(durable.WriteFailed) as failed:
        NodeProcess("pam_report", "pam_record", log_path=str(log))
    assert failed.value.path == str(log) and failed.value.errno == errno.ENOSPC
    assert not log.exists()


@pytest.mark.ros        # (starts one process: pam_offline, no ROS)
def test_a_process_that_stopped_on_a_write_is_read_back_as_that_write_failure(tmp_path):
    from pam_bringup.processes import NodeProcess

    out = tmp_path / "out"
    env = {**os.environ, durable.FAULTS_ENV: "*/traces/trial_001.npz=EROFS"}
    proc = NodeProcess("pam_offline", "pam_offline", ["--config", short_config(tmp_path), "--trials", "3",
                                                      "--out", str(out), "--quiet"],
                       env=env, log_path=str(tmp_path / "offline.log"))
    try:
        proc.proc.wait(timeout=120)
    finally:
        proc.stop()
    failure = proc.write_failure()
    assert proc.proc.returncode == 4
    assert (failure.path, failure.errno) == (str(out / "traces" / "trial_001.npz"), errno.EROFS)
    assert str(failure) == f"cannot write {out / 'traces' / 'trial_001.npz'}: Read-only file system"


def test_the_results_log_entry_is_appended_in_one_write_or_not_at_all(tmp_path):
    from pam_bringup.results_log import append

    path = str(tmp_path / "results-log.md")
    append("first", ["a"], path=path)
    before = open(path).read()
    with durable.inject("*/results-log.md"), pytest.raises(durable.WriteFailed):
        append("second", ["b"], path=path)
    assert open(path).read() == before
    append("third", ["c"], path=path)
    assert open(path).read().startswith(before) and "third" in open(path).read()


# -- the bag -------------------------------------------------------------------------------------
def test_a_bag_message_that_cannot_be_written_names_the_mcap_and_the_bag_keeps_the_ones_before(tmp_path):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from pam_report.bag import BagWriter, bag_info

    bag = BagWriter(str(tmp_path / "bag"))
    bag.add_topic("/x", "std_msgs/msg/String")
    data = serialize_message(String(data="m"))
    with durable.inject("*/bag/bag.mcap", nth=4):
        for i in range(3):
            bag.write("/x", 1000 + i, data)
        with pytest.raises(durable.WriteFailed) as failed:
            bag.write("/x", 1003, data)
    assert failed.value.path == str(tmp_path / "bag" / "bag.mcap")
    bag.close()
    assert bag_info(str(tmp_path / "bag"))["topics"]["/x"]["count"] == 3


def test_a_bag_whose_metadata_cannot_be_written_says_so_at_close(tmp_path):
    from pam_report.bag import BagWriter

    bag = BagWriter(str(tmp_path / "bag"))
    with durable.inject("*/bag/metadata.yaml"), pytest.raises(durable.WriteFailed, match="metadata.yaml"):
        bag.close()


# -- pam_study -----------------------------------------------------------------------------------
STUDY = """
name: tiny
base: {trial: {T: 1.0, rate_hz: 1000.0, t_delta: 0.5, b_eps: 0.15}}
controllers: [pid]
trials: 2
seeds: {start: 1, count: 4}
chunk: 1
"""


def test_pam_study_stops_at_a_chunk_it_cannot_write_and_a_rerun_resumes_to_the_same_table(tmp_path, capsys):
    from pam_study.cli import main

    study = tmp_path / "study.yaml"
    study.write_text(STUDY)
    out, clean = tmp_path / "out", tmp_path / "clean"
    with durable.inject("*/chunks/*.csv", nth=3):
        assert main([str(study), "--out", str(out), "--workers", "1", "--quiet"]) == 4
    err = capsys.readouterr().err
    third = out / "chunks" / "pid_p0000_s00002.csv"
    assert stopped_lines(err, "pam_study") == [f"[pam_study] stopped: cannot write {third}: No space left on device"]
    assert sorted(os.listdir(out / "chunks")) == ["pid_p0000_s00000.csv", "pid_p0000_s00001.csv"]
    assert not (out / "results.csv").exists()
    assert leftovers(out) == []
    assert main([str(study), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert main([str(study), "--out", str(clean), "--workers", "1", "--quiet"]) == 0
    assert (out / "results.csv").read_text() == (clean / "results.csv").read_text()
    assert len(list(csv.DictReader((out / "results.csv").open()))) == 4 * 2


@pytest.mark.parametrize("name", ["learning.png", "aggregate.json", "index.html", "results.csv"])
def test_pam_study_report_files_that_cannot_be_written_exit_4_leaving_no_half_file(tmp_path, capsys, name):
    from pam_study.cli import main

    study = tmp_path / "study.yaml"
    study.write_text(STUDY)
    out = tmp_path / "out"
    with durable.inject(f"*/out/{name}"):
        assert main([str(study), "--out", str(out), "--workers", "1", "--quiet"]) == 4
    assert stopped_lines(capsys.readouterr().err, "pam_study") == [
        f"[pam_study] stopped: cannot write {out / name}: No space left on device"]
    assert not (out / name).exists()
    assert leftovers(out) == []


# -- pam_report ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def offline_results(tmp_path_factory):
    from pam_offline.cli import main

    root = tmp_path_factory.mktemp("results")
    (root / "short.yaml").write_text(SHORT)
    assert main(["--config", str(root / "short.yaml"), "--trials", "2", "--out", str(root / "run"), "--quiet"]) == 0
    return root / "run"


@pytest.mark.parametrize("target", ["*/report/*.png#3", "*/report/index.html"])
def test_pam_report_stops_at_a_file_it_cannot_write_with_exit_4_and_no_half_file(offline_results, tmp_path,
                                                                                   capsys, target):
    from pam_report.cli import main

    glob, _, nth = target.partition("#")
    out = tmp_path / "report"
    with durable.inject(glob, nth=int(nth) if nth else None):
        assert main([str(offline_results), "--trials", "last1", "--out", str(out), "--quiet"]) == 4
    lines = stopped_lines(capsys.readouterr().err, "pam_report")
    assert len(lines) == 1 and lines[0].endswith(": No space left on device")
    failed = lines[0].split("cannot write ", 1)[1].rsplit(": ", 1)[0]
    assert os.path.dirname(failed) == os.path.realpath(out) and not os.path.exists(failed)
    assert not (out / "index.html").exists()
    assert leftovers(out) == []
    for png in (p for p in os.listdir(out) if p.endswith(".png")):
        assert (out / png).read_bytes().startswith(b"\x89PNG")


# -- pam_experiment over its processes -----------------------------------------------------------
def run_experiment_command(tmp_path, out, faults: str, *extra, trials: int = 3) -> subprocess.CompletedProcess:
    from pam_bringup.processes import executable

    env = {**os.environ, durable.FAULTS_ENV: faults}
    return subprocess.run([executable("pam_bringup", "pam_experiment"), "--trials", str(trials), "--mode", "lockstep",
                           "--T", "1.5", "--out", str(out), *extra], env=env, capture_output=True, text=True,
                          timeout=300, stdin=subprocess.DEVNULL)


@pytest.mark.ros
def test_pam_experiment_whose_third_summary_write_fails_stops_every_node_and_keeps_the_two_trials_before(
        tmp_path, ros_domain_id):
    from pam_bringup.processes import leftover_nodes

    out = tmp_path / "run"
    done = run_experiment_command(tmp_path, out, "*/run/summary.json#3", "--no-record")
    assert done.returncode == 4, done.stdout + done.stderr
    assert done.stderr.splitlines() == [
        f"[pam_experiment] stopped: cannot write {out / 'summary.json'}: No space left on device"]
    summary = json.loads((out / "summary.json").read_text())
    assert [t["k"] for t in summary["trials"]] == [0, 1]
    assert summary["stopped_early"].startswith("WriteFailed: cannot write ")
    assert summary["processes"] == {n: {"exit": 0, "stopped_by": "SIGINT"}
                                    for n in ("plant_node", "reference_node", "ilc_node")}
    assert sorted(os.listdir(out / "traces")) == [f"trial_{k:03d}.npz" for k in range(3)]
    assert leftovers(out) == []
    assert "stopping: valves at the preload voltage" in (out / "logs" / "plant_node.log").read_text()
    assert leftover_nodes(ros_domain_id) == []


@pytest.mark.ros
def test_pam_experiment_stops_when_its_recorder_cannot_write_the_bag(tmp_path, ros_domain_id):
    from pam_bringup.processes import leftover_nodes

    out = tmp_path / "run"
    done = run_experiment_command(tmp_path, out, "*/run/bag/bag.mcap#40", trials=30)
    assert done.returncode == 4, done.stdout + done.stderr
    mcap = out / "bag" / "bag.mcap"
    assert done.stderr.splitlines() == [f"[pam_experiment] stopped: cannot write {mcap}: No space left on device"]
    assert f"[pam_record] stopped: cannot write {mcap}" in (out / "logs" / "pam_record.log").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["trials"]) < 30 and summary["stopped_early"].startswith("WriteFailed: cannot write ")
    assert summary["processes"]["pam_record"]["exit"] == 4
    assert all(summary["processes"][n] == {"exit": 0, "stopped_by": "SIGINT"}
               for n in ("plant_node", "reference_node", "ilc_node"))
    assert leftovers(out) == []
    assert leftover_nodes(ros_domain_id) == []


# -- pam_conformance --json -----------------------------------------------------------------------
@pytest.mark.ros
def test_pam_conformance_whose_json_cannot_be_written_prints_the_table_then_exits_4(tmp_path, ros_domain_id):
    from pam_bringup.processes import NodeProcess, ros_args, stop_all

    report = tmp_path / "conformance.json"
    procs = [NodeProcess("pam_plant", "plant_node", ros_args(), env=dict(os.environ),
                         log_path=str(tmp_path / "plant_node.log"))]
    try:
        check = NodeProcess("pam_conformance", "pam_conformance", ["--json", str(report), "--duration", "1"],
                            env={**os.environ, durable.FAULTS_ENV: "*/conformance.json=EIO"},
                            log_path=str(tmp_path / "conformance.log"))
        procs.append(check)
        code = check.proc.wait(timeout=120)
    finally:
        stop_all(procs)
    text = check.log_text()
    assert code == 4, text
    assert "pam_conformance: " in text                         # the table and its verdict came first
    assert stopped_lines(text, "pam_conformance") == [
        f"[pam_conformance] stopped: cannot write {report}: Input/output error"]
    assert not report.exists()
    assert leftovers(tmp_path) == []


# -- a real full filesystem ----------------------------------------------------------------------
@pytest.fixture
def small_tmpfs(tmp_path):
    """``small_tmpfs(size)``: a tmpfs of ``size`` (mount's syntax, e.g. ``1m``) mounted in tmp_path
    (root only; skipped where mount is refused); unmounted at teardown."""
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("a tmpfs needs root (mount -t tmpfs)")
    mounted = []

    def mount(size: str):
        mnt = tmp_path / f"small_{len(mounted)}"
        mnt.mkdir()
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", f"pam_write_{uuid.uuid4().hex[:8]}",
                               str(mnt)], capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"mount -t tmpfs refused here: {done.stderr.strip()[:200]}")
        mounted.append(mnt)
        return mnt
    yield mount
    for mnt in mounted:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.ros        # (starts one process: pam_offline, no ROS)
def test_pam_offline_on_a_tmpfs_that_fills_exits_4_and_leaves_only_whole_files(tmp_path, small_tmpfs):
    from pam_bringup.processes import executable

    out = small_tmpfs("1m") / "out"
    # 1 s trials: about 115 kB of trace each, so the 1 MiB filesystem fills within the 20 trials
    done = subprocess.run([executable("pam_offline", "pam_offline"), "--config", short_config(tmp_path),
                           "--trials", "20", "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 4, done.stdout + done.stderr
    lines = stopped_lines(done.stderr, "pam_offline")
    assert len(lines) == 1 and lines[0].endswith(": No space left on device") and "Traceback" not in done.stderr
    assert leftovers(out) == []
    traces = sorted(os.listdir(out / "traces"))
    assert 1 <= len(traces) < 20
    for name in traces:
        assert len(load_trace(str(out / "traces" / name))["t"]) == 1001
    if (out / "summary.json").exists():     # it may not fit either: then it is absent, never half
        summary = json.loads((out / "summary.json").read_text())
        assert [t["k"] for t in summary["trials"]] == list(range(len(traces)))
        assert summary["stopped_early"].startswith("WriteFailed: cannot write ")


@pytest.mark.ros
def test_pam_experiment_on_a_tmpfs_that_fills_exits_4_with_whole_files_and_the_trials_before(
        tmp_path, small_tmpfs, ros_domain_id):
    from pam_bringup.processes import leftover_nodes

    # per 1.5 s trial: a trace of 42 pages (171 kB) after the ILC's weights of 21 pages (86 kB); at
    # 948 kB (237 pages) the 4th trace is the first write that does not fit, 21 pages from either edge
    out = small_tmpfs("948k") / "run"
    done = run_experiment_command(tmp_path, out, "", "--no-record", trials=8)
    assert done.returncode == 4, done.stdout + done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"[pam_experiment] stopped: cannot write {out}/"), lines
    assert lines[0].endswith(": No space left on device")
    assert leftovers(out) == []
    traces = sorted(os.listdir(out / "traces"))
    for name in traces:
        assert len(load_trace(str(out / "traces" / name))["t"]) == 1501
    summary = json.loads((out / "summary.json").read_text())
    assert [t["k"] for t in summary["trials"]] == list(range(len(traces))) and 1 <= len(traces) < 8
    assert summary["stopped_early"].startswith("WriteFailed: cannot write ")
    assert all(p == {"exit": 0, "stopped_by": "SIGINT"} for p in summary["processes"].values())
    assert leftover_nodes(ros_domain_id) == []
