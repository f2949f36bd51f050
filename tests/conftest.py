"""Shared test set-up: every test module runs on a ROS domain of its own, discovery on localhost only;
the ``ros`` marker splits the suite into two lanes; the stack fixtures start and stop node processes.

    bash scripts/test.sh                 # the whole suite (both lanes)
    bash scripts/test.sh -m "not ros"    # the fast lane: no process, no DDS participant; on every
                                         # core, each property test with a tenth of its examples
                                         # (tests/lanes.py)

The ``ros`` marker (registered in pytest.ini, where ``strict_markers`` makes a misspelt marker an
error) is on every test that starts a process or a DDS participant:

- a process: anything ``subprocess`` starts (a node, a command-line tool of the stack such as
  pam_offline, pam_report or pam_experiment, a Python interpreter running a script, ``ros2``) and
  a ``multiprocessing`` worker started by ``spawn`` or ``forkserver`` (a dask worker); each takes
  seconds to come up.  A worker ``fork`` copies off this process (the offline batch runners' pool)
  starts nothing and is no process here;
- a DDS participant: an rclpy context initialised in this process (``rclpy.init``, the experiment's
  ``Driver``), which takes seconds to discover its peers and to go.

In a test without the marker (its set-up, call and teardown) the guard of tests/process_guard.py,
armed here, fails the test at the first such start and names what was started, so the fast lane
never starts one.  A whole module of process tests says so with ``pytestmark = pytest.mark.ros``;
a module that mixes both marks its process tests one by one.

Every process a test starts inherits this environment, so concurrent runs (another checkout,
a CI job, an experiment) never see each other's topics, and a module never sees the ghosts of
the previous module's nodes (a killed participant stays in the DDS graph until its lease runs out).

The stack fixtures (``ros_stack`` per test, ``module_ros_stack`` per module) open
:class:`stack.Stack` handles: node processes started from a params file in lockstep or realtime,
a driver that waits for them by matched peers, their logs, the domain; every process is stopped
at teardown (SIGINT, then SIGTERM, then SIGKILL; Fast DDS shared memory cleaned), the test passed
or not.
"""
from __future__ import annotations

import os

import pytest

import lanes
from pam_ros.isolation import claim_domain, isolated_env
from process_guard import ProcessGuard
from stack import Stacks

_session_claim = claim_domain()
os.environ.update(isolated_env(_session_claim.domain_id))

_guard = ProcessGuard()


def pytest_configure(config):
    lanes.fast_lane = config.option.markexpr.strip() == lanes.FAST_LANE_MARKEXPR
    _guard.install()


def pytest_report_header(config):
    if lanes.fast_lane:
        return (f"fast lane: property tests with 1/{lanes.FAST_LANE_SHARE} of their examples "
                f"(at least {lanes.FAST_LANE_MIN_EXAMPLES}); the whole suite runs them all")


def pytest_unconfigure(config):
    _guard.uninstall()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """The guard is armed around the set-up, call and teardown of every test not marked ``ros``."""
    _guard.arm(None if item.get_closest_marker("ros") else item.nodeid)
    try:
        return (yield)
    finally:
        _guard.arm(None)


def _phase_checked():
    """A start the guard refused fails the test even where the code under test caught the error
    (or the start came from another thread, which the guard lets through)."""
    try:
        result = yield
    except BaseException:
        _guard.arm(_guard.test)         # the test fails already: nothing more to report
        raise
    _guard.check()
    return result


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item):
    return (yield from _phase_checked())


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    return (yield from _phase_checked())


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item, nextitem):
    return (yield from _phase_checked())


@pytest.fixture(scope="module", autouse=True)
def _module_domain():
    """A fresh domain for the module, set before any of its other fixtures starts a process."""
    claim = claim_domain()
    previous = os.environ["ROS_DOMAIN_ID"]
    os.environ["ROS_DOMAIN_ID"] = str(claim.domain_id)
    try:
        yield claim.domain_id
    finally:
        os.environ["ROS_DOMAIN_ID"] = previous
        claim.release()


@pytest.fixture(scope="module")
def ros_domain_id(_module_domain) -> int:
    return _module_domain


@pytest.fixture
def ros_stack(tmp_path, _module_domain):
    """``ros_stack(params, mode="lockstep", out=None)`` -> a :class:`stack.Stack` in ``out`` (the
    test's tmp_path by default), not started yet; every stack opened is stopped at teardown and
    none of its processes may outlive it."""
    stacks = Stacks(str(tmp_path))
    yield stacks.open
    stacks.close()


@pytest.fixture(scope="module")
def module_ros_stack(tmp_path_factory, _module_domain):
    """``ros_stack`` for a module's shared stack: stopped when the module's tests are done."""
    stacks = Stacks(str(tmp_path_factory.mktemp("stack")))
    yield stacks.open
    stacks.close()


def pytest_sessionfinish(session, exitstatus):
    _session_claim.release()
