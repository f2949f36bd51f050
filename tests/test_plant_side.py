"""Every plant-side duty of pam_hardware.plant_side.PlantSide, once, against every backend: the
simulator, the serial line template over a real pty (pam_hardware.fake_device in a thread, the
core plant behind it), and the fault injector wrapping each (all faults off: a pass-through).
No ROS, no processes: the time the duties see is a clock the test drives (the device's own time
is real).  What the valves got is read at the device: the simulator's held voltages, the fake
device's."""
from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from pam_core import sections
from pam_core.loop_stats import LoopStats, TrialLoop, period_jitter_ms
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator
from pam_hardware.backend import DeviceError
from pam_hardware.backends import BACKEND_KINDS, backend_class, make_backend
from pam_hardware.fake_device import FakeDevice
from pam_hardware.faults import FaultInjector, Faults
from pam_hardware.plant_side import LOOP_SETTLE, PlantConfig, PlantSide
from pam_hardware.serial_line import SerialLineBackend
from pam_hardware.sim_backend import SimBackend

U_O = PamParameters.u_o
DT_NS = 1_000_000
ORIGIN = 10_000_000_000
KINDS = ("names", "length", "non_finite", "stamp_backwards", "reference_grid", "encoding")


class Clock:
    """The monotonic clock the duties see (ns), moved by the test."""

    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t

    def advance(self, s: float):
        self.t += int(s * 1e9)


class Rig:
    """One backend under test, the PlantSide over it, and what reached the valves."""

    def __init__(self, backend, applied, lockstep=False, **config):
        self.backend, self._applied, self.clock, self.logs = backend, applied, Clock(), []
        backend.open()
        cfg = PlantConfig(dt=1e-3, u_o=U_O, valve_v_min=0.0, valve_v_max=10.0, command_timeout_s=0.1,
                          lockstep=lockstep, **config)
        self.n = 0
        self.side = PlantSide(backend, cfg, wall=lambda: ORIGIN + self.n * DT_NS, log=lambda lv, text: self.logs.append((lv, text)),
                              clock=self.clock, bad_kinds=KINDS)

    def applied(self):
        return self._applied()

    def tick(self, late_s: float = 0.0, periods: int = 1):
        """The next grid tick (``periods`` on, ``late_s`` late), 1 ms on the duties' clock."""
        self.n += periods
        self.clock.advance(1e-3 * periods)
        return self.side.tick(ORIGIN + self.n * DT_NS + int(late_s * 1e9))

    def log_text(self):
        return "\n".join(t for _, t in self.logs)


@pytest.fixture
def fake_device():
    master, slave = os.openpty()
    device = FakeDevice(master, PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=3), U_O)
    stop = threading.Event()
    thread = threading.Thread(target=device.serve, args=(stop.is_set,), daemon=True)
    thread.start()

    def halt():
        stop.set()
        thread.join(timeout=2.0)
    try:
        yield device, os.ttyname(slave), halt
    finally:
        stop.set()
        thread.join(timeout=2.0)
        os.close(master)
        os.close(slave)


def _sim():
    b = SimBackend(dt=1e-3, seed=3)
    return b, lambda: b.u


def _serial(fake):
    device, path, _ = fake
    b = SerialLineBackend(path, io_timeout_s=0.5, preload_v=U_O)

    def applied():
        b.read_state()          # a round trip: every line written before it has been handled
        return device.u
    return b, applied


BACKENDS = ("sim", "serial_line", "faults(sim)", "faults(serial_line)")


@pytest.fixture(params=BACKENDS)
def rig(request):
    name = request.param
    inner = "serial_line" if "serial" in name else "sim"
    fake = request.getfixturevalue("fake_device") if inner == "serial_line" else None
    backend, applied = _serial(fake) if fake else _sim()
    if name.startswith("faults"):
        backend = FaultInjector(backend)
    r = Rig(backend, applied)
    r.name = name
    yield r
    r.side.shutdown()


