"""Strict JSON on every topic and file: what crosses a process boundary as JSON (the reset
answers), the JSON form of the typed records (trial status, summary, plant loop figures: what
pam_contract.records reads from them, as summary.json and pam_live write it) and every JSON file
pam_offline and pam_experiment write parse with a strict parser (``parse_constant`` raising on
NaN/Infinity); a value that is missing or not finite (a trial aborted before t_delta has no error
over [t_delta, T]: NaN on the typed summary) is ``null``, and the readers take it."""
from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import time

import numpy as np
import pytest

from pam_bringup.experiment import node_parameters, run
from pam_bringup.processes import leftover_nodes
from pam_contract import contract, records
from pam_core import strict_json
from pam_core.ilc.controllers import TrialSpec
from pam_offline import cli as offline_cli
from pam_offline.config import load_config

JSON_TOPICS = (contract.TRIAL_STATUS, contract.TRIAL_SUMMARY, contract.PLANT_LOOP)
READERS = {contract.TRIAL_STATUS: records.status_from, contract.TRIAL_SUMMARY: records.summary_from,
           contract.PLANT_LOOP: records.plant_loop_from}


def strict(text: str):
    def refuse(name):
        raise AssertionError(f"not strict JSON: {name} in {text[:200]}")
    return json.loads(text, parse_constant=refuse)


def test_encoder_writes_null_for_missing_or_non_finite_values_and_the_parser_refuses_nan():
    text = strict_json.dumps({"J": float("nan"), "u": [1.0, float("inf"), np.float64(-np.inf)],
                              "k": np.int64(3), "ok": np.bool_(True), "a": np.array([0.5, np.nan])})
    assert strict(text) == {"J": None, "u": [1.0, None, None], "k": 3, "ok": True, "a": [0.5, None]}
    assert contract.json_from(contract.json_msg({"x1_0": float("nan")})) == {"x1_0": None}
    for bad in ('{"J": NaN}', '{"J": Infinity}', '[-Infinity]'):
        with pytest.raises(ValueError, match="not strict JSON"):
            contract.json_from(bad)
    assert math.isnan(strict_json.number(None)) and strict_json.number(2) == 2.0


