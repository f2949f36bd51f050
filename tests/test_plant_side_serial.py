"""plant_node over the serial line backend (the rig template) end to end over a real
pseudo-terminal: the line protocol between the serial backend and the fake device (the core plant
behind it), the node refusing to start without its device, the conformance check through the same
node that runs the simulator, a whole trial of reference_node + ilc_node + plant_node through the
serial path compared with pam_offline's trial on the same reset draw, and pam_experiment
--plant external on it with the plant side's loop figures."""
from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest

from pam_bringup.experiment import Driver, node_parameters, write_params_file
from pam_bringup.processes import NodeProcess, leftover_nodes, ros_args, stop_all
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config
from pam_offline.runner import build, run_trial
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator
from pam_hardware.backend import DeviceError
from pam_hardware.fake_device import FakeDevice
from pam_hardware.serial_line import SerialLineBackend
from host_bounds import j_tolerance
from test_conformance import SHARED_MACHINE, TIMING_ROWS, assert_passes_the_contract   # the shared test machine's timing room

RIG_EXECUTABLES = ("plant_node", "pam_fake_device", "reference_node", "ilc_node", "pam_conformance")


# -- the serial path, in one process ---------------------------------------------------------------
@pytest.fixture
def pty_device():
    master, slave = os.openpty()
    sim = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=3)
    device = FakeDevice(master, sim, PamParameters.u_o)
    stop = threading.Event()
    thread = threading.Thread(target=device.serve, args=(stop.is_set,), daemon=True)
    thread.start()
    try:
        yield device, os.ttyname(slave)
    finally:
        stop.set()
        thread.join(timeout=2.0)
        os.close(master)
        os.close(slave)


def test_serial_backend_reads_the_simulated_plant_through_a_pty(pty_device):
    device, path = pty_device
    backend = SerialLineBackend(path, io_timeout_s=0.5, preload_v=PamParameters.u_o)
    backend.open()
    try:
        assert backend.identity == {"name": "pam_fake_device", "version": 1, "preload_v": PamParameters.u_o}
        x1_0, x2_0 = backend.home(0.7, timeout_s=2.0)
        twin = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=3)
        assert x1_0 == pytest.approx(twin.reset(), abs=5e-9) and x2_0 == 0.0   # the device's reset draw 0
        assert backend.read_state() == pytest.approx((x1_0, 0.0), abs=5e-9)    # held until a command
        backend.write_valves(4.5, 0.5)
        for _ in range(20):
            time.sleep(1e-3)
            x1, x2 = backend.read_state()
        for _ in range(device.steps):                                          # the same steps, same ZOH
            twin.step(4.5, 0.5)
        assert (x1, x2) == pytest.approx((twin.x1, twin.x2), abs=1e-8) and x2 > 0.0
    finally:
        backend.close()


def test_device_errors_reach_the_backend_and_a_wrong_preload_is_refused(pty_device):
    device, path = pty_device
    backend = SerialLineBackend(path, io_timeout_s=0.5)
    backend.open()
    try:
        backend._write(b"U nan 1\n")
        backend.read_state()
        assert any("non-finite" in e for e in backend.errors), backend.errors
        assert device.u == (PamParameters.u_o, PamParameters.u_o)              # the NaN never applied
    finally:
        backend.close()
    wrong = SerialLineBackend(path, io_timeout_s=0.5, preload_v=3.0)
    with pytest.raises(DeviceError, match="preload"):
        wrong.open()
    wrong.close()


def test_a_lockstep_device_steps_exactly_the_periods_the_host_counts_whatever_time_passed(pty_device):
    device, path = pty_device
    backend = SerialLineBackend(path, io_timeout_s=0.5, preload_v=PamParameters.u_o, lockstep_device=True)
    assert backend.capabilities.lockstep
    backend.open()
    try:
        x1_0, _ = backend.home(0.7, timeout_s=2.0)
        twin = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=3)
        assert x1_0 == pytest.approx(twin.reset(), abs=5e-9)
        backend.write_valves(4.5, 0.5)
        time.sleep(0.05)                                                    # 50 periods of wall time: none count
        assert backend.read_state(0) == pytest.approx((x1_0, 0.0), abs=5e-9)
        for periods in (1, 3, 1):
            state = backend.read_state(periods)
            for _ in range(periods):
                twin.step(4.5, 0.5)
            assert state == pytest.approx((twin.x1, twin.x2), abs=1e-8)
        assert device.steps == 5 and device.counts["T"] == 5                # the open's 0-period probe too
        backend._write(b"T 9 -1\n")
        backend._write(b"T 9 1.5\n")
        backend.read_state(0)
        assert [e for e in backend.errors if e.startswith("T:")] == [
            "T: period count -1 outside 0..1000", "T: period count '1.5' is not an integer"], backend.errors
        assert device.steps == 5
    finally:
        backend.close()


