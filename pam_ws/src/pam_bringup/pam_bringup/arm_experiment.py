"""pam_experiment on an arm (an arm YAML of pam_offline.arm_config, docs/arm.md): the three nodes'
parameters of the arm, the joints a rig's plant must drive (``--plant external``, checked before
trial 0 for one joint and an arm), where a resumed arm's run starts, and its results folder, which
is pam_offline's arm layout (pam_offline.arm_runner: summary.json with ``joints`` and per trial the
arm's entry, OUT/joints/<joint>/summary.json a lone joint's, OUT/joints/<joint>/traces/trial_KKK.npz
from the ILC node's trace of each joint on pam/ilc/trace)."""
from __future__ import annotations

import os

import yaml

from pam_core import durable


def is_arm(cfg) -> bool:
    from pam_offline.arm_config import ArmConfig

    return isinstance(cfg, ArmConfig)


class PlantRefused(ValueError):
    """A rig's plant that drives other joints than the run's: the run stops before trial 0 (exit 2)."""


def run_joints(cfg) -> list:
    """The joint names a plant of the run ``cfg`` publishes in pam/joint_state, in order: an arm's
    joints, or one joint's pam_contract.contract.JOINT_NAME."""
    from pam_contract.contract import JOINT_NAME

    return list(cfg.names) if is_arm(cfg) else [JOINT_NAME]


def plant_joints_refusal(heard, names, plant=None) -> str | None:
    """The one line that refuses a plant whose pam/joint_state names ``heard`` are not the run's
    ``names`` (the same names in the same order), or None. ``plant``: its node's name, if known."""
    heard, names = [str(n) for n in heard], list(names)
    if heard == names:
        return None

    def joints(ns):             # a foreign plant's names are escaped (one line) and the first 16 shown
        shown = ",".join(n.encode("unicode_escape").decode("ascii") for n in ns[:16]) + (",..." if len(ns) > 16 else "")
        return f"one joint ({shown})" if len(ns) == 1 else f"{len(ns)} joints ({shown})"
    who = f"the plant {plant}" if plant else "the plant on pam/joint_state"
    return (f"{who} drives {joints(heard)}; this run's are {joints(names)}, the same names in the same order: "
            "give the rig's plant node these joints, or run the YAML of the rig's joints")


def check_plant_joints(driver, names, timeout: float, procs=(), plant=None) -> None:
    """Before trial 0 with a rig's plant (``--plant external``): the names of the first
    pam/joint_state heard must be ``names`` (run_joints), else PlantRefused (plant_joints_refusal),
    so that a rig of other joints is never reset; RuntimeError when no state comes in ``timeout`` s.
    ``driver``: pam_bringup.experiment.Driver; its reader of the state is gone when this returns."""
    from sensor_msgs.msg import JointState

    contract, heard = driver.contract, []
    sub = driver.node.create_subscription(JointState, contract.JOINT_STATE, lambda msg: heard.append(list(msg.name)),
                                          contract.LOOP_QOS)
    try:
        if not driver.spin_until(lambda: heard, timeout, procs):
            raise RuntimeError(f"no {contract.JOINT_STATE} from the plant within {timeout:g} s")
    finally:
        driver.node.destroy_subscription(sub)
    why = plant_joints_refusal(heard[0], names, plant)
    if why is not None:
        raise PlantRefused(why)


REFUSED_AT_RESET = "trial refused: "     # the reason of a trial the reference node refused at its plant's reset


def refused_at_reset(statuses, k: int) -> PlantRefused | None:
    """Why trial ``k`` ended at its reset without running, as PlantRefused (exit status 2), or None:
    the reference node refused the plant's reset answer (``statuses``: the trial status records
    heard, pam_contract.records.status_from's), e.g. a plant of other joints than the run's that
    appeared after :func:`check_plant_joints` (``the plant's reset answer has joints=[...]; the
    trials run [...]``).  Such a trial never runs, so no summary of it comes."""
    mine = [st for st in statuses if st.get("k") == k]
    if any(st.get("phase") == "running" for st in mine):
        return None
    for st in mine:
        reason = st.get("reason") or ""
        if st.get("phase") == "aborted" and reason.startswith(REFUSED_AT_RESET):
            return PlantRefused(f"trial {k} not run: the reference node refused the plant's reset: "
                                f"{reason[len(REFUSED_AT_RESET):]}")
    return None


def traces_note(cfg) -> dict:
    """summary.json's ``traces`` of an arm's run: what the folder holds and where it came from."""
    return {"path": "joints/<joint>/traces/trial_KKK.npz", "joints": list(cfg.names),
            "source": "pam/ilc/trace, one message per joint and trial (its rows <joint>.<field>)"}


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
    nodes' law on the exact path, and ``traces`` (traces_note)."""
    from pam_offline.arm_runner import arm_summary_header

    head = arm_summary_header(cfg)
    head["traces"] = traces_note(cfg)
    return head


