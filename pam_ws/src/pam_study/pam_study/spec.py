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
(valve_v_min, valve_v_max, valve_rate_limit), ``limits.*`` (angle_limit, velocity_limit, reach_margin,
acceleration_limit), ``trial.*`` (rate_hz, T, t_delta, b_eps).  A base that is an arm (a ``joints:``
experiment of two joints or more) also has ``joints.<joint>.<section>.<key>`` and ``arm.<key>``
(pam_study.arm_study).
Every point's configuration is built and validated (ranges of pam_core's parameter tables) here,
and every trial's reference checked inside the joint's reach (pam_core.reference.reach; per seed
when the limits are spread).
The file is read by pam_core.yaml_input (no aliases, bounded depth and size); the sizes (seeds,
points, units of work, the budget) are checked from the counts before the seed list, the grid or the
random draws are built.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import sys
from dataclasses import dataclass, field, replace

import numpy as np
import yaml

from pam_core import sections, yaml_input
from pam_core.ilc.controllers import REGISTRY
from pam_core.params import quote
from pam_core.plugins import PluginError
from pam_offline.arm_config import load_arm_config
from pam_offline.config import MAX_TRIALS, ExperimentConfig
from pam_study import arm_study

KEYS = {"name", "base", "controllers", "trials", "seeds", "grid", "random", "spread", "spread_seed",
        "budget", "chunk", "best"}
STATISTICS = ("median", "p95", "mean", "max")
METRICS = ("J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u")
# the per-lane memory of a kernel chunk: eta (m = 5 centres), varpi, epsN, theta (3), draws, in doubles
_LANE_DOUBLES_PER_SAMPLE = 5 + 2 + 3 + 1
# what one study may hold, checked from the counts before the lists are built (the budget, if
# given, is checked from the same counts)
MAX_SEEDS = 1_000_000
MAX_POINTS = 10_000
MAX_UNITS = 200_000               # units of work: controllers x points x chunks of seeds


class StudyError(ValueError):
    """Bad study input: one line, exit status 2."""


@dataclass
class Study:
    path: str
    name: str
    base: ExperimentConfig            # or an arm's pam_offline.arm_config.ArmConfig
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


def _real(v) -> bool:
    """A number (not a bool) within the range of the floats: nan, inf and a huge int are not."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) <= sys.float_info.max


def _check_name(path, name: str, controllers) -> None:
    allowed = ", ".join(["controller", *sections.SECTIONS])
    if not isinstance(name, str):
        _fail(path, f"parameter {quote(name)} must be section.key (sections: {allowed})")
    section, sep, key = name.partition(".")
    if not sep:
        _fail(path, f"parameter {quote(name)} must be section.key (sections: {allowed})")
    if section == "controller":
        known = sorted({s.name for c in controllers for s in REGISTRY[c].PARAMS})
        if key not in known:
            _fail(path, f"unknown parameter {quote(name)} for controllers {controllers}; known: "
                        f"{', '.join('controller.' + k for k in known)}")
    elif section in sections.SECTIONS:
        if name in sections.RENAMED:
            _fail(path, f"{name}: renamed {sections.RENAMED[name]}")
        known = sorted(s.name for s in sections.SECTIONS[section])
        if key not in known:
            _fail(path, f"unknown parameter {quote(name)}; known in {section}: {known}")
    else:
        _fail(path, f"unknown parameter section in {quote(name)}; allowed: {allowed}")


def _check_param(path, name, controllers, base) -> None:
    """A varied or spread parameter's name: a lone joint's (:func:`_check_name`) or an arm's
    (pam_study.arm_study.check_name)."""
    if arm_study.is_arm(base):
        arm_study.check_name(path, name, base, controllers, _check_name)
    else:
        _check_name(path, name, controllers)


def configure_point(base, controller: str, values: dict):
    """:func:`configure` for a lone joint's base, pam_study.arm_study.configure_arm for an arm's."""
    if arm_study.is_arm(base):
        return arm_study.configure_arm(base, controller, values)
    return configure(base, controller, values)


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
            cfg.set_limits({**cfg.section_values()["limits"], **kv})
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
    if arm_study.is_arm(cfg):
        return arm_study.current_value(cfg, name)
    section, _, key = name.partition(".")
    if section == "controller":
        from pam_core.ilc.controllers import resolve_params
        return float(resolve_params(REGISTRY[cfg.controller].PARAMS, cfg.controller_params, cfg.controller).get(key, 0.0))
    return float(cfg.section_values()[section][key])


def _seeds(path, v) -> tuple:
    """(how many, the seeds): a range for a count or {start, count} (nothing built), or the list
    the file gave."""
    if isinstance(v, bool):
        _fail(path, "seeds: a count, {start, count} or a list")
    if isinstance(v, int):
        v = {"start": 0, "count": v}
    if isinstance(v, dict):
        unknown = set(v) - {"start", "count"}
        if unknown:
            _fail(path, f"seeds: unknown key(s) {quote(sorted(unknown, key=str))}; allowed: start, count")
        count, start = v.get("count"), v.get("start", 0)
        if not isinstance(count, int) or isinstance(count, bool) or count < 1:
            _fail(path, f"seeds: count must be an integer >= 1, got {quote(count)}")
        if not isinstance(start, int) or isinstance(start, bool) or start < 0:
            _fail(path, f"seeds: start must be an integer >= 0, got {quote(start)}")
        return count, range(start, start + count)
    if isinstance(v, list) and v and all(isinstance(s, int) and not isinstance(s, bool) for s in v):
        if len(set(v)) != len(v):
            _fail(path, "seeds: the list repeats a seed")
        return len(v), list(v)
    _fail(path, f"seeds: a count >= 1, {{start, count}} or a non-empty list of integers, got {quote(v)}")


def _grid_axes(path, grid, controllers, base) -> list:
    """The grid's parameter names, each with a non-empty list of values (nothing expanded)."""
    if not isinstance(grid, dict) or not grid:
        _fail(path, "grid: a mapping of parameter -> list of values")
    for name, values in grid.items():
        _check_param(path, name, controllers, base)
        if not isinstance(values, list) or not values:
            _fail(path, f"grid: empty range for {quote(name)} (give a non-empty list of values)")
    return list(grid)


