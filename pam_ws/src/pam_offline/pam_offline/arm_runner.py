"""An arm's trials, no ROS: pam_core.arm.Arm (one TrialRunner per joint, in lockstep, over the
joints' simulators) trial after trial, or the compiled kernel's lanes of its joints
(pam_offline.kernel.KernelArm, ``engine="kernel"``), and its results folder (docs/arm.md):

    OUT/summary.json                      the arm's: a lone joint's header with ``joints`` (the names)
                                          and ``engine`` ("exact" or "kernel"), per trial the arm's entry
                                          (pam_core.arm.ArmTrialRecord.entry)
    OUT/joints/<joint>/summary.json       that joint's, in a lone joint's layout (its own config,
                                          its entries), so that pam_report reads it as one
    OUT/joints/<joint>/traces/trial_KKK.npz
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace

from pam_offline.arm_config import ArmConfig
from pam_offline.runner import stop_on_write_failure, summary_header, write_summary, write_trace

JOINTS_FOLDER = "joints"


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


def joint_folder(out_dir: str, name: str) -> str:
    return os.path.join(out_dir, JOINTS_FOLDER, name)


def joint_summaries(cfg: ArmConfig, summary: dict) -> list[dict]:
    """Each joint's summary in a lone joint's layout: its header (its own config), ``joint`` (its
    name), the arm's ``engine`` and ``wall_s``, its entries without their ``joint`` key."""
    out = []
    for j, (name, joint_cfg) in enumerate(zip(cfg.names, cfg.joints)):
        head = summary_header(joint_cfg)
        head.update(joint=name, engine=summary["engine"], wall_s=summary.get("wall_s"))
        head["trials"] = [{k: v for k, v in t["joints"][j].items() if k != "joint"} for t in summary["trials"]]
        out.append(head)
    return out


def write_joint_summaries(out_dir: str, cfg: ArmConfig, summary: dict) -> None:
    """OUT/joints/<joint>/summary.json of every joint (joint_summaries) for the arm's ``summary``."""
    for name, joint_summary in zip(cfg.names, joint_summaries(cfg, summary)):
        write_summary(joint_folder(out_dir, name), joint_summary)


def with_run(cfg: ArmConfig, seed: int, trials: int) -> ArmConfig:
    """The arm of one run: every joint on ``seed`` for ``trials`` trials (what pam_offline's
    --seed and --trials set)."""
    return ArmConfig(list(cfg.names), [replace(c, seed=int(seed), trials=int(trials)) for c in cfg.joints],
                     cfg.coupling)


def _exact_trials(cfg: ArmConfig, record: bool):
    """Each trial of the arm on the exact path: (the arm's entry, each joint's trace, the record)."""
    arm = cfg.arm()
    yield arm
    for k in range(cfg.trials):
        rec = arm.run_trial(k)
        yield rec.entry(), [joint.trace for joint in rec.joints], rec


def _kernel_trials(cfg: ArmConfig, record: bool):
    """Each trial of the arm on the kernel (one seed's lanes, a lane per joint): (the arm's entry,
    each joint's trace when ``record``, None)."""
    from pam_core.ilc.trial import make_trace
    from pam_offline.kernel import kernel_arm

    arm = kernel_arm(cfg)
    yield None
    spec = cfg.spec
    for k in range(cfg.trials):
        res, x1_0, refs = arm.trial(k, record)
        entry = arm.arm_entries(k, arm.entries(k, refs, x1_0, res))[0]
        traces = ([make_trace(spec, ref, float(x1_0[g]), *res.trace[g][:, :res.ran[g]]) for g, ref in enumerate(refs)]
                  if record else None)
        yield entry, traces, None


def run_arm_experiment(cfg: ArmConfig, out_dir: str | None = None, trace_format: str = "npz", progress=None,
                       keep_records: bool = False, engine: str = "exact"):
    """cfg.trials trials of the arm on ``engine`` ("exact": pam_core.arm; "kernel": the compiled
    kernel, pam_offline.kernel.arm_refusal says when it cannot).  Writes the results folder of the
    module docstring when ``out_dir``.  Returns (the arm's summary, the Arm (exact; None on the
    kernel), its trial records when ``keep_records`` (exact))."""
    if engine not in ("exact", "kernel"):
        raise ValueError(f"engine={engine!r}: an arm runs on 'exact' or 'kernel'")
    trials = (_kernel_trials if engine == "kernel" else _exact_trials)(cfg, record=out_dir is not None)
    arm = next(trials)
    summary = arm_summary_header(cfg)
    summary["engine"] = engine
    records = []
    t0 = time.perf_counter()
    for k, (entry, traces, rec) in enumerate(trials):
        if out_dir:
            with stop_on_write_failure(out_dir, summary):
                for name, trace in zip(cfg.names, traces):
                    write_trace(joint_folder(out_dir, name), k, trace, trace_format)
        summary["trials"].append(entry)
        if progress:
            progress(k, cfg.trials, ArmTrialResult(k, entry["status"], entry["reason"], entry),
                     time.perf_counter() - t0)
        if rec is not None:
            if keep_records:
                records.append(rec)
            else:
                for joint in rec.joints:
                    joint.trace = joint.columns = None
    summary["wall_s"] = time.perf_counter() - t0
    if out_dir:
        with stop_on_write_failure(out_dir, summary):
            write_joint_summaries(out_dir, cfg, summary)
        write_summary(out_dir, summary)
    return summary, arm, records