# -- a resumed arm: from the trial every joint stored, with the trials summary.json holds ----------
def resume_first_trial(out_dir: str, names) -> int:
    """The trial after the newest every joint stored in OUT/weights/<joint>/ (0 when none has
    any); ValueError (one line, naming each joint's) when the joints' newest trials differ, as the
    ILC node's ArmControllerSide refuses them."""
    from pam_bringup.experiment import newest_stored
    from pam_core.arm import joint_label

    newest = [newest_stored(os.path.join(out_dir, "weights", name)) for name in names]
    if len(set(newest)) != 1:
        held = ", ".join(f"{joint_label(j, n)}: {'none' if k is None else f'trial {k}'}"
                         for j, (n, k) in enumerate(zip(names, newest)))
        raise ValueError(f"--resume: the joints' newest stored trials in {os.path.join(out_dir, 'weights')} differ "
                         f"({held}); an arm resumes from a trial every joint stored")
    return 0 if newest[0] is None else newest[0] + 1


def _run_settings(config: dict) -> dict:
    """An arm's config (ArmConfig.describe, as summary.json holds it) without its trial counts."""
    from pam_core import strict_json

    out = strict_json.loads(strict_json.dumps(config))
    out.pop("trials", None)
    for joint in out.get("joints") or []:
        joint.pop("trials", None)
    return out


def earlier_trials(out_dir: str, cfg, first_trial: int) -> list:
    """The entries of OUT/summary.json before ``first_trial``, that a resumed arm's summary.json
    carries on (none without a summary.json); ValueError (one line) when that file is not readable
    or is another arm's run (other joints or settings)."""
    from pam_core import strict_json

    path = os.path.join(out_dir, "summary.json")
    if not os.path.exists(path):
        return []
    try:
        with open(path, encoding="utf-8") as fh:
            old = strict_json.loads(fh.read())
        trials = [t for t in old["trials"] if isinstance(t, dict) and int(t["k"]) < first_trial]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--resume: {path} is not an arm's summary.json ({type(exc).__name__}: {exc})") from None
    if old.get("joints") != list(cfg.names) or _run_settings(old.get("config") or {}) != _run_settings(cfg.describe()):
        raise ValueError(f"--resume: {path} is another run's (its joints or settings differ from this arm's); "
                         "resume with the settings it ran")
    return trials


# -- a trial's record: every joint's trace, the loop figures, the summaries ------------------------
def joint_traces(cfg, entry: dict, columns: dict) -> dict:
    """{joint: its offline trace of the trial} from the ILC node's trace columns of each joint
    (pam/ilc/trace): pam_core.ilc.trial.make_trace over the joint's own reference of trial k and
    its x1(0), as pam_offline's arm runner writes it."""
    from pam_core.ilc.trial import make_trace
    from pam_core.strict_json import number

    k, out = entry["k"], {}
    for name, joint_cfg, joint_entry in zip(cfg.names, cfg.joints, entry["joints"]):
        cols, spec = columns[name], joint_cfg.spec
        ref = joint_cfg.trajectories.samples(k, spec.T, spec.dt)
        out[name] = make_trace(spec, ref, number(joint_entry["x1_0"]), cols["x1"], cols["x2"], cols["u"],
                               cols["u_l"], cols["u_r"])
    return out


def e1_at_missed_run(traces: dict, loop: dict):
    """The worst joint's max |e1| over the trial's longest run of missed deadlines and after it
    (pam_bringup.experiment.e1_at_missed_run of each joint's trace), None without a miss."""
    from pam_bringup.experiment import e1_at_missed_run as of_joint

    values = [v for v in (of_joint(t, loop) for t in traces.values()) if v is not None]
    return max(values) if values else None


def add_arm_trial(out_dir: str, cfg, summary: dict, entry: dict, columns: dict, loop=None,
                  realtime: bool = False) -> None:
    """The arm's trial ``entry`` into the folder: every joint's trace (``columns`` by joint), with
    ``realtime`` the plant's loop figures as ``loop`` (as a lone joint's entry has them), every
    joint's summary.json, then the arm's (each written whole).  When a write fails (WriteFailed,
    raised on), ``summary`` keeps the trials before this one and every joint's summary.json is
    written back to them, as far as the disk lets it: the folder does not hold a trial in some
    joints that the arm's summary.json lacks."""
    from pam_contract.records import summary_loop
    from pam_offline.arm_runner import joint_folder, write_joint_summaries
    from pam_offline.runner import add_trial, write_trace

    traces = joint_traces(cfg, entry, columns)
    if realtime:
        entry["loop"] = summary_loop(loop, e1_at_missed_run(traces, loop)) if loop else None
    for name, trace in traces.items():
        write_trace(joint_folder(out_dir, name), entry["k"], trace)
    try:
        write_joint_summaries(out_dir, cfg, {**summary, "trials": summary["trials"] + [entry]})
        add_trial(out_dir, summary, entry)
    except durable.WriteFailed:
        try:
            write_joint_summaries(out_dir, cfg, summary)
        except durable.WriteFailed:
            pass            # the first failure is the news; the joint that failed kept its trials before
        raise


def has_trial(driver, cfg, k: int) -> bool:
    """Whether the driver has heard all of trial k of the arm: its entry and every joint's trace."""
    return k in driver.arm_summaries and set(driver.joint_traces.get(k, ())) == set(cfg.names)
