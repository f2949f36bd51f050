"""What ilc_node reads and writes, for one joint or an arm (the node's parameter ``joints``).

:class:`JointWire` is one joint's contract (today's messages, byte for byte); :class:`ArmWire` an
arm's (pam_contract.contract.ArmContract: a value per joint in the state and the command, every
joint's reference in one pam/reference).  An arm's controller side is
pam_core.ilc.arm_controller_side.ArmControllerSide, one ControllerConfig per joint from the node's
values and ``joints.<name>.<key>`` (:func:`arm_params`: each joint's u_o, delta_u, valve range
and slew limit, state limits and the node's controller's gains; every joint runs the node's
``controller``).  The node's ``engine`` (:data:`ENGINE`) picks the trial runner of either:
``exact`` (pam_core's TrialRunner) or ``compiled`` (pam_offline.compiled_step).
An arm's trial summary goes out twice: the typed pam/trial/summary with the
arm's aggregate entry (one joint's fields: x1_0 NaN, ``reference`` the joints' names comma-separated,
``filled_samples`` the most of any joint's), and pam/trial/arm_summary
(pam_contract.contract.ARM_SUMMARY: std_msgs/String, strict JSON) with the whole entry: ``joints``,
a lone joint's entry per joint, and ``weights``, a path per joint.
An arm's trace goes out on pam/ilc/trace as one message per joint before the summaries, its rows
named ``<joint>.<field>`` (pam_contract.contract.trace_msg's ``joint``), as its signals name them.
"""
from __future__ import annotations

from dataclasses import replace

from std_msgs.msg import Float64MultiArray, String
from pam_interfaces.msg import TrialSummary

from pam_contract import contract, records
from pam_core import sections
from pam_core.ilc.arm_controller_side import ArmControllerSide
from pam_core.ilc.controller_side import ControllerConfig, ControllerSide
from pam_core.ilc.controllers import REGISTRY
from pam_core.params import ParamSpec
from pam_core.reference.arm_references import ArmSamples
from pam_core.reference.trajectories import ReferenceSamples

JOINT_KEYS = sections.pick(sections.PLANT, "u_o", "delta_u") + sections.VALVES + sections.LIMITS
ENGINE = ParamSpec("engine", "exact", "the per-period step: exact (each law's own code; every law) or compiled "
                   "(pam_offline.compiled_step: one compiled call per period for every joint; barrier and pid)",
                   choices=sections.ENGINES, read_only=True)


def controller_side(names, values: dict, settings, **kwargs) -> ControllerSide:
    """The node's controller side: an arm's (``names``) or one joint's, on the engine ``values["engine"]``
    (compiled: loaded now, before the first trial; a law it does not run is refused, ValueError)."""
    engine = None
    if values["engine"] == "compiled":
        import pam_offline.compiled_step as compiled_step

        compiled_step.warm_up()
        engine = compiled_step
    if names:
        return arm_side(names, values, settings, engine=engine, **kwargs)
    return ControllerSide(ControllerConfig.from_values(values), settings, engine=engine, **kwargs)


def arm_params(names, controller: str) -> tuple:
    """The ILC node's parameters of the arm ``names``: per joint JOINT_KEYS and ``<controller>.<gain>``."""
    per_joint = JOINT_KEYS + tuple(replace(s, name=f"{controller}.{s.name}") for s in REGISTRY[controller].PARAMS)
    return tuple(replace(s, name=f"joints.{name}.{s.name}", description=f"joint {name}: {s.description}",
                         read_only=True) for name in names for s in per_joint)


def arm_side(names, values: dict, settings, **kwargs) -> ArmControllerSide:
    """The arm's controller side: joint j's config from the node's values with its own ``joints.<name>.*``."""
    configs = []
    for name in names:
        prefix = f"joints.{name}."
        mine = {key[len(prefix):]: v for key, v in values.items() if key.startswith(prefix)}
        configs.append(ControllerConfig.from_values({**values, **mine}))
    return ArmControllerSide(names, configs, settings, **kwargs)


def record_publishers(node, joints: int) -> dict:
    """The summary's and the trace's publishers of ``node`` (the trace's depth: contract.trace_qos)."""
    return {contract.TRIAL_SUMMARY: node.create_publisher(TrialSummary, contract.TRIAL_SUMMARY,
                                                          contract.RECORD_QOS),
            contract.TRIAL_TRACE: node.create_publisher(Float64MultiArray, contract.TRIAL_TRACE,
                                                        contract.trace_qos(joints))}


class JointWire:
    """One joint's messages."""

    arm = False

    def __init__(self):
        self.command = contract.PeriodCdr.valve_command()     # the serialized command, filled again every period

    state = staticmethod(contract.joint_state_from_cdr)     # (stamp_ns, x1, x2) of the serialized state

    @staticmethod
    def reference(data: bytes) -> tuple:
        """(k, samples, trial_id) of a serialized reference; BadMessage."""
        r = contract.reference_from_cdr(data)
        return r["k"], ReferenceSamples(r["t"], r["x1d"], r["x2d"], r["dx2d"], r["reference"]), r["trial_id"]

    @staticmethod
    def preload(side) -> tuple:
        return side.valves.u_o, side.valves.u_o

    @staticmethod
    def publishers(node) -> dict:
        """{topic: publisher} of a trial's end (finished's topics)."""
        return record_publishers(node, 1)

    @staticmethod
    def finished(f) -> list:
        """[(topic, message)] of a trial's end: its trace and summary."""
        return [(contract.TRIAL_TRACE, contract.trace_msg(f.k, f.columns)),
                (contract.TRIAL_SUMMARY, records.summary_msg(f.entry))]


class ArmWire:
    """An arm's messages (ArmContract of ``names``)."""

    arm = True

    def __init__(self, names):
        self.names = tuple(names)
        self.contract = contract.ArmContract(self.names)
        self.command = self.contract.command_cdr()

    def state(self, data: bytes):
        return self.contract.state_from_cdr(data)

    def reference(self, data: bytes) -> tuple:
        r = self.contract.reference_from_cdr(data)
        joints = tuple(ReferenceSamples(r["t"], r["x1d"][:, j].copy(), r["x2d"][:, j].copy(), r["dx2d"][:, j].copy(),
                                        r["reference"][j]) for j in range(len(self.names)))
        return r["k"], ArmSamples(self.names, joints, r["facts"]), r["trial_id"]

    @staticmethod
    def preload(side) -> tuple:
        return side.preload, side.preload

    def publishers(self, node) -> dict:
        """{topic: publisher} of a trial's end (finished's topics)."""
        return {**record_publishers(node, len(self.names)),
                contract.ARM_SUMMARY: node.create_publisher(String, contract.ARM_SUMMARY, contract.RECORD_QOS)}

    def finished(self, f) -> list:
        """[(topic, message)] of a trial's end: every joint's trace (``f.columns`` by joint), the
        typed aggregate and the whole entry."""
        joints = f.entry["joints"]
        typed = {k: v for k, v in f.entry.items() if k not in ("joints", "weights")}
        typed.update(x1_0=None, reference=",".join(e["reference"] for e in joints))
        traces = [(contract.TRIAL_TRACE, contract.trace_msg(f.k, f.columns[n], joint=n)) for n in self.names]
        return traces + [(contract.TRIAL_SUMMARY, records.summary_msg(typed)),
                         (contract.ARM_SUMMARY, contract.json_msg(f.entry))]
