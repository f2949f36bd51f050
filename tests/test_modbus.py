"""The Modbus TCP backend (pam_modbus) against pymodbus's own server with the simulated joint behind
the register map (pam_modbus.sim_server): real Modbus TCP frames on 127.0.0.1.

In this process (the server in a thread: no process, no DDS participant): the register layouts of
every byte and word order, the backend reading the core plant stepped as a twin is, refusals at
open (another map, another byte order, another preload, a wrong address), and PlantSide over the
backend putting the valves at preload at once on each device fault (an exception response, a
register out of range, a device error code, answers lost, the server gone), read back at the device.
The process tests (marked ros) run plant_node with ``backend:=modbus_tcp`` against pam_modbus_sim."""
from __future__ import annotations

import json
import os
import re
import socket
import time

import pytest

from pam_bringup.processes import NodeProcess, leftover_nodes, ros_args, stop_all
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator
from pam_hardware.backend import DeviceError
from pam_modbus import register_map as rm
from pam_modbus.backend import ModbusTcpBackend
from pam_modbus.bench import start_sim, trial_over_modbus
from pam_modbus.sim_server import CONTROL_UNIT, FAULT_CODES, ServerThread, SimulatedJoint
from host_bounds import j_tolerance
from test_conformance import SHARED_MACHINE, assert_passes_the_contract
from test_plant_side import U_O, Rig, started

ORDERS = [(b, w) for b in rm.ORDERS for w in rm.ORDERS]


def joint(seed=3, scaling=None):
    sim = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=seed)
    sim.reset()                                  # the device's start-up state: reset draw 0 spent
    return SimulatedJoint(sim, scaling or rm.Scaling(), U_O)


@pytest.fixture
def served():
    """(joint, server) on a free port of 127.0.0.1, stopped after the test."""
    j = joint()
    server = ServerThread(j).start()
    try:
        yield j, server
    finally:
        server.stop()


