"""pam_modbus_sim: the simulated joint behind the register map of pam_modbus.register_map, served by
pymodbus's own Modbus TCP server, for tests and demos without hardware.

    pam_modbus_sim [--host 127.0.0.1] [--port 5020] [--unit-id 1] [--seed S] [--rate-hz HZ]
                   [--x1-0-spread RAD] [--preload-v V] [--byte-order big|little] [--word-order big|little]
                   [--input-address A] [--holding-address A] [--realtime-priority P] [...scalings]
                   [--joints a,b,... [--params-file PLANT.yaml]]

Behind the registers is the core plant, pam_core.plant.simulator.PlantSimulator (the object
plant_node and pam_offline step).  The device samples when the host reads the state block (ANGLE
included): each such read first integrates every period dt that passed since the previous one
(rounded, at least one, at most MAX_CATCH_UP) with the set-points last written (zero-order hold),
as pam_fake_device does; a host reading once a period steps the plant once a period.  A state beyond
the model's range (3) is first put at the end stop with zero velocity, as the simulator backend does.  A new
HOME_REQUEST re-draws the start state (x1(0) = HOME_TARGET + spread rand, x2(0) = 0, reset n from
SeedSequence([seed, n])), puts the valves at preload and holds the pose until the next valve write.

Device faults, switched at runtime through the simulator's control unit (unit id CONTROL_UNIT, never
faulted): holding register 0 the fault (FAULTS), 1 its argument.  Input registers of the control
unit: 0-1 the valve set-points the joint applies (int16 counts), 2 holding (1/0), 3-4 state reads served,
5-6 set-point writes served (uint32, high word first).

| fault | the joint's unit answers |
|---|---|
| 1 ``exception`` | every state read with a Modbus exception response, code = the argument (default 4, device failure) |
| 2 ``out_of_range`` | state reads with ANGLE at int32's maximum (beyond any angle range) |
| 3 ``silent`` | nothing: each request is applied but its answer is never sent (the backend times out) |
| 4 ``device_error`` | state reads with STATUS FAULT and ERROR = the argument (default 1) |

Writes are applied under every fault: the backend's preload after an error reaches the valves, which
the control unit shows.

An arm (``--joints``, ``--params-file``: as pam_fake_device's, the plant node's ``joints.<name>.*``
and ``arm.*`` parameters): :class:`SimulatedArm`, pam_core.arm's ArmPlant behind the arm's map
(MAP_VERSION 2, pam_modbus.register_map).  No rclpy.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
import threading
import time

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator, end_stops, step_within_end_stops
from pam_hardware.fake_device import add_arm_arguments, arm_of_arguments
from pam_modbus import register_map as rm

NAME = "pam_modbus_sim"
MAX_CATCH_UP = 1000          # periods integrated at most per state read (a stalled host)
CONTROL_UNIT = 247
FAULTS = {0: "none", 1: "exception", 2: "out_of_range", 3: "silent", 4: "device_error"}
FAULT_CODES = {name: code for code, name in FAULTS.items()}
FC_READ_INPUT = 4


class SimulatedJoint:
    """The device: the plant behind the register map (no I/O; the server calls it)."""

    input_count, holding_count, control_count = rm.INPUT_COUNT, rm.HOLDING_COUNT, 7

    def __init__(self, sim: PlantSimulator, scaling: rm.Scaling, preload_v: float, clock=time.monotonic):
        self.sim, self.scaling, self.clock = sim, scaling, clock
        self.stops = end_stops((sim,))              # the joint's end stop, as pam_hardware.sim_backend's
        self.preload_counts = scaling.valve_counts(preload_v)
        self.counts = (self.preload_counts, self.preload_counts)
        self.u = (scaling.volts(self.preload_counts),) * 2
        self.holding, self.sample, self.home_done, self.last_read = True, 0, 0, None
        self.holding_regs = [0] * self.holding_count
        self.steps, self.reads, self.writes = 0, 0, 0
        self.fault, self.fault_arg = "none", 0

    # -- what the registers show -----------------------------------------------------------------
    def _integrate(self) -> None:
        now = self.clock()
        if self.last_read is not None and not self.holding:
            periods = min(max(int(round((now - self.last_read) / self.sim.dt)), 1), MAX_CATCH_UP)
            step_within_end_stops(self.sim, (self.sim,), self.stops, *self.u, periods)
            self.steps += periods
        self.last_read = now

    def input_registers(self, sample: bool) -> list[int]:
        """The input registers now; ``sample``: a state read (integrate, a new SAMPLE)."""
        s = self.scaling
        status, error = rm.READY | (rm.HOLDING if self.holding else 0), 0
        if sample:
            self._integrate()
            self.sample = (self.sample + 1) & rm.UINT16_MAX
            self.reads += 1
        angle = s.angle_registers(self.sim.x1)
        if sample and self.fault == "out_of_range":
            angle = s.int32_registers(rm.INT32_MAX)
        if sample and self.fault == "device_error":
            status, error = status | rm.FAULT, self.fault_arg or 1
        return (angle + s.velocity_registers(self.sim.x2)
                + [s.uint16_registers(v)[0] for v in (status, error, self.sample, self.home_done, rm.MAP_ID_VALUE,
                                                      rm.MAP_VERSION_VALUE)] + s.int16_registers(self.preload_counts))

    # -- what the host writes --------------------------------------------------------------------
    def write(self, offset: int, values: list[int]) -> None:
        """Holding registers ``offset`` .. written: valves applied, homing started."""
        before = list(self.holding_regs)
        self.holding_regs[offset:offset + len(values)] = values
        touched = range(offset, offset + len(values))
        s = self.scaling
        if rm.VALVE_LEFT in touched or rm.VALVE_RIGHT in touched:
            self.counts = (s.int16(self.holding_regs[rm.VALVE_LEFT:]), s.int16(self.holding_regs[rm.VALVE_RIGHT:]))
            self.u = (s.volts(self.counts[0]), s.volts(self.counts[1]))
            self.holding = False
            self.writes += 1
        request = s.uint16(self.holding_regs[rm.HOME_REQUEST:])
        if rm.HOME_REQUEST in touched and request != s.uint16(before[rm.HOME_REQUEST:]):
            self.home(s.angle(self.holding_regs[rm.HOME_TARGET:]), request)

    def home(self, target: float, request: int) -> None:
        self.sim.x1_0_base = float(target)
        self.sim.reset()
        self.counts = (self.preload_counts, self.preload_counts)
        self.u = (self.scaling.volts(self.preload_counts),) * 2
        self.holding, self.home_done, self.last_read = True, request, None

    def control_registers(self) -> list[int]:
        def u32(n):
            return [(n >> 16) & 0xFFFF, n & 0xFFFF]
        return [*(c & 0xFFFF for c in self.counts), int(self.holding), *u32(self.reads & 0xFFFFFFFF),
                *u32(self.writes & 0xFFFFFFFF)]

    def set_fault(self, fault: str, arg: int = 0) -> None:
        if fault not in FAULT_CODES:
            raise ValueError(f"unknown fault {fault!r}; known: {', '.join(FAULT_CODES)}")
        self.fault, self.fault_arg = fault, int(arg)


class SimulatedArm(SimulatedJoint):
    """The device of an arm: pam_core.arm.ArmPlant behind the arm's map (MAP_VERSION 2).  Each state
    read integrates the periods since the previous one on every joint's set-points (each joint's
    state beyond its range first put at its end stop), ARM_HOME_REQUEST homes every joint (reset n:
    joint j's draws of stream j) and holds them until the next valve write.  ``counts`` and ``u``
    hold a (left, right) pair per joint; the control unit's input registers 7 + 2 (j - 1) show joint
    j >= 1's set-points."""

    def __init__(self, plant, scaling: rm.Scaling, preload_v, clock=time.monotonic):
        self.plant, self.joints = plant, len(plant.sims)
        if len(preload_v) != self.joints:
            raise ValueError(f"{len(preload_v)} preload voltages for an arm of {self.joints} joints")
        self.input_count, self.holding_count = rm.arm_input_count(self.joints), rm.ARM_HOLDING_COUNT
        self.control_count = 7 + 2 * (self.joints - 1)
        self.joint_preload_counts = tuple(scaling.valve_counts(v) for v in preload_v)
        super().__init__(plant.sims[0], scaling, preload_v[0], clock)
        self.stops = end_stops(plant.sims)
        self._preloaded()

    def _preloaded(self) -> None:
        self.counts = tuple((c, c) for c in self.joint_preload_counts)
        self.u = tuple((self.scaling.volts(c),) * 2 for c in self.joint_preload_counts)

    def _integrate(self) -> None:
        now = self.clock()
        if self.last_read is not None and not self.holding:
            periods = min(max(int(round((now - self.last_read) / self.sim.dt)), 1), MAX_CATCH_UP)
            u_l, u_r = [u[0] for u in self.u], [u[1] for u in self.u]
            step_within_end_stops(self.plant, self.plant.sims, self.stops, u_l, u_r, periods)
            self.steps += periods
        self.last_read = now

    def input_registers(self, sample: bool) -> list[int]:
        regs = super().input_registers(sample) + self.scaling.uint16_registers(self.joints)
        s = self.scaling
        for sim, preload in zip(self.plant.sims[1:], self.joint_preload_counts[1:]):
            angle = s.int32_registers(rm.INT32_MAX) if sample and self.fault == "out_of_range" else \
                s.angle_registers(sim.x1)
            regs += angle + s.velocity_registers(sim.x2) + s.int16_registers(preload)
        regs[rm.MAP_VERSION] = s.uint16_registers(rm.ARM_MAP_VERSION)[0]
        return regs

    def write(self, offset: int, values: list[int]) -> None:
        before = list(self.holding_regs)
        self.holding_regs[offset:offset + len(values)] = values
        touched = range(offset, offset + len(values))
        s = self.scaling
        if any(r in touched for r in range(2 * self.joints)):
            self.counts = tuple((s.int16(self.holding_regs[2 * j:]), s.int16(self.holding_regs[2 * j + 1:]))
                                for j in range(self.joints))
            self.u = tuple((s.volts(a), s.volts(b)) for a, b in self.counts)
            self.holding = False
            self.writes += 1
        request = s.uint16(self.holding_regs[rm.ARM_HOME_REQUEST:])
        if rm.ARM_HOME_REQUEST in touched and request != s.uint16(before[rm.ARM_HOME_REQUEST:]):
            targets = [s.angle(self.holding_regs[rm.ARM_HOME_TARGETS + 2 * j:]) for j in range(self.joints)]
            self.home(targets, request)

    def home(self, targets, request: int) -> None:
        for sim, target in zip(self.plant.sims, targets):
            sim.x1_0_base = float(target)
        self.plant.reset()
        self._preloaded()
        self.holding, self.home_done, self.last_read = True, request, None

    def control_registers(self) -> list[int]:
        counts, self.counts = self.counts, self.counts[0]        # joint 0's in the one-joint layout
        try:
            regs = super().control_registers()
        finally:
            self.counts = counts
        return regs + [c & 0xFFFF for pair in counts[1:] for c in pair]


def _block(address: int, count: int) -> list:
    return [SimData(address, count=count, values=0, datatype=DataType.REGISTERS)]


def _bits() -> list:
    return [SimData(0, values=False, datatype=DataType.BITS)]


def devices(joint: SimulatedJoint, unit_id: int, input_address: int = 0, holding_address: int = 0) -> list:
    """The joint's unit and the control unit as pymodbus SimDevices whose actions drive ``joint``."""

    async def joint_action(fc, start, address, count, registers, values):
        if values is not None:                      # a write (function codes 6, 16): applied at once
            joint.write(address - holding_address, list(values))
        while joint.fault == "silent":              # the answer withheld until the fault ends (the host gave up)
            await asyncio.sleep(0.01)
        if values is not None:
            return None
        base = input_address if fc == FC_READ_INPUT else holding_address
        state_read = fc == FC_READ_INPUT and address - base <= rm.ANGLE < address - base + count
        if state_read and joint.fault == "exception":
            return ExcCodes(joint.fault_arg or ExcCodes.DEVICE_FAILURE)
        if fc == FC_READ_INPUT:
            registers[base - start:base - start + joint.input_count] = joint.input_registers(state_read)
        else:
            registers[base - start:base - start + joint.holding_count] = joint.holding_regs
        return None

    async def control_action(fc, start, address, count, registers, values):
        if values is not None:
            regs = [*registers[:2]]
            regs[address - start:address - start + len(values)] = list(values)
            fault = FAULTS.get(regs[0])
            if fault is None:
                return ExcCodes.ILLEGAL_VALUE
            joint.set_fault(fault, regs[1])
        elif fc == FC_READ_INPUT:
            registers[:joint.control_count] = joint.control_registers()
        return None

    joint_dev = SimDevice(unit_id, simdata=(_bits(), _bits(), _block(holding_address, joint.holding_count),
                                            _block(input_address, joint.input_count)), action=joint_action)
    control = SimDevice(CONTROL_UNIT, simdata=(_bits(), _bits(), _block(0, 2), _block(0, joint.control_count)),
                        action=control_action)
    return [joint_dev, control]


class ServerThread:
    """The server on ``host``:``port`` (0: any free one, ``port`` is the bound one once started) in a
    thread of its own with its own event loop: for tests in one process."""

    def __init__(self, joint: SimulatedJoint, unit_id: int = 1, host: str = "127.0.0.1", port: int = 0, **addresses):
        self.joint, self.unit_id, self.host, self.port, self.addresses = joint, unit_id, host, port, addresses
        self._ready = threading.Event()
        self._error = None
        self._thread = threading.Thread(target=self._run, name=NAME, daemon=True)

    def _run(self) -> None:
        loop = self.loop = asyncio.new_event_loop()
        try:
            self.server = loop.run_until_complete(self._listen())
        except BaseException as exc:        # reported by start()
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        loop.run_forever()
        loop.run_until_complete(self.server.shutdown())
        loop.close()

    async def _listen(self) -> ModbusTcpServer:
        server = ModbusTcpServer(devices(self.joint, self.unit_id, **self.addresses), address=(self.host, self.port))
        await server.serve_forever(background=True)
        self.port = server.transport.sockets[0].getsockname()[1]
        return server

    def start(self) -> "ServerThread":
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None or not self._ready.is_set():
            raise RuntimeError(f"{NAME}: cannot serve on {self.host}:{self.port}: {self._error}")
        return self

    def stop(self) -> None:
        if self._thread.is_alive():
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(5.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=NAME, description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=5020, help="TCP port (0: any free one, printed)")
    ap.add_argument("--unit-id", type=int, default=1)
    ap.add_argument("--input-address", type=int, default=0)
    ap.add_argument("--holding-address", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="integration period 1/rate (s)")
    ap.add_argument("--substeps", type=int, default=1)
    ap.add_argument("--x1-0-spread", type=float, default=0.1, help="start pose lands within this of the target")
    ap.add_argument("--preload-v", type=float, default=PamParameters.u_o)
    ap.add_argument("--byte-order", choices=rm.ORDERS, default="big")
    ap.add_argument("--word-order", choices=rm.ORDERS, default="big")
    ap.add_argument("--valve-counts-per-volt", type=float, default=rm.Scaling.valve_counts_per_volt)
    ap.add_argument("--angle-counts-per-rad", type=float, default=rm.Scaling.angle_counts_per_rad)
    ap.add_argument("--velocity-counts-per-rad-s", type=float, default=rm.Scaling.velocity_counts_per_rad_s)
    add_arm_arguments(ap)
    ap.add_argument("--realtime-priority", type=int, default=0,
                    help="SCHED_FIFO priority of the device process (a device does not wait for a loaded host)")
    args = ap.parse_args(argv)
    try:
        arm = arm_of_arguments(args)
    except ValueError as exc:
        print(f"{NAME}: refused: {exc}", file=sys.stderr, flush=True)
        return 2
    if args.realtime_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime_priority))
        except OSError as exc:
            print(f"{NAME}: realtime priority not applied: {exc}", flush=True)
    scaling = rm.Scaling(args.valve_counts_per_volt, args.angle_counts_per_rad, args.velocity_counts_per_rad_s,
                         args.byte_order, args.word_order)
    if arm is None:
        sim = PlantSimulator(PamParameters(u_o=args.preload_v), Disturbance(), dt=1.0 / args.rate_hz,
                             substeps=args.substeps, seed=args.seed, x1_0_spread=args.x1_0_spread)
        sim.reset()
        joint = SimulatedJoint(sim, scaling, args.preload_v)
    else:
        plant, preloads = arm
        plant.reset()              # reset draw 0 spent at start-up, every joint's
        joint = SimulatedArm(plant, scaling, preloads)
    server = ServerThread(joint, args.unit_id, args.host, args.port, input_address=args.input_address,
                          holding_address=args.holding_address)
    stopping = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stopping.set())
    try:
        server.start()
    except RuntimeError as exc:
        print(exc, file=sys.stderr, flush=True)
        return 2
    print(f"{NAME}: serving the register map on {args.host}:{server.port} unit {args.unit_id} "
          f"(control unit {CONTROL_UNIT})" + (f", {joint.joints} joints" if arm else ""), flush=True)
    while not stopping.wait(0.2):
        pass
    server.stop()
    print(f"{NAME}: stopped; state reads {joint.reads}, set-point writes {joint.writes}, steps {joint.steps}",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
