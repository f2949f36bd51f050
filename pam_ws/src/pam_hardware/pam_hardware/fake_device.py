"""pam_fake_device: a simulated rig controller on a real pseudo-terminal, for trying the driver
without hardware (and for its tests).

    pam_fake_device [--link PATH] [--seed S] [--rate-hz HZ] [--x1-0-spread RAD] [--preload-v V]
    pam_fake_device --joints a,b,... [--params-file PLANT.yaml] [--link PATH] [--seed S] [--rate-hz HZ]

Opens a pty pair, prints the device path of its slave side (and makes ``--link`` a symlink to
it), and answers the line protocol of pam_hardware.line_protocol on the master side until
SIGINT/SIGTERM.  Behind the protocol is the core plant, pam_core.plant.simulator.PlantSimulator (the
object plant_node and pam_offline step).  The device samples when the host reads (``R``), as a DAQ
triggered by the host does: each read first integrates every period dt that passed since the
previous read (rounded, at least one) with the voltages last written (zero-order hold), so a
host reading once a period steps the plant once a period, as pam_offline does.  A step request
(``T seq n``, a simulator's own request: the serial backend's ``lockstep_device``) integrates exactly
the n periods the host counts instead, whatever time passed, so a plant node in lockstep steps it as
pam_offline steps its plant, on any host.  A state beyond the
model's range (3), or not finite, is first put at its end stop at rest, as the simulator backend
does (pam_core.plant.simulator.step_within_end_stops).  ``H x1`` re-draws the start state
(x1(0) = x1 + spread rand, x2(0) = 0, reset n from SeedSequence([seed, n])) and holds it until the
next ``U``, as a rig's homing loop would.

An arm (``--joints``, the names in the plant node's order): pam_core.arm's ArmPlant behind the
arm's frames (every joint in one line; the joint count in the identity), each joint's plant,
preload and draw settings the plant node's ``joints.<name>.*`` and ``arm.coupling_*`` parameters
(pam_hardware.arm_side) from ``--params-file`` (a params file of plant_node, or a flat mapping of
those parameters; the sections' defaults otherwise).  The same reads, writes and homings step it
as the simulated arm steps (ArmPlant, each joint at its end stop: reset n homes joint j with the
draws of stream j), bit for bit: the arm's
states go in full precision (the host's voltages are ``%.9g``: ArmPlant stepped on the voltages the
line carries).
No rclpy.
"""
from __future__ import annotations

import argparse
import os
import select
import signal
import sys
import time
import tty

from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator, end_stops, step_within_end_stops
from pam_hardware import line_protocol as L

NAME = "pam_fake_device"
MAX_CATCH_UP = 1000          # periods integrated at most per request (a stalled host)


