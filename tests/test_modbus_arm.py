"""The Modbus TCP backend for an arm (pam_modbus.register_map's arm map, MAP_VERSION 2) against
pymodbus's own server with pam_core.arm's ArmPlant behind it (pam_modbus.sim_server.SimulatedArm):
the one-joint map is unchanged; every joint's state in one read and every valve in one write; the
device's arm through PlantSide equal to ArmPlant bit for bit for the same set-points, the host's
readings to half a count; a device of another joint count, or another joint's preload, refused
at open naming both; a device fault preloads every valve.  The process test (marked ros) runs
pam_conformance on plant_node over ``modbus_tcp`` on ``pam_modbus_sim --joints``: every row per joint."""
from __future__ import annotations

import pytest

from pam_core import sections
from pam_core.arm import ArmPlant
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator
from pam_hardware import arm_side
from pam_hardware.backend import DeviceError
from pam_hardware.backends import backend_class
from pam_hardware.fake_device import simulated_arm
from pam_hardware.plant_side import PlantConfig, PlantSide
from pam_modbus import register_map as rm
from pam_modbus.sim_server import ServerThread, SimulatedArm, SimulatedJoint
from test_modbus import eventually
from test_serial_arm import ARM, DT_NS, NAMES, ORIGIN, SEED, arm_values

SCALING = rm.Scaling()


def served_arm(extra=ARM):
    plant, preloads = simulated_arm(",".join(NAMES), extra, 1e-3, SEED)
    plant.reset()                                   # the start-up draw, as pam_modbus_sim spends it
    device = SimulatedArm(plant, SCALING, preloads, clock=lambda: 0.0)     # one period stepped per read
    return device, ServerThread(device).start()


def arm_backend(server, extra=ARM):
    joints, coupling, settings = arm_side.arm_of(NAMES, arm_values(NAMES, extra))
    cls = backend_class("modbus_tcp")
    values = {**sections.defaults(cls.parameters), "port": server.port, "timeout_s": 0.5}
    return cls.for_arm(joints, coupling, values, 1e-3), joints, coupling, settings


def test_the_one_joint_map_is_unchanged_and_the_arm_map_extends_it():
    assert (rm.ANGLE, rm.VELOCITY, rm.STATUS, rm.ERROR, rm.SAMPLE, rm.HOME_DONE, rm.MAP_ID, rm.MAP_VERSION,
            rm.PRELOAD, rm.STATE_BLOCK, rm.INPUT_COUNT) == (0, 2, 4, 5, 6, 7, 8, 9, 10, 7, 11)
    assert (rm.VALVE_LEFT, rm.VALVE_RIGHT, rm.HOME_TARGET, rm.HOME_REQUEST, rm.HOLDING_COUNT) == (0, 1, 2, 4, 5)
    assert rm.MAP_VERSION_VALUE == 1 and rm.ARM_MAP_VERSION == 2
    assert rm.joint_offsets(0) == (rm.ANGLE, rm.VELOCITY, rm.PRELOAD) and rm.joint_offsets(1) == (12, 14, 16)
    assert rm.joint_offsets(3) == (22, 24, 26) and rm.arm_input_count(4) == 27
    assert rm.arm_input_count(rm.MAX_ARM_JOINTS) <= 125            # one Modbus read (at most 125 registers)
    assert rm.ARM_HOME_TARGETS == 2 * rm.MAX_ARM_JOINTS and rm.ARM_HOLDING_COUNT - rm.ARM_HOME_TARGETS <= 123