def _random_ranges(path, r, controllers, base) -> tuple:
    """(samples, the parameter names) of a random: section, checked (nothing drawn)."""
    if not isinstance(r, dict) or set(r) - {"samples", "seed", "ranges"}:
        _fail(path, "random: {samples: N, seed: S, ranges: {parameter: [low, high]}}")
    samples = r.get("samples")
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
        _fail(path, f"random: samples must be an integer >= 1, got {quote(samples)}")
    ranges = r.get("ranges") or {}
    if not isinstance(ranges, dict) or not ranges:
        _fail(path, "random: no ranges given")
    for name, lohi in ranges.items():
        _check_param(path, name, controllers, base)
        if not isinstance(lohi, list) or len(lohi) != 2 or not all(_real(v) for v in lohi):
            _fail(path, f"random: range of {quote(name)} must be [low, high], got {quote(lohi)}")
        if not lohi[0] < lohi[1]:
            _fail(path, f"random: empty range for {quote(name)}: [{lohi[0]}, {lohi[1]}] (need low < high)")
    seed = r.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        _fail(path, f"random: seed must be an integer >= 0, got {quote(seed)}")
    return samples, list(ranges)


def load_study(path: str) -> Study:
    """Read and check a study file; every error is a :class:`StudyError` (one line).  The sizes
    (seeds, points, units of work, the budget) are checked from the counts, before the seed list,
    the grid or the random draws are built."""
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            raw = yaml_input.load(fh, where=path, error=StudyError) or {}
    except OSError as exc:
        raise StudyError(f"{path}: cannot read ({exc.strerror})") from None
    if not isinstance(raw, dict):
        _fail(path, "a study is a mapping")
    unknown = set(raw) - KEYS
    if unknown:
        _fail(path, f"unknown key(s) {quote(sorted(unknown, key=str), 200)}; allowed: {sorted(KEYS)}")
    base_dir = os.path.dirname(os.path.abspath(path))
    base_spec = raw.get("base")
    try:
        if base_spec is None:
            base = load_arm_config(None)
        elif isinstance(base_spec, str):
            base = load_arm_config(os.path.join(base_dir, base_spec))
        elif isinstance(base_spec, dict):
            import tempfile
            with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=True) as tmp:   # paths in it: from the cwd
                yaml.safe_dump(base_spec, tmp)
                tmp.flush()
                base = load_arm_config(tmp.name)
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
        if arm_study.is_arm(base) and c == base.controller:
            continue                # the arm's own label: each joint its own law
        try:
            REGISTRY[c]             # not installed, installed twice, fails to import: refused here
        except PluginError as exc:
            _fail(path, str(exc))
    if len(set(controllers)) != len(controllers):
        _fail(path, "controllers: a controller is named twice")
    trials = raw.get("trials", base.trials)
    if not isinstance(trials, int) or isinstance(trials, bool) or trials < 1:
        _fail(path, f"trials must be an integer >= 1, got {quote(trials)}")
    if trials > MAX_TRIALS:
        _fail(path, f"trials: {trials} per run, over the limit of {MAX_TRIALS}")
    n_seeds, seeds = _seeds(path, raw.get("seeds", 10))
    if "grid" in raw and "random" in raw:
        _fail(path, "give grid or random, not both")
    params, n_points = [], 1
    if "grid" in raw:
        params = _grid_axes(path, raw["grid"], controllers, base)
        n_points = math.prod(len(raw["grid"][n]) for n in params)
    elif "random" in raw:
        n_points, params = _random_ranges(path, raw["random"], controllers, base)
    spread = raw.get("spread") or {}
    if not isinstance(spread, dict):
        _fail(path, "spread: a mapping parameter -> relative spread")
    for name, s in spread.items():
        _check_param(path, name, controllers, base)
        if not _real(s) or not 0.0 < s <= 1.0:
            _fail(path, f"spread of {quote(name)} must be a relative spread in (0, 1], got {quote(s)}")
        if name in params:
            _fail(path, f"{name!r} is both varied and spread")
        if arm_study.is_arm(base):
            if arm_study.spread_refusal(name):
                _fail(path, arm_study.spread_refusal(name))
        elif name.startswith("trial.") or name in ("simulation.substeps", "controller.rbf_m"):
            _fail(path, f"{name!r} cannot be spread (it is not a continuous amount); vary it in grid or random")
    chunk = raw.get("chunk", 50)
    if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 1:
        _fail(path, f"chunk must be an integer >= 1, got {quote(chunk)}")
    budget = raw.get("budget") or {}
    allowed = {"max_trials", "max_hours", "max_memory_mb", "trials_per_second"}
    if not isinstance(budget, dict) or set(budget) - allowed:
        _fail(path, f"budget: a mapping with keys among {sorted(allowed)}")
    for key, value in budget.items():
        if not _real(value) or not value > 0:
            _fail(path, f"budget: {key} must be a number > 0, got {quote(value)}")
    spread_seed = raw.get("spread_seed", 0)
    if not isinstance(spread_seed, int) or isinstance(spread_seed, bool) or spread_seed < 0:
        _fail(path, f"spread_seed must be an integer >= 0, got {quote(spread_seed)}")
    best = raw.get("best") or {}
    if not isinstance(best, dict):
        _fail(path, "best: a mapping {metric, statistic, constraint_fraction}")
    best = {"metric": "max_e1", "statistic": "p95", "constraint_fraction": 1.0, **best}
    if set(best) - {"metric", "statistic", "constraint_fraction"} or best["metric"] not in METRICS \
            or best["statistic"] not in STATISTICS:
        _fail(path, f"best: {{metric: one of {list(METRICS)}, statistic: one of {list(STATISTICS)}, "
                    f"constraint_fraction: 0..1}}")
    sizes = {"controllers": len(controllers), "points": n_points, "seeds": n_seeds, "trials": trials}
    _check_sizes(path, sizes, chunk)
    _check_budget(path, budget, sizes, base, chunk)
    # the counts hold: now the lists
    seeds = list(seeds)
    if "grid" in raw:
        points = [dict(zip(params, combo)) for combo in itertools.product(*(raw["grid"][n] for n in params))]
    elif "random" in raw:
        ranges = raw["random"]["ranges"]
        rng = np.random.Generator(np.random.PCG64(raw["random"].get("seed", 0)))
        draws = rng.uniform(size=(n_points, len(params)))
        points = [{n: float(ranges[n][0] + d * (ranges[n][1] - ranges[n][0])) for n, d in zip(params, row)}
                  for row in draws]
    else:
        points = [{}]
    study = Study(path=path, name=str(raw.get("name", os.path.splitext(os.path.basename(path))[0])),
                  base=base, base_spec=base_spec, controllers=controllers, trials=trials, seeds=seeds,
                  params=params, points=points, spread={k: float(v) for k, v in spread.items()},
                  spread_seed=spread_seed, chunk=chunk, budget=budget, best=best, raw=raw)
    # every point's configuration, for every controller, is valid (ranges of the parameter tables)
    for p_i, point in enumerate(points):
        for c in controllers:
            try:
                cfg = configure_point(base, c, point)
            except (ValueError, TypeError, OverflowError) as exc:
                _fail(path, f"point {p_i} {quote(point, 200)} with {c}: {exc}")
        _check_reach(study, p_i, point, cfg)
    return study


