"""The serial backend, the rig template: pam_hardware.line_protocol over a tty (raw 8N1 via
termios, no pyserial).  docs/hardware-contract.md shows this class whole: it is all a rig owner
writes; plant_node's PlantSide does every duty around it.

One joint (from_parameters) or an arm of N joints (for_arm: capability ``joints`` = N), every joint
in one line each way; the device announces its joints in its identity (one preload per joint), and a
device of another joint count, or a preload other than the plant side's, is refused at open.

``lockstep_device``: the device is a simulator that steps on the host's count (pam_fake_device: the
protocol's T request), which gives the backend the ``lockstep`` capability (plant_node mode=lockstep
over the line, the same trial on any host); a device that does not answer a step request, as a rig
cannot, is refused at open."""
from __future__ import annotations

import os
import select
import termios
import time
import tty

from pam_core import sections
from pam_core.params import ParamSpec
from pam_hardware import line_protocol as L
from pam_hardware.backend import Capabilities, DeviceBackend, DeviceError


def configure_raw(fd: int, baud: int) -> None:
    """Raw 8N1 at ``baud``: no echo, no line editing, no CR/LF translation, no flow control."""
    speed = getattr(termios, f"B{int(baud)}", None)
    if speed is None:
        raise ValueError(f"baud rate {baud} not supported by termios")
    tty.setraw(fd, termios.TCSANOW)
    attrs = termios.tcgetattr(fd)
    attrs[2] |= termios.CLOCAL | termios.CREAD       # cflag: ignore modem lines, enable receiver
    attrs[4] = attrs[5] = speed                       # ispeed, ospeed
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


