"""The serial line backend and the fake device for an arm (pam_hardware.line_protocol's arm frames):
the frames round trip and a one-joint device's lines are today's bytes; over a real pty a 2-joint
serial arm through PlantSide equals pam_core.arm's ArmPlant bit for bit for the same commands; a
short, long, non-numeric or non-finite frame is refused whole in one line (by the device and by the
host); a device of another joint count, or another joint's preload, is refused at open naming both.
The process tests (marked ros) run plant_node over ``serial_line`` on ``pam_fake_device --joints``:
pam_conformance passes every row per joint, and a device of another joint count stops the node at
start in one line."""
from __future__ import annotations

import os
import select
import threading

import pytest

from pam_core import sections
from pam_core.arm import ArmPlant
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator
from pam_hardware import arm_side
from pam_hardware import line_protocol as L
from pam_hardware.backend import DeviceError
from pam_hardware.backends import backend_class
from pam_hardware.fake_device import FakeDevice, main as fake_device_main, plant_parameters_of, simulated_arm
from pam_hardware.plant_side import PlantConfig, PlantSide
from pam_hardware.serial_line import SerialLineBackend
from test_modbus import eventually

NAMES = ("shoulder", "elbow")
ARM = {"joints": ",".join(NAMES), "joints.elbow.J": 9.0, "joints.elbow.delta_0": 0.1, "joints.elbow.u_o": 2.75,
       "joints.elbow.start_pose_rad": 0.5, "arm.coupling_stiffness": 0.5, "arm.coupling_damping": 0.05}
DT_NS, ORIGIN, SEED = 1_000_000, 10_000_000_000, 5


def arm_values(names=NAMES, extra=ARM):
    table = arm_side.arm_params(names)
    return {**sections.defaults(table), **{k: v for k, v in extra.items() if k != "joints"}}


def serve(device):
    """``device`` answering on its pty master in a thread; stop() ends it."""
    stop = threading.Event()
    thread = threading.Thread(target=device.serve, args=(stop.is_set,), daemon=True)
    thread.start()
    return lambda: (stop.set(), thread.join(timeout=2.0))


@pytest.fixture
def pty():
    master, slave = os.openpty()
    yield master, os.ttyname(slave)
    os.close(master)
    os.close(slave)


def fake_arm(master, names=NAMES, extra=ARM, clock=lambda: 0.0):
    """The fake device of the arm on ``master``; a constant clock: one period stepped per read."""
    plant, preloads = simulated_arm(",".join(names), extra, 1e-3, SEED)
    plant.reset()                                         # the start-up draw, as pam_fake_device spends it
    return FakeDevice(master, plant, preloads, clock=clock)


def arm_backend(path, names=NAMES, extra=ARM):
    joints, coupling, settings = arm_side.arm_of(names, arm_values(names, extra))
    values = {"port": path, "baud": 1000000, "io_timeout_s": 0.5, "u_o": 2.5}
    return backend_class("serial_line").for_arm(joints, coupling, values, 1e-3), joints, coupling, settings


# -- the frames ---------------------------------------------------------------------------------------
def test_arm_frames_round_trip_and_a_one_joint_devices_lines_are_todays_bytes():
    x1, x2 = [0.1 + 1e-12, -0.7123456789012345], [1 / 3, 2e-300]
    line = L.encode("S", 7, *L.pairs(x1, x2), full=True)
    kind, fields = L.decode(line)
    assert kind == "S" and fields[0] == "7" and L.unpair(fields[1:], 2, "state") == (x1, x2)    # exact
    assert L.preloads_of(L.preloads_field([2.5, 2.75, 3.0])) == [2.5, 2.75, 3.0]
    # one joint: the protocol's lines as they were (%.9g, one preload without a comma)
    assert L.encode("S", 7, *L.pairs([0.1 + 1e-12], [1 / 3])) == b"S 7 0.1 0.333333333\n"
    assert L.encode("I", "pam_fake_device", L.PROTOCOL_VERSION, L.preloads_field([2.5])) == b"I pam_fake_device 1 2.5\n"
    r, w = os.pipe()
    try:
        sim = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=3)
        device = FakeDevice(w, sim, 2.5, clock=lambda: 0.0)
        for request in (b"?", b"H 0.7", b"U 4.5 0.5", b"U 1 2 3 4", b"R 1"):
            device.handle(request)
        sent = os.read(r, 4096).decode().splitlines()
    finally:
        os.close(r)
        os.close(w)
    assert sent[0] == "I pam_fake_device 1 2.5" and sent[1] == f"H {sim.x1:.9g} 0"
    assert sent[2] == "E U: expected 2 numbers, got 4" and sent[3] == f"S 1 {sim.x1:.9g} 0"


