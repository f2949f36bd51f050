"""pam_experiment on an arm (an arm YAML of pam_offline.arm_config, docs/arm.md): the three nodes'
parameters of the arm, what the run accepts of an arm, and its results folder, which is
pam_offline's arm layout (pam_offline.arm_runner: summary.json with ``joints`` and per trial the
arm's entry, OUT/joints/<joint>/summary.json a lone joint's) without traces: an arm's ILC node
publishes none (its entry on pam/trial/arm_summary is what the run records)."""
from __future__ import annotations

import os

import yaml

from pam_core import durable

# summary.json's word on the traces an arm's run does not write
NO_TRACES = "none: an arm's ILC node publishes no trace (pam/ilc/trace is one joint's columns)"


def is_arm(cfg) -> bool:
    from pam_offline.arm_config import ArmConfig

    return isinstance(cfg, ArmConfig)


def check_arm_run(mode: str, plant: str = "sim", via_action: bool = False, resume: bool = False) -> None:
    """ValueError (one line) for what pam_experiment does not run on an arm: a rig's plant, the
    pam/run_trials action, a resumed run or one from another first trial."""
    if plant != "sim":
        raise ValueError("an arm runs on the simulated plant only (--plant sim): a rig's arm is not measured "
                         "(docs/arm.md)")
    if via_action:
        raise ValueError("an arm's trials run through the trial reset service, not --via-action")
    if resume:
        raise ValueError("an arm's run starts fresh from trial 0: --resume and --first-trial run one joint")


def ilc_keys(controller: str) -> tuple[list, list]:
    """(the names the ILC node declares, the per-joint keys of an arm's joint): what
    ArmConfig.ilc_parameter_values asks for."""
    from pam_ilc import arm_wire
    from pam_ilc.ilc_node import NODE_PARAMS, controller_param_table

    keys = [s.name for s in NODE_PARAMS + controller_param_table(controller)]
    prefix = "joints.j."
    return keys, [s.name[len(prefix):] for s in arm_wire.arm_params(["j"], controller)]


def arm_node_parameters(cfg, mode: str, rate_hz: float, out_dir: str, first_trial: int, fresh: bool,
                        priority: int = 0, archive_weights: bool = False) -> dict:
    """{node name: {parameter: value}} that make the three nodes run the arm ``cfg`` as pam_offline
    does: joint 0's lone parameters and the run's settings (pam_bringup.experiment.node_parameters:
    the shared trial, seed and law), under them the arm's (ArmConfig's plant, reference and ILC
    values: ``joints``, ``joints.<name>.*``, the coupling); a joint's inline trajectory set is
    written to OUT/trajectories_<joint>.yaml."""
    from pam_bringup.experiment import node_parameters

    lone = node_parameters(cfg.joints[0], mode, rate_hz, out_dir, first_trial, fresh, priority, archive_weights)

    def spec_file(name, spec):
        return durable.write_atomic(os.path.join(out_dir, f"trajectories_{name}.yaml"), yaml.safe_dump(spec))

    arm = {"plant_node": cfg.plant_parameter_values(), "reference_node": cfg.reference_parameter_values(spec_file),
           "ilc_node": cfg.ilc_parameter_values(*ilc_keys(cfg.joints[0].controller))}
    return {node: {**arm[node], **values} for node, values in lone.items()}


def arm_header(cfg) -> dict:
    """summary.json's header of an arm's run: pam_offline's (arm_runner.arm_summary_header), the
    nodes' law on the exact path, and ``traces`` (NO_TRACES)."""
    from pam_offline.arm_runner import arm_summary_header

    head = arm_summary_header(cfg)
    head["traces"] = NO_TRACES
    return head


def add_arm_trial(out_dir: str, cfg, summary: dict, entry: dict) -> None:
    """The arm's trial ``entry`` into ``summary``: every joint's summary.json, then the arm's (each
    written whole).  When a write fails (WriteFailed, raised on), ``summary`` keeps the trials before
    this one and every joint's summary.json is written back to them, as far as the disk lets it: the
    folder does not hold a trial in some joints that the arm's summary.json lacks."""
    from pam_offline.arm_runner import write_joint_summaries
    from pam_offline.runner import add_trial

    try:
        write_joint_summaries(out_dir, cfg, {**summary, "trials": summary["trials"] + [entry]})
        add_trial(out_dir, summary, entry)
    except durable.WriteFailed:
        try:
            write_joint_summaries(out_dir, cfg, summary)
        except durable.WriteFailed:
            pass            # the first failure is the news; the joint that failed kept its trials before
        raise