def eventually(predicate, timeout_s: float) -> bool:
    """``predicate()`` now, or within ``timeout_s`` (polled)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def backend(server, **kw):
    return ModbusTcpBackend("127.0.0.1", server.port, **{"timeout_s": 0.5, "preload_v": U_O, **kw})


# -- the register map --------------------------------------------------------------------------------
def test_register_layouts_of_each_byte_and_word_order():
    value = 0x12345678
    layouts = {("big", "big"): [0x1234, 0x5678], ("big", "little"): [0x5678, 0x1234],
               ("little", "big"): [0x3412, 0x7856], ("little", "little"): [0x7856, 0x3412]}
    for (b, w), regs in layouts.items():
        s = rm.Scaling(byte_order=b, word_order=w)
        assert s.int32_registers(value) == regs and s.int32(regs) == value
        assert s.int32(s.int32_registers(-123456789)) == -123456789
        assert s.int16(s.int16_registers(-2500)) == -2500 and s.uint16(s.uint16_registers(0xBEEF)) == 0xBEEF
    s = rm.Scaling()
    assert s.angle(s.angle_registers(0.7123456)) == 0.712346 and s.valve_counts(2.5) == 2500
    with pytest.raises(ValueError, match="beyond int16"):
        s.valve_counts(40.0)
    with pytest.raises(ValueError, match="byte_order='middle'"):
        rm.Scaling(byte_order="middle")


# -- the backend against the server ------------------------------------------------------------------
def test_backend_reads_the_simulated_plant_through_modbus_tcp(served):
    j, server = served
    b = backend(server)
    b.open()
    try:
        assert b.identity == {"map_version": 1, "preload_v": U_O}
        x1_0, x2_0 = b.home(0.7, timeout_s=2.0)
        twin = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=3)
        twin.reset()
        assert x1_0 == pytest.approx(twin.reset(), abs=5e-7) and x2_0 == 0.0     # draw 1, to an angle count
        assert b.read_state() == pytest.approx((x1_0, 0.0), abs=5e-7)           # held until a command
        assert j.holding and j.counts == (2500, 2500)
        b.write_valves(4.5, 0.5)
        assert j.counts == (4500, 500) and not j.holding
        for _ in range(20):
            x1, x2 = b.read_state()
        for _ in range(j.steps):                                                # the same steps, same ZOH
            twin.step(4.5, 0.5)
        assert (x1, x2) == pytest.approx((twin.x1, twin.x2), abs=1e-5) and x2 > 0.0
        b.preload()
        assert j.counts == (2500, 2500)
    finally:
        b.close()


@pytest.mark.parametrize("byte_order,word_order", ORDERS)
def test_backend_and_device_agree_in_every_byte_and_word_order(byte_order, word_order):
    s = rm.Scaling(byte_order=byte_order, word_order=word_order)
    j = joint(scaling=s)
    server = ServerThread(j).start()
    try:
        b = backend(server, scaling=s)
        b.open()
        x1, x2 = b.home(-0.4, 2.0)
        assert x1 == pytest.approx(j.sim.x1, abs=5e-7) and x1 < 0.0             # a negative int32 too
        b.write_valves(-1.25, 7.0)
        assert j.u == (-1.25, 7.0)
        b.close()
        if byte_order != "big":                                                 # the default order: refused
            with pytest.raises(DeviceError, match="MAP_ID"):
                backend(server).open()
        elif word_order != "big":                                               # its angles beyond any range
            wrong = backend(server)
            wrong.open()
            with pytest.raises(DeviceError, match="register out of range: angle"):
                wrong.home(0.7, 2.0)
            wrong.close()
    finally:
        server.stop()


def test_open_refuses_another_preload_a_wrong_address_and_no_server(served):
    j, server = served
    with pytest.raises(DeviceError, match="device preload 2.5 V .* configured for 3.0 V"):
        backend(server, preload_v=3.0).open()
    with pytest.raises(DeviceError, match=r"identify: Modbus exception response 2 \(ILLEGAL_ADDRESS\)"):
        backend(server, input_address=100).open()
    port = server.port
    server.stop()
    with pytest.raises(DeviceError, match=f"modbus://127.0.0.1:{port}/1: cannot connect"):
        ModbusTcpBackend("127.0.0.1", port, timeout_s=0.5).open()
    with pytest.raises(ValueError, match="beyond int16"):
        ModbusTcpBackend("127.0.0.1", port, preload_v=50.0)                     # refused before any I/O


# -- PlantSide over the backend: each device fault -> valves at preload at once -----------------------
FAULT_ROWS = [("exception", 4, r"read: Modbus exception response 4 \(DEVICE_FAILURE\)"),
              ("exception", 6, r"read: Modbus exception response 6 \(DEVICE_BUSY\)"),
              ("out_of_range", 0, "register out of range: angle 2147.48 rad"),
              ("device_error", 1, r"device reports error 1 \(valve supply pressure lost\)"),
              ("silent", 0, "(read|preload): no answer within 0.05 s")]


@pytest.mark.parametrize("fault,arg,reason", FAULT_ROWS, ids=[f"{f}-{a}" for f, a, _ in FAULT_ROWS])
def test_a_device_fault_puts_the_valves_at_preload_at_once_and_the_next_command_writes_again(served, fault, arg,
                                                                                           reason):
    j, server = served
    r = Rig(backend(server, timeout_s=0.05), lambda: j.u)
    answer, state = started(r)
    r.side.command(state[0], 8.0, 1.0, r.side.command_trial)
    s = r.tick()
    assert j.u == (8.0, 1.0) and s is not None
    j.set_fault(fault, arg)
    assert r.tick() is None                                        # that period's state is skipped
    # the preload went out at once; answered, it was applied before the answer; unanswered (silent), the device
    # applies it when its server thread gets to it
    assert eventually(lambda: j.u == (U_O, U_O) and j.counts == (2500, 2500), 1.0 if fault == "silent" else 0.0)
    assert r.side.device_errors["read"] == 1 and r.side.device_errors["preload"] == (fault == "silent")
    # one line a second: silent, the preload's own time-out (inside the read's handling) is the one logged
    assert re.search(r"device error on (read|preload) \(1 so far\)", r.log_text())
    assert re.search(reason, r.log_text()), r.log_text()
    j.set_fault("none")
    states = []
    assert eventually(lambda: states.append(r.tick()) or states[-1] is not None, 2.0)   # it answers again
    s = states[-1]
    r.side.command(s[0], 8.0, 1.0, r.side.command_trial)
    assert j.u == (8.0, 1.0)
    r.side.shutdown()
    assert j.u == (U_O, U_O)


def test_the_server_gone_is_a_device_error_every_period_without_a_connect_storm_until_it_is_back(served):
    j, server = served
    r = Rig(backend(server, timeout_s=0.05, reconnect_s=0.5), lambda: j.u)
    answer, state = started(r)
    r.side.command(state[0], 8.0, 1.0, r.side.command_trial)
    r.tick()
    server.stop()
    assert [r.tick() for _ in range(5)] == [None] * 5
    assert r.side.device_errors["read"] == 5 and r.side.device_errors["preload"] >= 1
    assert "cannot connect" in r.log_text() or "Connection unexpectedly closed" in r.log_text(), r.log_text()
    with pytest.raises(DeviceError, match="not connected .next attempt in"):
        r.backend.read_state()                                     # within reconnect_s: no new connect
    back = ServerThread(j, port=server.port).start()               # the device back on its port
    try:
        deadline = time.monotonic() + 5.0
        while (s := r.tick()) is None:                             # connected again after reconnect_s
            assert time.monotonic() < deadline, r.log_text()
            time.sleep(0.05)
        r.side.command(s[0], 8.0, 1.0, r.side.command_trial)
        assert j.u == (8.0, 1.0)                                   # and the next valid command writes again
        r.side.shutdown()
    finally:
        back.stop()


def test_a_sample_the_device_sent_before_is_no_new_state(served):
    j, server = served
    b = backend(server)
    b.open()
    b.home(0.7, 2.0)
    b.write_valves(4.5, 0.5)
    assert b.read_state() is not None
    j.sample -= 1                          # the next answer carries the SAMPLE number already read
    assert b.read_state() is None          # the period's state is skipped, never the old one again
    assert b.read_state() is not None
    b.close()


def test_a_set_point_beyond_the_register_is_a_write_error_and_the_valves_go_to_preload(served):
    j, server = served
    r = Rig(backend(server), lambda: j.u)
    r.side.config.valve_v_max = 40.0                               # a plant side wider than the register
    answer, state = started(r)
    r.side.command(state[0], 30.0, 1.0, r.side.command_trial)
    r.tick()
    assert j.u == (30.0, 1.0)
    s = r.tick()
    r.side.command(s[0], 35.0, 1.0, r.side.command_trial)          # 35000 counts: beyond int16
    assert j.u == (U_O, U_O) and r.side.device_errors["write"] == 1
    assert "set-point 35.0 V is 35000 counts, beyond int16" in r.log_text()
    r.side.shutdown()


# -- processes: plant_node over pam_modbus_sim ----------------------------------------------------------
MODBUS_EXECUTABLES = ("plant_node", "pam_modbus_sim", "reference_node", "ilc_node", "pam_conformance")
# the rate these tests run the Modbus path at: inside the whole suite the path sustained about 290 Hz on
# this machine (500 Hz alone), and a CI host dropped 58 of 401 periods at 200 Hz; 100 Hz leaves room on a
# host twice as slow (docs/modbus.md has the measured figures; the path's rate is pam_modbus_bench's figure)
MODBUS_RATE_HZ = 100.0


def modbus_rig(tmp_path, plant_params=None, sim_args=()):
    """pam_modbus_sim (a free port) + plant_node (backend modbus_tcp on it); the processes, the port."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    sim, port = start_sim(str(tmp_path / "modbus_sim.log"), "--realtime-priority", "50", *sim_args, env=env)
    procs = [sim]
    try:
        params = {"backend": "modbus_tcp", "backend.port": port, "backend.timeout_s": 0.05,
                  "rate_hz": MODBUS_RATE_HZ, "realtime_priority": 50, **(plant_params or {})}
        procs.append(NodeProcess("pam_plant", "plant_node", ros_args(params=params), env=env,
                                 log_path=str(tmp_path / "plant_node.log")))
    except BaseException:
        stop_all(procs)
        raise
    return procs, port


