"""A realtime trial (wall clock, 1 kHz, three processes) lands close to the offline trial with the
same seed, and its summary entry carries the loop figures the plant measured.  Closeness, not
equality: late or lost samples are part of realtime (thresholds are loose because the test
machine is shared; the benchmark script reports the real figures)."""
from __future__ import annotations

import json
import os
import struct

import pytest

from pam_bringup.experiment import node_parameters, run
from pam_bringup.processes import leftover_nodes
from pam_contract import records
from pam_core import strict_json
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config
from pam_offline.runner import run_experiment

pytestmark = pytest.mark.ros


def config():
    cfg = load_config(None, controller="barrier", trials=1, seed=5)
    cfg.spec = TrialSpec(T=3.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    return cfg


def _cpu_latency_target():
    """The kernel's CPU wake-up latency target now (reading /dev/cpu_dma_latency), None if unreadable."""
    try:
        with open("/dev/cpu_dma_latency", "rb") as fh:
            return struct.unpack("i", fh.read(4))[0]
    except OSError:
        return None


def test_realtime_trial_is_close_to_offline_and_reports_its_loop(tmp_path):
    # as the main job runs it: SCHED_FIFO for plant and ILC, idle CPUs polling (where permitted)
    before = _cpu_latency_target()
    summary = run(config(), "realtime", str(tmp_path), quiet=True, priority=50, cpu_latency_us=0)
    granted = summary["cpu_latency"].startswith("0 us (held on")
    assert granted or "not granted" in summary["cpu_latency"], summary["cpu_latency"]
    assert _cpu_latency_target() == before            # the request ended with the run
    offline, _, _ = run_experiment(config())
    node, off = summary["trials"][0], offline["trials"][0]
    assert node["status"] == "ok", node          # e.g. a barrier-margin abort after a long stall
    assert node["x1_0"] == pytest.approx(off["x1_0"], abs=1e-12)       # same reset draw
    assert node["constraint_ok"]
    assert node["J"] == pytest.approx(off["J"], rel=0.15)
    assert node["max_e1"] == pytest.approx(off["max_e1"], rel=0.25, abs=2e-3)
    assert node["rms_e1"] == pytest.approx(off["rms_e1"], rel=0.25, abs=1e-3)
    loop = node["loop"]
    assert loop["samples"] == config().spec.samples
    # how many periods were on time is the host's figure (pam_loop_bench sets it against the floor of
    # the same host); the trial's closeness to offline above is what the loop must give on any host
    assert 0.0 < loop["on_time"] <= 1.0
    assert 0.0 < loop["latency_p50_ms"] <= loop["latency_p99_ms"]
    assert loop["overruns"] >= 0
    with open(os.path.join(tmp_path, "summary.json")) as fh:
        entry = json.load(fh)["trials"][0]
    assert entry["loop"] == loop
    msg = records.summary_msg(entry)           # the file entry is one typed message, field for field
    assert msg.plant_loop_due and msg.plant_loop[0].on_time == loop["on_time"]
    assert strict_json.dumps(records.summary_from(msg)) == strict_json.dumps(entry)
    assert summary["mode"] == "realtime"
    # the plant side one above the controller, as the kernel granted it (where SCHED_FIFO is permitted)
    if summary["scheduling"]["ilc_node"] != "normal":
        assert summary["scheduling"] == {"plant_node": "SCHED_FIFO 51", "reference_node": "normal",
                                         "ilc_node": "SCHED_FIFO 50"}, summary["scheduling"]
    assert leftover_nodes(summary["domain_id"]) == []


def test_the_plant_side_runs_one_priority_above_the_controller_in_the_stack_and_the_floor(tmp_path):
    from pam_bringup.processes import loop_priorities
    assert loop_priorities(50) == {"plant_node": 51, "ilc_node": 50}
    assert loop_priorities(1) == {"plant_node": 2, "ilc_node": 1}
    assert loop_priorities(98) == {"plant_node": 98, "ilc_node": 98}      # the nodes' highest: no room above
    assert loop_priorities(0) == {"plant_node": 0, "ilc_node": 0}         # normal scheduling for both
    params = node_parameters(config(), "realtime", 1000.0, str(tmp_path), first_trial=0, fresh=True, priority=50)
    assert params["plant_node"]["realtime_priority"] == 51 and params["ilc_node"]["realtime_priority"] == 50
    assert "realtime_priority" not in params["reference_node"]


def test_every_trial_reports_its_loop_figures_when_the_next_reset_comes_at_once(tmp_path, ros_domain_id, ros_stack):
    # the figures of a trial go out LOOP_SETTLE periods after its last sample, or at the next reset
    # when that comes first (a driver asking for the next trial as soon as the summary arrives)
    cfg = config()
    cfg.spec = TrialSpec(T=1.0, dt=1e-3, t_delta=0.5, b_eps=0.15)
    params = node_parameters(cfg, "realtime", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    params["ilc_node"]["auto_advance"] = False
    stack = ros_stack(params, "realtime")
    procs = stack.procs
    try:
        driver = stack.up("loop_figures_test")
        for k in range(3):
            assert driver.request_trial()["k"] == k
            assert driver.spin_until(lambda k=k: k in driver.summaries, 30.0, procs)
        assert driver.spin_until(lambda: all(k in driver.loops for k in range(3)), 30.0, procs), sorted(driver.loops)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    N = cfg.spec.samples
    for k in range(3):
        summary = driver.summaries[k]
        if summary["status"] == "ok":
            # samples 0 .. the last one answered before the reset (the answer to sample N may still be on its way)
            assert N - 10 <= driver.loops[k]["samples"] <= N, (k, driver.loops[k])
        else:
            # a trial that ended early (a host that holds the ILC off for a few hundred ms: the plant's
            # stale-command duty preloads the valves and the barrier guard aborts the trial): its window
            # is the samples computed up to the end, each answered or missed
            computed = summary["ilc_states"] + summary["filled_samples"]
            assert computed - 10 <= driver.loops[k]["samples"] <= computed, (k, summary["reason"], driver.loops[k])
        # consistent figures; how many periods were on time is the host's business (pam_loop_bench
        # measures that against the floor of the same host): here only that the loop closed
        lp = driver.loops[k]
        assert 0.0 < lp["on_time"] <= 1.0 and lp["missed"] == lp["samples"] - round(lp["on_time"] * lp["samples"])
        assert 0.0 < lp["latency_p50_ms"] <= lp["latency_p99_ms"] <= lp["latency_max_ms"]


def test_the_scheduling_is_what_the_kernel_granted_when_read_and_a_loop_process_without_fifo_is_warned_of():
    import io
    import os
    import subprocess
    from types import SimpleNamespace

    from pam_bringup.experiment import note_scheduling
    child = subprocess.Popen(["sleep", "60"])
    try:
        procs = [SimpleNamespace(name="plant_node", pid=child.pid), SimpleNamespace(name="reference_node", pid=os.getpid())]
        summary, out = {}, io.StringIO()
        note_scheduling(summary, procs, 50, out)
        assert summary["scheduling"] == {"plant_node": "normal", "reference_node": "normal"}
        assert "SCHED_FIFO not granted to plant_node (asked 51): needs root" in out.getvalue()   # the reference node is no loop process
        note_scheduling(summary, procs, 0, out := io.StringIO())                      # none asked: nothing to warn of
        assert out.getvalue() == ""
        try:
            os.sched_setscheduler(child.pid, os.SCHED_FIFO, os.sched_param(10))
        except PermissionError:
            pytest.skip("SCHED_FIFO needs root or CAP_SYS_NICE here")
        note_scheduling(summary, procs, 50, out := io.StringIO())       # read again: what it has now
        assert summary["scheduling"]["plant_node"] == "SCHED_FIFO 10" and out.getvalue() == ""
    finally:
        child.kill()
        child.wait()
