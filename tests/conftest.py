"""Shared test set-up: the whole run on a ROS domain of its own, discovery on localhost only.

Every process a test starts inherits this environment, so concurrent runs (another checkout,
a CI job, an experiment) never see each other's topics.
"""
from __future__ import annotations

import os

import pytest

from pam_common.isolation import claim_domain, isolated_env

_claim = claim_domain()
os.environ.update(isolated_env(_claim.domain_id))


@pytest.fixture(scope="session")
def ros_domain_id() -> int:
    return _claim.domain_id


def pytest_sessionfinish(session, exitstatus):
    _claim.release()
