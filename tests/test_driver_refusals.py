"""pam_experiment's driver refuses a JSON record it cannot use (not strict JSON, not an object, no
integer trial index k) on the trial summary, status and plant loop topics: counted by kind
("record") and logged, never raised out of its executor nor stored; a good record after them is
stored as it came.  Over DDS: a second node in the driver's process publishes them."""
from __future__ import annotations

import pytest
from std_msgs.msg import String

from pam_bringup.experiment import Driver
from pam_contract import contract

pytestmark = pytest.mark.ros

BAD = ('{"k": NaN}', "[1, 2]", "not json", '{"k": "3"}', '{"k": true}', '{"phase": "running"}')


def test_the_driver_counts_every_unusable_record_as_record_and_keeps_the_good_ones(ros_domain_id, capfd):
    driver = Driver("refusal_test")
    try:
        import rclpy
        stranger = rclpy.create_node("stray_publisher", context=driver.context)
        pubs = {topic: stranger.create_publisher(String, topic, qos) for topic, qos in (
            (contract.TRIAL_SUMMARY, contract.RECORD_QOS), (contract.TRIAL_STATUS, contract.LATCHED_QOS),
            (contract.PLANT_LOOP, contract.RECORD_QOS))}
        assert driver.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()), 20.0)
        n_bad = 0
        for pub in pubs.values():
            for text in BAD:            # one at a time: the status topic keeps the last record only
                pub.publish(String(data=text))
                n_bad += 1
                assert driver.spin_until(lambda: driver.refusals.counts["record"] == n_bad, 20.0), (
                    pub.topic_name, text, driver.refusals.counts)
        assert driver.summaries == {} and driver.loops == {} and driver.statuses == []
        pubs[contract.TRIAL_SUMMARY].publish(contract.json_msg({"k": 4, "status": "ok"}))
        assert driver.spin_until(lambda: 4 in driver.summaries, 20.0)
        assert driver.summaries[4] == {"k": 4, "status": "ok"} and driver.refusals.total == n_bad
        stranger.destroy_node()
    finally:
        driver.close()
    err = capfd.readouterr().err
    assert "[refusal_test] trial summary refused [record] (1 so far)" in err, err
