"""Shared test set-up: every test module runs on a ROS domain of its own, discovery on localhost only.

Every process a test starts inherits this environment, so concurrent runs (another checkout,
a CI job, an experiment) never see each other's topics, and a module never sees the ghosts of
the previous module's nodes (a killed participant stays in the DDS graph until its lease runs out).
"""
from __future__ import annotations

import os

import pytest

from pam_ros.isolation import claim_domain, isolated_env

_session_claim = claim_domain()
os.environ.update(isolated_env(_session_claim.domain_id))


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


def pytest_sessionfinish(session, exitstatus):
    _session_claim.release()
