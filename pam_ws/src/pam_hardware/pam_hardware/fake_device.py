"""pam_fake_device: a simulated rig controller on a real pseudo-terminal, for trying the driver
without hardware (and for its tests).

    pam_fake_device [--link PATH] [--seed S] [--rate-hz HZ] [--x1-0-spread RAD] [--preload-v V]

Opens a pty pair, prints the device path of its slave side (and makes ``--link`` a symlink to
it), and answers the line protocol of pam_hardware.line_protocol on the master side until
SIGINT/SIGTERM.  Behind the protocol is the core plant, pam_core.plant.simulator.PlantSimulator (the
object plant_node and pam_offline step).  The device samples when the host reads (``R``), as a DAQ
triggered by the host does: each read first integrates every period dt that passed since the
previous read (rounded, at least one) with the voltages last written (zero-order hold), so a
host reading once a period steps the plant once a period, as pam_offline does.  ``H x1`` re-draws the start state (x1(0) = x1 + spread rand, x2(0) = 0, reset n from
SeedSequence([seed, n])) and holds it until the next ``U``, as a rig's homing loop would.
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
from pam_core.plant.simulator import PlantSimulator
from pam_hardware import line_protocol

NAME = "pam_fake_device"
MAX_CATCH_UP = 1000          # periods integrated at most per request (a stalled host)


class FakeDevice:
    """The device side of the protocol over ``fd`` (the pty master)."""

    def __init__(self, fd: int, sim: PlantSimulator, preload_v: float, clock=time.monotonic):
        self.fd, self.sim, self.preload_v, self.clock = fd, sim, float(preload_v), clock
        self.lines = line_protocol.LineBuffer()
        self.u = (self.preload_v, self.preload_v)
        self.holding = True
        self.last_read = None
        self.steps = 0
        self.counts = {"?": 0, "R": 0, "U": 0, "P": 0, "H": 0, "E": 0}

    def _integrate(self) -> None:
        """The periods since the previous read, stepped with the held voltages (none while holding)."""
        now = self.clock()
        if self.last_read is not None and not self.holding:
            periods = min(max(int(round((now - self.last_read) / self.sim.dt)), 1), MAX_CATCH_UP)
            for _ in range(periods):
                self.sim.step(*self.u)
            self.steps += periods
        self.last_read = now

    def _send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def handle(self, raw: bytes) -> None:
        try:
            kind, fields = line_protocol.decode(raw)
        except ValueError as exc:
            return self._error(str(exc))
        try:
            if kind == "?":
                self._send(line_protocol.encode("I", NAME, line_protocol.PROTOCOL_VERSION, self.preload_v))
            elif kind == "R":
                if len(fields) != 1:
                    raise ValueError("R takes a sequence number")
                self._integrate()
                self._send(line_protocol.encode("S", fields[0], float(self.sim.x1), float(self.sim.x2)))
            elif kind == "U":
                u_l, u_r = line_protocol.finite_floats(fields, 2, "U")
                self.u = (u_l, u_r)
                self.holding = False
            elif kind == "P":
                self.u = (self.preload_v, self.preload_v)
            elif kind == "H":
                (target,) = line_protocol.finite_floats(fields, 1, "H")
                self.sim.x1_0_base = target
                self.sim.reset()
                self.u = (self.preload_v, self.preload_v)
                self.holding = True
                self._send(line_protocol.encode("H", float(self.sim.x1), float(self.sim.x2)))
            else:
                raise ValueError(f"unknown request {kind!r}")
            self.counts[kind] += 1
        except ValueError as exc:
            self._error(str(exc))

    def _error(self, reason: str) -> None:
        self.counts["E"] += 1
        self._send(line_protocol.encode("E", reason.replace("\n", " ")))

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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=NAME, description=__doc__.split("\n\n")[0])
    ap.add_argument("--link", help="make this path a symlink to the device (replaced if it exists)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="integration period 1/rate (s)")
    ap.add_argument("--substeps", type=int, default=1)
    ap.add_argument("--x1-0-spread", type=float, default=0.1, help="start pose lands within this of the target")
    ap.add_argument("--preload-v", type=float, default=PamParameters.u_o)
    ap.add_argument("--realtime-priority", type=int, default=0,
                    help="SCHED_FIFO priority of the device process (a microcontroller does not wait for a "
                         "loaded host); 0 = normal scheduling")
    args = ap.parse_args(argv)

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
    sim = PlantSimulator(PamParameters(u_o=args.preload_v), Disturbance(), dt=1.0 / args.rate_hz,
                         substeps=args.substeps, seed=args.seed, x1_0_spread=args.x1_0_spread)
    sim.reset()
    device = FakeDevice(master, sim, args.preload_v)
    if args.link:
        tmp = args.link + ".tmp"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(path, tmp)
        os.replace(tmp, args.link)
    print(f"{NAME}: serving the line protocol on {path}" + (f" (link {args.link})" if args.link else ""),
          flush=True)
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
