"""The floor of pam_loop_bench (two bare rclpy processes, the stack's messages, executor and QoS)
closes the loop on this host and reports consistent figures; CPU placement pins every thread of a
node process (what pam_experiment --placement relies on)."""
from __future__ import annotations

import os
import time

import pytest

from pam_bringup.floor import _figures, run_floor
from pam_bringup.processes import PLACEMENTS, NodeProcess, placement_cpus


@pytest.mark.ros
@pytest.mark.parametrize("codec", ["cdr", "message"])
def test_floor_loop_closes_and_its_figures_are_consistent_on_both_message_paths(tmp_path, codec):
    fig = run_floor(rate_hz=500.0, duration_s=2.0, priority=0, placement="one-core", log_dir=str(tmp_path), codec=codec)
    assert fig["samples"] == 1001
    # the loop closed (answers came back) and its figures agree; how many periods were on time and how
    # fast the answers came is the host's figure (pam_loop_bench measures it): printed, not asserted
    print(f"floor ({codec}): on time {fig['on_time']:.3f}, latency p50 {fig['latency_p50_ms']:.3f} ms, "
          f"p99 {fig['latency_p99_ms']:.3f} ms")
    assert 0.0 < fig["on_time"] <= 1.0, fig
    assert fig["missed"] == round(fig["samples"] * (1 - fig["on_time"]))
    assert 0.0 < fig["latency_p50_ms"] <= fig["latency_p99_ms"], fig
    assert fig["cpu_s_per_sim_s"] > 0.0 and set(fig["cpu"]) == {"plant", "controller"}


def test_floor_figures_count_an_answer_after_the_next_tick_as_missed():
    ticks = [0, 1_000_000, 2_000_000, 3_000_000]
    answers = [300_000, 1_500_000, 0, 3_100_000]          # the third never came; the second is on time
    import numpy as np
    fig = _figures(np.array(ticks), np.array(answers), 1_000_000)
    assert fig["missed"] == 1 and fig["on_time"] == 0.75
    fig = _figures(np.array(ticks), np.array([1_200_000, 1_500_000, 2_100_000, 3_100_000]), 1_000_000)
    assert fig["missed"] == 1                          # answered after the next tick


@pytest.mark.ros
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to tell the placements apart")
def test_placement_pins_the_process_and_the_threads_it_starts(tmp_path):
    cpus = placement_cpus("split")
    first, second = sorted(os.sched_getaffinity(0))[:2]
    assert cpus["plant_node"] == {first} and cpus["ilc_node"] == {first} and cpus["reference_node"] == {second}
    assert placement_cpus("spread")["plant_node"] is None
    assert set(PLACEMENTS) == {"one-core", "split", "spread"}
    # a real node process (the floor's controller): every thread it has, DDS's included, on `second`
    node = NodeProcess("pam_bringup", "pam_floor_controller", ["--ros-args"], cpus={second},
                       log_path=str(tmp_path / "node.log"))
    try:
        deadline = time.monotonic() + 30.0
        while len(os.listdir(f"/proc/{node.pid}/task")) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)          # rclpy and Fast DDS start their threads
        tasks = os.listdir(f"/proc/{node.pid}/task")
        assert len(tasks) >= 4, node.log_text()
        for tid in tasks:
            assert os.sched_getaffinity(int(tid)) == {second}
    finally:
        node.stop()


def test_bench_pools_the_floor_before_and_after_the_stack_by_periods():
    from pam_bringup.bench import compare_lines, pooled_floor
    before = {"samples": 1000, "missed": 2, "on_time": 0.998, "latency_p50_ms": 0.2, "latency_p99_ms": 0.6,
              "cpu_s_per_sim_s": 0.4}
    after = {"samples": 3000, "missed": 18, "on_time": 0.994, "latency_p50_ms": 0.4, "latency_p99_ms": 1.0,
             "cpu_s_per_sim_s": 0.6}
    floor = pooled_floor([before, after])
    assert floor["samples"] == 4000 and floor["missed"] == 20 and floor["on_time"] == pytest.approx(0.995)
    assert floor["cpu_s_per_sim_s"] == pytest.approx(0.5) and floor["latency_p99_ms"] == pytest.approx(0.8)
    stack = {"missed_fraction": 0.0075, "on_time": 0.9925, "on_time_worst_trial": 0.99, "trials": 3,
             "latency_p50_ms": 0.3, "latency_p99_ms_median": 0.9, "latency_p99_ms_worst": 1.1, "overruns": 9,
             "cpu_s_per_sim_s": 0.8, "cpu": {"plant_node": 0.4, "ilc_node": 0.4}}
    lines = compare_lines("1 kHz one-core", floor, stack, 1.5)
    assert "before / after the stack" in lines[0] and "99.800% / 99.400%" in lines[0]
    assert "misses 1.50x (target <= 1.5x: met), CPU 1.60x (target <= 1.5x: NOT met)" in lines[2]


