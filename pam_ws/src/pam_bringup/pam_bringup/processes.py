"""Starting and stopping node processes without ``launch`` (not installable here): each node in a
process group of its own, stopped by SIGINT, then SIGTERM, then SIGKILL, so nothing is orphaned.

No rclpy import: tests and the experiment use this before (or without) a ROS context.

A node's log (``log_path``) is opened through the write layer (pam_core.durable.open_stream): a log
that cannot be created stops the start with :class:`~pam_core.durable.WriteFailed` naming it, and
PAM_WRITE_FAULTS can fail it.  What the node writes to it afterwards goes through the file
descriptor it inherited, not through this process: a full disk loses those lines (the node's own
output, not a result), and the node goes on.  A node that stops itself because one of *its* writes
failed exits with status ``durable.EXIT_WRITE_FAILED`` after one line ``... cannot write <path>:
<cause>``; :meth:`NodeProcess.write_failure` reads that back.
"""
from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import time

from pam_core import durable


def executable(package: str, name: str) -> str:
    """The console script ``name`` of ``package`` as ``ros2 run`` would find it (install/PKG/lib/PKG)."""
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        path = os.path.join(prefix, "lib", package, name)
        if prefix and os.access(path, os.X_OK):
            return path
    found = shutil.which(name)
    if found:
        return found
    raise FileNotFoundError(f"no executable {name} of package {package} (source scripts/setup.sh)")


def ros_args(params_file: str | None = None, params: dict | None = None, remaps=()) -> list[str]:
    """``--ros-args`` for a node: a params file, single parameters (-p), remappings (-r)."""
    out = ["--ros-args"]
    if params_file:
        out += ["--params-file", params_file]
    for name, value in (params or {}).items():
        if isinstance(value, bool):
            value = "true" if value else "false"
        out += ["-p", f"{name}:={value}"]
    for remap in remaps:
        out += ["-r", remap]
    return out