def fake_device_states(device, r, requests) -> list:
    """(the states on the wire, the device's own states) after each R or H ``requests`` (``device``
    writes to the pipe end ``r`` reads)."""
    wire, own = [], []
    for request in requests:
        device.handle(request)
        if request.startswith((b"R", b"H")):
            kind, fields = L.decode(os.read(r, 65536).strip())
            wire.append(L.unpair(fields[kind == "S":], device.joints, "state"))
            own.append(([s.x1 for s in device.sims], [s.x2 for s in device.sims]))
    return wire, own


def test_a_fake_devices_joints_driven_into_their_end_stops_step_as_the_simulated_arm_bit_for_bit():
    from pam_hardware.sim_backend import ArmSimBackend, SimBackend
    from pam_modbus.register_map import Scaling
    from pam_modbus.sim_server import SimulatedArm

    periods = 2200                 # full opposite voltages: both joints at their stops (2.5 rad) well before
    reads = [f"R {i}".encode() for i in range(periods)]
    r, w = os.pipe()
    try:
        full = L.encode("U", *L.pairs([10.0, 0.0], [0.0, 10.0])).strip()
        wire, own = fake_device_states(fake_arm(w), r, [b"H 0 0.5", b"R 0", full] + reads)   # one period per read
        lone = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=SEED)
        lone.reset()                                           # the start-up draw
        one = FakeDevice(w, lone, 2.5, clock=lambda: 0.0)
        _, own_one = fake_device_states(one, r, [b"H 0.3", b"R 0", b"U 10 0"] + reads)
    finally:
        os.close(r)
        os.close(w)
    # the simulated arm (plant_node's sim backend, exact) and pam_modbus_sim's arm on the same voltages
    joints, coupling, _ = arm_side.arm_of(NAMES, arm_values())
    backend = ArmSimBackend(joints, coupling, 1e-3, SEED)
    backend.plant.reset()
    plant, preloads = simulated_arm(",".join(NAMES), ARM, 1e-3, SEED)
    plant.reset()
    modbus = SimulatedArm(plant, Scaling(), preloads, clock=lambda: 0.0)
    modbus.home([0.0, 0.5], 1)
    want = [backend.home_joints([0.0, 0.5], 1.0)] * 2          # the homing's answer, a read while held
    modbus.input_registers(True)
    backend.write_joints([10.0, 0.0], [0.0, 10.0])
    modbus.write(0, [10000, 0, 0, 10000])                      # 10 V and 0 V: exact in counts
    for _ in range(periods):
        want.append(backend.read_joints(1))
        modbus.input_registers(True)
        assert ([s.x1 for s in plant.sims], [s.x2 for s in plant.sims]) == want[-1]
    assert [tuple(map(list, x)) for x in wire] == [tuple(map(list, x)) for x in want] == \
        [tuple(map(list, x)) for x in own]
    stops = backend._stops
    assert wire[-1][0][0] >= stops[0] and wire[-1][0][1] <= -stops[1]           # each held at its stop
    assert max(abs(x) for x1, _ in wire for x in x1) < stops[0] + 0.01    # beyond it by a period's travel at most
    assert abs(wire[-1][1][0]) < 0.01 and abs(wire[-1][1][1]) < 0.01
    # one joint: SimBackend's
    sim = SimBackend(dt=1e-3, seed=SEED)
    sim.sim.reset()
    want_one = [sim.home(0.3, 1.0)] * 2
    sim.write_valves(10.0, 0.0)
    want_one += [sim.read_state(1) for _ in range(periods)]
    assert [(x1[0], x2[0]) for x1, x2 in own_one] == want_one
    assert own_one[-1][0][0] >= sim._stops[0]


