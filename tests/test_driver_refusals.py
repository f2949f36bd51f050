"""pam_experiment's driver refuses a typed record it cannot use (a phase outside TrialStatus's
constants, a trial length that is not finite, an oversize text) on the trial summary, status and
plant loop topics: counted by kind and logged, never raised out of its executor nor stored; a good
record after them is stored as it came.  Over DDS: a second node in the driver's process publishes
them."""
from __future__ import annotations

import math

import pytest
from pam_interfaces.msg import PlantLoop, TrialStatus, TrialSummary

from pam_bringup.experiment import Driver
from pam_contract import contract, records

pytestmark = pytest.mark.ros

LONG = "x" * (records.TEXT_MAX + 1)
BAD = {contract.TRIAL_SUMMARY: [(TrialSummary(k=1, reason=LONG), "record"), (TrialSummary(k=2, weights=LONG), "record")],
       contract.TRIAL_STATUS: [(TrialStatus(k=1, phase=9, dt=1e-3, duration=1.0), "record"),
                               (TrialStatus(k=1, phase=TrialStatus.RUNNING, dt=1e-3, duration=math.nan), "non_finite"),
                               (TrialStatus(k=1, dt=1e-3, duration=1.0, reason=LONG), "record")],
       contract.PLANT_LOOP: [(PlantLoop(k=1, warning=LONG), "record")]}


def test_the_driver_counts_every_unusable_record_by_kind_and_keeps_the_good_ones(ros_domain_id, capfd):
    driver = Driver("refusal_test")
    try:
        import rclpy
        stranger = rclpy.create_node("stray_publisher", context=driver.context)
        pubs = {topic: stranger.create_publisher(contract.TYPES[topic], topic, qos) for topic, qos in (
            (contract.TRIAL_SUMMARY, contract.RECORD_QOS), (contract.TRIAL_STATUS, contract.LATCHED_QOS),
            (contract.PLANT_LOOP, contract.RECORD_QOS))}
        assert driver.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()), 20.0)
        n_bad = 0
        for topic, pub in pubs.items():
            for msg, kind in BAD[topic]:        # one at a time: the status topic keeps the last record only
                before = driver.refusals.counts[kind]
                pub.publish(msg)
                n_bad += 1
                assert driver.spin_until(lambda: driver.refusals.counts[kind] == before + 1, 20.0), (
                    pub.topic_name, msg, driver.refusals.counts)
        assert driver.summaries == {} and driver.loops == {} and driver.statuses == []
        good = TrialSummary(k=4, status="ok", j=0.01, x1_0=math.nan)
        pubs[contract.TRIAL_SUMMARY].publish(good)
        assert driver.spin_until(lambda: 4 in driver.summaries, 20.0)
        assert driver.summaries[4] == records.summary_from(good) and driver.refusals.total == n_bad
        assert driver.summaries[4]["status"] == "ok" and driver.summaries[4]["x1_0"] is None
        stranger.destroy_node()
    finally:
        driver.close()
    err = capfd.readouterr().err
    assert "[refusal_test] trial summary refused [record] (1 so far)" in err, err
    assert "[refusal_test] trial status refused [non_finite] (1 so far)" in err, err


def test_discovered_by_refuses_in_one_line_when_the_node_is_never_heard(ros_domain_id):
    """Driver.discovered_by (run_trials waits on it before its first goal) ends at its time-out with
    the node named, when no /diagnostics of that node comes."""
    driver = Driver("discovery_test")
    try:
        with pytest.raises(RuntimeError, match=r"^no_such_node did not discover this process's new readers "
                                               r"within 0.5 s \(no /diagnostics of it heard\)$"):
            driver.discovered_by("no_such_node", 0.5)
    finally:
        driver.close()
