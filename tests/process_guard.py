"""The guard that keeps the fast lane free of processes (tests/conftest.py says what counts as one).

While armed with a test's id, :class:`ProcessGuard` refuses, with a message that names the test and
what it started:

- ``subprocess.Popen`` (so also ``subprocess.run`` and every ``NodeProcess``);
- a ``multiprocessing`` process started by ``spawn`` or ``forkserver`` (a ``fork`` copy is allowed);
- the initialisation of an rclpy context (``rclpy.init``, a ``Driver``), when rclpy is installed.

In the main thread the refusal is raised where the start happens (``pytest.fail``: a
BaseException, which an ``except Exception`` in the code under test does not swallow).  In another
thread (a library starting its workers, which would wait for them for ever) the start goes ahead
and is only recorded.  Either way :meth:`check`, after the test's set-up, call and teardown, fails
the test with the first refusal.
"""
from __future__ import annotations

import multiprocessing.popen_forkserver
import multiprocessing.popen_spawn_posix
import subprocess
import threading

import pytest

HOW_TO_MARK = ("mark it @pytest.mark.ros (a module of process tests: pytestmark = pytest.mark.ros); "
               "tests/conftest.py says what the marker means")


def _command(args) -> str:
    if isinstance(args, (str, bytes)):
        return args if isinstance(args, str) else args.decode(errors="replace")
    return " ".join(map(str, args))[:300]


class ProcessGuard:
    """Patches the three ways to start a process or a DDS participant; refuses them while armed."""

    def __init__(self):
        self.test = None            # the id of the running test the guard holds to its lane, or None
        self.refused = []           # what it refused since the last check
        self._saved = []

    def arm(self, test_id: str | None) -> None:
        self.test = test_id
        self.refused = []

    def refuse(self, what: str) -> None:
        """Fail the armed test: it started ``what`` without the ``ros`` marker."""
        if self.test is None:
            return
        message = f"{self.test} is not marked ros but {what}: {HOW_TO_MARK}"
        self.refused.append(message)
        if threading.current_thread() is threading.main_thread():
            pytest.fail(message)

    def check(self) -> None:
        """Fail now if a start was refused (caught on its way, or let through in another thread)."""
        if self.refused:
            message, self.refused = self.refused[0], []
            pytest.fail(message)

    def install(self) -> None:
        guard = self

        def popen_init(original):
            def __init__(self, args, *rest, **kwargs):
                guard.refuse(f"starts a process ({_command(args)})")
                original(self, args, *rest, **kwargs)
            return __init__

        def launch(original, method):
            def _launch(self, process_obj):
                guard.refuse(f"starts a multiprocessing {method} process ({process_obj.name})")
                return original(self, process_obj)
            return _launch

        self._patch(subprocess.Popen, "__init__", popen_init)
        self._patch(multiprocessing.popen_spawn_posix.Popen, "_launch", lambda o: launch(o, "spawn"))
        self._patch(multiprocessing.popen_forkserver.Popen, "_launch", lambda o: launch(o, "forkserver"))
        try:
            from rclpy.context import Context
        except ImportError:
            return

        def context_init(original):
            def init(self, *args, **kwargs):
                guard.refuse("initialises an rclpy context (a DDS participant)")
                return original(self, *args, **kwargs)
            return init

        self._patch(Context, "init", context_init)

    def _patch(self, owner, name: str, wrap) -> None:
        original = getattr(owner, name)
        self._saved.append((owner, name, original))
        setattr(owner, name, wrap(original))

    def uninstall(self) -> None:
        while self._saved:
            owner, name, original = self._saved.pop()
            setattr(owner, name, original)
