"""An arm's trials, no ROS: pam_core.arm.Arm (one TrialRunner per joint, in lockstep, over the
joints' simulators) trial after trial, and its summary.json (docs/arm.md).

The summary is a lone joint's (pam_offline.runner.summary_header) with ``joints`` (the names) and
``engine`` ("exact": the arm runs on the core objects), and per trial the arm's entry
(pam_core.arm.ArmTrialRecord.entry: k, the aggregate figures over the joints, the trial's status
and reason, ``joints``: each joint's entry as a lone joint's, with its name); traces go to
OUT/traces/<joint>/trial_KKK.npz.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from pam_offline.arm_config import ArmConfig
from pam_offline.runner import stop_on_write_failure, write_summary, write_trace


@dataclass
class ArmTrialResult:
    """What the progress line shows of an arm's trial: the aggregate figures, status and reason."""

    k: int
    status: str
    reason: str
    metrics: dict            # the arm's entry (aggregate figures, and ``joints``)


def arm_summary_header(cfg: ArmConfig) -> dict:
    s = cfg.spec
    return {"controller": cfg.controller, "seed": cfg.seed, "dt": s.dt, "T": s.T, "t_delta": s.t_delta,
            "b_eps": s.b_eps, "joints": list(cfg.names), "engine": "exact", "config": cfg.describe(), "trials": []}


def run_arm_experiment(cfg: ArmConfig, out_dir: str | None = None, trace_format: str = "npz", progress=None,
                       keep_records: bool = False):
    """cfg.trials trials of the arm.  Writes ``out_dir/summary.json`` and each joint's traces when
    ``out_dir``.  Returns (summary, the Arm, its trial records when ``keep_records``)."""
    arm = cfg.arm()
    summary = arm_summary_header(cfg)
    records = []
    t0 = time.perf_counter()
    for k in range(cfg.trials):
        rec = arm.run_trial(k)
        if out_dir:
            with stop_on_write_failure(out_dir, summary):
                for name, joint in zip(cfg.names, rec.joints):
                    write_trace(out_dir, k, joint.trace, trace_format, joint=name)
        entry = rec.entry()
        summary["trials"].append(entry)
        if progress:
            progress(k, cfg.trials, ArmTrialResult(k, rec.status, rec.reason, entry), time.perf_counter() - t0)
        if keep_records:
            records.append(rec)
        else:
            for joint in rec.joints:
                joint.trace = joint.columns = None
    summary["wall_s"] = time.perf_counter() - t0
    if out_dir:
        write_summary(out_dir, summary)
    return summary, arm, records

