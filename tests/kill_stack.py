"""Helpers of the node-process tests (the ``kill -9`` tests tests/test_safety_kill*.py, and the
offline run with cut-off trials for the fault tests): the three node processes in
lockstep, restartable one by one; a trial request that survives an answer lost to a peer's kill;
the offline run the restarted stack must equal; a watch on a directory (inotify) to kill a node at
the moment it creates a file."""
from __future__ import annotations

import ctypes
import os
import select
import signal
import struct
import time

from sensor_msgs.msg import JointState

from pam_bringup.experiment import Driver, write_params_file
from pam_bringup.processes import NodeProcess, clean_shared_memory, ros_args, stop_all
from pam_contract import contract as C
from pam_offline.runner import build, run_trial

METRICS = ("x1_0", "J", "max_e1", "rms_e1", "max_u", "tv_u")


class LockstepStack:
    """The three node processes (lockstep, restartable one by one) and a driver that also follows
    the sample index the ILC node computes (pam/ilc/state)."""

    def __init__(self, out: str, params: dict):
        self.path = write_params_file(os.path.join(out, "params.yaml"), params, sim_time=True)
        self.logs = os.path.join(out, "logs")
        os.makedirs(self.logs)
        self.runs, self.procs, self.driver, self.samples = 0, [], None, []

    def start(self, pkg: str, exe: str) -> NodeProcess:
        self.runs += 1
        p = NodeProcess(pkg, exe, ros_args(self.path), env=dict(os.environ),
                        log_path=os.path.join(self.logs, f"{exe}_{self.runs}.log"))
        self.procs.append(p)
        return p

    def up(self, order=("plant_node", "reference_node", "ilc_node")) -> Driver:
        pkgs = {"plant_node": "pam_plant", "reference_node": "pam_reference", "ilc_node": "pam_ilc"}
        for exe in order:
            self.start(pkgs[exe], exe)
        self.driver = Driver("safety_restart_test")
        self.driver.node.create_subscription(JointState, C.ILC_STATE,
                                             lambda m: self.samples.append(C.named_values_from(m)["i"]), C.LOOP_QOS)
        self.driver.wait_for_graph(60.0, self.procs)
        return self.driver

    def node(self, exe: str) -> NodeProcess:
        return [p for p in self.procs if p.name == exe][-1]

    def kill9(self, exe: str) -> NodeProcess:
        """SIGKILL to the node's process group (first thing: no delay), then reap it."""
        proc = self.node(exe)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.proc.wait(timeout=10)
        proc.stop()
        self.procs.remove(proc)
        return proc

    def trial_until_sample(self, k: int, i: int) -> None:
        """Request trial k and wait until the ILC has computed its sample i."""
        assert self.driver.request_trial()["k"] == k
        self.samples.clear()
        assert self.driver.spin_until(lambda: self.samples and self.samples[-1] >= i, 30.0, self.procs)

    def close(self) -> None:
        if self.driver is not None:
            self.driver.close()
        stop_all(self.procs)
        clean_shared_memory()


def request_after_kill(driver, k: int, procs) -> None:
    """Trial k requested; right after a peer's kill -9 the service answer can be lost although the
    request was served (Fast DDS), so a lost answer is judged by the status the reference publishes."""
    try:
        assert driver.request_trial()["k"] == k
    except RuntimeError:
        assert driver.spin_until(lambda: any(s["k"] == k and s["phase"] == "running" for s in driver.statuses),
                                 10.0, procs)


def offline_without(cfg, trials: int, cut_off=()):
    """The offline run a restarted stack must equal: trials 0 .. trials-1 of ``cfg`` on one lane,
    where a trial in ``cut_off`` (killed before it was learned) only spends the plant's reset draw.
    Returns {k: summary entry} and {k: memory after trial k} of the trials that ran."""
    plant, ctrl, valves = build(cfg)
    entries, memories = {}, {}
    for k in range(trials):
        if k in cut_off:
            plant.reset()
            continue
        entries[k] = run_trial(cfg, plant, ctrl, valves, k).summary_entry()
        memories[k] = ctrl.memory()
    return entries, memories


class DirectoryWatch:
    """inotify on one directory (Linux; libc through ctypes): the names of the files created in it,
    renamed into it or written to (each write), as it happens, without polling.  A context manager;
    watch before the file can appear."""

    IN_MODIFY, IN_MOVED_TO, IN_CREATE = 0x00000002, 0x00000080, 0x00000100
    _EVENT = struct.Struct("iIII")                 # struct inotify_event: wd, mask, cookie, len; name

    def __init__(self, directory: str):
        libc = ctypes.CDLL(None, use_errno=True)
        self.fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        if self.fd < 0:
            raise OSError(ctypes.get_errno(), "inotify_init1 failed")
        if libc.inotify_add_watch(self.fd, os.fsencode(directory), self.IN_CREATE | self.IN_MOVED_TO | self.IN_MODIFY) < 0:
            err = ctypes.get_errno()
            os.close(self.fd)
            raise OSError(err, f"inotify_add_watch({directory}) failed")

    def _names(self) -> list[str]:
        try:
            data = os.read(self.fd, 1 << 16)
        except BlockingIOError:
            return []
        names, off = [], 0
        while off < len(data):
            _, _, _, length = self._EVENT.unpack_from(data, off)
            off += self._EVENT.size
            names.append(data[off:off + length].rstrip(b"\0").decode())
            off += length
        return names

    def wait_for(self, predicate, timeout: float, procs=()) -> str | None:
        """The first name created, renamed or written to from now on for which ``predicate(name)``
        holds (None after ``timeout`` s); raises if one of ``procs`` exits meanwhile."""
        deadline = time.monotonic() + timeout
        while True:
            for name in self._names():
                if predicate(name):
                    return name
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            for p in procs:
                if not p.alive():
                    raise RuntimeError(f"{p.name} exited with status {p.proc.returncode}:\n{p.log_text()[-3000:]}")
            select.select([self.fd], [], [], min(0.05, remaining))

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