def conformance_over_modbus(tmp_path, plant_params=None, sim_args=()):
    """pam_conformance on pam_modbus_sim (with ``sim_args``) + plant_node (modbus_tcp): (exit code,
    {row: (ok, detail)}, its log, plant_node's log)."""
    procs, _ = modbus_rig(tmp_path, plant_params, sim_args)
    report = tmp_path / "conformance.json"
    try:
        check = NodeProcess("pam_conformance", "pam_conformance",
                            ["--json", str(report), "--rate-hz", str(MODBUS_RATE_HZ), *SHARED_MACHINE],
                            env=dict(os.environ), log_path=str(tmp_path / "conformance.log"))
        procs.append(check)
        code = check.proc.wait(timeout=150)
        assert procs[1].alive(), procs[1].log_text()[-2000:]
    finally:
        procs[1].stop()                 # plant_node before its device: it preloads and closes a live device
        stop_all(procs)
    assert report.exists(), check.log_text()
    rows = {r["name"]: (r["ok"], r["detail"]) for r in json.loads(report.read_text())["rows"]}
    return code, rows, check.log_text(), procs[1].log_text()


@pytest.mark.ros
def test_conformance_passes_through_plant_node_over_modbus_tcp(tmp_path, ros_domain_id):
    code, rows, text, plant_log = conformance_over_modbus(tmp_path / "first")
    assert_passes_the_contract(code, rows, text, MODBUS_RATE_HZ)
    assert "plant up: backend=modbus_tcp" in plant_log
    assert "stopping: valves at the preload voltage" in plant_log      # SIGINT: preload written, device closed
    assert leftover_nodes(ros_domain_id, MODBUS_EXECUTABLES) == []


