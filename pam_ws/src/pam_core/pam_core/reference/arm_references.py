"""The references of an arm's trials, ROS-free: each joint's own iteration-varying set
(pam_core.arm.Joint.trajectories), sampled together for trial k, and each joint's reach.

:class:`ArmReferences` and :class:`ArmReach` stand where a lone joint's TrajectorySet and Reach
stand in pam_core.trial_lifecycle.TrialLifecycle: ``samples(k, T, dt)`` gives an
:class:`ArmSamples` (every joint's ReferenceSamples of trial k, in joint order), a refusal of the
reach names the joint (``joint 1 (elbow): reference ... at sample i ...``).  One trial reset
thereby starts trial k of every joint, each on its own set's trajectory of k.

The reference node's parameters of an arm (:func:`arm_reference_params`): ``joints`` (the names,
comma-separated; pam_core.arm.joint_names), then per joint ``joints.<name>.trajectories`` ('paper'
or a trajectory-set YAML, as the node's ``trajectories``) and ``joints.<name>.<key>`` for the
``limits`` section (the joint's reach); :func:`arm_references_of` builds the objects above from
their values.  pam_offline.arm_config's YAML gives them (its ``reference_parameter_values``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from pam_core import sections
from pam_core.arm import check_joints, joint_label
from pam_core.params import ParamSpec
from pam_core.reference.reach import named_trial
from pam_core.reference.trajectories import TrajectoryError, load_set

TRAJECTORIES = ParamSpec("trajectories", "paper", "'paper' for (74)-(75), or the path of a trajectory-set YAML file",
                         read_only=True)
JOINT_KEYS = (TRAJECTORIES,) + sections.SECTIONS["limits"]        # per joint: joints.<name>.<key>


@dataclass(frozen=True)
class ArmSamples:
    """Trial k's reference of every joint (``joints``: ReferenceSamples, in the order of ``names``)
    and, once the plant answered, its facts per joint (pam_core.trial_lifecycle.ARM_FACTS)."""

    names: tuple
    joints: tuple
    facts: dict | None = None      # the plant's facts of the trial per joint (the arm's pam/reference), when known

    @property
    def name(self) -> str:
        """The joints' reference names, comma-separated (the arm's trial status carries this)."""
        return ",".join(r.name for r in self.joints)

    @property
    def reference_names(self) -> list:
        return [r.name for r in self.joints]

    def columns(self) -> tuple:
        """(x1d, x2d, dx2d), each of shape (samples, joints)."""
        return tuple(np.column_stack([getattr(r, f) for r in self.joints]) for f in ("x1d", "x2d", "dx2d"))

    def __len__(self) -> int:
        return len(self.joints[0].t)


class ArmReferences:
    """Each joint's TrajectorySet under its name; trial k samples every joint's trajectory of k."""

    def __init__(self, names, sets):
        self.names, self.sets = tuple(names), tuple(sets)
        check_joints(self.names)
        if len(self.sets) != len(self.names):
            raise ValueError(f"{len(self.names)} joints and {len(self.sets)} trajectory sets")

    @property
    def schedule(self) -> list:
        """Which trajectory of each joint's set a trial runs, over one period of all schedules
        (so that pam_core.reference.reach.named_trial tells whether the reference varies with k)."""
        period = math.lcm(*(len(s.schedule) for s in self.sets))
        return [tuple(s.index_for_trial(k) for s in self.sets) for k in range(min(period, 10_000))]

    def samples(self, k: int, T: float, dt: float) -> ArmSamples:
        return ArmSamples(self.names, tuple(s.samples(k, T, dt) for s in self.sets))


class ArmReach:
    """Each joint's Reach (pam_core.reference.reach), in joint order; a refusal names the joint."""

    def __init__(self, names, reaches, references: ArmReferences):
        self.names, self.reaches, self.references = tuple(names), tuple(reaches), references

    def validate(self) -> None:
        for j, reach in enumerate(self.reaches):
            try:
                reach.validate()
            except ValueError as exc:
                raise ValueError(f"{joint_label(j, self.names[j])}: {exc}") from None

    def refusal(self, samples: ArmSamples, k: int | None = None) -> str | None:
        """The first joint's line whose reference of trial k leaves its reach, or None."""
        for j, (reach, ref, trajectories) in enumerate(zip(self.reaches, samples.joints, self.references.sets)):
            why = reach.refusal(ref, None if k is None else named_trial(trajectories, k))
            if why is not None:
                return f"{joint_label(j, self.names[j])}: {why}"
        return None


def arm_reference_params(names) -> tuple:
    """The reference node's parameters of the arm ``names``: every joint's JOINT_KEYS, read-only."""
    return tuple(replace(s, name=f"joints.{name}.{s.name}", description=f"joint {name}: {s.description}",
                         read_only=True) for name in names for s in JOINT_KEYS)


def arm_references_of(names, values: dict) -> tuple:
    """(ArmReferences, ArmReach) of the values of :func:`arm_reference_params`; ValueError, one line
    naming the joint, for a set that cannot be read or a reach the core refuses."""
    sets, reaches = [], []
    for j, name in enumerate(names):
        path = values[f"joints.{name}.trajectories"]
        try:
            sets.append(load_set(path))
            reaches.append(sections.reach({s.name: values[f"joints.{name}.{s.name}"] for s in JOINT_KEYS[1:]}))
        except (OSError, KeyError, TypeError, TrajectoryError, ValueError) as exc:
            raise ValueError(f"{joint_label(j, name)}: trajectories={path!r}: {exc}") from None
    references = ArmReferences(names, sets)
    return references, ArmReach(names, reaches, references)