def test_a_frame_of_the_wrong_count_or_a_bad_number_is_refused_whole():
    for fields, why in ((["1", "2", "3"], "expected 4 numbers, got 3"), (["1", "2", "3", "4", "5"], "got 5"),
                        (["1", "nan", "3", "4"], "non-finite"), (["1", "x", "3", "4"], "could not convert")):
        with pytest.raises(ValueError, match=why):
            L.unpair(fields, 2, "state")
    for field in ("", "2.5,", "2.5,inf", "2.5;2.5"):
        with pytest.raises(ValueError):
            L.preloads_of(field)


# -- the serial arm over a pty ---------------------------------------------------------------------
def test_serial_arm_through_the_plant_side_equals_the_arm_plant_bit_for_bit(pty):
    master, path = pty
    device = fake_arm(master)
    stop = serve(device)
    backend, joints, coupling, settings = arm_backend(path)
    assert backend.capabilities.joints == 2 and SerialLineBackend.capabilities.joints == 1
    config = PlantConfig(dt=1e-3, u_o=2.5, valve_v_min=0.0, valve_v_max=10.0, command_timeout_s=10.0,
                         joints=settings)
    ticks = [0]
    side = PlantSide(backend, config, wall=lambda: ORIGIN + ticks[0] * DT_NS, clock=lambda: 0)
    try:
        backend.open()
        assert backend.identity == {"name": "pam_fake_device", "version": 1, "preload_v": (2.5, 2.75)}
        twin = ArmPlant(joints, coupling, 1e-3, seed=SEED)
        twin.reset()
        # voltages of a few digits: the host's %.9g carries them exactly (ArmPlant steps on what the line carries)
        voltages = [([round(3.0 + 0.001 * i, 3), 1.5], [1.0, round(2.0 + 0.002 * i, 3)]) for i in range(150)]
        for reset in range(2):                                     # each reset its own draw per joint
            answer, _ = side.reset()
            assert answer["x1_0"] == twin.reset() and answer["joints"] == list(NAMES)
            ticks[0] = (answer["start_ns"] - ORIGIN) // DT_NS
            state = side.tick(answer["start_ns"])
            assert state == (answer["start_ns"], tuple(answer["x1_0"]), (0.0, 0.0))     # held at the start pose
            for i, (u_l, u_r) in enumerate(voltages):
                side.command(state[0], u_l, u_r, side.command_trial)
                ticks[0] += 1
                state = side.tick(ORIGIN + ticks[0] * DT_NS)
                x1, x2 = twin.step(u_l, u_r)
                assert state[1:] == (tuple(x1), tuple(x2)), f"reset {reset}, period {i}"       # bit for bit
        assert max(abs(v) for v in x2) > 0.05 and device.counts["E"] == 0
        side.shutdown()
        assert eventually(lambda: device.u == ((2.5, 2.75), (2.5, 2.75)), 2.0)   # every valve at its joint's preload
    finally:
        backend.close()
        stop()