def test_a_device_that_does_not_step_on_the_hosts_count_is_refused_as_a_lockstep_device(pty_device):
    # a rig's firmware speaks R, not T (it samples in real time): lockstep over it is refused at open
    device, path = pty_device
    handle = device.handle
    device.handle = lambda raw: device._error("unknown request 'T'") if raw.startswith(b"T") else handle(raw)
    backend = SerialLineBackend(path, io_timeout_s=0.05, preload_v=PamParameters.u_o, lockstep_device=True)
    with pytest.raises(DeviceError, match="does not step on the host's count .*unknown request 'T'"):
        backend.open()
    backend.close()
    realtime = SerialLineBackend(path, io_timeout_s=0.5, preload_v=PamParameters.u_o)
    assert not realtime.capabilities.lockstep
    realtime.open()
    realtime.close()


# -- processes --------------------------------------------------------------------------------------
def start_rig(tmp_path, env, seed=0, spread=0.1, driver_params=None, params_file=None, device_args=()):
    """pam_fake_device (with ``device_args``) on a new pty + plant_node (backend serial_line) on it;
    the processes (fake device first)."""
    link = str(tmp_path / "rig_tty")
    procs = [NodeProcess("pam_hardware", "pam_fake_device",
                         ["--link", link, "--seed", str(seed), "--x1-0-spread", str(spread),
                          "--realtime-priority", "50", *device_args], env=env,
                         log_path=str(tmp_path / "fake_device.log"))]
    try:
        deadline = time.monotonic() + 30.0
        while not os.path.islink(link):
            assert procs[0].alive() and time.monotonic() < deadline, procs[0].log_text()
            time.sleep(0.02)
        params = {"backend": "serial_line", "port": link, "realtime_priority": 50, **(driver_params or {})}
        args = ros_args(params_file, params) if params_file is None else ros_args(params_file, {"port": link})
        procs.append(NodeProcess("pam_plant", "plant_node", args, env=env, log_path=str(tmp_path / "plant_node.log")))
    except BaseException:
        stop_all(procs)
        raise
    return procs


def refused_at_start(tmp_path, **params) -> str:
    """plant_node over serial_line with ``params``: it must exit 2 at start; its log."""
    proc = NodeProcess("pam_plant", "plant_node", ros_args(params={"backend": "serial_line",
                                                                   "port": str(tmp_path / "none"), **params}),
                       env=dict(os.environ), log_path=str(tmp_path / "plant_node.log"))
    try:
        assert proc.proc.wait(timeout=30) == 2
    finally:
        proc.stop()
    return proc.log_text()


@pytest.mark.ros
def test_plant_node_without_its_device_refuses_to_start(tmp_path):
    assert "refused: device: cannot open" in refused_at_start(tmp_path)


@pytest.mark.ros
def test_lockstep_on_the_serial_backend_is_refused_at_start(tmp_path):
    log = refused_at_start(tmp_path, mode="lockstep")
    assert "refused: mode=lockstep needs a backend with the lockstep capability" in log


def conformance_on_rig(tmp_path, driver_params=None, device_args=()):
    """pam_conformance on fake device + plant_node (serial_line): (exit code, rows, check, processes)."""
    tmp_path.mkdir(exist_ok=True)
    env = dict(os.environ)
    procs = start_rig(tmp_path, env, driver_params=driver_params, device_args=device_args)
    report = tmp_path / "conformance.json"
    try:
        check = NodeProcess("pam_conformance", "pam_conformance", ["--json", str(report), *SHARED_MACHINE], env=env,
                            log_path=str(tmp_path / "conformance.log"))
        procs.append(check)
        code = check.proc.wait(timeout=120)
        assert procs[1].alive(), procs[1].log_text()
    finally:
        procs[1].stop()                 # plant_node before its device: it preloads and closes a live device
        stop_all(procs)
    return code, json.loads(report.read_text())["rows"], check, procs