def started(rig):
    """A reset, then the trial's first state (the held start pose): (answer, first state)."""
    answer, _ = rig.side.reset()
    state = rig.tick()
    assert state[0] == answer["start_ns"]
    return answer, state


# -- the duties, each against every backend ------------------------------------------------------
def test_states_are_stamped_on_the_fixed_grid_and_a_late_tick_reads_over_the_periods_it_skipped(rig):
    stamps = [rig.tick(late_s=j * 1e-4)[0] for j in range(4)]          # up to 0.3 ms late: same grid
    assert stamps == [ORIGIN + n * DT_NS for n in range(1, 5)]
    late = rig.tick(periods=3)                                         # two grid periods skipped
    assert late[0] == ORIGIN + 7 * DT_NS and rig.side.loop.overruns == 2
    again = rig.side.tick(ORIGIN + 7 * DT_NS)                          # a second tick in the same period
    assert again[0] == ORIGIN + 8 * DT_NS                              # never a repeated stamp
    rig.n = 8
    answer, _ = rig.side.reset()
    rig.n += 3                                                         # homing took 3 periods
    assert answer["start_ns"] == ORIGIN + 9 * DT_NS                    # the period after it was home...
    assert rig.tick()[0] == answer["start_ns"]                         # ...and the first state after it


def test_reset_answers_the_start_state_the_grid_stamp_and_the_plant_facts_and_holds_the_pose(rig):
    rig.tick()
    answer, state = started(rig)
    assert set(answer) == {"x1_0", "x2_0", "start_ns", "reset_index", "trial_id", "dt", "u_o", "valve_v_min", "valve_v_max"}
    assert (answer["dt"], answer["u_o"], answer["valve_v_min"], answer["valve_v_max"]) == (1e-3, U_O, 0.0, 10.0)
    assert answer["reset_index"] == 0 and answer["start_ns"] == ORIGIN + 2 * DT_NS
    assert abs(answer["x1_0"] - 0.7) <= 0.1 and answer["x2_0"] == 0.0
    for _ in range(5):                                                 # no command yet: held exactly
        assert rig.tick()[1:] == pytest.approx((answer["x1_0"], 0.0), abs=5e-9)
    assert rig.side.reset()[0]["reset_index"] == 1


def test_a_start_hold_keeps_the_pose_stamped_before_start_ns_and_the_trial_begins_at_it(rig):
    rig.tick()
    rig.side.config.start_hold_s = 0.05                  # plant_node's parameter start_hold_s
    answer, _ = rig.side.reset()
    assert answer["start_ns"] == ORIGIN + (2 + 50) * DT_NS      # the next period, then 50 more
    held = [rig.tick() for _ in range(50)]               # the hold: the grid's own stamps, before start_ns
    assert [s[0] for s in held] == [ORIGIN + n * DT_NS for n in range(2, 52)]
    assert all(s[1:] == pytest.approx((answer["x1_0"], 0.0), abs=5e-9) for s in held)
    rig.side.command(held[-1][0], 9.0, 1.0, rig.side.command_trial)    # answers a state of the hold
    assert rig.side.refused.get("outside_window") == 1 and rig.applied() == (U_O, U_O)
    first = rig.tick()
    assert first[0] == answer["start_ns"] and first[1:] == pytest.approx((answer["x1_0"], 0.0), abs=5e-9)
    rig.side.command(first[0], 9.0, 1.0, rig.side.command_trial)       # sample 0's answer: written
    assert rig.applied() == (9.0, 1.0)
    # a tick that jumps past the promised period still carries start_ns; the grid catches up after it
    rig.n += 200
    answer, _ = rig.side.reset()
    late = rig.tick(periods=60)
    assert late[0] == answer["start_ns"] and rig.tick()[0] == ORIGIN + rig.n * DT_NS


