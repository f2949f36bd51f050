"""One experiment's settings, from defaults (the paper's Section VI) overlaid with a YAML file.

YAML layout (every key optional)::

    trial:        {T: 7.0, dt: 0.001, t_delta: 1.0, b_eps: 0.15}
    plant:        {units: paper, r: 4.0, ...}          # pam_core.plant.model.PamParameters
    disturbance:  {use_rand: true, a_sin: 0.5, ...}    # pam_core.plant.model.Disturbance
    simulation:   {substeps: 1, x1_0_base: 0.7, x1_0_spread: 0.1}
    valves:       {v_min: 0.0, v_max: 10.0, rate_limit: 0.0}
    limits:       {angle: 2.5, velocity: 20.0}
    controller:   {name: barrier, params: {c: 5.0, ...}}
    trajectories: paper                                # or a spec, see pam_core.reference.trajectories
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, fields, replace

import yaml

from pam_core.actuation import ValveLimits
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.safety import StateLimits
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.reference.trajectories import TrajectorySet, from_spec, paper_pair


def _overlay(cls, base, values: dict | None, section: str):
    values = dict(values or {})
    known = {f.name for f in fields(cls) if f.init}
    unknown = set(values) - known
    if unknown:
        raise ValueError(f"section {section!r}: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    return replace(base, **values) if values else base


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
    x1_0_base: float = 0.7
    x1_0_spread: float = 0.1
    valves: ValveLimits = field(default_factory=ValveLimits)
    limits: StateLimits = field(default_factory=StateLimits)
    trajectories: TrajectorySet = field(default_factory=paper_pair)
    trajectory_spec: object = "paper"

    def validate(self) -> None:
        self.plant.validate()
        self.valves.validate()
        self.limits.validate()
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        make_controller(self.controller, self.controller_params, self.spec)  # refuses bad params

    def describe(self) -> dict:
        from dataclasses import asdict
        return {"controller": self.controller, "controller_params": dict(self.controller_params),
                "trials": self.trials, "seed": self.seed, "trial": self.spec.as_dict(),
                "plant": self.plant.as_dict(), "disturbance": asdict(self.disturbance),
                "simulation": {"substeps": self.substeps, "x1_0_base": self.x1_0_base,
                               "x1_0_spread": self.x1_0_spread},
                "valves": asdict(self.valves), "limits": asdict(self.limits),
                "trajectories": self.trajectories.describe()}


def load_config(path: str | None = None, **overrides) -> ExperimentConfig:
    """Defaults, then the YAML file at ``path``, then keyword overrides (from a command line)."""
    data = {}
    base_dir = "."
    if path:
        with open(path) as fh:
            data = yaml.safe_load(fh) or {}
        base_dir = os.path.dirname(os.path.abspath(path))
        unknown = set(data) - {"trial", "plant", "disturbance", "simulation", "valves", "limits",
                               "controller", "trajectories", "trials", "seed"}
        if unknown:
            raise ValueError(f"{path}: unknown section(s) {sorted(unknown)}")
    cfg = ExperimentConfig()
    trial = dict(data.get("trial") or {})
    unknown = set(trial) - {"T", "dt", "t_delta", "b_eps"}
    if unknown:
        raise ValueError(f"section 'trial': unknown key(s) {sorted(unknown)}")
    cfg.spec = TrialSpec(**{**cfg.spec.as_dict(), **trial})
    cfg.plant = _overlay(PamParameters, cfg.plant, data.get("plant"), "plant")
    cfg.disturbance = _overlay(Disturbance, cfg.disturbance, data.get("disturbance"), "disturbance")
    cfg.valves = _overlay(ValveLimits, cfg.valves, data.get("valves"), "valves")
    cfg.limits = _overlay(StateLimits, cfg.limits, data.get("limits"), "limits")
    sim = dict(data.get("simulation") or {})
    unknown = set(sim) - {"substeps", "x1_0_base", "x1_0_spread"}
    if unknown:
        raise ValueError(f"section 'simulation': unknown key(s) {sorted(unknown)}")
    cfg.substeps = int(sim.get("substeps", cfg.substeps))
    cfg.x1_0_base = float(sim.get("x1_0_base", cfg.x1_0_base))
    cfg.x1_0_spread = float(sim.get("x1_0_spread", cfg.x1_0_spread))
    ctrl = data.get("controller") or {}
    cfg.controller = ctrl.get("name", cfg.controller)
    cfg.controller_params = dict(ctrl.get("params") or {})
    if "trajectories" in data:
        cfg.trajectory_spec = data["trajectories"]
        cfg.trajectories = from_spec(data["trajectories"], base_dir=base_dir)
    cfg.trials = int(data.get("trials", cfg.trials))
    cfg.seed = int(data.get("seed", cfg.seed))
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
