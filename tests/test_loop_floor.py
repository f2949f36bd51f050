"""The floor of pam_loop_bench (two bare rclpy processes, the stack's messages, executor and QoS)
closes the loop on this host and reports consistent figures; CPU placement pins every thread of a
node process (what pam_experiment --placement relies on)."""
from __future__ import annotations

import os
import time

import pytest

from pam_bringup.floor import _figures, run_floor
from pam_bringup.processes import PLACEMENTS, NodeProcess, placement_cpus


def test_floor_loop_closes_and_its_figures_are_consistent(tmp_path):
    fig = run_floor(rate_hz=500.0, duration_s=2.0, priority=0, placement="one-core", log_dir=str(tmp_path))
    assert fig["samples"] == 1001
    assert 0.5 < fig["on_time"] <= 1.0, fig          # the loop closed (any host of this kind holds most periods)
    assert fig["missed"] == round(fig["samples"] * (1 - fig["on_time"]))
    assert 0.0 < fig["latency_p50_ms"] <= fig["latency_p99_ms"] < 2.0 / 500.0 * 1e3 * 10
    assert fig["cpu_s_per_sim_s"] > 0.0 and set(fig["cpu"]) == {"plant", "controller"}


def test_floor_figures_count_an_answer_after_the_next_tick_as_missed():
    ticks = [0, 1_000_000, 2_000_000, 3_000_000]
    answers = [300_000, 1_500_000, 0, 3_100_000]          # the third never came; the second is on time
    import numpy as np
    fig = _figures(np.array(ticks), np.array(answers), 1_000_000)
    assert fig["missed"] == 1 and fig["on_time"] == 0.75
    fig = _figures(np.array(ticks), np.array([1_200_000, 1_500_000, 2_100_000, 3_100_000]), 1_000_000)
    assert fig["missed"] == 1                          # answered after the next tick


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