@pytest.mark.ros
def test_conformance_passes_on_the_serial_template_through_plant_node(tmp_path, ros_domain_id):
    code, rows, check, procs = conformance_on_rig(tmp_path / "first")
    assert_passes_the_contract(code, {r["name"]: (r["ok"], r["detail"]) for r in rows}, check.log_text())
    driver_log = procs[1].log_text()
    assert "valve command refused" in driver_log and "valves at the preload voltage" in driver_log
    for kind in ("names", "length", "non_finite"):                          # pam_contract's BadMessage kinds
        assert f"'{kind}'" in driver_log.split("refused by kind", 1)[1], driver_log[-2000:]
    assert "stopping: valves at the preload voltage" in driver_log     # SIGINT: preload written, device closed
    assert leftover_nodes(ros_domain_id, RIG_EXECUTABLES) == []


@pytest.mark.ros
def test_plant_side_that_holds_a_stale_command_too_long_fails_the_stale_row(tmp_path, ros_domain_id):
    # io_timeout_s 0.5: a read answered late on this loaded machine must not count as a device error, which
    # would preload the valves at once (the contract's rule) and hide the stale command this test holds
    code, rows, check, procs = conformance_on_rig(tmp_path, {"command_timeout_s": 5.0, "io_timeout_s": 0.5})
    verdict = {r["name"]: r["ok"] for r in rows}
    assert "device error on" not in procs[1].log_text(), procs[1].log_text()[-2000:]
    assert code == 1, check.log_text()
    failed = [name for name, ok in verdict.items() if not ok and name not in TIMING_ROWS]   # timing: the machine's
    assert failed == ["stale_command_preload"], check.log_text()
    assert leftover_nodes(ros_domain_id, RIG_EXECUTABLES) == []


def trial_through_the_serial_path(tmp_path, ros_domain_id: int, mode: str):
    """reference_node + ilc_node + plant_node (serial_line, on the fake device) run trial 0 of the paper's
    barrier controller (T 2 s, 1 kHz) in ``mode``; (the node's summary entry, its trace, pam_offline's
    entry of the same trial on the same reset draw, the processes)."""
    cfg = load_config(None, controller="barrier", trials=1, seed=4)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, mode, 1000.0, str(tmp_path), first_trial=0, fresh=True, priority=50)
    params["plant_node"] = {"backend": "serial_line", "mode": mode, "rate_hz": 1000.0, "u_o": cfg.plant.u_o,
                            "valve_v_min": cfg.valves.v_min, "valve_v_max": cfg.valves.v_max,
                            "start_pose_rad": cfg.start_pose_rad, "realtime_priority": 50,
                            "lockstep_device": mode == "lockstep",
                            # a read answered late on this shared machine is no device fault here (a device
                            # error preloads at once, tests/test_plant_side.py): 50 ms instead of the rig's 5
                            "io_timeout_s": 0.05}
    path = write_params_file(str(tmp_path / "params.yaml"), params, sim_time=mode == "lockstep")
    env = dict(os.environ)
    procs = start_rig(tmp_path, env, seed=cfg.seed, spread=cfg.x1_0_spread, params_file=path)
    driver = None
    try:
        for pkg, exe in (("pam_reference", "reference_node"), ("pam_ilc", "ilc_node")):
            procs.append(NodeProcess(pkg, exe, ros_args(path), env=env, log_path=str(tmp_path / f"{exe}.log")))
        driver = Driver("rig_test")
        contract, n = driver.contract, driver.node
        assert driver.spin_until(lambda: driver.trial_reset.service_is_ready()
                                 and n.count_publishers(contract.JOINT_STATE) >= 1
                                 and n.count_subscribers(contract.JOINT_STATE) >= 1
                                 and n.count_publishers(contract.VALVE_COMMAND) >= 1
                                 and n.count_subscribers(contract.VALVE_COMMAND) >= 1
                                 and n.count_publishers(contract.TRIAL_SUMMARY) >= 1
                                 and n.count_subscribers(contract.REFERENCE) >= 1,
                                 60.0, procs), "the stack did not come up"
        # as pam_experiment --plant external: the ILC and the plant hear each other, by their own
        # count, before trial 0 (this process's view of the graph can be ahead of theirs; commands
        # the plant never got shift its loop window and the trial's start)
        driver.wait_for_peers(60.0, procs)
        assert driver.request_trial()["k"] == 0
        assert driver.spin_until(lambda: 0 in driver.summaries and 0 in driver.traces, 60.0, procs)
        node = driver.summaries[0]
        trace = driver.traces[0]
    finally:
        if driver is not None:
            driver.close()
        stop_all(procs)
    assert leftover_nodes(ros_domain_id, RIG_EXECUTABLES) == []
    # offline: the fake device spent reset draw 0 at start-up, so the trial ran on draw 1
    plant, ctrl, valves = build(cfg)
    plant.reset()
    off = run_trial(cfg, plant, ctrl, valves, 0).summary_entry()
    assert node["status"] == "ok", (node["status"], node["reason"], node.get("filled_samples"),
                                    procs[1].log_text()[-1500:], procs[-1].log_text()[-1500:])
    assert node["x1_0"] == pytest.approx(off["x1_0"], abs=5e-9)             # %.9g on the wire
    assert len(trace["x1"]) == cfg.spec.samples and np.all(np.isfinite(trace["u"]))
    assert node["constraint_ok"]
    return node, trace, off, procs


