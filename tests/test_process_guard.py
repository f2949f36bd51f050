"""The guard that keeps the fast lane free of processes (tests/process_guard.py): armed with a test's
id it refuses a subprocess, a spawned multiprocessing worker and an rclpy context before they
start, naming the test and what it started; a refusal caught on its way, or a start let through in
another thread, still fails the test at the check; disarmed it lets everything start.

Each test installs a guard of its own over the suite's (so it refuses first) and removes it after."""
from __future__ import annotations

import multiprocessing
import subprocess
import threading

import pytest

from process_guard import ProcessGuard

TEST_ID = "tests/test_elsewhere.py::test_unmarked"
REFUSED = pytest.fail.Exception


@pytest.fixture
def guard():
    g = ProcessGuard()
    g.install()
    try:
        yield g
    finally:
        g.uninstall()


def test_an_armed_guard_refuses_a_subprocess_before_it_runs_naming_the_test_and_the_command(guard):
    guard.arm(TEST_ID)
    # a program that does not exist: had it been started, FileNotFoundError would be raised instead
    with pytest.raises(REFUSED, match=rf"^{TEST_ID} is not marked ros but starts a process "
                                      r"\(/no/such/program --flag\): mark it @pytest\.mark\.ros"):
        subprocess.run(["/no/such/program", "--flag"])
    guard.arm(None)


def test_an_armed_guard_refuses_an_rclpy_context_before_it_is_initialised(guard):
    from rclpy.context import Context

    guard.arm(TEST_ID)
    ctx = Context()
    with pytest.raises(REFUSED, match="initialises an rclpy context"):
        ctx.init()
    assert not ctx.ok()
    guard.arm(None)


def test_an_armed_guard_refuses_a_spawned_worker_but_not_a_fork_copy(guard):
    guard.arm(TEST_ID)
    with pytest.raises(REFUSED, match=r"starts a multiprocessing spawn process"):
        multiprocessing.get_context("spawn").Process(target=print).start()
    fork = multiprocessing.get_context("fork").Process(target=int)
    fork.start()
    fork.join(10)
    assert fork.exitcode == 0
    assert len(guard.refused) == 1 and "spawn process" in guard.refused[0]     # the fork copy: no refusal
    guard.arm(None)


def test_a_refusal_the_code_under_test_caught_still_fails_at_the_check(guard):
    guard.arm(TEST_ID)
    try:
        subprocess.Popen(["/no/such/program"])
    except BaseException:            # what a careless caller does
        pass
    with pytest.raises(REFUSED, match=r"starts a process \(/no/such/program\)"):
        guard.check()
    guard.check()                    # reported once
    guard.arm(None)


@pytest.mark.ros
def test_a_start_from_another_thread_goes_ahead_and_fails_at_the_check(guard):
    guard.arm(TEST_ID)
    done = []
    worker = threading.Thread(target=lambda: done.append(subprocess.run(["true"]).returncode))
    worker.start()
    worker.join(30)
    assert done == [0]               # a library waiting for its worker would otherwise wait for ever
    with pytest.raises(REFUSED, match=r"starts a process \(true\)"):
        guard.check()
    guard.arm(None)


@pytest.mark.ros
def test_a_disarmed_guard_lets_a_process_start(guard):
    guard.arm(None)
    assert subprocess.run(["true"]).returncode == 0
    guard.check()
