"""A study file: what to run (controllers x points x seeds x trials), read and checked before anything runs.

    name: robustness                       # optional, shown in the report
    base: experiment.yaml                  # pam_offline experiment (a path relative to this file, or a mapping)
    controllers: [barrier, barrier_rim, pid]   # compared on the same seeds
    trials: 30                             # per run (default: the base's)
    seeds: 1000                            # or {start: 0, count: 1000}, or a list
    grid:                                  # every combination of the values (at most one of grid/random)
      controller.c: [2.0, 5.0, 10.0]
      disturbance.a_rand: [0.1, 0.2, 0.4]
    random:                                # or samples drawn uniformly from ranges, with their own seed
      samples: 20
      seed: 7
      ranges: {controller.lambda_s: [0.5, 10.0]}
    spread:                                # per-seed relative spreads: value * (1 + s U(-1, 1)), drawn from
      disturbance.a_sin: 0.5               # (spread_seed, seed), the same for every controller and point
    spread_seed: 0
    budget: {max_trials: 2000000, max_hours: 2.0, max_memory_mb: 4000, trials_per_second: 500}
    chunk: 50                              # seeds per unit of work (resumable, written atomically)
    best: {metric: max_e1, statistic: p95, constraint_fraction: 1.0}

A parameter is ``section.key``: ``controller.<param of a law>`` (applies to the controllers that
have it; it must exist in at least one), or a name of a section of pam_core.sections: ``plant.*``,
``disturbance.*``, ``simulation.*`` (substeps, start_pose_rad, x1_0_spread), ``valves.*``
(valve_v_min, valve_v_max, valve_rate_limit), ``limits.*`` (angle_limit, velocity_limit),
``trial.*`` (rate_hz, T, t_delta, b_eps).
Every point's configuration is built and validated (ranges of pam_core's parameter tables) here.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import os
from dataclasses import dataclass, field, replace

import numpy as np
import yaml

from pam_core import sections
from pam_core.ilc.controllers import REGISTRY, controller_names
from pam_offline.config import ExperimentConfig, load_config

KEYS = {"name", "base", "controllers", "trials", "seeds", "grid", "random", "spread", "spread_seed",
        "budget", "chunk", "best"}
STATISTICS = ("median", "p95", "mean", "max")
METRICS = ("J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u")
# the per-lane memory of a kernel chunk: eta (m = 5 centres), varpi, epsN, theta (3), draws, in doubles
_LANE_DOUBLES_PER_SAMPLE = 5 + 2 + 3 + 1


class StudyError(ValueError):
    """Bad study input: one line, exit status 2."""


@dataclass
class Study:
    path: str
    name: str
    base: ExperimentConfig
    base_spec: object                 # what the file said (path or mapping), for the record
    controllers: list
    trials: int
    seeds: list
    params: list                      # varied parameter names, in column order
    points: list                      # list of dicts name -> value
    spread: dict
    spread_seed: int
    chunk: int
    budget: dict
    best: dict
    raw: dict = field(repr=False, default_factory=dict)

    @property
    def total_trials(self) -> int:
        return len(self.controllers) * len(self.points) * len(self.seeds) * self.trials

    def digest(self) -> str:
        """What makes two runs the same study (a restart may only resume the same one)."""
        key = {k: self.raw.get(k) for k in sorted(KEYS - {"budget", "name", "best"})}
        key["base"] = self.base.describe()
        return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _fail(path, msg):
    raise StudyError(f"{path}: {msg}")


def _check_name(path, name: str, controllers) -> None:
    section, sep, key = name.partition(".")
    allowed = ", ".join(["controller", *sections.SECTIONS])
    if not sep:
        _fail(path, f"parameter {name!r} must be section.key (sections: {allowed})")
    if section == "controller":
        known = sorted({s.name for c in controllers for s in REGISTRY[c].PARAMS})
        if key not in known:
            _fail(path, f"unknown parameter {name!r} for controllers {controllers}; known: "
                        f"{', '.join('controller.' + k for k in known)}")
    elif section in sections.SECTIONS:
        if name in sections.RENAMED:
            _fail(path, f"{name}: renamed {sections.RENAMED[name]}")
        known = sorted(s.name for s in sections.SECTIONS[section])
        if key not in known:
            _fail(path, f"unknown parameter {name!r}; known in {section}: {known}")
    else:
        _fail(path, f"unknown parameter section in {name!r}; allowed: {allowed}")


def configure(base: ExperimentConfig, controller: str, values: dict) -> ExperimentConfig:
    """The base experiment with ``controller`` and the point's (or a seed's) parameter values."""
    cfg = replace(base, controller=controller, controller_params=dict(base.controller_params)
                  if controller == base.controller else {})
    own = {s.name for s in REGISTRY[controller].PARAMS}
    varied: dict = {}
    for name, value in values.items():
        section, _, key = name.partition(".")
        if section == "controller":
            if key in own:
                cfg.controller_params[key] = value
        else:
            varied.setdefault(section, {})[key] = value
    for section, kv in varied.items():
        if section in ("plant", "disturbance"):
            setattr(cfg, section, replace(getattr(cfg, section), **kv))
        elif section == "valves":
            cfg.valves = sections.valve_limits({**sections.valve_values(cfg.valves), **kv})
        elif section == "limits":
            cfg.limits = sections.state_limits({**sections.limit_values(cfg.limits), **kv})
        elif section == "simulation":
            for key, value in kv.items():
                setattr(cfg, key, int(value) if key == "substeps" else float(value))
        elif section == "trial":
            kv = {k: float(v) for k, v in kv.items()}
            if "rate_hz" in kv:
                kv["dt"] = 1.0 / kv.pop("rate_hz")
            cfg.spec = replace(cfg.spec, **kv)
    cfg.validate()
    return cfg


def spread_values(spread: dict, spread_seed: int, cfg_for_point: ExperimentConfig, seed: int) -> dict:
    """The per-seed values of the spread parameters: value * (1 + s U(-1, 1)), U drawn from
    SeedSequence([spread_seed, seed]) in the order of the names (sorted)."""
    if not spread:
        return {}
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([spread_seed, int(seed)])))
    out = {}
    for name in sorted(spread):
        u = rng.uniform(-1.0, 1.0)
        out[name] = current_value(cfg_for_point, name) * (1.0 + spread[name] * u)
    return out


def current_value(cfg: ExperimentConfig, name: str) -> float:
    section, _, key = name.partition(".")
    if section == "controller":
        from pam_core.ilc.controllers import resolve_params
        return float(resolve_params(REGISTRY[cfg.controller].PARAMS, cfg.controller_params, cfg.controller).get(key, 0.0))
    return float(cfg.section_values()[section][key])


def _seeds(path, v) -> list:
    if isinstance(v, bool):
        _fail(path, "seeds: a count, {start, count} or a list")
    if isinstance(v, int):
        v = {"start": 0, "count": v}
    if isinstance(v, dict):
        unknown = set(v) - {"start", "count"}
        if unknown:
            _fail(path, f"seeds: unknown key(s) {sorted(unknown)}; allowed: start, count")
        count = v.get("count")
        if not isinstance(count, int) or count < 1:
            _fail(path, f"seeds: count must be an integer >= 1, got {count!r}")
        start = int(v.get("start", 0))
        return list(range(start, start + count))
    if isinstance(v, list) and v and all(isinstance(s, int) and not isinstance(s, bool) for s in v):
        if len(set(v)) != len(v):
            _fail(path, "seeds: the list repeats a seed")
        return list(v)
    _fail(path, f"seeds: a count >= 1, {{start, count}} or a non-empty list of integers, got {v!r}")


def load_study(path: str) -> Study:
    """Read and check a study file; every error is a :class:`StudyError` (one line)."""
    try:
        with open(path) as fh:
            raw = yaml.safe_load(fh) or {}
    except OSError as exc:
        raise StudyError(f"{path}: cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise StudyError(f"{path}: not YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        _fail(path, "a study is a mapping")
    unknown = set(raw) - KEYS
    if unknown:
        _fail(path, f"unknown key(s) {sorted(unknown)}; allowed: {sorted(KEYS)}")
    base_dir = os.path.dirname(os.path.abspath(path))
    base_spec = raw.get("base")
    try:
        if base_spec is None:
            base = load_config(None)
        elif isinstance(base_spec, str):
            base = load_config(os.path.join(base_dir, base_spec))
        elif isinstance(base_spec, dict):
            import tempfile
            with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=True) as tmp:   # paths in it: from the cwd
                yaml.safe_dump(base_spec, tmp)
                tmp.flush()
                base = load_config(tmp.name)
        else:
            _fail(path, "base: a pam_offline experiment YAML path or mapping")
    except StudyError:
        raise
    except (ValueError, OSError) as exc:
        _fail(path, f"base: {exc}")
    controllers = raw.get("controllers", [base.controller])
    if isinstance(controllers, str):
        controllers = [controllers]
    if not controllers or not isinstance(controllers, list):
        _fail(path, "controllers: a non-empty list")
    for c in controllers:
        if c not in REGISTRY:
            _fail(path, f"unknown controller {c!r}; known: {controller_names()}")
    if len(set(controllers)) != len(controllers):
        _fail(path, "controllers: a controller is named twice")
    trials = raw.get("trials", base.trials)
    if not isinstance(trials, int) or isinstance(trials, bool) or trials < 1:
        _fail(path, f"trials must be an integer >= 1, got {trials!r}")
    seeds = _seeds(path, raw.get("seeds", 10))
    if "grid" in raw and "random" in raw:
        _fail(path, "give grid or random, not both")
    params, points = [], [{}]
    if "grid" in raw:
        grid = raw["grid"]
        if not isinstance(grid, dict) or not grid:
            _fail(path, "grid: a mapping of parameter -> list of values")
        for name, values in grid.items():
            _check_name(path, name, controllers)
            if not isinstance(values, list) or not values:
                _fail(path, f"grid: empty range for {name!r} (give a non-empty list of values)")
        params = list(grid)
        points = [dict(zip(params, combo)) for combo in itertools.product(*(grid[n] for n in params))]
    elif "random" in raw:
        r = raw["random"]
        if not isinstance(r, dict) or set(r) - {"samples", "seed", "ranges"}:
            _fail(path, "random: {samples: N, seed: S, ranges: {parameter: [low, high]}}")
        samples = r.get("samples")
        if not isinstance(samples, int) or samples < 1:
            _fail(path, f"random: samples must be an integer >= 1, got {samples!r}")
        ranges = r.get("ranges") or {}
        if not ranges:
            _fail(path, "random: no ranges given")
        for name, lohi in ranges.items():
            _check_name(path, name, controllers)
            if (not isinstance(lohi, list) or len(lohi) != 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in lohi)):
                _fail(path, f"random: range of {name!r} must be [low, high], got {lohi!r}")
            if not lohi[0] < lohi[1]:
                _fail(path, f"random: empty range for {name!r}: [{lohi[0]}, {lohi[1]}] (need low < high)")
        params = list(ranges)
        rng = np.random.Generator(np.random.PCG64(int(r.get("seed", 0))))
        draws = rng.uniform(size=(samples, len(params)))
        points = [{n: float(ranges[n][0] + d * (ranges[n][1] - ranges[n][0])) for n, d in zip(params, row)}
                  for row in draws]
    spread = raw.get("spread") or {}
    if not isinstance(spread, dict):
        _fail(path, "spread: a mapping parameter -> relative spread")
    for name, s in spread.items():
        _check_name(path, name, controllers)
        if not isinstance(s, (int, float)) or isinstance(s, bool) or not 0.0 < s <= 1.0:
            _fail(path, f"spread of {name!r} must be a relative spread in (0, 1], got {s!r}")
        if name in params:
            _fail(path, f"{name!r} is both varied and spread")
        if name.startswith("trial.") or name in ("simulation.substeps", "controller.rbf_m"):
            _fail(path, f"{name!r} cannot be spread (it is not a continuous amount); vary it in grid or random")
    chunk = raw.get("chunk", 50)
    if not isinstance(chunk, int) or chunk < 1:
        _fail(path, f"chunk must be an integer >= 1, got {chunk!r}")
    budget = raw.get("budget") or {}
    allowed = {"max_trials", "max_hours", "max_memory_mb", "trials_per_second"}
    if not isinstance(budget, dict) or set(budget) - allowed:
        _fail(path, f"budget: a mapping with keys among {sorted(allowed)}")
    best = {"metric": "max_e1", "statistic": "p95", "constraint_fraction": 1.0, **(raw.get("best") or {})}
    if set(best) - {"metric", "statistic", "constraint_fraction"} or best["metric"] not in METRICS \
            or best["statistic"] not in STATISTICS:
        _fail(path, f"best: {{metric: one of {list(METRICS)}, statistic: one of {list(STATISTICS)}, "
                    f"constraint_fraction: 0..1}}")
    study = Study(path=path, name=str(raw.get("name", os.path.splitext(os.path.basename(path))[0])),
                  base=base, base_spec=base_spec, controllers=controllers, trials=trials, seeds=seeds,
                  params=params, points=points, spread={k: float(v) for k, v in spread.items()},
                  spread_seed=int(raw.get("spread_seed", 0)), chunk=chunk, budget=budget, best=best, raw=raw)
    # every point's configuration, for every controller, is valid (ranges of the parameter tables)
    for p_i, point in enumerate(points):
        for c in controllers:
            try:
                configure(base, c, point)
            except (ValueError, TypeError) as exc:
                _fail(path, f"point {p_i} {point} with {c}: {exc}")
    _check_budget(study)
    return study


def estimated_memory_mb(study: Study, workers: int) -> float:
    """Peak memory estimate: per worker, one chunk's lanes (memories and draws) plus an interpreter."""
    n = study.base.spec.samples
    lanes = min(study.chunk, 64)
    per_worker = lanes * n * _LANE_DOUBLES_PER_SAMPLE * 8 / 2 ** 20 + 150.0
    return workers * per_worker + 200.0


def _check_budget(study: Study) -> None:
    b = study.budget
    total = study.total_trials
    if "max_trials" in b and total > b["max_trials"]:
        _fail(study.path, f"{len(study.controllers)} controllers x {len(study.points)} points x "
                          f"{len(study.seeds)} seeds x {study.trials} trials = {total} trials exceeds "
                          f"budget max_trials = {b['max_trials']}")
    if "max_hours" in b:
        rate = float(b.get("trials_per_second", 500.0))
        hours = total * study.base.spec.T / 7.0 / rate / 3600.0
        if hours > b["max_hours"]:
            _fail(study.path, f"{total} trials at {rate:g} trials/s take about {hours:.2f} h, over budget "
                              f"max_hours = {b['max_hours']}")
    if "max_memory_mb" in b:
        mb = estimated_memory_mb(study, os.cpu_count() or 1)
        if mb > b["max_memory_mb"]:
            _fail(study.path, f"chunk of {study.chunk} seeds needs about {mb:.0f} MB, over budget "
                              f"max_memory_mb = {b['max_memory_mb']} (lower chunk)")
