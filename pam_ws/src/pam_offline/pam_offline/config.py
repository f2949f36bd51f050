"""One experiment's settings, from defaults (the paper's Section VI) overlaid with a YAML file.

YAML layout (every key optional; the names of pam_core.sections, which the node parameters use too)::

    trial:        {rate_hz: 1000.0, T: 7.0, t_delta: 1.0, b_eps: 0.15}    # TrialSpec, dt = 1 / rate_hz
    plant:        {units: paper, r: 4.0, u_o: 2.5, ...}                     # pam_core.plant.model.PamParameters
    disturbance:  {use_rand: true, a_sin: 0.5, ...}                         # pam_core.plant.model.Disturbance
    simulation:   {substeps: 1, start_pose_rad: 0.7, x1_0_spread: 0.1}
    valves:       {valve_v_min: -20.0, valve_v_max: 25.0, valve_rate_limit: 0.0}
    limits:       {angle_limit: 2.5, velocity_limit: 20.0, reach_margin: 0.05, acceleration_limit: 20.0}
    controller:   {name: barrier, params: {c: 5.0, ...}}
    trajectories: paper                                # or a spec, see pam_core.reference.trajectories

A ``joints:`` list and an ``arm:`` section make a multi-joint arm (pam_offline.arm_config,
docs/arm.md); :func:`load_config` reads a file of one joint as the flat file of its values and
refuses an arm of more (the tools that call it run one joint).

Every value is checked against the kind of its default before anything is built (a number,
finite; true/false; a string); floats written ``1e-3`` (a string to YAML 1.1) are read as
floats.  A key of the former vocabulary (``trial.dt``, ``simulation.x1_0_base``, ``valves.v_min``,
...) is refused with the name that replaced it.  A trial's size is bounded: T / dt samples
times the learned profiles (RBF centres) must fit pam_core.ilc.trial.MEMORY_BUDGET, and every
trajectory of the set is sampled once at load time, so that a table too short for T or an
inconsistent reference is refused before trial 0.  :meth:`ExperimentConfig.check_reach` refuses
the references of a run's trials that leave the joint's reach (pam_core.reference.reach; the
entry points call it once they know which trials run).  Errors are :class:`ConfigError` (a
ValueError), one line each, quoting a value by its first characters (pam_core.params.quote).  The
file is read by pam_core.yaml_input: an alias, a document too deep or too large is refused with
the line (a TrajectoryError, as for a trajectory file).
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field

from pam_core import sections
from pam_core.actuation import ValveLimits
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.safety import StateLimits
from pam_core.ilc.trial import trial_size_check
from pam_core.params import quote
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plugins import PluginError
from pam_core.reference.reach import Reach, first_refusal, trial_references
from pam_core.reference.trajectories import TrajectoryError, TrajectorySet, from_spec, paper_pair, yaml_load

MAX_TRIALS = 1_000_000
MAX_SUBSTEPS = 1000
MAX_SEED = 2 ** 63 - 1
TOP_LEVEL = set(sections.SECTIONS) | {"controller", "trajectories", "trials", "seed"}
ARM_SECTIONS = {"joints", "arm"}      # an arm's (pam_offline.arm_config; docs/arm.md)


class ConfigError(ValueError):
    """An experiment setting that cannot be used: what, where, the allowed values."""


def typed(where: str, value, default):
    """``value`` of the kind of ``default``: bool, int, float (finite; a YAML 1.1 string such as
    '1e-3' read as the float) or str; ConfigError otherwise (the value quoted by its prefix)."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}={quote(value)}: must be true or false")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}={quote(value)}: must be a string")
        return value
    if isinstance(default, (int, float)):
        if isinstance(value, str):
            try:
                value = float(value.strip())
            except ValueError:
                raise ConfigError(f"{where}={quote(value)}: must be a number") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}={quote(value)}: must be a number")
        try:
            finite = math.isfinite(value)
        except OverflowError:           # an int beyond the floats
            finite = False
        if not finite:
            raise ConfigError(f"{where}={quote(value)}: must be finite")
        if isinstance(default, int):
            if float(value) != int(value):
                raise ConfigError(f"{where}={quote(value)}: must be an integer")
            return int(value)
        return float(value)
    return value


def _section(data: dict, name: str) -> dict:
    value = data.get(name)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"section {name!r}: must be a mapping, got {type(value).__name__}")
    if not all(isinstance(k, str) for k in value):
        raise ConfigError(f"section {name!r}: keys must be names")
    return dict(value)