class SerialLineBackend(DeviceBackend):
    parameter_prefix = ""       # plant_node's port, baud, io_timeout_s (the rig files' names)
    parameters = (
        ParamSpec("port", "/dev/ttyACM0", "serial_line: the device's tty", read_only=True),
        ParamSpec("baud", 1000000, "serial_line: baud rate (8N1, raw)", 50, 4000000, read_only=True),
        ParamSpec("io_timeout_s", 0.005, "serial_line: longest wait for a device answer to a read (s); a late "
                  "answer is a device error (valves at preload, that period's state skipped)", 1e-4, 1.0,
                  read_only=True),
        ParamSpec("lockstep_device", False, "serial_line: the device is a simulator stepped on the host's count "
                  "(the T request: pam_fake_device), for plant_node mode=lockstep; a rig is refused at open",
                  read_only=True),
        *sections.pick(sections.PLANT, "u_o"),        # the preload voltage: must equal the device's (checked at open)
    )

    @classmethod
    def from_parameters(cls, values: dict, dt: float, seed: int = 0, first_reset: int = 0) -> "SerialLineBackend":
        return cls(values["port"], values["baud"], values["io_timeout_s"], preload_v=values["u_o"],
                   lockstep_device=values.get("lockstep_device", False))

    @classmethod
    def for_arm(cls, joints, coupling, values: dict, dt: float, seed: int = 0,
                first_reset: int = 0) -> "SerialLineBackend":
        """The device of the arm ``joints``: each joint's preload its plant's u_o (checked at open)."""
        return cls(values["port"], values["baud"], values["io_timeout_s"], preload_v=tuple(j.plant.u_o for j in joints),
                   lockstep_device=values.get("lockstep_device", False))

    def __init__(self, port: str, baud: int = 1000000, io_timeout_s: float = 0.005, preload_v=None,
                 lockstep_device: bool = False):
        """``preload_v``: the plant side's preload voltage (one joint), or a tuple of one per joint (an arm);
        ``lockstep_device``: the device steps on the host's count (module docstring)."""
        self.port, self.baud, self.io_timeout_s, self.preload_v = port, int(baud), float(io_timeout_s), preload_v
        self.joints = len(preload_v) if isinstance(preload_v, tuple) else 1
        self.lockstep_device = bool(lockstep_device)
        if isinstance(preload_v, tuple) or self.lockstep_device:
            self.capabilities = Capabilities(lockstep=self.lockstep_device, joints=self.joints)
        self.fd, self.identity, self.errors = None, None, []    # errors: the device's E lines (last 100)
        self._lines, self._pending, self._seq = L.LineBuffer(), [], 0

    def open(self) -> None:
        try:
            self.fd = os.open(self.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            configure_raw(self.fd, self.baud)
            termios.tcflush(self.fd, termios.TCIOFLUSH)
        except OSError as exc:
            self.close()
            raise DeviceError(f"cannot open {self.port}: {exc}") from exc
        _, f = self._request(L.encode("?"), "I", max(self.io_timeout_s, 1.0))
        if len(f) < 3 or f[1] != str(L.PROTOCOL_VERSION):
            raise DeviceError(f"{self.port}: device speaks {' '.join(f)}, expected protocol {L.PROTOCOL_VERSION}")
        try:
            preloads = L.preloads_of(f[2])
        except ValueError as exc:
            raise DeviceError(f"{self.port}: device identity {' '.join(f)}: {exc}") from None
        if len(preloads) != self.joints:
            raise DeviceError(f"{self.port}: the device drives {len(preloads)} joint(s), the plant node is "
                              f"configured for {self.joints} (its parameter joints)")
        self.identity = {"name": f[0], "version": int(f[1]),
                         "preload_v": preloads[0] if self.joints == 1 else tuple(preloads)}
        mine = self.preload_v if self.joints > 1 else (self.preload_v,)
        for j, (theirs, ours) in enumerate(zip(preloads, mine)):
            if ours is not None and abs(theirs - ours) > 1e-6:
                which = f"joint {j}'s " if self.joints > 1 else ""
                raise DeviceError(f"{self.port}: device {which}preload {L.preloads_field([theirs])} V, plant side "
                                  f"configured for {ours} V")
        if self.lockstep_device:
            self._check_steps()
        self.preload()

    def _check_steps(self) -> None:
        """A lockstep device answers a step request of 0 periods (its state, nothing stepped)."""
        try:
            self._sample(0)
        except DeviceError as exc:
            last = f" (it answered E {self.errors[-1]})" if self.errors else ""
            raise DeviceError(f"{self.port}: lockstep_device is set but the device does not step on the host's "
                              f"count{last}: a rig runs in realtime (mode realtime, lockstep_device false)") from exc

    def read_state(self, periods: int = 1) -> tuple[float, float]:       # the device samples now
        return self._numbers(self._sample(periods), "state")

    def write_valves(self, u_l: float, u_r: float) -> None:
        self._write(L.encode("U", u_l, u_r))

    def preload(self) -> None:
        self._write(L.encode("P"))

    def home(self, x1_target: float, timeout_s: float) -> tuple[float, float]:
        return self._numbers(self._request(L.encode("H", x1_target), "H", timeout_s)[1], "home answer")

    # -- every joint in one line (an arm; one joint: the same lines as above) ---------------------
    def read_joints(self, periods: int = 1):
        return self._per_joint(self._sample(periods), "state")

    def write_joints(self, u_l, u_r) -> None:
        self._write(L.encode("U", *L.pairs(u_l, u_r)))

    def home_joints(self, x1_targets, timeout_s: float):
        return self._per_joint(self._request(L.encode("H", *x1_targets), "H", timeout_s)[1], "home answer")

    def close(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            os.close(fd)

    # -- bytes and lines -------------------------------------------------------------------------
    def _sample(self, periods: int = 1) -> list:
        """The numbers of the S answer (after its sequence number) to a new R, or with lockstep_device
        to a new T of ``periods`` (the plant side's count on its stamp grid)."""
        self._seq = (self._seq + 1) % 1_000_000_000
        seq = str(self._seq)
        line = L.encode("T", self._seq, periods) if self.lockstep_device else L.encode("R", self._seq)
        return self._request(line, "S", self.io_timeout_s, check=lambda f: f[:1] == [seq])[1][1:]

    def _numbers(self, fields, what):
        try:
            return tuple(L.finite_floats(fields, 2, what))
        except ValueError as exc:
            raise DeviceError(f"{self.port}: {exc}") from exc

    def _per_joint(self, fields, what):
        try:
            return L.unpair(fields, self.joints, what)
        except ValueError as exc:
            raise DeviceError(f"{self.port}: {exc}") from exc

    def _write(self, data: bytes) -> None:
        if self.fd is None:
            raise DeviceError("device not open")
        view, deadline = memoryview(data), time.monotonic() + max(self.io_timeout_s, 0.05)
        while view:
            try:
                view = view[os.write(self.fd, view):]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise DeviceError(f"{self.port}: write timed out") from None
                select.select([], [self.fd], [], 0.001)
            except OSError as exc:
                raise DeviceError(f"{self.port}: write failed: {exc}") from exc

    def _request(self, line: bytes, answer: str, timeout_s: float, check=None):
        """Send ``line``; the first answer of kind ``answer`` (accepted by ``check``) as (kind, fields).
        A late answer to an earlier, timed-out request is skipped; an E line is kept in ``errors``."""
        self._write(line)
        deadline = time.monotonic() + timeout_s
        while True:
            while not self._pending:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([self.fd], [], [], left)[0]:
                    raise DeviceError(f"{self.port}: no {answer} answer to {line.strip().decode()} within {timeout_s} s")
                try:
                    data = os.read(self.fd, 4096)
                except BlockingIOError:
                    continue
                except OSError as exc:
                    raise DeviceError(f"{self.port}: read failed: {exc}") from exc
                if not data:
                    raise DeviceError(f"{self.port}: device hung up")
                self._pending.extend(self._lines.feed(data))
            try:
                kind, fields = L.decode(self._pending.pop(0))
            except ValueError:
                continue
            if kind == "E":
                self.errors = (self.errors + [" ".join(fields)])[-100:]
                if answer == "H":
                    raise DeviceError(f"{self.port}: device refused homing: {' '.join(fields)}")
            elif kind == answer and (check is None or check(fields)):
                return kind, fields