@pytest.mark.ros
def test_a_lockstep_trial_through_the_serial_path_equals_pam_offline_to_the_lines_precision(tmp_path, ros_domain_id):
    # the plant node in lockstep over the line (lockstep_device: the fake device steps on the host's T
    # requests), so the trial is pam_offline's on any host: every state reached the ILC, and J and the
    # largest error equal offline's but for the line's %.9g numbers (a plumbing fault, a unit or a swapped
    # valve, is orders of magnitude off)
    node, trace, off, procs = trial_through_the_serial_path(tmp_path, ros_domain_id, "lockstep")
    assert node["filled_samples"] == 0 and node["saturated"] == off["saturated"]
    assert node["J"] == pytest.approx(off["J"], rel=1e-7), (node["J"], off["J"])
    assert node["max_e1"] == pytest.approx(off["max_e1"], rel=1e-7), (node["max_e1"], off["max_e1"])
    print(f"lockstep serial-path trial: J {node['J']!r} (offline {off['J']!r}), max_e1 {node['max_e1']!r} "
          f"(offline {off['max_e1']!r})")


@pytest.mark.ros
def test_a_realtime_trial_through_the_serial_path_keeps_the_barrier_and_lands_near_offline_as_far_as_the_host_kept_its_periods(
        tmp_path, ros_domain_id):
    # the realtime path (stamp grid, watchdog, device time-outs) on the host's clock: the trial ends ok on the
    # device's draw, the barrier held (a swapped valve or a unit error breaks it), the trace is whole, and J
    # lands on offline's as far as the host kept its periods (tests/host_bounds.py); the lockstep trial above
    # is the host-independent check of the numbers
    node, trace, off, procs = trial_through_the_serial_path(tmp_path, ros_domain_id, "realtime")
    missed, samples = node["filled_samples"], len(trace["x1"])
    rel = j_tolerance(missed, samples)
    if rel is not None:
        assert node["J"] == pytest.approx(off["J"], rel=rel), (
            {k: node.get(k) for k in ("filled_samples", "ilc_states", "ilc_longest_gap",
                                      "ilc_compute_max_ms", "max_e1", "saturated")},
            {k: off.get(k) for k in ("max_e1", "saturated")}, procs[1].log_text()[-1500:])
        assert node["max_e1"] == pytest.approx(off["max_e1"], rel=0.25, abs=2e-3)
    print(f"realtime serial-path trial: J {node['J']:.6g} (offline {off['J']:.6g}), max_e1 {node['max_e1']:.4g} "
          f"(offline {off['max_e1']:.4g}), filled samples {missed} of {samples}"
          + ("" if rel is not None else ": over a quarter dropped by the host, J not compared"))