class FakeDevice:
    """The device side of the protocol over ``fd`` (the pty master): ``sim`` a PlantSimulator and
    ``preload_v`` its preload (one joint), or pam_core.arm.ArmPlant and a preload per joint (an arm)."""

    def __init__(self, fd: int, sim, preload_v, clock=time.monotonic):
        self.fd, self.sim, self.clock = fd, sim, clock
        self.arm = not isinstance(sim, PlantSimulator)
        self.sims = sim.sims if self.arm else [sim]
        self.stops = end_stops(self.sims)
        self.preload_v = tuple(float(v) for v in preload_v) if self.arm else float(preload_v)
        if self.arm and len(self.preload_v) != len(self.sims):
            raise ValueError(f"{len(self.preload_v)} preload voltages for an arm of {len(self.sims)} joints")
        self.lines = L.LineBuffer()
        self.u = self._preloaded()
        self.holding = True
        self.last_read = None
        self.steps = 0
        self.counts = {"?": 0, "R": 0, "T": 0, "U": 0, "P": 0, "H": 0, "E": 0}

    @property
    def joints(self) -> int:
        return len(self.sims)

    def _preloaded(self) -> tuple:
        """The held voltages at preload: (u_o, u_o), or ((u_o_j), (u_o_j)) for an arm."""
        return (self.preload_v, self.preload_v)

    def _integrate(self, periods=None) -> None:
        """``periods`` (a step request's), or the periods since the previous read, stepped with the
        held voltages (none while holding), each joint's state beyond its range first put at its end
        stop (the simulator backend's rule)."""
        now = self.clock()
        if periods is None and self.last_read is not None:
            periods = min(max(int(round((now - self.last_read) / self.sims[0].dt)), 1), MAX_CATCH_UP)
        if periods and not self.holding:
            step_within_end_stops(self.sim, self.sims, self.stops, *self.u, periods)
            self.steps += periods
        self.last_read = now

    def _send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def _state_fields(self) -> list:
        return L.pairs([s.x1 for s in self.sims], [s.x2 for s in self.sims])

    def handle(self, raw: bytes) -> None:
        try:
            kind, fields = L.decode(raw)
        except ValueError as exc:
            return self._error(str(exc))
        n, full = self.joints, self.arm
        try:
            if kind == "?":
                preloads = L.preloads_field(self.preload_v if self.arm else [self.preload_v])
                self._send(L.encode("I", NAME, L.PROTOCOL_VERSION, preloads))
            elif kind == "R":
                if len(fields) != 1:
                    raise ValueError("R takes a sequence number")
                self._integrate()
                self._send(L.encode("S", fields[0], *self._state_fields(), full=full))
            elif kind == "T":
                self._integrate(L.step_periods(fields, MAX_CATCH_UP))
                self._send(L.encode("S", fields[0], *self._state_fields(), full=full))
            elif kind == "U":
                u_l, u_r = L.unpair(fields, n, "U")
                self.u = (tuple(u_l), tuple(u_r)) if self.arm else (u_l[0], u_r[0])
                self.holding = False
            elif kind == "P":
                self.u = self._preloaded()
            elif kind == "H":
                targets = L.finite_floats(fields, n, "H")
                for sim, target in zip(self.sims, targets):
                    sim.x1_0_base = target
                self.sim.reset()
                self.u = self._preloaded()
                self.holding = True
                self._send(L.encode("H", *self._state_fields(), full=full))
            else:
                raise ValueError(f"unknown request {kind!r}")
            self.counts[kind] += 1
        except ValueError as exc:
            self._error(str(exc))

    def _error(self, reason: str) -> None:
        self.counts["E"] += 1
        self._send(L.encode("E", reason.replace("\n", " ")))

    def serve(self, stop) -> None:
        while not stop():
            ready, _, _ = select.select([self.fd], [], [], 0.1)
            if not ready:
                continue
            try:
                data = os.read(self.fd, 4096)
            except OSError:          # EIO while no one holds the slave side open: wait for one
                time.sleep(0.01)
                continue
            for line in self.lines.feed(data):
                self.handle(line)


def plant_parameters_of(path: str) -> dict:
    """The plant node's parameters in the YAML file ``path``: a params file's ``plant_node``
    (``ros__parameters``, under any namespace), or a flat mapping; ValueError (one line) otherwise,
    a params file (a mapping of node sections) without a plant_node section included."""
    from pam_core import yaml_input

    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml_input.load(fh, path)
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a mapping of plant_node's parameters")
    plant = [section for node, section in data.items() if str(node).rsplit("/", 1)[-1] == "plant_node"]
    sections = [str(node) for node, section in data.items() if isinstance(section, dict)]
    if plant:
        data = plant[0].get("ros__parameters", plant[0]) if isinstance(plant[0], dict) else plant[0]
    elif sections:
        raise ValueError(f"{path}: no plant_node section (plant_node: ros__parameters: ..., under any "
                         f"namespace); its sections: {', '.join(sections)}")
    if not isinstance(data, dict):
        raise ValueError(f"{path}: plant_node's ros__parameters are not a mapping")
    return data