def test_commands_are_clamped_to_the_valve_range_and_move_the_joint(rig):
    answer, state = started(rig)
    rig.side.command(state[0], 25.0, -3.0, rig.side.command_trial)
    for _ in range(30):
        x = rig.tick()
    assert rig.applied() == (10.0, 0.0)
    assert x[2] > 0.0 and x[1] > answer["x1_0"]


def test_a_command_answering_a_state_before_the_reset_is_not_written(rig):
    rig.tick()
    old = rig.tick()[0]
    answer, _ = rig.side.reset()
    rig.side.command(old, 10.0, 0.0, rig.side.command_trial)           # stamped before the trial's window
    states = [rig.tick() for _ in range(10)]
    assert rig.applied() == (U_O, U_O) and all(s[2] == 0.0 for s in states)
    assert rig.side.holding and rig.side.refusals.nonzero() == {"outside_window": 1}


def test_refused_commands_are_counted_by_kind_logged_once_a_second_and_never_written(rig):
    answer, state = started(rig)
    for kind in ("names", "length", "non_finite", "non_finite"):
        rig.side.refuse(kind, f"a {kind} command")
    state = rig.tick()
    rig.side.command(state[0], U_O, U_O, rig.side.command_trial)       # accepted: the newest stamp
    rig.side.command(state[0] - DT_NS, 10.0, 0.0, rig.side.command_trial)   # older than the accepted one
    assert {k: n for k, n in rig.side.refused.items() if n} == {"names": 1, "length": 1, "non_finite": 2,
                                                                 "stamp_backwards": 1}
    assert rig.log_text().count("valve command refused [non_finite]") == 1      # throttled
    assert "valve command refused [non_finite] (1 so far)" in rig.log_text()
    for _ in range(5):
        rig.tick()
    assert rig.applied() == (U_O, U_O)                                 # the 10 V never reached a valve
    rig.clock.advance(1.0)
    rig.side.refuse("non_finite", "again")
    assert "valve command refused [non_finite] (3 so far)" in rig.log_text()


def test_stale_command_preloads_once_per_episode_and_the_next_command_resumes(rig):
    answer, state = started(rig)
    rig.side.command(state[0], 8.0, 1.0, rig.side.command_trial)
    rig.tick()
    assert rig.applied() == (8.0, 1.0)
    for _ in range(98):                                                # 99 ms: not yet beyond the time-out
        rig.tick()
    assert rig.side.stale_commands == 0 and rig.applied() == (8.0, 1.0)
    for _ in range(50):
        rig.tick()
    assert rig.applied() == (U_O, U_O) and rig.side.stale_commands == 1
    assert rig.log_text().count("stale command") == 1 and "(episode 1)" in rig.log_text()
    s = rig.tick()
    rig.side.command(s[0], 8.0, 1.0, rig.side.command_trial)
    rig.tick()
    assert rig.applied() == (8.0, 1.0) and "valve commands back" in rig.log_text()
    for _ in range(150):
        rig.tick()
    assert rig.side.stale_commands == 2 and rig.applied() == (U_O, U_O)


def test_a_trials_last_answer_at_preload_is_no_stale_episode(rig):
    answer, state = started(rig)
    rig.side.command(state[0], U_O, U_O, rig.side.command_trial)
    for _ in range(200):
        rig.tick()
    assert rig.side.stale_commands == 0 and "stale command" not in rig.log_text()


def test_device_errors_put_the_valves_at_preload_at_once_and_are_counted(rig):
    if not isinstance(rig.backend, FaultInjector):
        rig.backend = rig.side.backend = FaultInjector(rig.backend)    # the errors come from the injector
    answer, state = started(rig)
    rig.side.command(state[0], 8.0, 1.0, rig.side.command_trial)
    rig.tick()
    assert rig.applied() == (8.0, 1.0)
    rig.backend.set(read_errors=1.0)
    assert rig.tick() is None                                          # that period's state is skipped
    assert rig.applied() == (U_O, U_O) and rig.side.device_errors["read"] == 1
    assert "device error on read (1 so far)" in rig.log_text()
    rig.backend.set(read_errors=0.0, write_errors=1.0)
    s = rig.tick()
    rig.side.command(s[0], 8.0, 1.0, rig.side.command_trial)           # the write fails: preload stays
    rig.tick()
    assert rig.applied() == (U_O, U_O) and rig.side.device_errors["write"] == 1
    rig.backend.set(write_errors=0.0)
    s = rig.tick()
    rig.side.command(s[0], 8.0, 1.0, rig.side.command_trial)           # the next valid command writes again
    rig.tick()
    assert rig.applied() == (8.0, 1.0)
    assert rig.side.counters()["device_errors"] == 2 and rig.side.stale_commands == 0