def refused_at_start(tmp_path, tag, **params) -> str:
    """plant_node over modbus_tcp with ``params``: it must exit 2 at start; its log."""
    proc = NodeProcess("pam_plant", "plant_node", ros_args(params={"backend": "modbus_tcp", **params}),
                       env=dict(os.environ), log_path=str(tmp_path / f"plant_node_{tag}.log"))
    try:
        assert proc.proc.wait(timeout=30) == 2, proc.log_text()
    finally:
        proc.stop()
    return proc.log_text()


@pytest.mark.ros
def test_plant_node_refuses_to_start_without_its_modbus_device_or_with_a_bad_backend_parameter(tmp_path):
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()                                                       # nothing listens there now
    log = refused_at_start(tmp_path, "no_device", **{"backend.port": port})
    assert f"refused: device: modbus://127.0.0.1:{port}/1: cannot connect" in log
    log = refused_at_start(tmp_path, "byte_order", **{"backend.byte_order": "middle"})
    assert "backend.byte_order='middle': must be one of ['big', 'little']" in log, log[-1000:]
    log = refused_at_start(tmp_path, "mode", mode="lockstep")         # a device cannot wait
    assert "refused: mode=lockstep needs a backend with the lockstep capability" in log


class ControlUnit:
    """The simulator's control unit over Modbus TCP, from the test: faults in, applied valve counts out."""

    def __init__(self, port):
        from pymodbus.client import ModbusTcpClient
        self.client = ModbusTcpClient("127.0.0.1", port=port, timeout=2.0)
        assert self.client.connect()

    def fault(self, name: str, arg: int = 0) -> None:
        assert not self.client.write_registers(0, [FAULT_CODES[name], arg], device_id=CONTROL_UNIT).isError()

    def valves(self) -> tuple:
        regs = self.client.read_input_registers(0, count=2, device_id=CONTROL_UNIT).registers
        return tuple(r - 0x10000 if r & 0x8000 else r for r in regs)

    def close(self) -> None:
        self.client.close()


