"""pam_line_floor: what the link under the serial path costs on this host, without the stack.

    pam_line_floor [--rate-hz HZ] [--n N] [--links pty,pipe] [--realtime-priority P]

One request line and one answer line (the line protocol's ``R <seq>`` and ``S <seq> <x1> <x2>``)
between two processes, once a period at ``--rate-hz``, over a pseudo-terminal in raw mode (the link
the serial backend and pam_fake_device use: the kernel's tty layer moves each line through its
flip buffer and a worker thread) and over a pair of pipes (the same two processes without the tty
layer).  It prints each link's round trip (p50, p90, p99, max) and the share of round trips longer
than half a period: a request/answer period of plant_node over that link can be no better.  The
answering process does nothing else (no simulator): a floor, to read the serial path's loop figures
against (docs/hardware-contract.md).  No rclpy.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import tty

REQUEST, ANSWER = b"R 1\n", b"S 1 0.5 0.1\n"


def _links(kind: str):
    """(host write fd, host read fd, device read fd, device write fd, every fd) of a link."""
    if kind == "pty":
        master, slave = os.openpty()
        tty.setraw(slave)
        return slave, slave, master, master, (master, slave)
    if kind == "pipe":
        to_dev_r, to_dev_w = os.pipe()
        to_host_r, to_host_w = os.pipe()
        return to_dev_w, to_host_r, to_dev_r, to_host_w, (to_dev_r, to_dev_w, to_host_r, to_host_w)
    raise ValueError(f"link must be pty or pipe, not {kind!r}")


def _answer(fd_in: int, fd_out: int) -> None:
    """The device side: one answer per request line, until the host closes the link (an empty read,
    or EIO on a pty's master)."""
    try:
        while data := os.read(fd_in, 4096):
            os.write(fd_out, ANSWER * data.count(b"\n"))
    except OSError:
        pass


def round_trips(kind: str, rate_hz: float, n: int, priority: int = 0) -> list:
    """``n`` round trips (s, sorted) over a new link of ``kind``, one a period at ``rate_hz``; the
    answering child is gone when it returns."""
    host_w, host_r, dev_r, dev_w, fds = _links(kind)
    pid = os.fork()
    if pid == 0:                                   # the child answers, then exits (never returns here)
        try:
            for fd in fds:
                if fd not in (dev_r, dev_w):
                    os.close(fd)
            if priority:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            _answer(dev_r, dev_w)
        finally:
            os._exit(0)
    try:
        for fd in fds:
            if fd not in (host_w, host_r):
                os.close(fd)
        period, out = 1.0 / rate_hz, []
        due = time.perf_counter()
        for _ in range(n):
            due += period
            time.sleep(max(0.0, due - time.perf_counter()))
            t0 = time.perf_counter()
            os.write(host_w, REQUEST)
            got = b""
            while not got.endswith(b"\n"):
                got += os.read(host_r, 4096)
            out.append(time.perf_counter() - t0)
    finally:
        for fd in {host_w, host_r}:
            os.close(fd)
        os.waitpid(pid, 0)
    return sorted(out)


def line(kind: str, trips: list, rate_hz: float) -> str:
    q = lambda p: trips[min(len(trips) - 1, int(p * len(trips)))] * 1e6   # noqa: E731
    late = sum(t > 0.5 / rate_hz for t in trips) / len(trips)
    return (f"[{kind}] {len(trips)} round trips at {rate_hz:g} Hz: p50 {q(0.5):.0f} us, p90 {q(0.9):.0f} us, "
            f"p99 {q(0.99):.0f} us, max {trips[-1] * 1e6:.0f} us; over half a period {100 * late:.2f} %")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_line_floor", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--n", type=int, default=5000, help="round trips per link")
    ap.add_argument("--links", default="pty,pipe", help="comma-separated: pty, pipe")
    ap.add_argument("--realtime-priority", type=int, default=0, help="SCHED_FIFO priority of both sides (0: normal)")
    args = ap.parse_args(argv)
    if args.rate_hz <= 0 or args.n < 1 or not 0 <= args.realtime_priority <= 98:
        print("pam_line_floor: refused: --rate-hz > 0, --n >= 1, --realtime-priority 0-98", file=sys.stderr)
        return 2
    try:
        if args.realtime_priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime_priority))
        for kind in args.links.split(","):
            print(line(kind, round_trips(kind, args.rate_hz, args.n, args.realtime_priority), args.rate_hz), flush=True)
    except (ValueError, OSError) as exc:
        print(f"pam_line_floor: refused: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