def test_shutdown_preloads_and_closes_the_device(rig):
    answer, state = started(rig)
    rig.side.command(state[0], 8.0, 1.0, rig.side.command_trial)
    rig.tick()
    applied_before = rig.applied()
    rig.side.shutdown()
    assert applied_before == (8.0, 1.0)
    if "serial" in rig.name:
        assert rig.backend.fd is None                                  # closed: after the P line went out
    else:
        assert rig.applied() == (U_O, U_O)
    assert "stopping: valves at the preload voltage 2.5 V" in rig.log_text()
    rig.side.command(state[0] + DT_NS, 8.0, 1.0, rig.side.command_trial)   # after shutdown nothing is written
    assert rig.side.counters()["device_errors"] == 0


def test_loop_figures_of_a_trial_from_the_ticks_and_answers_the_plant_side_saw(rig):
    answer, _ = rig.side.reset()
    rig.side.trial_status({"phase": "running", "trial_id": rig.side.trial_id,
                           "k": 4, "start_ns": answer["start_ns"], "T": 0.05, "dt": 1e-3})
    records = []
    for i in range(51 + LOOP_SETTLE + 2):
        s = rig.tick()
        if i < 51 and i not in (10, 11, 12, 30):                          # 4 samples answered only after the next tick
            rig.clock.advance(2e-4)
            rig.side.command(s[0], U_O, U_O, rig.side.command_trial)
            rig.clock.advance(-2e-4)
        records.append(rig.side.loop_figures())
    due = [r for r in records if r is not None]
    assert len(due) == 1 and records.index(due[0]) == 51 + LOOP_SETTLE
    f = due[0]
    assert f["k"] == 4 and f["samples"] == 51 and f["missed"] == 4 and f["missed_run_max"] == 3
    assert f["on_time"] == pytest.approx(47 / 51)
    assert f["latency_p50_ms"] == pytest.approx(0.2) and f["latency_max_ms"] == pytest.approx(0.2)
    assert f["period_jitter_p99_ms"] == 0.0 and f["overruns"] == 0
    assert rig.side.loop_figures(final=True) is None                   # each trial's once


def test_loop_figures_carry_the_devices_own_time_per_period_its_read_and_the_answers_write():
    """A backend whose read takes 0.3 ms and whose write takes 0.1 ms on the duties' clock (a
    fieldbus's two round trips): device_io is 0.4 ms a period; a second answer adds nothing."""
    class SlowBus(SimBackend):
        def read_state(self, periods):
            rig.clock.advance(3e-4)
            return super().read_state(periods)

        def write_valves(self, u_l, u_r):
            rig.clock.advance(1e-4)
            super().write_valves(u_l, u_r)
    bus = SlowBus(dt=1e-3, seed=3)
    rig = Rig(bus, lambda: bus.u)
    rig.tick()
    answer, _ = rig.side.reset()
    rig.side.trial_status({"phase": "running", "trial_id": rig.side.trial_id,
                           "k": 0, "start_ns": answer["start_ns"], "T": 0.02, "dt": 1e-3})
    due = []
    for _ in range(21 + LOOP_SETTLE + 2):
        s = rig.tick()
        if s is not None and s[0] <= answer["start_ns"] + 20 * DT_NS:
            rig.side.command(s[0], U_O, U_O, rig.side.command_trial)
            rig.side.command(s[0], U_O, U_O, rig.side.command_trial)          # the same answer again
        due += [f for f in [rig.side.loop_figures()] if f is not None]
    f = due[0]
    assert f["samples"] == 21
    assert f["device_io_p50_ms"] == pytest.approx(0.4) and f["device_io_max_ms"] == pytest.approx(0.4)


