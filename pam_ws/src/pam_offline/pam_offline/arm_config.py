"""An arm's settings: the experiment YAML of pam_offline.config with a ``joints:`` list and an
``arm:`` section (docs/arm.md)::

    trial: {...}                   # shared by every joint (one trial: one rate, one T)
    plant: {...}                   # ... and every section of today: what each joint inherits
    joints:
      - {name: shoulder, plant: {J: 14.0}, simulation: {start_pose_rad: 0.6}}
      - {name: elbow, controller: {params: {c: 4.0}}, trajectories: {...}}
    arm: {coupling_stiffness: 0.5, coupling_damping: 0.05}    # pam_core.arm.Coupling

A joint gives ``name`` and any of the sections plant, disturbance, simulation, valves, limits,
controller and trajectories; a section it gives is merged key by key over the top-level one (its
``controller.params`` over the top-level params when it names the same law, alone when it names
another); ``trajectories`` replaces the top-level set whole.  ``trial``, ``trials`` and ``seed``
are the arm's, never a joint's.  Every joint is then built and validated as a lone experiment
(pam_offline.config.config_from_data), its refusals prefixed with the joint (``joint 2 (elbow):
plant.J=...``).  The arm is bounded: at most pam_core.arm.MAX_JOINTS joints, and the arrays of all
of them together within pam_core.ilc.trial.MEMORY_BUDGET.

One joint (a file without ``joints:``, or with one joint) is today's experiment: load_arm_config
gives the :class:`~pam_offline.config.ExperimentConfig` a flat file with the same values gives.
"""
from __future__ import annotations

import difflib
import os
from dataclasses import dataclass

from pam_core import sections
from pam_core.arm import MAX_JOINTS, PLANT_SIDE_KEYS, Arm, Coupling, Joint, check_joints, joint_label
from pam_core.ilc.trial import MEMORY_BUDGET, trial_need
from pam_core.params import quote
from pam_core.reference.trajectories import TrajectoryError
from pam_offline.config import (ARM_SECTIONS, ConfigError, ExperimentConfig, config_from_data, read_config_file,
                                section_values, typed)

JOINT_SECTIONS = ("plant", "disturbance", "simulation", "valves", "limits", "controller", "trajectories")
JOINT_KEYS = ("name",) + JOINT_SECTIONS
SHARED = ("trial", "trials", "seed")                 # the arm's, never a joint's
ARM_KEYS = {"coupling_stiffness": Coupling.stiffness, "coupling_damping": Coupling.damping}


def _closest(key, known) -> str:
    near = difflib.get_close_matches(str(key), list(known), n=1)
    return f" (did you mean {near[0]!r}?)" if near else f"; known: {', '.join(known)}"


def _joint_items(data: dict, where: str) -> list:
    items = data.get("joints")
    if not isinstance(items, list):
        raise ConfigError(f"{where}joints: must be a list of joints ({{name: ..., plant: {{...}}, ...}})")
    if not 1 <= len(items) <= MAX_JOINTS:
        raise ConfigError(f"{where}joints: {len(items)} joints; an arm has 1 to {MAX_JOINTS}")
    for j, item in enumerate(items):
        if not isinstance(item, dict):
            raise ConfigError(f"{where}joint {j}: must be a mapping with a name, got {type(item).__name__}")
        if "name" not in item:
            raise ConfigError(f"{where}joint {j}: needs a name")
        label = joint_label(j, item["name"]) if isinstance(item["name"], str) else f"joint {j}"
        for key in item:
            if key in SHARED:
                raise ConfigError(f"{where}{label}.{key}: shared by every joint (one trial); set it at the top level")
            if key not in JOINT_KEYS:
                raise ConfigError(f"{where}{label}: unknown key {quote(key)}{_closest(key, JOINT_KEYS)}")
            if key not in ("name", "trajectories") and not isinstance(item[key], dict):
                raise ConfigError(f"{where}{label}.{key}: must be a mapping, got {type(item[key]).__name__}")
    try:
        check_joints([item["name"] for item in items])
    except ValueError as exc:
        raise ConfigError(f"{where}{exc}") from None
    return items


def _merged(data: dict, item: dict) -> dict:
    """The sections of one joint: the top-level ones with the joint's merged over them."""
    out = {k: v for k, v in data.items() if k not in ARM_SECTIONS}
    for key in JOINT_SECTIONS:
        if key not in item:
            continue
        if key == "trajectories":
            out[key] = item[key]
            continue
        top = out.get(key) if out.get(key) is not None else {}
        if not isinstance(top, dict):
            raise ConfigError(f"section {key!r}: must be a mapping, got {type(top).__name__}")
        mine = dict(item[key])
        if key == "controller" and "params" in mine and isinstance(top.get("params"), dict):
            if mine.get("name", top.get("name")) == top.get("name") and isinstance(mine["params"], dict):
                mine["params"] = {**top["params"], **mine["params"]}
        elif key == "controller" and "name" in mine and mine["name"] != top.get("name"):
            top = {k: v for k, v in top.items() if k != "params"}       # another law: none of the top's gains
        out[key] = {**top, **mine}
    return out