def _check_reach(study: Study, p_i: int, point: dict, cfg: ExperimentConfig) -> None:
    """Every trial's reference of the point inside the joint's reach (the same for every controller),
    for every seed's limits when the limits are spread (the references sampled once)."""
    if arm_study.is_arm(cfg):
        return arm_study.check_reach(study, p_i, point, cfg)
    from pam_core.reference.reach import first_refusal
    refs = cfg.references(trials=study.trials)
    seeds = study.seeds if any(n.startswith("limits.") for n in study.spread) else [None]
    for seed in seeds:
        limits = cfg.section_values()["limits"]
        if seed is not None:
            values = spread_values(study.spread, study.spread_seed, cfg, seed)
            limits.update((n.partition(".")[2], v) for n, v in values.items() if n.startswith("limits."))
        why = first_refusal(refs, sections.reach(limits))
        if why is not None:
            seed_text = "" if seed is None else f" seed {seed}"
            _fail(study.path, f"point {p_i} {quote(point, 200)}{seed_text}: {why}")


def estimated_memory_mb(study: Study, workers: int) -> float:
    """Peak memory estimate: per worker, one chunk's lanes (memories and draws) plus an interpreter."""
    return _memory_mb(study.base, study.chunk, workers)


def _memory_mb(base: ExperimentConfig, chunk: int, workers: int) -> float:
    if arm_study.is_arm(base):
        return arm_study.memory_mb(base, workers)
    n = base.spec.samples
    lanes = min(chunk, 64)
    per_worker = lanes * n * _LANE_DOUBLES_PER_SAMPLE * 8 / 2 ** 20 + 150.0
    return workers * per_worker + 200.0