# -- what only one backend has ---------------------------------------------------------------------
def test_lockstep_needs_a_backend_with_that_capability(fake_device):
    _, path, _ = fake_device
    serial = SerialLineBackend(path, io_timeout_s=0.5)
    cfg = PlantConfig(dt=1e-3, u_o=U_O, valve_v_min=0.0, valve_v_max=10.0, lockstep=True)
    with pytest.raises(ValueError, match="lockstep capability"):
        PlantSide(serial, cfg)
    with pytest.raises(ValueError, match="outside"):
        PlantSide(SimBackend(), PlantConfig(dt=1e-3, u_o=12.0, valve_v_min=0.0, valve_v_max=10.0))
    assert {"sim", "serial_line"} <= set(BACKEND_KINDS) and isinstance(make_backend("sim"), SimBackend)
    with pytest.raises(ValueError, match=r"unknown device backend 'canbus': must be one of the installed "
                                         r"\(pam_ws.backends\): .*serial_line, sim"):
        make_backend("canbus")


def test_each_backend_builds_itself_from_its_parameter_table():
    path = "/dev/null"          # not opened here
    values = {"a_rand": 0.0, "J": 12.0, "substeps": 2, "x1_0_spread": 0.0, "u_o": 3.0}
    sim = make_backend("sim", values, dt=2e-3, seed=7, first_reset=4)
    assert isinstance(sim, SimBackend) and (sim.sim.dt, sim.sim.substeps, sim.sim.seeds, sim.sim.resets) == (
        2e-3, 2, [7], 4)
    assert (sim.sim.params.J, sim.sim.params.u_o, sim.sim.disturbance.a_rand, sim.u_o) == (12.0, 3.0, 0.0, 3.0)
    serial = make_backend("serial_line", {"port": path, "io_timeout_s": 0.5, "baud": 115200, "u_o": U_O})
    assert isinstance(serial, SerialLineBackend)
    assert (serial.port, serial.baud, serial.io_timeout_s, serial.preload_v) == (path, 115200, 0.5, U_O)
    for kind in ("sim", "serial_line"):      # every name a backend reads is in its table
        assert {s.name for s in backend_class(kind).parameters} >= ({"port", "baud", "io_timeout_s", "u_o"}
                                                                     if kind == "serial_line" else set(values))


def test_reconfiguration_follows_the_capability():
    sim = SimBackend(dt=1e-3, seed=2)
    assert sim.capabilities.reconfigure
    before = sim.sim
    sim.reconfigure({**sections.defaults(SimBackend.parameters), "b_v": 3.0})
    assert sim.sim is before and sim.sim.params.b_v == 2.0          # applied at the next reset, not now
    with pytest.raises(ValueError):                                   # a bad set refused, the good one kept
        sim.reconfigure({**sections.defaults(SimBackend.parameters), "eps_0": 1.5})
    sim.home(0.7, 1.0)
    assert sim.sim is not before and sim.sim.params.b_v == 3.0 and sim.sim.resets == 1
    serial = SerialLineBackend("/dev/null")
    assert not serial.capabilities.reconfigure
    with pytest.raises(ValueError, match="fixed while the device is open"):
        serial.reconfigure({"u_o": 3.0})
    assert FaultInjector(sim).capabilities.reconfigure and not FaultInjector(serial).capabilities.reconfigure
    FaultInjector(sim).reconfigure({**sections.defaults(SimBackend.parameters), "b_v": 4.0})
    sim.home(0.7, 1.0)
    assert sim.sim.params.b_v == 4.0                                  # through the wrapper to the simulator