def coupling_of(data: dict, where: str = "") -> Coupling:
    """The ``arm:`` section's coupling (pam_core.arm.Coupling), each gain a number in range."""
    given = data.get("arm") or {}
    if not isinstance(given, dict):
        raise ConfigError(f"{where}arm: must be a mapping, got {type(given).__name__}")
    for key in given:
        if key not in ARM_KEYS:
            raise ConfigError(f"{where}arm: unknown key {quote(key)}{_closest(key, ARM_KEYS)}")
    values = {k: typed(f"arm.{k}", given.get(k, d), d) for k, d in ARM_KEYS.items()}
    coupling = Coupling(values["coupling_stiffness"], values["coupling_damping"])
    try:
        coupling.validate()
    except ValueError as exc:
        raise ConfigError(f"{where}{exc}") from None
    return coupling


def one_joint_data(data: dict, path: str | None) -> dict:
    """The flat sections of a file whose ``joints:`` holds one joint (today's experiment); an arm
    of more is refused by the tools that run one joint."""
    where = f"{path}: " if path else ""
    items = _joint_items(data, where) if "joints" in data else [{"name": "joint"}]
    coupling_of(data, where)
    if len(items) > 1:
        raise ConfigError(f"{where}an arm of {len(items)} joints: pam_offline runs it (docs/arm.md); this tool "
                          "runs one joint")
    return _merged(data, items[0])


@dataclass
class ArmConfig:
    """An arm of two joints or more: each joint a validated lone experiment, the coupling."""

    names: list
    joints: list                 # ExperimentConfig per joint (trial, trials and seed the same in all)
    coupling: Coupling

    @property
    def spec(self):
        return self.joints[0].spec

    @property
    def trials(self) -> int:
        return self.joints[0].trials

    @property
    def seed(self) -> int:
        return self.joints[0].seed

    @property
    def controller(self) -> str:
        """The joints' laws, each once in joint order (``barrier`` or ``barrier,pid``)."""
        return ",".join(dict.fromkeys(c.controller for c in self.joints))

    def label(self, j: int) -> str:
        return joint_label(j, self.names[j])

    def arm(self) -> Arm:
        """The pam_core.arm.Arm of these settings (fresh controllers: nothing learned)."""
        joints = [Joint(name, c.plant, c.disturbance, c.valves, c.limits, c.trajectories, c.controller,
                        dict(c.controller_params), c.start_pose_rad, c.x1_0_spread, c.substeps)
                  for name, c in zip(self.names, self.joints)]
        return Arm(joints, self.spec, self.coupling, self.seed)

    def plant_parameter_values(self) -> dict:
        """The plant node's parameters of this arm (pam_hardware.arm_side): ``joints``, each joint's
        ``joints.<name>.<key>`` (pam_core.arm.PLANT_SIDE_KEYS) and the coupling, from every joint's settings."""
        values = {"joints": ",".join(self.names), "arm.coupling_stiffness": self.coupling.stiffness,
                  "arm.coupling_damping": self.coupling.damping}
        for name, cfg in zip(self.names, self.joints):
            mine = {k: v for section in cfg.section_values().values() for k, v in section.items()}
            values.update({f"joints.{name}.{s.name}": mine[s.name] for s in PLANT_SIDE_KEYS})
        return values

    def reference_parameter_values(self, spec_file) -> dict:
        """The reference node's parameters of this arm (pam_core.reference.arm_references): ``joints``,
        each joint's ``joints.<name>.trajectories`` ('paper', a path made absolute, or
        ``spec_file(name, spec)``'s path of a file it wrote holding an inline spec) and its
        ``joints.<name>.<key>`` of the limits section."""
        values = {"joints": ",".join(self.names)}
        for name, cfg in zip(self.names, self.joints):
            traj = cfg.trajectory_spec
            if not isinstance(traj, str):
                traj = spec_file(name, traj)
            elif traj != "paper":
                traj = os.path.abspath(traj)
            values[f"joints.{name}.trajectories"] = traj
            values.update({f"joints.{name}.{k}": v for k, v in cfg.section_values()["limits"].items()})
        return values

    def ilc_parameter_values(self, keys, per_joint) -> dict:
        """The ILC node's parameters of this arm (pam_ilc.arm_wire): ``keys`` (the names the node
        declares) from joint 0's settings, ``joints``, and each joint's ``joints.<name>.<key>`` for
        the names ``per_joint`` (its valves, limits, gains) from its own."""
        mine = [c.parameter_values() for c in self.joints]
        if len({c.controller for c in self.joints}) != 1:
            raise ConfigError(f"joints run {self.controller}: the ILC node of an arm runs one law on every joint")
        values = {k: mine[0][k] for k in keys if k in mine[0]}
        values["joints"] = ",".join(self.names)
        for name, v in zip(self.names, mine):
            values.update({f"joints.{name}.{k}": v[k] for k in per_joint})
        return values

    def check_reach(self, first_trial: int = 0, trials: int | None = None) -> None:
        """Every joint's references of the run within that joint's reach (ConfigError naming the joint)."""
        for j, cfg in enumerate(self.joints):
            try:
                cfg.check_reach(first_trial, trials)
            except ConfigError as exc:
                raise ConfigError(f"{self.label(j)}: {exc}") from None

    def describe(self) -> dict:
        return {"joints": [{"name": n, **c.describe()} for n, c in zip(self.names, self.joints)],
                "arm": {"coupling_stiffness": self.coupling.stiffness, "coupling_damping": self.coupling.damping},
                "trials": self.trials, "seed": self.seed, "trial": sections.trial_values(self.spec)}


