"""Helpers of the node-process tests that kill nodes (the ``kill -9`` tests tests/test_safety_kill*.py,
the end of a trial a kill cut off, and the offline run with cut-off trials for the fault tests; the stack itself, restartable node by
node: tests/stack.py): a trial request that survives an answer lost to a peer's kill; the offline
run the restarted stack must equal; a watch on a directory (inotify) to kill a node at the moment
it creates a file."""
from __future__ import annotations

import ctypes
import os
import select
import struct
import time

from pam_offline.runner import build, run_trial

METRICS = ("x1_0", "J", "max_e1", "rms_e1", "max_u", "tv_u")


def request_after_kill(driver, k: int, procs) -> None:
    """Trial k requested; right after a peer's kill -9 the service answer can be lost although the
    request was served (Fast DDS), so a lost answer is judged by the status the reference publishes."""
    try:
        assert driver.request_trial()["k"] == k
    except RuntimeError:
        assert driver.spin_until(lambda: any(s["k"] == k and s["phase"] == "running" for s in driver.statuses),
                                 10.0, procs)


def publisher_gids(driver, topic: str) -> set:
    """The endpoint gids of ``topic``'s publishers in the driver's graph."""
    return {bytes(i.endpoint_gid) for i in driver.node.get_publishers_info_by_topic("/" + topic)}


def wait_for_replaced_publisher(driver, topic: str, before: set, procs, timeout: float = 60.0) -> None:
    """Until the driver's graph holds exactly one publisher of ``topic``: a named one whose gid was
    not in ``before`` (a restarted node's), the killed node's gone.  The killed node's publisher stays
    in the graph until its DDS lease runs out (about 20 s, measured).  Asking for a trial before then
    races the reference node's own view: while it still sees only the dead publisher, it takes the
    reset (the graph looks like the stack's) and then aborts the trial when the restarted node's
    publisher shows up (the graph guard), a correct abort that a test must not provoke by chance.
    Once the dead publisher is gone here, the reference node has seen the new one long before
    (discovery takes milliseconds, the lease seconds); should it still see the dead one, it refuses
    the reset and pam_experiment's driver asks again."""
    from pam_core.graph_guard import UNNAMED, full_name

    def replaced():
        infos = driver.node.get_publishers_info_by_topic("/" + topic)
        return len(infos) == 1 and bytes(infos[0].endpoint_gid) not in before and \
            full_name(infos[0].node_namespace, infos[0].node_name) != UNNAMED
    assert driver.spin_until(replaced, timeout, procs), \
        f"{topic}: the killed node's publisher not replaced by one new one within {timeout} s"


def cut_off_by_the_restart(driver, k: int, procs) -> None:
    """Trial k, cut off by a ``kill -9`` of the ILC node, ends aborted and unlearned once the node is
    back: the reference node's graph guard sees the restarted node's publisher on pam/valve_command
    (a new publisher during the trial) and aborts it; should the restarted node's own report come
    first, it says the trial was already under way; should the restart take longer than the reference
    node's supervision margin, the reference node aborts the trial as a silent controller's."""
    from pam_core.graph_guard import APPEARED

    def aborted():
        return [s for s in driver.statuses if s["k"] == k and s["phase"] == "aborted"]
    assert driver.spin_until(lambda: k in driver.summaries or aborted(), 60.0, procs)
    if k in driver.summaries:
        reason = driver.summaries[k]["reason"]
        assert driver.summaries[k]["status"] == "aborted" and ("already under way" in reason or APPEARED in reason)
    else:
        # (named /ilc_node, or unnamed when the guard saw the endpoint before the node's name); a restart
        # slower than the supervision margin (a loaded host: 2 CPU hogs here) meets the silent controller's abort
        assert aborted()[0]["reason"].startswith((f"{APPEARED}: pam/valve_command from ",
                                                  f"controller silent: no summary of trial {k} ")), aborted()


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