def test_bench_holds_the_chosen_trials_against_pam_offline():
    from pam_bringup.bench import against_offline, compare_trials, config
    from pam_offline.runner import run_experiment
    assert compare_trials("", 40) == [9, 19, 29, 39] and compare_trials("", 30) == [9, 19, 29]
    assert compare_trials("", 5) == [4] and compare_trials("29,39,2", 30) == [2, 29]
    cfg = config(trials=2, T=2.0, rate=1000.0, controller="barrier")
    offline, _, _ = run_experiment(cfg)
    same = against_offline("t", cfg, offline, [0, 1], 0.10)[0]
    assert "worst difference 0.00% (target <= 10%: met)" in same
    worse = {"trials": [dict(t) for t in offline["trials"]]}
    worse["trials"][1]["max_e1"] *= 1.2
    line = against_offline("t", cfg, worse, [1], 0.10)[0]
    assert "worst difference 20.00% (target <= 10%: NOT met)" in line and "trial 1 " in line


def test_bench_reports_the_hosts_steal_beside_floor_and_stack():
    from pam_bringup.bench import compare_lines, timed_steal
    result, share = timed_steal(lambda: sum(range(200000)))
    assert result == sum(range(200000)) and (0.0 <= share <= 1.0 or share != share)   # nan: no tick passed
    runs = [{"samples": 1000, "missed": 2, "on_time": 0.998, "latency_p50_ms": 0.2, "latency_p99_ms": 0.6,
             "cpu_s_per_sim_s": 0.4, "steal": 0.001}] * 2
    floor = {"runs": runs, "samples": 2000, "missed": 4, "on_time": 0.998, "latency_p50_ms": 0.2,
             "latency_p99_ms": 0.6, "cpu_s_per_sim_s": 0.4}
    stack = {"missed_fraction": 0.003, "on_time": 0.997, "on_time_worst_trial": 0.99, "trials": 3,
             "latency_p50_ms": 0.3, "latency_p99_ms_median": 0.9, "latency_p99_ms_worst": 1.1, "overruns": 9,
             "cpu_s_per_sim_s": 0.5, "cpu": {"plant_node": 0.3, "ilc_node": 0.2}, "steal": 0.0125}
    assert compare_lines("1 kHz one-core", floor, stack, 1.5)[-1].endswith("floor 0.10% / 0.10%, stack 1.25%")


@pytest.mark.ros
def test_bench_cpu_hogs_burn_cpu_at_normal_priority_one_on_each_cpu_and_are_stopped():
    import os
    import time

    from pam_bringup.bench import start_cpu_hogs, stop_cpu_hogs
    cpus = sorted(os.sched_getaffinity(0))
    hogs = start_cpu_hogs(2)
    try:
        time.sleep(0.5)
        # "a hog on both cores": pinned round robin (unpinned, the kernel may put both on one)
        assert [os.sched_getaffinity(h.pid) for h in hogs] == [{cpus[i % len(cpus)]} for i in range(2)]
        for h in hogs:
            assert h.poll() is None and os.sched_getscheduler(h.pid) == os.SCHED_OTHER
            assert os.getpriority(os.PRIO_PROCESS, h.pid) == os.getpriority(os.PRIO_PROCESS, 0)   # not niced
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:          # each one busy: user time accumulates
            ticks = [int(open(f"/proc/{h.pid}/stat").read().rsplit(")", 1)[1].split()[11]) for h in hogs]
            if min(ticks) >= 10:
                break
            time.sleep(0.1)
        assert min(ticks) >= 10, ticks
    finally:
        stop_cpu_hogs(hogs)
    assert all(h.poll() is not None for h in hogs)