class NodeProcess:
    """One node process.  ``stop()`` is idempotent and always leaves no process behind."""

    def __init__(self, package: str, name: str, args=(), env: dict | None = None, log_path: str | None = None,
                 cpus=None):
        """``cpus``: the CPUs the process (and every thread it starts) may run on; None = any."""
        self.package, self.name = package, name
        self.cmd = [executable(package, name), *args]
        self.log_path = log_path
        self._log = durable.open_stream(log_path) if log_path else subprocess.DEVNULL
        self.started = time.monotonic()
        self.cpus = None if cpus is None else sorted(cpus)
        pin = None if cpus is None else (lambda: os.sched_setaffinity(0, self.cpus))   # in the child, before exec
        self.proc = subprocess.Popen(self.cmd, env=env, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=pin)
        self.pid = self.proc.pid
        self.killed = False
        self.stopped_by = None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def cpu_seconds(self) -> float:
        """User + system CPU time of the process so far (from /proc)."""
        try:
            with open(f"/proc/{self.pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            return float("nan")

    def write_failure(self) -> durable.WriteFailed | None:
        """The write that stopped this process, when it exited with ``durable.EXIT_WRITE_FAILED``:
        from the last ``cannot write <path>: <cause>`` line of its log; None otherwise."""
        if self.proc.poll() != durable.EXIT_WRITE_FAILED:
            return None
        said = [line for line in self.log_text().splitlines() if "cannot write " in line]
        if not said:
            return durable.WriteFailed(self.log_path or self.name,
                                       OSError(errno.EIO, f"{self.name} exited with status {durable.EXIT_WRITE_FAILED}"))
        path, _, cause = said[-1].split("cannot write ", 1)[1].rpartition(": ")
        code = next((n for n in errno.errorcode if os.strerror(n) == cause), errno.EIO)
        return durable.WriteFailed(path, OSError(code, cause))

    def log_text(self) -> str:
        if not self.log_path:
            return ""
        try:
            with open(self.log_path) as fh:
                return fh.read()
        except OSError:
            return ""

    def _signal_group(self, sig) -> None:
        try:
            os.killpg(self.pid, sig)
        except ProcessLookupError:
            pass

    def stop(self, timeouts=(5.0, 3.0, 2.0)) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL (each after its timeout); returns the exit code."""
        if self.alive():
            for sig, timeout in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts):
                self._signal_group(sig)
                try:
                    self.proc.wait(timeout=timeout)
                    self.stopped_by = sig.name
                    break
                except subprocess.TimeoutExpired:
                    continue
            if sig == signal.SIGKILL:
                self.killed = True
        # the group may hold children of the node; none must outlive it
        self._signal_group(signal.SIGKILL)
        if self._log is not subprocess.DEVNULL:
            self._log.close()
            self._log = subprocess.DEVNULL
        return self.proc.returncode


# Where the processes of a running stack sit (pam_experiment --placement; measured in docs/results-log.md):
#   one-core  every process (plant, ILC, reference, recorder, live view) on the first allowed CPU
#   split     the loop (plant, ILC) on the first CPU, everything else (reference, recorder, ...) on the second
#   spread    no pinning: the kernel places them
PLACEMENTS = ("one-core", "split", "spread")
LOOP_PROCESSES = ("plant_node", "ilc_node")


def loop_priorities(priority: int) -> dict:
    """{process: SCHED_FIFO priority} of the loop's two processes for ``--rt-priority P`` (0: both
    normal scheduling): the plant side at P + 1 (at most 98, the nodes' highest), the controller at
    P.  On one core at equal priorities the plant took the command only once the controller had
    finished its whole period (its bookkeeping, a signals block, a /diagnostics step after the
    command) and blocked; one above, the plant preempts the controller the moment the command is
    sent and writes it to the valves (measured: docs/results-log.md, 2026-12-21 afternoon).  The
    floor's two processes take the same two priorities (pam_bringup.floor)."""
    if priority <= 0:
        return {"plant_node": 0, "ilc_node": 0}
    from pam_ros.params import REALTIME_PRIORITY      # the nodes' range of realtime_priority

    return {"plant_node": min(priority + 1, REALTIME_PRIORITY.high), "ilc_node": priority}


def placement_cpus(placement: str) -> dict:
    """{process name: CPU set or None} for a placement; unknown names get the ``other`` entry."""
    if placement not in PLACEMENTS:
        raise ValueError(f"placement must be one of {PLACEMENTS}, got {placement!r}")
    allowed = sorted(os.sched_getaffinity(0))
    first, second = allowed[0], allowed[1] if len(allowed) > 1 else allowed[0]
    loop = other = None
    if placement == "one-core":
        loop = other = {first}
    elif placement == "split":
        loop, other = {first}, {second}
    return _Placement(loop, other)


class _Placement(dict):
    def __init__(self, loop, other):
        super().__init__({name: loop for name in LOOP_PROCESSES})
        self.other = other

    def __missing__(self, name):
        return self.other


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


def check_cpu_latency_us(us: int | None) -> None:
    """A CPU wake-up latency request is None (none) or a number of microseconds >= 0."""
    if us is not None and us < 0:
        raise ValueError(f"--cpu-latency-us must be >= 0, not {us}")


class CpuLatencyRequest:
    """A PM QoS request on the CPUs' wake-up latency, held while the object is open: idle CPUs then
    use only idle states whose exit latency is at most ``us`` microseconds (0: they poll instead of
    halting), the knob cyclictest and realtime set-ups use.  The kernel drops the request when the
    file closes (close(), the end of a ``with`` block, or the process's exit): nothing of the host
    stays changed.  ``granted``: whether the request is in force; ``note``: what happened, for the
    summary.  The price: a polling CPU is busy for the host (a VM's vCPU never yields its core),
    although the guest books that time as idle, not to any process."""

    def __init__(self, us: int | None, device: str = CPU_LATENCY_DEVICE):
        import struct

        self.us, self.fd, self.granted = us, None, False
        if us is None:
            self.note = "not requested"
            return
        check_cpu_latency_us(us)
        try:
            self.fd = os.open(device, os.O_WRONLY)
            os.write(self.fd, struct.pack("i", int(us)))
        except OSError as exc:
            self.close()
            self.note = f"{us} us requested, not granted ({device}: {exc.strerror})"
            return
        self.granted = True
        self.note = f"{us} us (held on {device} while the run lasts)"

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        self.granted = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def stop_all(processes) -> None:
    """Stop every process (SIGINT to all first, so they shut down in parallel)."""
    for p in processes:
        if p.alive():
            p._signal_group(signal.SIGINT)
    deadline = time.monotonic() + 5.0
    for p in processes:
        try:
            p.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            p.stopped_by = p.stopped_by or "SIGINT"
        except subprocess.TimeoutExpired:
            pass
    for p in processes:
        p.stop()
    if any(p.killed for p in processes):
        clean_shared_memory()


def clean_shared_memory(directory: str = "/dev/shm") -> list[str]:
    """Remove Fast DDS shared-memory segments whose owner is gone (left by a SIGKILL).

    A segment ``fastrtps_X`` is in use while some process holds the lock of ``fastrtps_X_el``;
    Fast DDS itself treats a segment whose lock can be taken as abandoned.  Only those go."""
    import fcntl

    removed = []
    try:
        entries = os.listdir(directory)
    except OSError:
        return removed
    for entry in entries:
        if not (entry.startswith("fastrtps_") and entry.endswith("_el")):
            continue
        lock = os.path.join(directory, entry)
        try:
            fh = open(lock, "rb")
        except OSError:
            continue
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue          # held: its owner is alive
        base = entry[:-3]
        for name in (base, entry, "sem." + base + "_mutex"):
            try:
                os.unlink(os.path.join(directory, name))
                removed.append(name)
            except OSError:
                pass
        fh.close()
    return removed


NODE_EXECUTABLES = ("plant_node", "reference_node", "ilc_node")


def leftover_nodes(domain_id: int, names=NODE_EXECUTABLES) -> list[int]:
    """PIDs of PAM node processes still running on ROS domain ``domain_id`` (should be none)."""
    found = []
    want = f"ROS_DOMAIN_ID={int(domain_id)}".encode()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                cmd = fh.read().split(b"\0")
            with open(f"/proc/{entry}/environ", "rb") as fh:
                env = fh.read().split(b"\0")
        except OSError:
            continue
        if want in env and any(os.path.basename(part.decode(errors="replace")) in names for part in cmd[:3]):
            found.append(int(entry))
    return found