def test_the_fake_arm_refuses_a_valve_frame_of_another_count_and_applies_nothing(pty):
    master, path = pty
    device = fake_arm(master)
    stop = serve(device)
    backend = arm_backend(path)[0]
    try:
        backend.open()
        backend.write_joints([4.0, 4.0], [1.0, 1.0])
        for bad in (b"U 3 1\n", b"U 3 1 3 1 3 1\n", b"U 3 1 3 inf\n", b"H 0.7\n"):
            backend._write(bad)
        backend.read_joints()
        assert backend.errors == ["U: expected 4 numbers, got 2", "U: expected 4 numbers, got 6",
                                  "U: non-finite value in ['3', '1', '3', 'inf']", "H: expected 2 numbers, got 1"]
        assert device.u == ((4.0, 4.0), (1.0, 1.0))                # nothing of them applied
    finally:
        backend.close()
        stop()


def scripted_device(master, answer):
    """A device on ``master`` that answers ``?`` as a 2-joint device and every ``R <seq>`` with
    ``S <seq> <answer>``; the stop function."""
    stop = threading.Event()

    def run():
        lines = L.LineBuffer()
        while not stop.is_set():
            if not select.select([master], [], [], 0.05)[0]:
                continue
            for line in lines.feed(os.read(master, 4096)):
                kind, fields = L.decode(line)
                if kind == "?":
                    os.write(master, b"I scripted 1 2.5,2.75\n")
                elif kind == "R":
                    os.write(master, f"S {fields[0]} {answer}\n".encode())
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return lambda: (stop.set(), thread.join(2.0))


@pytest.mark.parametrize("answer,why", [("0.7 0", "state: expected 4 numbers, got 2"),
                                        ("0.7 0 0.5 0 0.1 0", "state: expected 4 numbers, got 6"),
                                        ("0.7 0 nan 0", "state: non-finite"),
                                        ("0.7 0 0.5 zero", "could not convert")])
def test_the_host_refuses_a_short_long_or_bad_state_frame_in_one_line(pty, answer, why):
    master, path = pty
    stop = scripted_device(master, answer)
    backend = arm_backend(path)[0]
    try:
        backend.open()
        with pytest.raises(DeviceError, match=why) as err:
            backend.read_joints()
        assert "\n" not in str(err.value) and str(err.value).startswith(path)
    finally:
        backend.close()
        stop()


def test_a_device_of_another_joint_count_or_preload_is_refused_at_open_naming_both(pty):
    master, path = pty
    sim = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=3)
    stop = serve(FakeDevice(master, sim, 2.5))
    try:
        arm = arm_backend(path)[0]
        with pytest.raises(DeviceError, match=r"the device drives 1 joint\(s\), the plant node is configured for 2"):
            arm.open()
        arm.close()
    finally:
        stop()
    device = fake_arm(master)
    stop = serve(device)
    try:
        one = SerialLineBackend(path, io_timeout_s=0.5, preload_v=2.5)
        with pytest.raises(DeviceError, match=r"the device drives 2 joint\(s\), the plant node is configured for 1"):
            one.open()
        one.close()
        other = arm_backend(path, extra={**ARM, "joints.elbow.u_o": 3.0})[0]
        with pytest.raises(DeviceError, match=r"device joint 1's preload 2.75 V, plant side configured for 3.0 V"):
            other.open()
        other.close()
    finally:
        stop()