def section_values(data: dict, name: str) -> dict:
    """The values of section ``name`` (pam_core.sections) in ``data``: the defaults overlaid with the
    given keys, each typed against its default; an unknown key or one of the former vocabulary is
    refused (ConfigError)."""
    given = _section(data, name)
    table = sections.SECTIONS[name]
    values = sections.defaults(table)
    for key in given:
        if f"{name}.{key}" in sections.RENAMED:
            raise ConfigError(f"{name}.{key}: renamed {sections.RENAMED[f'{name}.{key}']}")
    unknown = set(given) - set(values)
    if unknown:
        raise ConfigError(f"section {name!r}: unknown key(s) {quote(sorted(unknown))}; known: {sorted(values)}")
    values.update({k: typed(f"{name}.{k}", v, values[k]) for k, v in given.items()})
    return values


@dataclass
class ExperimentConfig:
    controller: str = "barrier"
    controller_params: dict = field(default_factory=dict)
    trials: int = 30
    seed: int = 0
    spec: TrialSpec = field(default_factory=TrialSpec)
    plant: PamParameters = field(default_factory=PamParameters)
    disturbance: Disturbance = field(default_factory=Disturbance)
    substeps: int = 1
    start_pose_rad: float = sections.defaults(sections.SIMULATION)["start_pose_rad"]
    x1_0_spread: float = sections.defaults(sections.SIMULATION)["x1_0_spread"]
    valves: ValveLimits = field(default_factory=ValveLimits)
    limits: StateLimits = field(default_factory=StateLimits)
    reach_margin: float = Reach.margin
    acceleration_limit: float = Reach.acceleration_limit
    trajectories: TrajectorySet = field(default_factory=paper_pair)
    trajectory_spec: object = "paper"

    def validate(self) -> None:
        """Everything checkable before trial 0 (ConfigError, one line); trajectories sampled once."""
        try:
            self.plant.validate()
            self.valves.validate()
            self.limits.validate()
            self.reach.validate()
        except (TypeError, ValueError) as exc:
            raise ConfigError(str(exc)) from None
        for name, value, low, high in (("trials", self.trials, 1, MAX_TRIALS), ("seed", self.seed, 0, MAX_SEED),
                                       ("substeps", self.substeps, 1, MAX_SUBSTEPS)):
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ConfigError(f"{name}={quote(value)}: must be an integer in [{low}, {high}]")
        for name in ("start_pose_rad", "x1_0_spread"):
            typed(f"simulation.{name}", getattr(self, name), 0.0)
        if not isinstance(self.controller_params, dict):
            raise ConfigError(f"controller.params: must be a mapping, got {type(self.controller_params).__name__}")
        try:
            trial_size_check(self.spec.T, self.spec.dt, self.controller, self.controller_params)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        try:
            make_controller(self.controller, self.controller_params, self.spec)  # refuses bad params
        except PluginError as exc:           # not installed, installed twice, fails to import
            raise ConfigError(str(exc)) from None
        except (TypeError, KeyError) as exc:
            raise ConfigError(f"controller {quote(self.controller)}: {exc}") from None
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        for i, traj in enumerate(self.trajectories.trajectories):   # a table too short for T, now
            try:
                traj.sample(self.spec.T, self.spec.dt)
            except ValueError as exc:
                raise ConfigError(f"trajectory {i} ({traj.name!r}): {exc}") from None

    @property
    def reach(self) -> Reach:
        """The reach of a reference: the state limits, reach_margin and acceleration_limit."""
        return Reach(self.limits.angle, self.limits.velocity, self.reach_margin, self.acceleration_limit)

    def set_limits(self, values: dict) -> None:
        """The limits section's values (pam_core.sections LIMITS + REACH, all four)."""
        self.limits = sections.state_limits(values)
        self.reach_margin, self.acceleration_limit = values["reach_margin"], values["acceleration_limit"]

    def references(self, first_trial: int = 0, trials: int | None = None) -> list:
        """[(k, samples)] of the trials first_trial .. first_trial + trials - 1 (default: this
        config's trials), each trajectory once (pam_core.reference.reach.trial_references)."""
        return trial_references(self.trajectories, self.spec.T, self.spec.dt, first_trial,
                                self.trials if trials is None else trials)

    def check_reach(self, first_trial: int = 0, trials: int | None = None) -> None:
        """ConfigError (one line: the trial, sample, quantity, value and limit) when the reference of
        one of the trials first_trial .. first_trial + trials - 1 (default: this config's trials)
        leaves the joint's reach; nothing is simulated."""
        why = first_refusal(self.references(first_trial, trials), self.reach)
        if why is not None:
            raise ConfigError(why)

    def section_values(self) -> dict:
        """{section: {name: value}} under the names of pam_core.sections (the node parameters' names)."""
        return {"trial": sections.trial_values(self.spec), "plant": self.plant.as_dict(),
                "disturbance": asdict(self.disturbance),
                "simulation": {"substeps": self.substeps, "start_pose_rad": self.start_pose_rad,
                               "x1_0_spread": self.x1_0_spread},
                "valves": sections.valve_values(self.valves), "limits": sections.reach_values(self.reach)}

    def parameter_values(self) -> dict:
        """{name: value}: every section's values, ``controller``, the law's gains as ``<controller>.<gain>``
        (its defaults filled in), ``seed`` and ``trajectories`` (the name or path the file gave; an
        inline spec as given): what a node parameter of the same name is set to."""
        values = {name: v for section in self.section_values().values() for name, v in section.items()}
        gains = make_controller(self.controller, self.controller_params, self.spec).params
        values.update({f"{self.controller}.{k}": v for k, v in gains.items()})
        values.update(controller=self.controller, seed=self.seed, trajectories=self.trajectory_spec)
        return values

    def describe(self) -> dict:
        return {"controller": self.controller, "controller_params": dict(self.controller_params),
                "trials": self.trials, "seed": self.seed, **self.section_values(),
                "trajectories": self.trajectories.describe()}


