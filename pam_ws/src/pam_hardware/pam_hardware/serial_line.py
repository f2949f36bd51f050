"""The serial backend: pam_hardware.line_protocol over a tty (raw mode, termios; no pyserial)."""
from __future__ import annotations

import os
import select
import termios
import time
import tty

from pam_hardware import line_protocol as L
from pam_hardware.backend import DeviceBackend, DeviceError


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
    def __init__(self, port: str, baud: int = 1000000, io_timeout_s: float = 0.005, preload_v: float | None = None):
        self.port, self.baud, self.io_timeout_s = port, int(baud), float(io_timeout_s)
        self.expected_preload = preload_v
        self.fd = None
        self._lines = L.LineBuffer()
        self._pending = []
        self._seq = 0
        self.errors = []            # E lines the device sent (newest last, at most 100)
        self.identity = None

    # -- bytes --------------------------------------------------------------------------------
    def open(self) -> None:
        try:
            self.fd = os.open(self.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            configure_raw(self.fd, self.baud)
            termios.tcflush(self.fd, termios.TCIOFLUSH)
        except OSError as exc:
            self.close()
            raise DeviceError(f"cannot open {self.port}: {exc}") from exc
        kind, fields = self._request(L.encode("?"), "I", max(self.io_timeout_s, 1.0))
        if len(fields) < 3 or int(fields[1]) != L.PROTOCOL_VERSION:
            raise DeviceError(f"{self.port}: device speaks {' '.join(fields)}, expected protocol "
                              f"{L.PROTOCOL_VERSION}")
        self.identity = {"name": fields[0], "version": int(fields[1]), "preload_v": float(fields[2])}
        if self.expected_preload is not None and abs(self.identity["preload_v"] - self.expected_preload) > 1e-6:
            raise DeviceError(f"{self.port}: device preload {self.identity['preload_v']} V, driver configured "
                              f"for {self.expected_preload} V")
        self.preload()

    def _write(self, data: bytes) -> None:
        if self.fd is None:
            raise DeviceError("device not open")
        view = memoryview(data)
        deadline = time.monotonic() + max(self.io_timeout_s, 0.05)
        while view:
            try:
                n = os.write(self.fd, view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise DeviceError(f"{self.port}: write timed out") from None
                select.select([], [self.fd], [], 0.001)
            except OSError as exc:
                raise DeviceError(f"{self.port}: write failed: {exc}") from exc

    def _read_line(self, deadline: float):
        while not self._pending:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return None
            ready, _, _ = select.select([self.fd], [], [], left)
            if not ready:
                return None
            try:
                data = os.read(self.fd, 4096)
            except BlockingIOError:
                continue
            except OSError as exc:
                raise DeviceError(f"{self.port}: read failed: {exc}") from exc
            if not data:
                raise DeviceError(f"{self.port}: device hung up")
            self._pending.extend(self._lines.feed(data))
        return self._pending.pop(0)

    def _request(self, line: bytes, answer: str, timeout_s: float, check=None):
        """Send ``line``, return the first answer of kind ``answer`` (accepted by ``check``)."""
        self._write(line)
        deadline = time.monotonic() + timeout_s
        while True:
            raw = self._read_line(deadline)
            if raw is None:
                raise DeviceError(f"{self.port}: no {answer} answer to {line.strip().decode()} within {timeout_s} s")
            try:
                kind, fields = L.decode(raw)
            except ValueError:
                continue
            if kind == "E":
                self.errors = (self.errors + [" ".join(fields)])[-100:]
                if answer == "H":
                    raise DeviceError(f"{self.port}: device refused homing: {' '.join(fields)}")
                continue
            if kind == answer and (check is None or check(fields)):
                return kind, fields
            # a late answer to an earlier, timed-out request: skip it

    # -- the backend interface -------------------------------------------------------------------
    def read_state(self) -> tuple[float, float]:
        self._seq = (self._seq + 1) % 1_000_000_000
        seq = str(self._seq)
        _, fields = self._request(L.encode("R", self._seq), "S", self.io_timeout_s,
                                  check=lambda f: len(f) >= 1 and f[0] == seq)
        try:
            x1, x2 = L.finite_floats(fields[1:], 2, "state")
        except ValueError as exc:
            raise DeviceError(f"{self.port}: {exc}") from exc
        return x1, x2

    def write_valves(self, u_l: float, u_r: float) -> None:
        self._write(L.encode("U", u_l, u_r))

    def preload(self) -> None:
        self._write(L.encode("P"))

    def home(self, x1_target: float, timeout_s: float) -> tuple[float, float]:
        _, fields = self._request(L.encode("H", x1_target), "H", timeout_s)
        try:
            x1, x2 = L.finite_floats(fields, 2, "home answer")
        except ValueError as exc:
            raise DeviceError(f"{self.port}: {exc}") from exc
        return x1, x2

    def close(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)
            finally:
                self.fd = None