def simulated_arm(names: str, values: dict, dt: float, seed: int = 0):
    """(pam_core.arm.ArmPlant, its preload per joint) of the arm ``names`` (comma-separated, the plant
    node's ``joints``) with the plant node's ``joints.<name>.*`` / ``arm.*`` ``values`` over the
    sections' defaults (pam_hardware.arm_side); ValueError (one line) for a set the plant node refuses."""
    from pam_core import sections
    from pam_core.arm import ArmPlant
    from pam_hardware import arm_side

    joints = arm_side.joint_names(names)
    if not joints:
        raise ValueError("--joints names no joints (an arm has 2 or more)")
    table = arm_side.arm_params(joints)
    known = {spec.name for spec in table}
    merged = {**sections.defaults(table), **{k: v for k, v in values.items() if k in known}}
    arm, coupling, settings = arm_side.arm_of(joints, merged)
    return ArmPlant(arm, coupling, dt, seed), tuple(s.u_o for s in settings)


def add_arm_arguments(ap) -> None:
    """``--joints`` and ``--params-file``: a simulated device's arm (read by :func:`arm_of_arguments`)."""
    ap.add_argument("--joints", help="an arm: its joints' names, comma-separated, in the plant node's order "
                                     "(default: the params file's joints; none: one joint)")
    ap.add_argument("--params-file", help="an arm: plant_node's parameters (joints.<name>.*, arm.*) for its joints")


def arm_of_arguments(args):
    """(ArmPlant, preload per joint) of ``--joints`` / ``--params-file``, or None for one joint;
    ValueError (one line) for an arm the plant node would refuse."""
    values = plant_parameters_of(args.params_file) if args.params_file else {}
    names = args.joints if args.joints is not None else values.get("joints", "")
    return simulated_arm(names, values, 1.0 / args.rate_hz, args.seed) if names else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=NAME, description=__doc__.split("\n\n")[0])
    ap.add_argument("--link", help="make this path a symlink to the device (replaced if it exists)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="integration period 1/rate (s)")
    ap.add_argument("--substeps", type=int, default=1)
    ap.add_argument("--x1-0-spread", type=float, default=0.1, help="start pose lands within this of the target")
    ap.add_argument("--preload-v", type=float, default=PamParameters.u_o)
    add_arm_arguments(ap)
    ap.add_argument("--realtime-priority", type=int, default=0,
                    help="SCHED_FIFO priority of the device process (a microcontroller does not wait for a "
                         "loaded host); 0 = normal scheduling")
    args = ap.parse_args(argv)
    try:
        arm = arm_of_arguments(args)
    except ValueError as exc:
        print(f"{NAME}: refused: {exc}", file=sys.stderr, flush=True)
        return 2

    stopping = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stopping.append(signum))
    if args.realtime_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime_priority))
        except OSError as exc:
            print(f"{NAME}: realtime priority not applied: {exc}", flush=True)
    master, slave = os.openpty()
    tty.setraw(slave)          # the driver sets raw mode too; this keeps early bytes untouched
    path = os.ttyname(slave)
    if arm is None:
        sim = PlantSimulator(PamParameters(u_o=args.preload_v), Disturbance(), dt=1.0 / args.rate_hz,
                             substeps=args.substeps, seed=args.seed, x1_0_spread=args.x1_0_spread)
        preload = args.preload_v
    else:
        sim, preload = arm
    sim.reset()                # reset draw 0 spent at start-up (every joint's, for an arm)
    device = FakeDevice(master, sim, preload)
    if args.link:
        tmp = args.link + ".tmp"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(path, tmp)
        os.replace(tmp, args.link)
    print(f"{NAME}: serving the line protocol on {path}" + (f" (link {args.link})" if args.link else "")
          + (f", {device.joints} joints" if device.arm else ""), flush=True)
    try:
        device.serve(lambda: bool(stopping))
    finally:
        if args.link and os.path.islink(args.link):
            os.unlink(args.link)
        os.close(master)
        os.close(slave)     # the slave stays open while serving: the pty never hangs up between clients
    print(f"{NAME}: stopped; requests {device.counts}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