def test_cpu_latency_request_writes_the_microseconds_and_is_dropped_when_closed(tmp_path):
    import struct

    from pam_bringup.processes import CpuLatencyRequest
    device = tmp_path / "cpu_dma_latency"          # the kernel's file takes one native int32
    device.write_bytes(b"")
    with CpuLatencyRequest(0, device=str(device)) as req:
        assert req.granted and "0 us" in req.note and req.fd is not None
    assert not req.granted and req.fd is None
    assert struct.unpack("i", device.read_bytes()) == (0,)
    refused = CpuLatencyRequest(5, device=str(tmp_path / "absent" / "cpu_dma_latency"))
    assert not refused.granted and "not granted" in refused.note
    assert not CpuLatencyRequest(None).granted
    with pytest.raises(ValueError):
        CpuLatencyRequest(-1)


def test_the_engine_targets_are_read_against_this_trees_one_joint_and_against_the_baseline_trees():
    from pam_bringup.bench import baseline_cpu, target_line, target_values
    pooled = {"on_time": 0.998}                      # the floor missed 0.2 % of its periods
    runs = {"1 joint exact": {"cpu_s_per_sim_s": 0.40}, "1 joint compiled": {"cpu_s_per_sim_s": 0.38},
            "4 joints compiled": {"cpu_s_per_sim_s": 0.50, "missed_fraction": 0.004}}
    values = target_values(runs, 4, pooled)
    assert values["arm misses / floor"] == (pytest.approx(2.0), "<= 1.5", False)
    line = target_line(values, 4)
    assert ("4 joints compiled / 1 joint exact loop CPU 1.25x (target <= 1.3x: met), its misses / the floor's "
            "2.00x (target <= 1.5x: NOT met); 1 joint compiled / exact loop CPU 0.95x (target < 1: met)") in line
    assert "baseline" not in line and line.startswith("[engines] target:")
    runs.update({"1 joint baseline before": {"cpu_s_per_sim_s": 0.36}, "1 joint baseline after": {"cpu_s_per_sim_s": 0.44}})
    values = target_values(runs, 4, pooled)
    assert baseline_cpu(runs) == pytest.approx(0.40) and values["1 joint exact / baseline"][2] is False
    line = target_line(values, 4, " round 2", baseline_cpu(runs))
    assert line.startswith("[engines round 2] target:")
    assert line.endswith("against the baseline tree's one joint (0.400, the mean of its two runs): 4 joints compiled "
                         "1.25x (target <= 1.3x: met), 1 joint exact 1.00x and compiled 0.95x (target < 1: NOT met, met)")


@pytest.mark.ros
def test_a_baseline_tree_runs_without_this_trees_paths_and_a_broken_one_is_refused_naming_its_step(tmp_path):
    import sys

    from pam_bringup.baseline import BaselineFailed, check_tree, command, run_baseline, tree_env
    with pytest.raises(ValueError, match="no scripts/setup.sh there"):
        check_tree(str(tmp_path))
    env = tree_env({"PATH": os.pathsep.join([os.path.dirname(sys.executable), "/usr/bin"]), "PYTHONPATH": "/x",
                    "AMENT_PREFIX_PATH": "/y", "ROS_DOMAIN_ID": "7", "HOME": "/h", "LD_LIBRARY_PATH": "/v/libs",
                    "_ROS_WHEELS_BOOTSTRAP_COMPLETE": "1"})
    assert env == {"PATH": "/usr/bin", "HOME": "/h"}
    assert command(3, 50, "one-core", "/o", "barrier", 0) == [
        "pam_experiment", "--mode", "realtime", "--trials", "3", "--controller", "barrier", "--rt-priority", "50",
        "--placement", "one-core", "--no-record", "--out", "/o", "--quiet", "--cpu-latency-us", "0"]
    (tmp_path / "scripts").mkdir()
    (tmp_path / "scripts" / "setup.sh").write_text('echo "[setup] colcon build failed: see colcon-build.log"\nreturn 1\n')
    tree = check_tree(str(tmp_path))
    with pytest.raises(BaselineFailed, match=r"ended with exit status 1: \[setup\] colcon build failed"):
        run_baseline(tree, 1, 0, "one-core", str(tmp_path / "out"))