def test_lockstep_steps_exactly_once_per_command_answering_the_current_stamp_as_the_simulator_does():
    r = Rig(SimBackend(dt=1e-3, seed=5), None, lockstep=True)
    answer, state = r.side.reset()
    twin = PlantSimulator(PamParameters(), Disturbance(), dt=1e-3, seed=5)
    assert state == (answer["start_ns"], twin.reset(), 0.0)
    for i in range(50):
        u = (U_O + 0.01 * i, U_O - 0.01 * i)
        assert r.side.command(state[0] - 2 * DT_NS, 9.0, 9.0, r.side.command_trial) is None   # an old stamp: refused, no step
        state_again = r.side.read_again()
        assert state_again == state
        state = r.side.command(state[0], *u, r.side.command_trial)
        twin.step(*u)
        assert state == (answer["start_ns"] + (i + 1) * DT_NS, twin.x1, twin.x2)   # bit for bit
    # the first two old stamps are before the trial's start, the others older than the last accepted
    assert r.side.refused["outside_window"] == 2 and r.side.refused["stamp_backwards"] == 48 and r.side.steps == 50


def test_serial_device_that_stops_answering_is_a_device_error_and_the_valves_go_to_preload(fake_device):
    device, path, halt = fake_device
    r = Rig(SerialLineBackend(path, io_timeout_s=0.05, preload_v=U_O), lambda: device.u)
    answer, state = started(r)
    r.side.command(state[0], 8.0, 1.0, r.side.command_trial)
    r.tick()
    assert device.u == (8.0, 1.0)
    halt()                                                             # the device goes silent
    assert r.tick() is None and r.side.device_errors["read"] == 1
    assert "device error on read" in r.log_text() and "no S answer" in r.log_text()
    r.side.shutdown()


# -- the fault injector ---------------------------------------------------------------------------------
def injector(**faults):
    sim = SimBackend(dt=1e-3, seed=1)
    f = FaultInjector(sim, Faults(**faults), seed=0)
    f.home(0.7, 1.0)
    f.write_valves(4.0, 1.0)
    return f, sim


def test_sensor_faults_stale_frozen_offset_dropped_and_delayed():
    f, sim = injector(stale_sensor=True)
    assert [f.read_state() for _ in range(3)] == [None] * 3 and sim.sim.x2 > 0.0     # the plant ran on
    f, sim = injector(freeze_sensor=True)
    first = f.read_state()
    assert [f.read_state() for _ in range(3)] == [first] * 3 and sim.sim.x1 != first[0]
    f, sim = injector(sensor_offset=0.25)
    assert f.read_state() == (sim.sim.x1 + 0.25, sim.sim.x2)
    f, sim = injector(delay_states=2)
    got = [f.read_state() for _ in range(5)]
    f2, sim2 = injector()
    truth = [f2.read_state() for _ in range(5)]
    assert got == [None, None] + truth[:3]
    f, _ = injector(drop_states=0.3)
    lost = sum(f.read_state() is None for _ in range(2000))
    assert 500 <= lost <= 700 and f.injected["states_lost"] == lost


def test_command_faults_dropped_and_delayed_and_device_errors():
    f, sim = injector()
    f.set(drop_commands=1.0)
    f.write_valves(9.0, 0.0)
    assert sim.u == (4.0, 1.0) and f.injected["commands_lost"] == 1     # the valves keep the previous ones
    f, sim = injector()
    f.set(delay_commands=2)
    f.write_valves(9.0, 0.0)
    f.read_state()
    f.read_state()
    assert sim.u == (4.0, 1.0)
    f.read_state()
    assert sim.u == (9.0, 0.0)                                          # applied 2 periods late
    f.write_valves(7.0, 0.0)
    f.preload()                                                         # preload passes at once, drops the queue
    f.read_state(5)
    assert sim.u == (U_O, U_O)
    f, _ = injector()
    f.set(read_errors=1.0, write_errors=1.0)
    with pytest.raises(DeviceError, match="injected read error"):
        f.read_state()
    with pytest.raises(DeviceError, match="injected write error"):
        f.write_valves(1.0, 1.0)
    assert Faults(read_errors=1.0).active() == {"read_errors": 1.0} and Faults().active() == {}


