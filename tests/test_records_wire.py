"""Every typed record crosses a process boundary whole: a second process builds the trial status, the
trial summary (summary.json's entry: the verdict's sides, the controller's and the plant's loop
figures) and the plant's loop figures with pam_contract.records, publishes them on the contract's
topics with their QoS, and what this process reads from DDS is the record it was built from, in
summary.json's form."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from pam_bringup.experiment import Driver
from pam_contract import contract, records
from pam_core import strict_json
from pam_core.trial_lifecycle import new_trial_id, status_record
from test_records import FACTS, file_entry, ilc_entry, plant_loop

pytestmark = pytest.mark.ros

SENDER = """
import json, sys, time
import rclpy
from pam_contract import contract, records
build = {contract.TRIAL_STATUS: records.status_msg, contract.TRIAL_SUMMARY: records.summary_msg,
         contract.PLANT_LOOP: records.plant_loop_msg}
sent = json.loads(sys.stdin.readline())
rclpy.init()
node = rclpy.create_node("record_sender")
pubs = {t: node.create_publisher(contract.TYPES[t], t, contract.LATCHED_QOS if t == contract.TRIAL_STATUS
                                 else contract.RECORD_QOS) for t in sent}
deadline = time.monotonic() + 60.0
while any(p.get_subscription_count() < 1 for p in pubs.values()):
    rclpy.spin_once(node, timeout_sec=0.05)
    if time.monotonic() > deadline:
        sys.exit("no reader matched")
for topic, recs in sent.items():
    for rec in recs:
        pubs[topic].publish(build[topic](rec))
print("sent", flush=True)
sys.stdin.readline()            # published until the test has read them
"""
READ = {contract.TRIAL_STATUS: records.status_from, contract.TRIAL_SUMMARY: records.summary_from,
        contract.PLANT_LOOP: records.plant_loop_from}


def test_every_typed_record_read_from_another_process_is_the_record_it_was_built_from(ros_domain_id):
    entry, trace = ilc_entry()
    loop = plant_loop()
    status = status_record(3, "running", "", 5_000_000_000, 0.2, 1e-3, "paper", 0.74, FACTS, new_trial_id())
    aborted, _ = ilc_entry(k=4, x1_0=None, weights="", samples=0)
    sent = {contract.TRIAL_STATUS: [status],
            contract.TRIAL_SUMMARY: [entry, file_entry(entry, trace, status_record(3, "ended"), loop), aborted],
            contract.PLANT_LOOP: [loop]}
    wire = {topic: [strict_json.dumps(r) for r in recs] for topic, recs in sent.items()}
    driver = Driver("record_reader")
    got = {topic: [] for topic in sent}
    for topic in sent:
        qos = contract.LATCHED_QOS if topic == contract.TRIAL_STATUS else contract.RECORD_QOS
        driver.node.create_subscription(contract.TYPES[topic], topic,
                                        lambda m, t=topic: got[t].append(strict_json.dumps(READ[t](m))), qos)
    sender = subprocess.Popen([sys.executable, "-c", SENDER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    try:
        sender.stdin.write(json.dumps({t: [json.loads(text) for text in texts] for t, texts in wire.items()}) + "\n")
        sender.stdin.flush()
        assert driver.spin_until(lambda: all(len(got[t]) == len(wire[t]) for t in wire), 60.0), (got, sender.poll())
    finally:
        sender.stdin.close()
        sender.wait(timeout=20)
        driver.close()
    assert sender.returncode == 0, sender.stderr.read()
    assert got == wire
    summary = json.loads(got[contract.TRIAL_SUMMARY][1])
    assert summary["lifecycle_status"] == "ended" and summary["loop"]["warning"] and summary["ilc_states"] > 0
    assert json.loads(got[contract.TRIAL_SUMMARY][2])["J"] is None         # NaN on the wire, null in the file