def _check_sizes(path, sizes: dict, chunk: int) -> None:
    """The study's own limits (MAX_SEEDS, MAX_POINTS, MAX_UNITS), from the counts."""
    if sizes["seeds"] > MAX_SEEDS:
        _fail(path, f"seeds: {quote(sizes['seeds'])} seeds, over the limit of {MAX_SEEDS}")
    if sizes["points"] > MAX_POINTS:
        _fail(path, f"{quote(sizes['points'])} points (grid combinations or random samples), over the limit of "
                    f"{MAX_POINTS}")
    units = sizes["controllers"] * sizes["points"] * -(-sizes["seeds"] // chunk)
    if units > MAX_UNITS:
        _fail(path, f"{sizes['controllers']} controllers x {sizes['points']} points x chunks of {chunk} of "
                    f"{sizes['seeds']} seeds = {units} units of work, over the limit of {MAX_UNITS} (raise chunk)")


def _check_budget(path, b: dict, sizes: dict, base: ExperimentConfig, chunk: int) -> None:
    total = sizes["controllers"] * sizes["points"] * sizes["seeds"] * sizes["trials"]     # Study.total_trials
    if "max_trials" in b and total > b["max_trials"]:
        _fail(path, f"{sizes['controllers']} controllers x {quote(sizes['points'])} points x "
                    f"{quote(sizes['seeds'])} seeds x {sizes['trials']} trials = {quote(total)} trials exceeds "
                    f"budget max_trials = {b['max_trials']}")
    if "max_hours" in b and arm_study.is_arm(base):
        rate = float(b.get("trials_per_second", arm_study.ARM_TRIALS_PER_SECOND))
        hours = total * len(base.names) * base.spec.T / 7.0 / rate / 3600.0
        if hours > b["max_hours"]:
            _fail(path, f"{quote(total)} trials of {len(base.names)} joints at {rate:g} joint-trials/s (the exact "
                        f"path) take about {hours:.2f} h, over budget max_hours = {b['max_hours']}")
    elif "max_hours" in b:
        rate = float(b.get("trials_per_second", 500.0))
        hours = total * base.spec.T / 7.0 / rate / 3600.0
        if hours > b["max_hours"]:
            _fail(path, f"{quote(total)} trials at {rate:g} trials/s take about {hours:.2f} h, over budget "
                        f"max_hours = {b['max_hours']}")
    if "max_memory_mb" in b:
        mb = _memory_mb(base, chunk, os.cpu_count() or 1)
        if mb > b["max_memory_mb"]:
            _fail(path, f"chunk of {chunk} seeds needs about {mb:.0f} MB, over budget "
                        f"max_memory_mb = {b['max_memory_mb']} (lower chunk)")