# -- the loop figures' arithmetic ----------------------------------------------------------------------
def test_period_jitter_is_one_definition_the_p99_of_the_deviation_from_the_nominal_interval():
    intervals = np.array([1.0e6] * 98 + [1.2e6, 3.0e6])
    assert period_jitter_ms(intervals, 1e6) == pytest.approx(0.2)       # nearest rank: the 99th of 100
    assert period_jitter_ms([1e6, 3e6, 1e6], [1e6, 3e6, 1e6]) == 0.0     # a skipped state spans 3 dt: no jitter
    assert period_jitter_ms([2e6, 4e6], None) == pytest.approx(1.0)      # no clock held: against the mean
    assert np.isnan(period_jitter_ms([], 1e6))
    stats = LoopStats(1e-3, clock=lambda: 0)
    for t in np.concatenate([[0], np.cumsum(intervals)]).astype(np.int64):
        stats.tick(int(t))
    assert stats.window(10.0, now_ns=int(np.sum(intervals))).jitter_p99_ms == pytest.approx(0.2)


def test_trial_loop_counts_late_answers_their_longest_run_and_skipped_periods():
    loop = TrialLoop(DT_NS)
    for i in range(10):
        t = i * DT_NS + (300_000 if i == 5 else 0)                   # tick 5 is 0.3 ms late
        loop.tick(i * DT_NS, t, t - i * DT_NS)
        if i not in (2, 3, 7):
            loop.answer(i * DT_NS, t + 100_000)
    loop.overrun(2)
    f = loop.figures(0, 0, 9)
    assert (f["samples"], f["missed"], f["missed_run_max"], f["overruns"]) == (10, 3, 2, 2)
    assert f["latency_max_ms"] == pytest.approx(0.1) and f["period_jitter_p99_ms"] == pytest.approx(0.3)
    assert f["tick_lateness_p99_ms"] == pytest.approx(np.percentile([0.0] * 9 + [0.3], 99))
    assert loop.figures(0, 0, 4)["samples"] == 5 and TrialLoop(DT_NS).figures(0, 0, 9) is None


def test_loop_figures_wait_for_the_answer_to_a_state_read_after_a_stall_past_the_trials_end(rig):
    """A tick that comes 60 periods late near the end of a trial (a serial read that stalled) jumps
    past sample N + LOOP_SETTLE at once; the figures wait LOOP_SETTLE ticks for the controller's
    answer to that state, and the trial spans samples 0..N, the stalled periods counted missed."""
    answer, _ = rig.side.reset()
    rig.side.trial_status({"phase": "running", "trial_id": rig.side.trial_id,
                           "k": 2, "start_ns": answer["start_ns"], "T": 0.05, "dt": 1e-3})
    records = []
    s = rig.tick()
    for i in range(40):                                                # samples 0-39 answered on time
        rig.clock.advance(2e-4)
        rig.side.command(s[0], U_O, U_O, rig.side.command_trial)
        rig.clock.advance(-2e-4)
        records.append(rig.side.loop_figures())
        s = rig.tick()
    s = rig.tick(periods=60)                                           # the stall: sample 40 -> 100
    assert rig.side.loop_figures() is None                             # not yet: its answer is on its way
    rig.clock.advance(2e-4)
    rig.side.command(s[0], U_O, U_O, rig.side.command_trial)           # the answer to the state after the stall
    rig.clock.advance(-2e-4)
    for _ in range(LOOP_SETTLE + 1):
        records.append(rig.side.loop_figures())
        rig.tick()
    due = [r for r in records if r is not None]
    assert len(due) == 1, due
    f = due[0]
    assert f["samples"] == 51 and f["missed"] == 11 and f["overruns"] >= 59, f     # samples 40-50 missed