@pytest.mark.ros
def test_every_typed_record_and_reset_answer_of_a_lockstep_stack_is_strict_json_including_an_aborted_trial(
        tmp_path, ros_domain_id, ros_stack):
    cfg = load_config(None, trials=2, seed=2)
    cfg.spec = TrialSpec(T=1.5, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    params["ilc_node"]["auto_advance"] = False
    stack, raw, typed = ros_stack(params), {t: [] for t in JSON_TOPICS}, {t: [] for t in JSON_TOPICS}
    try:
        driver = stack.up("strict_json_test")
        procs = stack.procs
        for topic in JSON_TOPICS:      # (latched or kept for late joiners: nothing is missed)
            qos = contract.LATCHED_QOS if topic == contract.TRIAL_STATUS else contract.RECORD_QOS
            driver.node.create_subscription(contract.TYPES[topic], topic, lambda m, t=topic: (
                typed[t].append(m), raw[t].append(contract.json_msg(READERS[t](m)).data)), qos)
        driver.discovered_by("reference_node", 60.0, procs)   # its answer to the first request is not lost
        answers = []
        for k in (0, 1):
            if k == 1:   # trial 1: the sensor freezes, the ILC aborts it after 0.25 s, before t_delta
                assert all(r.successful for r in driver.set_parameters("/plant_node", {"fault.freeze_sensor": True},
                                                                       procs))
            deadline = time.monotonic() + 20.0
            while True:      # (asked again while the reference node has not yet discovered the plant's service)
                fut = driver.trial_reset.call_async(driver.Trigger.Request())
                assert driver.spin_until(fut.done, 10.0, procs), "no answer"
                if fut.result().success or "not available" not in fut.result().message:
                    break
                assert time.monotonic() < deadline, fut.result()
                driver.spin_until(lambda: False, 0.2, procs)
            assert fut.result().success, fut.result()
            answers.append(fut.result().message)
            assert driver.spin_until(lambda k=k: k in driver.summaries, 60.0, procs)
        assert driver.spin_until(lambda: any('"aborted"' in t and '"k": 1' in t for t in raw[contract.TRIAL_STATUS]),
                                 10.0, procs)
    finally:
        stack.close()
    assert leftover_nodes(ros_domain_id) == []
    assert driver.summaries[0]["status"] == "ok"
    aborted = driver.summaries[1]
    assert aborted["status"] == "aborted" and "frozen sensor" in aborted["reason"], aborted
    summaries = [strict(t) for t in raw[contract.TRIAL_SUMMARY]]
    assert [s["k"] for s in summaries] == [0, 1]
    assert summaries[1]["max_e1"] is None and summaries[1]["rms_e1"] is None      # no sample in [t_delta, T]
    assert "NaN" not in raw[contract.TRIAL_SUMMARY][1] and math.isnan(typed[contract.TRIAL_SUMMARY][1].max_e1)
    statuses = [strict(t) for t in raw[contract.TRIAL_STATUS]]
    assert {(s["k"], s["phase"]) for s in statuses} >= {(0, "running"), (0, "ended"), (1, "running"), (1, "aborted")}
    for text in raw[contract.PLANT_LOOP]:
        assert strict(text)["k"] in (0, 1)
    assert [strict(a)["k"] for a in answers] == [0, 1]


def test_every_json_file_pam_offline_writes_is_strict_with_trials_stopped_before_t_delta(tmp_path, capsys):
    out = tmp_path / "offline"
    cfg_path = tmp_path / "cfg.yaml"
    # a joint that soon moves faster than 0.65 rad/s (the references stay below 0.63 rad/s, inside the
    # reach): the barrier law's trials stop before t_delta (no error there: null)
    cfg_path.write_text("trial: {T: 1.0, t_delta: 0.5}\nlimits: {velocity_limit: 0.65}\n")
    assert offline_cli.main(["--config", str(cfg_path), "--trials", "2", "--seed", "1", "--out", str(out),
                             "--compare", "--quiet"]) == 0
    files = sorted(glob.glob(str(out / "**" / "*.json"), recursive=True))
    assert {os.path.relpath(f, out) for f in files} >= {"summary.json", "comparison.json", "pid/summary.json",
                                                        "pd_ilc/summary.json"}
    nulls = 0
    for f in files:
        text = open(f).read()
        strict(text)
        nulls += text.count("null")
    stopped = [t for f in files if f.endswith("summary.json") for t in strict(open(f).read())["trials"]
               if t["status"] != "ok"]
    assert any(t["max_e1"] is None for t in stopped), stopped
    assert nulls > 0
    printed = capsys.readouterr().out               # and the printed summary reads them back: no NaN shown
    assert "== barrier: no trial completed (0/2 trials)" in printed and "nan" not in printed, printed


@pytest.mark.ros
def test_the_summary_json_pam_experiment_writes_is_strict_with_a_trial_stopped_before_t_delta(tmp_path):
    cfg = load_config(None, trials=1, seed=0)
    cfg.spec = TrialSpec(T=3.0, dt=1e-3, t_delta=2.5, b_eps=0.15)
    # the joint soon moves faster than this (the reference peaks at 0.63 rad/s, inside the reach): the
    # ILC stops the trial before t_delta
    cfg.limits = dataclasses.replace(cfg.limits, velocity=0.65)
    out = tmp_path / "exp"
    summary = run(cfg, "lockstep", str(out), quiet=True)
    entry = summary["trials"][0]
    assert entry["status"] == "diverged", entry
    on_disk = strict((out / "summary.json").read_text())
    assert on_disk["trials"][0]["max_e1"] is None and on_disk["trials"][0]["status"] == "diverged"
    assert offline_cli.final_summary(on_disk)["completed"] == 0     # the reader takes the nulls
