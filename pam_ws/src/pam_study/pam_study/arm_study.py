"""A study whose base is an arm (a ``joints:`` experiment of two joints or more: docs/arm.md).

Its parameters (docs/study.md):

    joints.<joint>.<section>.<key>     that joint's (joints.elbow.plant.J, joints.wrist.controller.c)
    arm.coupling_stiffness             the arm's (arm.coupling_damping too)
    <section>.<key>                    every joint's (trial.*: the arm's one trial)

A controller of the study's ``controllers`` runs on every joint; the arm's own label
(pam_offline.arm_config.ArmConfig.controller, ``barrier`` or ``barrier,pid``: the default) keeps
each joint's law.  A point's arm is each joint's configuration (pam_study.spec.configure) with the
coupling, validated, and its arrays within the arm's memory budget (pam_offline.arm_config).

An arm runs as ``pam_offline`` runs it on its default engine: on the compiled kernel when it covers
every joint's law (pam_offline.kernel.arm_refusal), a chunk's seeds at once (lanes = joints x
seeds; one run per seed when the seeds' parameters are spread), else on the exact path (pam_core.arm
through pam_offline.arm_runner), one run per seed.  Its rows of results.csv carry a
``joint`` column: one row per joint and trial (that joint's entry) and one for the arm's aggregate
(joint ``(arm)``, a name no joint can have: pam_core.arm.JOINT_NAME).
"""
from __future__ import annotations

import difflib
from pam_core import sections
from pam_core.arm import Coupling, joint_label
from pam_core.ilc.controllers import REGISTRY
from pam_core.ilc.trial import trial_need
from pam_core.params import quote
from pam_offline.arm_config import ARM_KEYS, ArmConfig, check_budget
from pam_offline.arm_runner import with_run
from pam_offline.config import ConfigError, typed

ARM_ROW = "(arm)"                 # the joint column of the arm's aggregate rows
JOINT_PREFIX = "joints."
ARM_PREFIX = "arm."
# exact-path joint-trials of T = 7 s per second, the default of budget.trials_per_second for an arm
# (on the project's 2-core host: pam_offline's arm4, 4 joints x 30 trials, in about 22 s; a study of
# arm4 on 2 workers, 80 joint-trials, in about 13 s)
ARM_TRIALS_PER_SECOND = 5.0


def is_arm(base) -> bool:
    return isinstance(base, ArmConfig)


def _closest(name: str, known, prefix: str = "") -> str:
    near = difflib.get_close_matches(name, list(known), n=1)
    return f" (did you mean {prefix + near[0]!r}?)" if near else ""


def laws(base: ArmConfig, controllers, j: int) -> list:
    """The laws joint j runs in the study: each controller's, or the joint's own for the arm's label."""
    return [base.joints[j].controller if c == base.controller else c for c in controllers]


def known_names(base: ArmConfig, controllers, j: int) -> list:
    """Every ``section.key`` joint j has in the study: its laws' parameters and every section's."""
    params = sorted({s.name for law in laws(base, controllers, j) for s in REGISTRY[law].PARAMS})
    return [f"controller.{k}" for k in params] + [f"{sec}.{s.name}" for sec, table in sections.SECTIONS.items()
                                                   for s in table]


def check_name(path, name, base: ArmConfig, controllers, check_plain) -> None:
    """StudyError (one line, with the closest name) for a parameter an arm does not have;
    ``check_plain`` checks a name of every joint (pam_study.spec's rule)."""
    from pam_study.spec import StudyError
    if not isinstance(name, str):
        raise StudyError(f"{path}: parameter {quote(name)}: joints.<joint>.<section>.<key>, arm.<key> or "
                         "<section>.<key>")
    if name.startswith(ARM_PREFIX):
        key = name[len(ARM_PREFIX):]
        if key not in ARM_KEYS:
            raise StudyError(f"{path}: unknown parameter {quote(name)}{_closest(key, ARM_KEYS, ARM_PREFIX)}; known: "
                             f"{', '.join(ARM_PREFIX + k for k in ARM_KEYS)}")
        return
    if not name.startswith(JOINT_PREFIX):
        check_plain(path, name, sorted({law for j in range(len(base.names)) for law in laws(base, controllers, j)}))
        return
    joint, _, tail = name[len(JOINT_PREFIX):].partition(".")
    if joint not in base.names:
        raise StudyError(f"{path}: unknown joint {quote(joint)} in {quote(name)}{_closest(joint, base.names)}; "
                         f"joints: {', '.join(base.names)}")
    j = base.names.index(joint)
    prefix = f"{JOINT_PREFIX}{joint}."
    if tail in sections.RENAMED:
        raise StudyError(f"{path}: {name}: renamed {prefix}{sections.RENAMED[tail]}")
    known = known_names(base, controllers, j)
    if tail not in known:
        raise StudyError(f"{path}: unknown parameter {quote(name)} of {joint_label(j, joint)}"
                         f"{_closest(tail, known, prefix)}")


def spread_refusal(name: str) -> str | None:
    """Why a parameter cannot be spread in an arm study (None: it can)."""
    if not name.startswith((JOINT_PREFIX, ARM_PREFIX)):
        return (f"{name!r} is every joint's and the joints' values differ: spread one joint's "
                f"({JOINT_PREFIX}<joint>.{name})")
    tail = name.split(".", 2)[2] if name.startswith(JOINT_PREFIX) else ""
    if tail.startswith("trial.") or tail in ("simulation.substeps", "controller.rbf_m"):
        return f"{name!r} cannot be spread (it is not a continuous amount); vary it in grid or random"
    return None