def _answer_samples_0_to_49(rig, k):
    """Trial k of T = 0.05 s (N = 50) with samples 0-49 answered on time; returns (reset answer, the
    state just read: sample 50 = N, unanswered)."""
    answer, _ = rig.side.reset()
    rig.side.trial_status({"phase": "running", "trial_id": rig.side.trial_id,
                           "k": k, "start_ns": answer["start_ns"], "T": 0.05, "dt": 1e-3})
    s = rig.tick()
    for i in range(50):
        rig.clock.advance(2e-4)
        rig.side.command(s[0], U_O, U_O, rig.side.command_trial)
        rig.clock.advance(-2e-4)
        assert rig.side.loop_figures() is None
        s = rig.tick()
    return answer, s


def test_a_reset_served_before_the_answer_to_the_last_sample_still_gives_the_whole_trial(rig):
    """The reset service and the command topic are served in either order: a reset taken after the
    grid passed sample N, before the answer to sample N arrived, still ends a trial that ran to its
    end: its window is 0..N, sample N missed."""
    _answer_samples_0_to_49(rig, 3)
    rig.tick()                                                         # past sample 50 = N, unanswered
    f = rig.side.loop_figures(final=True)                              # the next reset comes first
    assert f["samples"] == 51 and f["missed"] == 1 and f["missed_run_start"] == 50, f
    # a reset within a trial (aborted early: the grid has not reached N) keeps the answered span
    answer, _ = rig.side.reset()
    rig.side.trial_status({"phase": "running", "trial_id": rig.side.trial_id,
                           "k": 4, "start_ns": answer["start_ns"], "T": 0.05, "dt": 1e-3})
    s = rig.tick()
    for i in range(10):
        rig.side.command(s[0], U_O, U_O, rig.side.command_trial)
        s = rig.tick()
    f = rig.side.loop_figures(final=True)
    assert f["k"] == 4 and f["samples"] == 10, f


def test_a_reset_served_at_sample_n_before_its_answer_and_the_next_tick_still_gives_the_whole_trial(rig):
    """The same race one period earlier: the ILC's summary of sample N reaches the reference node,
    and its reset reaches the plant, before the command of sample N and before the next tick.  The
    state of sample N was read: the trial ran to its end, window 0..N, sample N missed."""
    answer, s = _answer_samples_0_to_49(rig, 1)
    assert s[0] == answer["start_ns"] + 50 * 1_000_000                # the state of sample 50 = N was read
    f = rig.side.loop_figures(final=True)                              # the reset, before anything else
    assert f["k"] == 1 and f["samples"] == 51 and f["missed"] == 1 and f["missed_run_start"] == 50, f


def test_faults_switched_off_at_runtime_pass_readings_and_writes_through_as_the_device_gives_them():
    f, sim = injector()
    f.set(freeze_sensor=True, delay_states=1, delay_commands=3)
    bare = SimBackend(dt=1e-3, seed=1)                   # the same device, never wrapped
    bare.home(0.7, 1.0)
    bare.write_valves(4.0, 1.0)
    f.read_state()
    bare.read_state()
    assert f.read_state() is not None
    bare.read_state()
    f.write_valves(9.0, 0.0)                            # queued: applied 3 reads later
    f.set(freeze_sensor=False, delay_states=0, delay_commands=0)
    bare.write_valves(9.0, 0.0)                         # the queued write is due at the next read now
    assert f.read_state() == bare.read_state()           # and the reading is live again
    assert sim.u == (9.0, 0.0)
    f.write_valves(6.0, 2.0)                            # no delay now: this write at once
    bare.write_valves(6.0, 2.0)
    assert sim.u == (6.0, 2.0)
    assert [f.read_state() for _ in range(5)] == [bare.read_state() for _ in range(5)]
    assert f.injected == dict.fromkeys(f.injected, 0)