def test_the_modbus_arm_through_the_plant_side_equals_the_arm_plant(monkeypatch):
    device, server = served_arm()
    backend, joints, coupling, settings = arm_backend(server)
    requests = []
    for name in ("read_input_registers", "write_registers"):          # every call's Modbus requests
        real = getattr(backend.client, name)
        monkeypatch.setattr(backend.client, name,
                            lambda *a, _real=real, _name=name, **kw: requests.append((_name, a[0], kw.get("count")
                                                                                      or len(a[1]))) or _real(*a, **kw))
    config = PlantConfig(dt=1e-3, u_o=2.5, valve_v_min=0.0, valve_v_max=10.0, command_timeout_s=10.0, joints=settings)
    ticks = [0]
    side = PlantSide(backend, config, wall=lambda: ORIGIN + ticks[0] * DT_NS, clock=lambda: 0)
    try:
        backend.open()
        assert backend.capabilities.joints == 2 and backend_class("modbus_tcp").capabilities.joints == 1
        assert backend.identity == {"map_version": 2, "joints": 2, "preload_v": (2.5, 2.75)}
        twin = ArmPlant(joints, coupling, 1e-3, seed=SEED)
        twin.reset()
        half = (0.5 / SCALING.angle_counts_per_rad, 0.5 / SCALING.velocity_counts_per_rad_s)
        for reset in range(2):
            answer, _ = side.reset()
            x1 = twin.reset()
            assert answer["x1_0"] == pytest.approx(x1, abs=half[0]) and answer["joints"] == list(NAMES)
            ticks[0] = (answer["start_ns"] - ORIGIN) // DT_NS
            state = side.tick(answer["start_ns"])
            for i in range(60):
                u_l, u_r = [round(3.0 + 0.001 * i, 3), 1.5], [1.0, round(2.0 + 0.002 * i, 3)]   # whole mV: exact counts
                requests.clear()
                side.command(state[0], u_l, u_r, side.command_trial)
                ticks[0] += 1
                state = side.tick(ORIGIN + ticks[0] * DT_NS)
                assert requests == [("write_registers", rm.VALVE_LEFT, 4),
                                    ("read_input_registers", rm.ANGLE, rm.arm_input_count(2))]    # one each
                x1, x2 = twin.step(u_l, u_r)
                assert [s.x1 for s in device.plant.sims] == x1 and [s.x2 for s in device.plant.sims] == x2   # bit for bit
                assert state[1] == pytest.approx(x1, abs=half[0]) and state[2] == pytest.approx(x2, abs=half[1])
        side.shutdown()
        assert device.counts == ((2500, 2500), (2750, 2750))       # every valve at its joint's preload
    finally:
        backend.close()
        server.stop()


def test_the_modbus_arms_register_offsets_are_computed_once_when_the_backend_is_made_not_every_period(monkeypatch):
    device, server = served_arm()
    backend = arm_backend(server)[0]
    counted = {"arm_input_count": 0, "joint_offsets": 0}
    for name in counted:                      # from here on, each call of the map's functions counted
        real = getattr(rm, name)
        monkeypatch.setattr(rm, name, lambda *a, _real=real, _name=name: counted.__setitem__(_name, counted[_name] + 1)
                            or _real(*a))
    try:
        backend.open()
        backend.home_joints([0.0, 0.5], 1.0)
        for i in range(20):
            backend.write_joints([round(3.0 + 0.01 * i, 2), 1.5], [1.0, 2.0])
            x1, x2 = backend.read_joints(1)
            sims = device.plant.sims                                   # each joint read where the device has it
            assert x1 == [SCALING.angle(SCALING.angle_registers(s.x1)) for s in sims]
            assert x2 == [SCALING.velocity(SCALING.velocity_registers(s.x2)) for s in sims]
            assert device.counts[0][0] == 3000 + 10 * i and device.counts[1] == (1500, 2000)
        assert device.steps == 20
        assert counted == {"arm_input_count": 0, "joint_offsets": 0}
    finally:
        backend.close()
        server.stop()