def _need(data: dict, overrides: dict) -> int:
    """The bytes of one joint's trial from its sections as given (pam_core.ilc.trial.trial_need),
    before anything is built; 0 when they cannot tell (its build then refuses them)."""
    try:
        trial = section_values(data, "trial")
        ctrl = data.get("controller") if isinstance(data.get("controller"), dict) else {}
        name = overrides.get("controller") or ctrl.get("name", ExperimentConfig.controller)
        params = {**(ctrl.get("params") if isinstance(ctrl.get("params"), dict) else {}),
                  **(overrides.get("controller_params") or {})}
        return trial_need(trial["T"], 1.0 / trial["rate_hz"], name, params)[2]
    except (ValueError, TypeError, ZeroDivisionError, OverflowError):
        return 0


def check_budget(names, needs, budget: int = MEMORY_BUDGET) -> None:
    """ConfigError when the arrays of every joint's trial (``needs``, bytes) together exceed ``budget``."""
    total = sum(needs)
    if total > budget:
        big = max(range(len(needs)), key=needs.__getitem__)
        raise ConfigError(f"joints: {len(needs)} joints need about {total / 2**30:.1f} GiB together (the largest, "
                          f"{joint_label(big, names[big])}, {needs[big] / 2**30:.1f} GiB), over the budget of "
                          f"{budget / 2**30:.1f} GiB (fewer joints, shorten T, raise dt or lower rbf_m)")


def load_arm_config(path: str | None = None, budget: int = MEMORY_BUDGET, **overrides):
    """The experiment of ``path`` (pam_offline.config.load_config's keyword overrides, applied to every
    joint): an :class:`ExperimentConfig` for one joint (today's, bit for bit), an :class:`ArmConfig`
    for more.  ConfigError (or TrajectoryError), one line naming the joint, before any trial."""
    try:
        data, base_dir = read_config_file(path)
    except OSError as exc:
        raise ConfigError(f"{exc.filename or path}: {exc.strerror or exc}") from None
    where = f"{path}: " if path else ""
    items = _joint_items(data, where) if "joints" in data else None
    if items is None or len(items) == 1:
        try:
            return config_from_data(one_joint_data(data, path) if ARM_SECTIONS & set(data) else data, base_dir,
                                    **overrides)
        except OSError as exc:
            raise ConfigError(f"{exc.filename or path}: {exc.strerror or exc}") from None
    coupling = coupling_of(data, where)
    names = [item["name"] for item in items]
    merged = [_merged(data, item) for item in items]
    try:
        check_budget(names, [_need(m, overrides) for m in merged], budget)      # before any joint is built
    except ConfigError as exc:
        raise ConfigError(f"{where}{exc}") from None
    joints = []
    for j, item in enumerate(merged):
        label = f"{where}{joint_label(j, names[j])}"
        try:
            joints.append(config_from_data(item, base_dir, **overrides))
        except (ConfigError, TrajectoryError) as exc:
            raise type(exc)(f"{label}: {exc}") from None
        except OSError as exc:
            raise ConfigError(f"{label}: {exc.filename}: {exc.strerror or exc}") from None
    return ArmConfig(names, joints, coupling)