@pytest.mark.ros
def test_pam_experiment_with_an_external_plant_runs_its_trials_on_the_rig_with_loop_figures(tmp_path, ros_domain_id):
    # a rig already running (fake device + plant_node on the serial template); pam_experiment --plant
    # external starts reference_node and ilc_node only, on this domain, and runs the experiment through
    # the serial path; the plant side reports its loop figures as it does over the simulator
    import subprocess

    from pam_bringup.processes import executable

    cfg = load_config(None, controller="barrier", trials=2, seed=4)
    procs = start_rig(tmp_path, dict(os.environ), seed=cfg.seed, spread=cfg.x1_0_spread,
                      driver_params={"u_o": cfg.plant.u_o, "start_pose_rad": cfg.start_pose_rad, "io_timeout_s": 0.05})
    out = tmp_path / "exp"
    try:
        run = subprocess.run([executable("pam_bringup", "pam_experiment"), "--plant", "external", "--trials", "2",
                              "--T", "2.0", "--seed", str(cfg.seed), "--rt-priority", "50", "--no-record", "--quiet",
                              "--out", str(out)], capture_output=True, text=True, timeout=300)
        assert procs[0].alive() and procs[1].alive(), procs[1].log_text()[-2000:]
    finally:
        stop_all(procs)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plant"] == "external" and set(summary["processes"]) == {"reference_node", "ilc_node"}
    assert summary["domain_id"] == ros_domain_id
    trials = summary["trials"]
    assert [t["k"] for t in trials] == [0, 1] and [t["status"] for t in trials] == ["ok", "ok"], [
        (t["status"], t.get("reason"), t.get("loop")) for t in trials]
    assert all(t["constraint_ok"] for t in trials)
    for t in trials:                                                         # the plant side's loop figures
        loop = t["loop"]
        # the plant's window starts at the first command it receives: a first command or two lost on the
        # way (best effort, a depth-1 queue behind the reset) shift it by a sample or two
        assert loop is not None and 2001 - 10 <= loop["samples"] <= 2001, t
        assert 0.0 < loop["on_time"] <= 1.0 and loop["latency_p50_ms"] > 0.0 and loop["period_jitter_p99_ms"] >= 0.0
    print("loop figures over the serial path:", [t["loop"] for t in trials])
    # the fake device spent its reset draw 0 at start-up: the trials ran on its draws 1 and 2
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    plant, _, _ = build(cfg)
    draws = [plant.reset() for _ in range(3)]
    assert [t["x1_0"] for t in trials] == pytest.approx(draws[1:], abs=5e-9)
    assert sorted(os.listdir(out / "weights")) == ["trial_000000.weights.npz", "trial_000001.weights.npz"]
    assert leftover_nodes(ros_domain_id, RIG_EXECUTABLES) == []


def test_the_hardware_contract_shows_the_serial_template_whole_as_the_module_has_it():
    # docs/hardware-contract.md says "the serial template, whole": the class as it is, line for line
    import re
    from pathlib import Path

    import pam_hardware.serial_line as module

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "hardware-contract.md").read_text()
    source = Path(module.__file__).read_text()
    cls = source[source.index("class SerialLineBackend"):]
    heading = re.search(r"### The serial template, whole \(`pam_hardware/serial_line.py`, (\d+) lines\)", doc)
    assert heading and int(heading.group(1)) == len(cls.splitlines())
    start = doc.index("```python\n", heading.end()) + len("```python\n")
    assert doc[start:doc.index("```", start)] == cls


def test_the_line_floor_times_a_round_trip_over_a_pty_and_over_pipes_and_refuses_bad_arguments(capsys):
    from pam_hardware import line_floor

    for kind in ("pty", "pipe"):
        trips = line_floor.round_trips(kind, 2000.0, 50)                   # the answering child is reaped
        assert len(trips) == 50 and trips == sorted(trips) and trips[0] > 0.0
        assert line_floor.line(kind, trips, 2000.0).startswith(f"[{kind}] 50 round trips at 2000 Hz: p50 ")
    assert line_floor.main(["--n", "20", "--links", "pipe"]) == 0
    assert capsys.readouterr().out.startswith("[pipe] 20 round trips at 1000 Hz")
    assert line_floor.main(["--links", "tcp", "--n", "5"]) == 2
    assert line_floor.main(["--rate-hz", "0"]) == 2
    assert "refused" in capsys.readouterr().err