@pytest.mark.ros
def test_each_modbus_fault_puts_the_valves_at_preload_at_once_and_shows_in_diagnostics(tmp_path, ros_domain_id):
    from pam_bringup.experiment import Driver
    from pam_contract import contract
    from pam_ros import diagnostics
    from sensor_msgs.msg import JointState
    from test_diagnostics import DiagnosticsLog

    # a long command time-out: only the device-error path can put the valves at preload within the test's bound
    procs, port = modbus_rig(tmp_path, {"command_timeout_s": 5.0, "diagnostics.period_s": 0.2})
    control, driver = ControlUnit(port), None
    try:
        driver = Driver("modbus_fault_test")
        n = driver.node
        log = DiagnosticsLog(driver)
        pub = n.create_publisher(JointState, contract.VALVE_COMMAND, contract.LOOP_QOS)
        start = {}

        def answer(msg):                   # every state after the reset answered with 4 V / 1 V
            stamp, _, _ = contract.joint_state_from(msg)
            if "ns" in start and stamp >= start["ns"]:
                pub.publish(contract.valve_command_msg(stamp, 4.0, 1.0, start["trial_id"]))
        n.create_subscription(JointState, contract.JOINT_STATE, answer, contract.LOOP_QOS)
        reset = n.create_client(driver.Trigger, contract.PLANT_RESET)
        assert driver.spin_until(lambda: reset.service_is_ready() and pub.get_subscription_count() >= 1
                                 and n.count_publishers(diagnostics.DIAGNOSTICS) >= 1, 60.0, procs)
        answer_of_reset = json.loads(driver.call(reset, driver.Trigger.Request(), procs=procs).message)
        start["trial_id"] = answer_of_reset["trial_id"]
        start["ns"] = answer_of_reset["start_ns"]
        for fault, arg in (("exception", 4), ("out_of_range", 0), ("device_error", 1), ("silent", 0)):
            assert driver.spin_until(lambda: control.valves() == (4000, 1000), 20.0, procs), (fault, control.valves())
            seen = len(log.of("plant_node"))
            control.fault(fault, arg)
            t0 = time.monotonic()
            assert driver.spin_until(lambda: control.valves() == (2500, 2500), 3.0, procs), fault
            took = time.monotonic() - t0
            print(f"{fault}: valves at preload {took * 1e3:.0f} ms after the fault (this host)")
            # by the next read's error, not the watchdog (5 s after the last command: past this bound)
            assert took < 3.0, (fault, took)
            assert driver.spin_until(lambda: any(lv >= diagnostics.WARN and "device_errors_window" in m
                                                 for _, lv, _, m in log.of("plant_node")[seen:]), 10.0, procs), \
                (fault, log.of("plant_node")[-2:])
            control.fault("none")
            driver.spin_until(lambda: False, 1.1, procs)   # the plant side logs device errors once a second
        errors_before = int(log.of("plant_node")[-1][2].get("device_errors.read_total", 0))
        procs[0].stop()                                                # the server gone
        seen = len(log.of("plant_node"))
        assert driver.spin_until(lambda: any(int(v.get("device_errors.read_total", 0)) > errors_before + 10
                                             for _, _, v, _ in log.of("plant_node")[seen:]), 10.0, procs[1:])
        assert procs[1].alive(), procs[1].log_text()[-2000:]
    finally:
        control.close()
        if driver is not None:
            driver.close()
        stop_all(procs[::-1])
    plant_log = procs[1].log_text()
    for reason in ("Modbus exception response 4 (DEVICE_FAILURE)", "register out of range: angle",
                   "device reports error 1 (valve supply pressure lost)", "no answer within 0.05 s"):
        assert reason in plant_log, (reason, plant_log[-3000:])
    assert "cannot connect" in plant_log or "Connection unexpectedly closed" in plant_log
    assert leftover_nodes(ros_domain_id, MODBUS_EXECUTABLES) == []


@pytest.mark.ros
def test_a_realtime_trial_through_the_modbus_path_lands_on_pam_offline(tmp_path):
    # a domain of its own: pam_experiment refuses a domain where the module's earlier tests' nodes
    # may still be in the graph (the graph guard's start check)
    from pam_ros.isolation import claim_domain

    claim = claim_domain()
    try:
        env = {**os.environ, "ROS_DOMAIN_ID": str(claim.domain_id)}
        t = trial_over_modbus(str(tmp_path), MODBUS_RATE_HZ, T=2.0, seed=4, priority=50, timeout_s=0.05, env=env)
        assert leftover_nodes(claim.domain_id, MODBUS_EXECUTABLES) == []
    finally:
        claim.release()
    assert t["status"] == "ok", t
    assert t["x1_0"] == pytest.approx(t["x1_0_offline"], abs=5e-7)     # the device's draw 1, to an angle count
    loop, missed = t["loop"], t["filled_samples"]
    assert loop is not None and loop["samples"] >= t["samples"] - 10, t
    # J against offline's as far as the host kept its periods (tests/host_bounds.py)
    figures = {k: loop.get(k) for k in ("on_time", "latency_p50_ms", "latency_p99_ms", "device_io_p99_ms")}
    rel = j_tolerance(missed, t["samples"])
    if rel is not None:
        assert t["J"] == pytest.approx(t["J_offline"], rel=rel), (t, figures)
    print(f"modbus-path trial at {MODBUS_RATE_HZ:g} Hz: J {t['J']:.6g} (offline {t['J_offline']:.6g}), filled "
          f"samples {missed}, loop on time {loop['on_time']:.4f}, latency p50 {loop['latency_p50_ms']:.3f} ms, "
          f"p99 {loop['latency_p99_ms']:.3f} ms" + ("" if rel is not None else ": over a quarter dropped, J not compared"))