def test_pam_modbus_sim_refuses_a_params_file_without_a_plant_node_section_in_one_line(tmp_path, capsys):
    from pam_hardware.fake_device import plant_parameters_of
    from pam_modbus.sim_server import main as modbus_sim_main

    others = tmp_path / "others.yaml"
    others.write_text("ilc_node:\n  ros__parameters:\n    joints: a,b\n")
    with pytest.raises(ValueError, match="no plant_node section"):    # (before main: which would serve on)
        plant_parameters_of(str(others))
    assert modbus_sim_main(["--params-file", str(others)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pam_modbus_sim: refused: ") and \
        f"{others}: no plant_node section" in err[0] and "its sections: ilc_node" in err[0], err


def test_a_device_of_another_joint_count_or_preload_is_refused_at_open_naming_both():
    sim = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=3)
    server = ServerThread(SimulatedJoint(sim, SCALING, 2.5)).start()
    try:
        with pytest.raises(DeviceError, match=r"the device drives 1 joint\(s\), the plant node is configured for 2"):
            arm_backend(server)[0].open()
    finally:
        server.stop()
    device, server = served_arm()
    try:
        cls = backend_class("modbus_tcp")
        one = cls.from_parameters({**sections.defaults(cls.parameters), "port": server.port, "timeout_s": 0.5}, 1e-3)
        with pytest.raises(DeviceError, match=r"the device drives 2 joint\(s\), the plant node is configured for 1"):
            one.open()
        with pytest.raises(DeviceError, match=r"device joint 1's preload 2.75 V \(2750 counts\), plant side "
                                              r"configured for 3.0 V \(3000 counts\)"):
            arm_backend(server, {**ARM, "joints.elbow.u_o": 3.0})[0].open()
    finally:
        server.stop()


@pytest.mark.parametrize("fault,why", [("out_of_range", "register out of range: joint 0: angle"),
                                       ("device_error", "device reports error 1"),
                                       ("exception", "Modbus exception response 4")])
def test_a_device_fault_preloads_every_valve_at_once(fault, why):
    device, server = served_arm()
    backend, _, _, settings = arm_backend(server)
    logs = []
    config = PlantConfig(dt=1e-3, u_o=2.5, valve_v_min=0.0, valve_v_max=10.0, command_timeout_s=10.0, joints=settings)
    ticks = [0]
    side = PlantSide(backend, config, wall=lambda: ORIGIN + ticks[0] * DT_NS, clock=lambda: 0,
                     log=lambda level, text: logs.append(text))
    try:
        backend.open()
        answer, _ = side.reset()
        ticks[0] = (answer["start_ns"] - ORIGIN) // DT_NS
        state = side.tick(answer["start_ns"])
        side.command(state[0], [4.0, 4.0], [1.0, 1.0], side.command_trial)
        assert device.counts == ((4000, 1000), (4000, 1000))
        device.set_fault(fault)
        ticks[0] += 1
        assert side.tick(ORIGIN + ticks[0] * DT_NS) is None                # the period's state skipped
        assert eventually(lambda: device.counts == ((2500, 2500), (2750, 2750)), 2.0)
        assert side.device_errors["read"] == 1 and any(why in line for line in logs), logs
    finally:
        backend.close()
        server.stop()


@pytest.mark.ros
def test_conformance_passes_every_row_per_joint_on_a_two_joint_modbus_arm(tmp_path, ros_domain_id):
    from pam_bringup.processes import leftover_nodes
    from test_modbus import MODBUS_EXECUTABLES, MODBUS_RATE_HZ, conformance_over_modbus
    from test_serial_arm import arm_params_file, assert_every_row_passes_per_joint

    sim_args = ("--params-file", arm_params_file(tmp_path), "--seed", str(SEED))
    code, rows, text, plant_log = conformance_over_modbus(tmp_path / "rig", ARM, sim_args)
    assert_every_row_passes_per_joint(code, rows, text, MODBUS_RATE_HZ)
    assert "plant up: backend=modbus_tcp" in plant_log and "joints shoulder,elbow" in plant_log
    assert leftover_nodes(ros_domain_id, MODBUS_EXECUTABLES) == []