def joint_values(values: dict, name: str) -> dict:
    """The ``section.key`` values of joint ``name``: every joint's, then its own over them."""
    own = {k: v for k, v in values.items() if not k.startswith((JOINT_PREFIX, ARM_PREFIX))}
    prefix = f"{JOINT_PREFIX}{name}."
    own.update((k[len(prefix):], v) for k, v in values.items() if k.startswith(prefix))
    return own


def configure_arm(base: ArmConfig, controller: str, values: dict) -> ArmConfig:
    """The base arm with ``controller`` on every joint (its own law for the arm's label) and the
    point's (or a seed's) values; ValueError naming the joint for a value out of range."""
    from pam_study.spec import configure
    joints = []
    for j, (name, cfg) in enumerate(zip(base.names, base.joints)):
        law = cfg.controller if controller == base.controller else controller
        try:
            joints.append(configure(cfg, law, joint_values(values, name)))
        except (ValueError, TypeError, OverflowError) as exc:
            raise type(exc)(f"{joint_label(j, name)}: {exc}") from None
    given = {k[len(ARM_PREFIX):]: v for k, v in values.items() if k.startswith(ARM_PREFIX)}
    now = coupling_values(base.coupling)
    gains = {k: float(typed(f"arm.{k}", given.get(k, now[k]), default)) for k, default in ARM_KEYS.items()}
    coupling = Coupling(gains["coupling_stiffness"], gains["coupling_damping"])
    try:
        coupling.validate()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    check_budget(base.names, [trial_need(c.spec.T, c.spec.dt, c.controller, c.controller_params)[2] for c in joints])
    return ArmConfig(list(base.names), joints, coupling)


def coupling_values(coupling: Coupling) -> dict:
    """The ``arm:`` section's values of a coupling."""
    return {"coupling_stiffness": coupling.stiffness, "coupling_damping": coupling.damping}


def current_value(cfg: ArmConfig, name: str) -> float:
    """The arm's value of a ``joints.<joint>.*`` or ``arm.*`` parameter."""
    from pam_study.spec import current_value as joint_value
    if name.startswith(ARM_PREFIX):
        return float(coupling_values(cfg.coupling)[name[len(ARM_PREFIX):]])
    joint, _, tail = name[len(JOINT_PREFIX):].partition(".")
    return joint_value(cfg.joints[cfg.names.index(joint)], tail)


def memory_mb(base: ArmConfig, workers: int) -> float:
    """Peak memory estimate: per worker, one trial's arrays of every joint plus an interpreter."""
    need = sum(trial_need(c.spec.T, c.spec.dt, c.controller, c.controller_params)[2] for c in base.joints)
    return workers * (need / 2 ** 20 + 150.0) + 200.0


def check_reach(study, p_i: int, point: dict, cfg: ArmConfig) -> None:
    """Every joint's references of the point inside that joint's reach, for every seed's limits
    when a joint's limits are spread (pam_study.spec._check_reach, per joint)."""
    from pam_core.reference.reach import first_refusal
    from pam_study.spec import StudyError, spread_values
    for j, (name, jc) in enumerate(zip(cfg.names, cfg.joints)):
        refs = jc.references(trials=study.trials)
        prefix = f"{JOINT_PREFIX}{name}.limits."
        seeds = study.seeds if any(n.startswith(prefix) for n in study.spread) else [None]
        for seed in seeds:
            limits = jc.section_values()["limits"]
            if seed is not None:
                values = spread_values(study.spread, study.spread_seed, cfg, seed)
                limits.update((n[len(prefix):], v) for n, v in values.items() if n.startswith(prefix))
            why = first_refusal(refs, sections.reach(limits))
            if why is not None:
                seed_text = "" if seed is None else f" seed {seed}"
                raise StudyError(f"{study.path}: point {p_i} {quote(point, 200)}{seed_text}: "
                                 f"{joint_label(j, name)}: {why}")


def _summaries(job: dict, cfg: ArmConfig):
    """(the seed's spread values, its arm summary) per seed of the chunk, as pam_offline runs it on its
    default engine: the kernel's lanes of every seed at once (one run per seed with spread values), or
    the exact path, one run per seed."""
    from pam_offline.arm_runner import run_arm_experiment
    from pam_offline.kernel import arm_refusal, run_kernel_arm_batch
    from pam_study.spec import spread_values
    if not job["spread"] and arm_refusal(cfg) is None:
        return [({}, s) for s in run_kernel_arm_batch(cfg, job["seeds"], job["trials"])]
    out = []
    for seed in job["seeds"]:
        values = spread_values(job["spread"], job["spread_seed"], cfg, seed) if job["spread"] else {}
        seed_cfg = configure_arm(job["base"], job["controller"], {**job["point"], **values}) if values else cfg
        if arm_refusal(seed_cfg) is None:
            out.append((values, run_kernel_arm_batch(seed_cfg, [seed], job["trials"])[0]))
        else:
            out.append((values, run_arm_experiment(with_run(seed_cfg, seed, job["trials"]))[0]))
    return out


def run_rows(job: dict, entry_columns: tuple, fmt) -> list:
    """One chunk of an arm (pam_offline's runs, _summaries): per trial a row per joint and one for
    the arm (the values before ``joint``: controller, point, its values, the spread values)."""
    cfg = configure_arm(job["base"], job["controller"], job["point"])
    rows = []
    for values, summary in _summaries(job, cfg):
        seed = summary["seed"]
        head = [job["controller"], job["point_index"], *(job["point"][n] for n in job["params"]),
                *(values[n] for n in sorted(job["spread"]))]
        for t in summary["trials"]:
            for e in [*t["joints"], {**t, "joint": ARM_ROW}]:
                rows.append([fmt(v) for v in head + [e["joint"], seed] + [e.get(c, "") for c in entry_columns[1:]]])
    return rows