def test_pam_fake_device_refuses_a_bad_arm_in_one_line(tmp_path, capsys):
    bad = tmp_path / "plant.yaml"
    bad.write_text("plant_node:\n  ros__parameters:\n    joints: a,b\n    joints.b.J: -1.0\n")
    assert fake_device_main(["--params-file", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pam_fake_device: refused: joint 1 (b): ") and "J" in err[0], err
    assert fake_device_main(["--joints", "solo"]) == 2
    assert "one joint is" in capsys.readouterr().err


def test_pam_fake_device_refuses_a_params_file_without_a_plant_node_section_in_one_line(tmp_path, capsys):
    others = tmp_path / "others.yaml"          # a params file of the other nodes only: the arm's values nowhere
    others.write_text("ilc_node:\n  ros__parameters:\n    joints: a,b\n/rig1/reference_node:\n"
                      "  ros__parameters:\n    joints: a,b\n")
    with pytest.raises(ValueError, match="no plant_node section"):    # (before main: which would serve on)
        plant_parameters_of(str(others))
    assert fake_device_main(["--params-file", str(others)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"pam_fake_device: refused: {others}: no plant_node section (plant_node: ros__parameters: ..., "
                   "under any namespace); its sections: ilc_node, /rig1/reference_node"], err
    assert fake_device_main(["--params-file", str(others), "--joints", "a,b"]) == 2     # named joints or not
    assert "no plant_node section" in capsys.readouterr().err
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("plant_node: 3\n")
    with pytest.raises(ValueError, match="not a mapping"):
        plant_parameters_of(str(scalar))
    assert fake_device_main(["--params-file", str(scalar)]) == 2
    assert "plant_node's ros__parameters are not a mapping" in capsys.readouterr().err


# -- processes ---------------------------------------------------------------------------------------
def assert_every_row_passes_per_joint(code, rows: dict, text: str, rate_hz: float = 1000.0) -> None:
    """pam_conformance on the 2-joint arm (its joints' preloads 2.5 V and 2.75 V): the rows of
    tests/test_conformance.py, the command rows once per joint, every one passing but the host's timing
    rows; the reset row answered by each joint."""
    from test_conformance import ALL_ROWS, assert_passes_the_contract

    per_joint = ALL_ROWS[ALL_ROWS.index("commands_obeyed"):]
    expected = ALL_ROWS[:ALL_ROWS.index("commands_obeyed")] + tuple(f"{r}.{j}" for j in NAMES for r in per_joint)
    assert_passes_the_contract(code, rows, text, rate_hz, expected_rows=expected)
    assert all(f"{j}: answered" in rows["reset"][1] for j in NAMES), rows["reset"][1]


def arm_params_file(tmp_path) -> str:
    from pam_bringup.experiment import write_params_file

    return write_params_file(str(tmp_path / "arm.yaml"), {"plant_node": ARM}, sim_time=False)


@pytest.mark.ros
def test_conformance_passes_every_row_per_joint_on_a_two_joint_serial_arm(tmp_path, ros_domain_id):
    from pam_bringup.processes import leftover_nodes
    from test_plant_side_serial import RIG_EXECUTABLES, conformance_on_rig

    device_args = ("--params-file", arm_params_file(tmp_path), "--seed", str(SEED))
    code, rows, check, procs = conformance_on_rig(tmp_path / "rig", {**ARM, "io_timeout_s": 0.05},
                                                  device_args)
    assert_every_row_passes_per_joint(code, {r["name"]: (r["ok"], r["detail"]) for r in rows}, check.log_text())
    assert "joints shoulder,elbow" in procs[1].log_text() and "2 joints" in procs[0].log_text()
    assert leftover_nodes(ros_domain_id, RIG_EXECUTABLES) == []


@pytest.mark.ros
def test_plant_node_refuses_a_device_of_another_joint_count_at_start_in_one_line(tmp_path, ros_domain_id):
    from pam_bringup.processes import leftover_nodes, stop_all
    from test_plant_side_serial import RIG_EXECUTABLES, start_rig

    procs = start_rig(tmp_path, dict(os.environ), driver_params=ARM, device_args=("--joints", "a,b,c"))
    try:
        assert procs[1].proc.wait(timeout=60) == 2, procs[1].log_text()
    finally:
        stop_all(procs)
    lines = [line for line in procs[1].log_text().splitlines() if "refused" in line]
    assert len(lines) == 1 and lines[0].endswith("the device drives 3 joint(s), the plant node is configured for 2 "
                                                 "(its parameter joints)"), procs[1].log_text()
    assert leftover_nodes(ros_domain_id, RIG_EXECUTABLES) == []
