"""pam_study runs a study into a tidy table and a report; killed with kill -9 and started again it
finishes without redoing finished chunks and gives the table of an uninterrupted run; a Dask
LocalCluster and a real scheduler with two worker processes give the same table; bad input is one
line and exit status 2 before anything runs."""
from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from pam_offline.runner import run_experiment
from pam_study.cli import main
from pam_study.run import run_study
from pam_study.spec import configure, load_study

STUDY = """
name: tiny
base: {trial: {T: 1.0, rate_hz: 1000.0, t_delta: 0.5, b_eps: 0.15}}
controllers: [barrier, pid]
trials: 3
seeds: {start: 4, count: 6}
grid:
  controller.c: [2.0, 5.0]
  disturbance.a_rand: [0.2, 0.4]
spread: {disturbance.a_sin: 0.3}
chunk: 2
"""


def write(tmp_path, text, name="study.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def reference_table(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    path = write(d, STUDY)
    out = str(d / "out")
    assert main([path, "--out", out, "--workers", "2", "--quiet"]) == 0
    with open(os.path.join(out, "results.csv")) as fh:
        return path, out, fh.read()


def test_local_study_writes_one_row_per_controller_point_seed_trial_and_a_report(reference_table):
    path, out, text = reference_table
    rows = list(csv.DictReader(text.splitlines()))
    assert len(rows) == 2 * 4 * 6 * 3
    assert {(r["controller"], r["point"], r["seed"], r["k"]) for r in rows} == {
        (c, str(p), str(s), str(k)) for c in ("barrier", "pid") for p in range(4) for s in range(4, 10) for k in range(3)}
    html = open(os.path.join(out, "index.html")).read()
    for fig in ("box_max_e1.png", "box_rms_e1.png", "constraint.png", "learning.png",
                "heat_barrier_max_e1_p95.png", "heat_pid_constraint_fraction.png"):
        assert fig in html and os.path.getsize(os.path.join(out, fig)) > 1000
    assert "Best points" in html and "Criterion" in html


def test_a_row_equals_pam_offline_on_that_seed_with_the_points_and_spread_values(reference_table):
    path, _, text = reference_table
    rows = [r for r in csv.DictReader(text.splitlines()) if r["controller"] == "barrier" and r["point"] == "3"
            and r["seed"] == "7"]
    study = load_study(path)
    values = {**study.points[3], "disturbance.a_sin": float(rows[0]["disturbance.a_sin"])}
    assert values["controller.c"] == 5.0 and values["disturbance.a_rand"] == 0.4
    assert values["disturbance.a_sin"] != 0.5                     # the spread moved it
    cfg = configure(study.base, "barrier", values)
    cfg.seed, cfg.trials = 7, 3
    exact, _, _ = run_experiment(cfg)
    for r, t in zip(rows, exact["trials"]):
        for m in ("x1_0", "J", "max_e1", "rms_e1", "max_u", "tv_u"):
            assert float(r[m]) == pytest.approx(t[m], rel=1e-9), m
        assert r["status"] == t["status"] and int(r["saturated"]) == t["saturated"]


@pytest.mark.ros
def test_study_killed_with_kill_9_resumes_without_redoing_chunks_and_gives_the_same_table(tmp_path, reference_table):
    _, _, want = reference_table
    path = write(tmp_path, STUDY)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pam_study.cli", path, "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    chunks = out / "chunks"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(chunks.glob("*.csv")) if chunks.exists() else []) < 3:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = {p.name: p.stat().st_mtime_ns for p in chunks.glob("*.csv")}
    assert 3 <= len(done) < 24, "the kill came before the end of the study"
    assert not (out / "results.csv").exists()
    assert main([path, "--out", str(out), "--workers", "2", "--quiet"]) == 0
    after = {p.name: p.stat().st_mtime_ns for p in chunks.glob("*.csv")}
    assert len(after) == 24
    assert all(after[name] == mtime for name, mtime in done.items())       # not redone
    assert not list(chunks.glob("*.tmp*"))
    assert (out / "results.csv").read_text() == want


@pytest.mark.ros
def test_dask_local_cluster_gives_the_same_table(tmp_path, reference_table):
    from distributed import Client, LocalCluster
    _, _, want = reference_table
    path = write(tmp_path, STUDY)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        table = run_study(load_study(path), str(tmp_path / "out"), client=client, quiet=True)
    assert open(table).read() == want


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.ros
def test_dask_scheduler_and_two_worker_processes_give_the_same_table(tmp_path, reference_table):
    from distributed import Client
    _, _, want = reference_table
    path = write(tmp_path, STUDY)
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = os.path.join(os.path.dirname(sys.executable), "dask")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", "127.0.0.1:0"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--nworkers", "1",
                                           "--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0",
                                           "--no-nanny"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 60
        while True:        # the scheduler comes up: wait until it answers, then for both workers
            try:
                with Client(address, timeout="2s") as client:
                    client.wait_for_workers(2, timeout=60)
                    assert len(client.scheduler_info()["workers"]) == 2
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        assert main([path, "--out", str(tmp_path / "out"), "--scheduler", address, "--quiet"]) == 0
        assert (tmp_path / "out" / "results.csv").read_text() == want
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.ros
@pytest.mark.parametrize("change, words", [
    (("  controller.c: [2.0, 5.0]", "  controller.nonsense: [2.0, 5.0]"), "unknown parameter 'controller.nonsense'"),
    (("  disturbance.a_rand: [0.2, 0.4]", "  disturbance.a_rand: []"), "empty range for 'disturbance.a_rand'"),
    (("chunk: 2", "chunk: 2\nbudget: {max_trials: 100}"), "exceeds budget max_trials = 100"),
    (("chunk: 2", "chunk: 2\nbudget: {max_hours: 0.00001}"), "over budget max_hours"),
    (("  controller.c: [2.0, 5.0]", "  controller.c: [2.0, -5.0]"), "point"),
    (("  disturbance.a_rand: [0.2, 0.4]", "  valves.v_max: [10.0, 25.0]"), "valves.v_max: renamed valve_v_max"),
    (("rate_hz: 1000.0", "dt: 0.001"), "trial.dt: renamed rate_hz (Hz)"),
])
def test_bad_study_is_one_line_and_exit_2_before_anything_runs(tmp_path, change, words):
    path = write(tmp_path, STUDY.replace(*change))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "pam_study.cli", path, "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and lines[0].startswith("pam_study: "), proc.stderr
    assert not out.exists()


@pytest.mark.ros
def test_unreachable_scheduler_is_one_line_and_exit_2_before_anything_runs(tmp_path):
    path = write(tmp_path, STUDY)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "pam_study.cli", path, "--out", str(out),
                           "--scheduler", f"tcp://127.0.0.1:{_free_port()}"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot reach the scheduler" in lines[0], proc.stderr
    assert not out.exists()


@pytest.mark.ros
def test_resuming_into_a_folder_of_another_study_is_refused(tmp_path, reference_table):
    _, out, _ = reference_table
    path = write(tmp_path, STUDY.replace("trials: 3", "trials: 2"))
    proc = subprocess.run([sys.executable, "-m", "pam_study.cli", path, "--out", out],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "another study" in proc.stderr