def load_config(path: str | None = None, **overrides) -> ExperimentConfig:
    """Defaults, then the YAML file at ``path``, then keyword overrides (from a command line).
    Raises ConfigError (or TrajectoryError for the trajectories), one line, before any trial."""
    try:
        return _load_config(path, **overrides)
    except (ConfigError, TrajectoryError):
        raise
    except OSError as exc:
        raise ConfigError(f"{exc.filename or path}: {exc.strerror or exc}") from None


def read_config_file(path: str | None) -> tuple[dict, str]:
    """(the sections of the YAML file at ``path``, the folder its relative paths start from); no
    file: ({}, "."); an unknown section is refused (ConfigError)."""
    data = {}
    base_dir = "."
    if path:
        with open(path, encoding="utf-8", errors="replace") as fh:
            data = yaml_load(fh, where=path)
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: must hold a mapping of sections, got {type(data).__name__}")
        base_dir = os.path.dirname(os.path.abspath(path))
        unknown = set(data) - TOP_LEVEL - ARM_SECTIONS
        if unknown:
            raise ConfigError(f"{path}: unknown section(s) {quote(sorted(unknown, key=str))}")
    return data, base_dir


def _load_config(path, **overrides) -> ExperimentConfig:
    data, base_dir = read_config_file(path)
    if ARM_SECTIONS & set(data):
        from pam_offline.arm_config import one_joint_data
        data = one_joint_data(data, path)
    return config_from_data(data, base_dir, **overrides)


def config_from_data(data: dict, base_dir: str = ".", **overrides) -> ExperimentConfig:
    """The experiment of the sections ``data`` (read_config_file's; relative paths from ``base_dir``),
    then the keyword overrides, validated (ConfigError, one line)."""
    cfg = ExperimentConfig()
    trial = section_values(data, "trial")
    if not (trial["rate_hz"] > 0.0 and math.isfinite(1.0 / trial["rate_hz"])):
        raise ConfigError(f"trial.rate_hz={quote(trial['rate_hz'])}: must be > 0 (Hz)")
    ctrl = _section(data, "controller")
    unknown = set(ctrl) - {"name", "params"}
    if unknown:
        raise ConfigError(f"section 'controller': unknown key(s) {quote(sorted(unknown, key=str))}")
    cfg.controller = typed("controller.name", ctrl.get("name", cfg.controller), "")
    cfg.controller_params = _section(ctrl, "params")
    if overrides.get("controller") is not None:
        cfg.controller = overrides["controller"]
    try:        # before the grid is built: a tiny dt is refused, not allocated
        trial_size_check(trial["T"], 1.0 / trial["rate_hz"], cfg.controller,
                         {**cfg.controller_params, **(overrides.get("controller_params") or {})})
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    try:
        cfg.spec = sections.trial_spec(trial)
    except ValueError as exc:
        raise ConfigError(f"section 'trial': {exc}") from None
    cfg.plant = PamParameters(**section_values(data, "plant"))
    cfg.disturbance = sections.disturbance(section_values(data, "disturbance"))
    cfg.valves = sections.valve_limits(section_values(data, "valves"))
    cfg.set_limits(section_values(data, "limits"))
    sim = section_values(data, "simulation")
    cfg.substeps, cfg.start_pose_rad, cfg.x1_0_spread = sim["substeps"], sim["start_pose_rad"], sim["x1_0_spread"]
    if "trajectories" in data:
        cfg.trajectory_spec = data["trajectories"]
        cfg.trajectories = from_spec(data["trajectories"], base_dir=base_dir)
    cfg.trials = typed("trials", data.get("trials", cfg.trials), 1)
    cfg.seed = typed("seed", data.get("seed", cfg.seed), 1)
    for key, value in overrides.items():
        if value is None:
            continue
        if key == "controller_params":
            cfg.controller_params.update(value)
        elif key == "trajectories":
            cfg.trajectory_spec = value
            cfg.trajectories = from_spec(value) if value == "paper" else _load_traj(value)
        else:
            setattr(cfg, key, value)
    cfg.validate()
    return cfg


def _load_traj(path: str) -> TrajectorySet:
    from pam_core.reference.trajectories import load_set
    return load_set(path)
