"""An arm on the plant side, ROS-free: the node parameters that name its joints and give each its
plant, and the objects they make (pam_core.arm's joints and coupling, the plant side's
:class:`~pam_hardware.plant_side.JointSettings`).

* ``joints``: the joints' names, comma-separated, in order (``shoulder,upper_arm,elbow,wrist``);
  empty (the default) is the one joint, with the plant node's own parameters, exactly as without
  an arm.  An arm has 2 to pam_core.arm.MAX_JOINTS joints (pam_core.arm.check_joints' names).
* ``joints.<name>.<key>`` for every key of :data:`JOINT_KEYS` (the plant and disturbance
  sections of pam_core.sections, the simulation section, valve_v_min and valve_v_max): that
  joint's value, the section's default when not given.
* ``arm.coupling_stiffness``, ``arm.coupling_damping``: pam_core.arm.Coupling.

pam_offline.arm_config.ArmConfig.plant_parameter_values gives these values from an experiment
YAML with a ``joints:`` list (docs/arm.md), so that the plant of an arm runs the joints
pam_offline runs.  Every parameter here is read-only: an arm is fixed while its plant is up.
"""
from __future__ import annotations

from dataclasses import replace

from pam_core import sections
from pam_core import arm as core_arm
from pam_core.arm import MAX_COUPLING, PLANT_SIDE_KEYS, Coupling, Joint
from pam_core.params import ParamSpec
from pam_hardware.plant_side import JointSettings

JOINTS = ParamSpec("joints", "", "an arm: its joints' names, comma-separated, in order (docs/arm.md); empty: one "
                   "joint with this node's own plant parameters", read_only=True)
JOINT_KEYS = PLANT_SIDE_KEYS
COUPLING = (
    ParamSpec("arm.coupling_stiffness", 0.0, "an arm: k_c, the torque per rad between neighbouring joints "
              "(pam_core.arm.Coupling)", 0.0, MAX_COUPLING, read_only=True),
    ParamSpec("arm.coupling_damping", 0.0, "an arm: d_c, the torque per rad/s between neighbouring joints",
              0.0, MAX_COUPLING, read_only=True),
)


def joint_names(text: str) -> tuple:
    """The joints of the ``joints`` parameter (pam_core.arm.joint_names): () for one joint."""
    return core_arm.joint_names(text, "the plant's")


def arm_params(names) -> tuple:
    """The parameter table of the arm ``names``: every joint's JOINT_KEYS, then the coupling."""
    return tuple(replace(s, name=f"joints.{name}.{s.name}", description=f"joint {name}: {s.description}",
                         read_only=True)
                 for name in names for s in JOINT_KEYS) + COUPLING


def joint_values(values: dict, name: str) -> dict:
    """Joint ``name``'s values under the sections' own keys."""
    return {s.name: values[f"joints.{name}.{s.name}"] for s in JOINT_KEYS}


def arm_of(names, values: dict) -> tuple:
    """(pam_core.arm.Joint per joint, Coupling, JointSettings per joint) of the values of
    :func:`arm_params`; ValueError (one line naming the joint) for a set the core refuses."""
    joints, settings = [], []
    for j, name in enumerate(names):
        v = joint_values(values, name)
        try:
            plant, disturbance = sections.plant_parameters(v), sections.disturbance(v)
            setting = JointSettings(name, plant.u_o, v["valve_v_min"], v["valve_v_max"], v["start_pose_rad"])
        except ValueError as exc:
            raise ValueError(f"joint {j} ({name}): {exc}") from None
        joints.append(Joint(name, plant, disturbance, start_pose_rad=v["start_pose_rad"],
                            x1_0_spread=v["x1_0_spread"], substeps=v["substeps"]))
        settings.append(setting)
    coupling = Coupling(values["arm.coupling_stiffness"], values["arm.coupling_damping"])
    coupling.validate()
    return joints, coupling, tuple(settings)
