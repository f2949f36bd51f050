"""A multi-joint PAM arm, ROS-free: a list of joints, each the paper's joint (1)-(6) with its own
antagonistic pair, and one trial for all of them (docs/arm.md).

Each :class:`Joint` has its own plant parameters, disturbance, valve limits, state limits,
iteration-varying reference set, start pose and controller with its gains; its plant is a
:class:`pam_core.plant.simulator.PlantSimulator`, its trial a
:class:`pam_core.ilc.trial_runner.TrialRunner` over its own controller and valve stage, so that a
joint computes exactly what a lone joint computes.

**Coupling** (an assumption the paper does not make: it has one joint).  Neighbouring joints
j and n = j +/- 1 may be joined by a spring-damper: joint j feels the torque

    tau_j = - sum over n in {j-1, j+1} of [ k_c (x1_j - x1_n) + d_c (x2_j - x2_n) ]

(torque in the units of (4); equal and opposite on the neighbour), i.e. theta''_j gains
tau_j / J_j with J_j the joint's inertia in the units (4) uses (PamParameters.in_model_units).
The torque is evaluated at the sampled state of t_i and held over [t_i, t_{i+1}], as the valve
voltages and the disturbance draw rand_1 are (ZOH; PlantSimulator.step's ``held_acceleration``).
k_c = d_c = 0 (the default) are independent joints: each PlantSimulator steps exactly as alone.

**Draws.**  Joint j's simulator is ``stream`` j of the arm's seed: reset n homes joint 0 with
x1(0) and the rand_1 sequence of ``SeedSequence([seed, n])`` (a lone joint's very draws) and joint
j >= 1 with those of ``SeedSequence([seed, n, j])``; one reset homes every joint, each its own draw.

**One trial.**  Every joint is given sample i (:meth:`TrialRunner.sample`); when any of them ends
its trial there (a guard fault: ``aborted``; beyond its state limits or not finite: ``diverged``),
the trial ends for all at that sample: the other joints are stopped ``aborted`` with the reason
naming the joint that stopped it (:meth:`TrialRunner.stop`), every valve goes to the preload
voltage, nothing is integrated after it and no joint learns from the trial (the joint that
stopped it follows its law's own rule, pam_core.ilc.trial.learns_from, as a lone joint does).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from pam_core import sections
from pam_core.actuation import ValveLimits, ValveStage
from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.safety import StateLimits
from pam_core.ilc.trial_runner import TrialRunner, signal_columns
from pam_core.params import quote
from pam_core.plant.model import Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator
from pam_core.reference.trajectories import TrajectorySet, paper_pair

MAX_JOINTS = 16
JOINT_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,31}\Z")      # a file name too (traces/<name>/)
MAX_COUPLING = 1e6

# what a plant of the arm takes per joint (the plant node's joints.<name>.<key>, pam_hardware.arm_side):
# the plant and disturbance sections, the simulation section and the valve range
PLANT_SIDE_KEYS = sections.PLANT + sections.DISTURBANCE + sections.SIMULATION + sections.pick(
    sections.VALVES, "valve_v_min", "valve_v_max")

# the aggregate of the arm's trial entry over its joints' entries (docs/arm.md)
WORST = ("J", "max_e1", "max_e2", "max_u")          # the largest over the joints
SUMMED = ("tv_u", "saturated")                      # the sum over the joints


@dataclass(frozen=True)
class Coupling:
    """The spring-damper between neighbouring joints of the module docstring."""

    stiffness: float = 0.0      # k_c: torque per rad of angle difference
    damping: float = 0.0        # d_c: torque per rad/s of velocity difference

    def validate(self) -> None:
        for name in ("stiffness", "damping"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= MAX_COUPLING:
                raise ValueError(f"arm.coupling_{name}={quote(v)}: must be a number in [0, {MAX_COUPLING:g}]")

    @property
    def active(self) -> bool:
        return self.stiffness != 0.0 or self.damping != 0.0

    def torques(self, x1, x2) -> list:
        """tau_j of every joint at the state (x1_j, x2_j) of each."""
        n = len(x1)
        k, d = self.stiffness, self.damping
        out = []
        for j in range(n):
            tau = 0.0
            for m in (j - 1, j + 1):
                if 0 <= m < n:
                    tau -= k * (x1[j] - x1[m]) + d * (x2[j] - x2[m])
            out.append(tau)
        return out


@dataclass(frozen=True)
class Joint:
    """One joint of the arm: what a lone joint's experiment sets, under a name."""

    name: str
    plant: PamParameters = field(default_factory=PamParameters)
    disturbance: Disturbance = field(default_factory=Disturbance)
    valves: ValveLimits = field(default_factory=ValveLimits)
    limits: StateLimits = field(default_factory=StateLimits)
    trajectories: TrajectorySet = field(default_factory=paper_pair)
    controller: str = "barrier"
    controller_params: dict = field(default_factory=dict)
    start_pose_rad: float = 0.7
    x1_0_spread: float = 0.1
    substeps: int = 1


def joint_label(j: int, name: str) -> str:
    """How a message names joint j: ``joint 2 (elbow)``."""
    return f"joint {j} ({name})"


def check_joints(names) -> None:
    """ValueError for a joint list that is empty, too long, or has a bad or repeated name."""
    if not 1 <= len(names) <= MAX_JOINTS:
        raise ValueError(f"joints: {len(names)} joints; an arm has 1 to {MAX_JOINTS}")
    seen = set()
    for j, name in enumerate(names):
        if not isinstance(name, str) or not JOINT_NAME.match(name):
            raise ValueError(f"joint {j}: name={quote(name)}: must be a letter then up to 31 letters, "
                             "digits or _")
        if name in seen:
            raise ValueError(f"joint {j}: name={quote(name)}: names a joint already (names are unique)")
        seen.add(name)


def joint_names(text: str, whose: str = "the node's") -> tuple:
    """The joints of a node's ``joints`` parameter (comma-separated names, in order): () for one
    joint (empty), else 2 or more names (ValueError, one line, for a bad, repeated or single name;
    ``whose`` names the node in the refusal of a single name)."""
    if not isinstance(text, str):
        raise ValueError(f"joints={quote(text)}: must be a string of comma-separated names")
    if not text.strip():
        return ()
    names = tuple(n.strip() for n in text.split(","))
    try:
        check_joints(names)
    except ValueError as exc:
        raise ValueError(f"joints={quote(text)}: {exc}") from None
    if len(names) == 1:
        raise ValueError(f"joints={quote(text)}: one joint is {whose} own parameters (leave joints empty); "
                         "an arm has 2 joints or more")
    return names


class ArmPlant:
    """The joints' simulators stepped together, with the coupling's torque held over each period."""

    def __init__(self, joints, coupling: Coupling, dt: float, seed: int = 0):
        self.sims = [PlantSimulator(j.plant, j.disturbance, dt=dt, substeps=j.substeps, seed=seed,
                                    x1_0_base=j.start_pose_rad, x1_0_spread=j.x1_0_spread, stream=i)
                     for i, j in enumerate(joints)]
        self.coupling = coupling
        self.inertias = [sim.params.in_model_units()[2] for sim in self.sims]

    def reset(self) -> list:
        """One reset homes every joint, each its own draw: [x1_j(0)]."""
        return [sim.reset() for sim in self.sims]

    def coupling_accelerations(self, x1, x2) -> list:
        """tau_j / J_j: what the coupling adds to each joint's theta'' at the state (x1, x2)."""
        return [tau / J for tau, J in zip(self.coupling.torques(x1, x2), self.inertias)]

    def step(self, u_l, u_r) -> tuple[list, list]:
        """One control period for every joint, voltages (u_l_j, u_r_j) held: ([x1_j], [x2_j])."""
        sims = self.sims
        if self.coupling.active:
            held = self.coupling_accelerations([s.x1 for s in sims], [s.x2 for s in sims])
            states = [s.step(a, b, h) for s, a, b, h in zip(sims, u_l, u_r, held)]
        else:
            states = [s.step(a, b) for s, a, b in zip(sims, u_l, u_r)]
        return [x for x, _ in states], [v for _, v in states]


@dataclass
class ArmTrialRecord:
    """A finished trial of the arm: its one status and reason, and every joint's record."""

    k: int
    status: str
    reason: str
    names: list
    joints: list          # TrialRecord per joint, in order
    commands: list        # (u_l, u_r) each joint holds once the trial is over

    @property
    def taught(self) -> list:
        return [r.taught for r in self.joints]

    @property
    def begun(self) -> bool:
        return any(r.begun for r in self.joints)

    @property
    def samples(self) -> int:
        """The samples computed (the most of any joint's: a joint that diverged at sample i has i)."""
        return max(r.samples for r in self.joints)

    @property
    def columns(self) -> dict:
        """{joint name: that joint's trace columns} (TrialRecord.columns)."""
        return {name: r.columns for name, r in zip(self.names, self.joints)}

    def joint_entry(self, j: int) -> dict:
        """Joint j's entry: a lone joint's summary entry (pam_offline.runner.TrialResult) and its name."""
        e = self.joints[j].entry
        return {"joint": self.names[j], "k": e["k"], "x1_0": e["x1_0"], **self.joints[j].metrics,
                "status": e["status"], "reason": e["reason"], "saturated": e["saturated"],
                "reference": e["reference"]}

    def entry(self) -> dict:
        """The arm's summary entry: k, the aggregate over the joints (the worst of J, max_e1, max_e2,
        max_u; the RMS over the joints of rms_e1; the sum of tv_u and saturated; constraint_ok of
        every joint), the trial's status and reason, and each joint's entry."""
        joints = [self.joint_entry(j) for j in range(len(self.joints))]
        agg = {"k": self.k}
        for key in WORST:
            values = [float(e[key]) for e in joints]
            agg[key] = math.nan if any(math.isnan(v) for v in values) else max(values)
        agg["rms_e1"] = math.sqrt(sum(float(e["rms_e1"]) ** 2 for e in joints) / len(joints))
        agg["tv_u"] = sum(float(e["tv_u"]) for e in joints)
        agg["constraint_ok"] = all(e["constraint_ok"] for e in joints)
        agg.update(status=self.status, reason=self.reason, saturated=sum(e["saturated"] for e in joints),
                   joints=joints)
        return agg


class ArmTrialRunner:
    """One trial of every joint, sample by sample: a TrialRunner per joint and the module
    docstring's one end (the object pam_core.arm.Arm and the controller side of an arm drive).

    ``sample(i, x1, x2)`` gives every joint its state of sample i and returns the voltages per
    joint ([u_l_j], [u_r_j]); once any joint has ended the trial there (or every joint reached
    sample N), ``outcome`` is the trial's one verdict and every other joint has been stopped
    (``aborted``, the reason naming the joint that ended it).  ``finish`` ends the record."""

    def __init__(self, names, runners):
        self.names, self.runners = list(names), list(runners)
        self.N = self.runners[0].N
        self.outcome = None
        self.k = None

    def prepare(self, k: int, references, x1_0_hints=None) -> None:
        """Trial k of every joint (``references``: a ReferenceSamples per joint, or an
        ArmSamples holding them; ``x1_0_hints`` the plant's x1(0) per joint, or None: see
        TrialRunner.prepare)."""
        self.k, self.outcome = int(k), None
        self.references = list(getattr(references, "joints", references))
        hints = x1_0_hints if x1_0_hints is not None else [None] * len(self.runners)
        for runner, ref, hint in zip(self.runners, self.references, hints):
            runner.prepare(k, ref, hint)

    def begin(self, k: int, references, x1_0) -> None:
        self.prepare(k, references, x1_0)

    def sample(self, i: int, x1, x2) -> tuple[list, list]:
        """Sample i of every joint with its measured state: ([u_l_j], [u_r_j]); every joint's
        preload voltage from the sample that ended the trial on (a joint's own end or another's)."""
        commands = [r.sample(i, a, b) for r, a, b in zip(self.runners, x1, x2)]
        if self.outcome is None and any(r.outcome is not None for r in self.runners):
            self._one_end(min(i, self.N))
        if self.outcome is not None:
            u_o = [r.valves.u_o for r in self.runners]
            return u_o, list(u_o)
        return [c[0] for c in commands], [c[1] for c in commands]

    def _one_end(self, i: int) -> None:
        """The trial's verdict once a joint ended it at sample i: ok when every joint reached N ok."""
        runners = self.runners
        stops = [(j, r.outcome) for j, r in enumerate(runners) if r.outcome is not None and r.outcome[0] != "ok"]
        if not stops and all(r.outcome is not None for r in runners):
            self.outcome = ("ok", "")
        elif stops:
            reason = "; ".join(f"{joint_label(j, self.names[j])}: {why}" for j, (_, why) in stops)
            for r in runners:
                r.stop("aborted", f"the trial ended at sample {i}: {reason}")
            self.outcome = (stops[0][1][0], reason)

    def stop(self, status: str, reason: str) -> None:
        """End the trial from outside at the sample it has reached (e.g. a stale sensor)."""
        if self.outcome is None:
            for r in self.runners:
                r.stop(status, reason)
            self.outcome = (status, reason)

    def finish(self, status: str | None = None, reason: str = "") -> ArmTrialRecord:
        """End every joint's record: with the trial's outcome, or ``status``/``reason`` from outside."""
        if self.outcome is None:
            if status is None:
                raise ValueError(f"trial {self.k} is not over: finish it with a status and a reason")
            self.stop(status, reason)
        records = [r.finish() for r in self.runners]
        u_o = [r.valves.u_o for r in self.runners]
        return ArmTrialRecord(self.k, self.outcome[0], self.outcome[1], list(self.names), records,
                              [(u, u) for u in u_o])

    @property
    def begun(self) -> bool:
        return any(r.begun for r in self.runners)

    @property
    def next_i(self) -> int:
        return self.runners[0].next_i

    @property
    def saturated(self) -> int:
        return sum(r.saturated for r in self.runners)

    @property
    def filled(self) -> int:
        """Samples filled (every joint is filled alike: joint 0's count)."""
        return self.runners[0].filled

    @property
    def longest_gap(self) -> int:
        return self.runners[0].longest_gap

    @property
    def X1(self) -> list:
        return self.runners[0].X1

    def signal_rows(self, start: int, names) -> tuple:
        """The samples every joint computed from ``start`` on, as (end, rows): ``names`` are "i",
        "k" and ``<joint>.<field>`` of TrialRunner.signal_rows' fields, in any order."""
        per = []
        for name, r in zip(self.names, self.runners):
            mine = [n.split(".", 1)[1] for n in names if n.startswith(name + ".")]
            per.append((name, mine, r.signal_rows(start, mine)))
        end = min(e for _, _, (e, _) in per)
        if end <= start:
            return start, np.empty((0, len(names)))
        cols = {}
        for name, mine, (_, rows) in per:
            cols.update((f"{name}.{f}", rows[:end - start, c]) for c, f in enumerate(mine))
        return end, signal_columns(start, end, self.k, names, cols.__getitem__)


class Arm:
    """The joints, their coupling and the one trial spec: per joint a controller, a valve stage and
    a TrialRunner, over one :class:`ArmPlant`; :meth:`run_trial` runs trial k of every joint."""

    def __init__(self, joints, spec: TrialSpec, coupling: Coupling | None = None, seed: int = 0,
                 frozen_limit: int = 0):
        self.joints = list(joints)
        check_joints([j.name for j in self.joints])
        self.coupling = coupling or Coupling()
        self.coupling.validate()
        self.spec, self.seed = spec, seed
        self.names = [j.name for j in self.joints]
        self.plant = ArmPlant(self.joints, self.coupling, spec.dt, seed)
        self.ctrls = [make_controller(j.controller, j.controller_params, spec) for j in self.joints]
        self.valves = [ValveStage(j.plant.u_o, j.plant.delta_u, j.valves, spec.dt) for j in self.joints]
        self.runners = [TrialRunner(c, v, spec, j.limits, frozen_limit)
                        for c, v, j in zip(self.ctrls, self.valves, self.joints)]
        self.trial = ArmTrialRunner(self.names, self.runners)

    def run_trial(self, k: int) -> ArmTrialRecord:
        """Trial k of every joint, in lockstep sample by sample (the module docstring's rules)."""
        spec, trial = self.spec, self.trial
        x1 = self.plant.reset()
        x2 = [0.0] * len(self.runners)
        trial.begin(k, [j.trajectories.samples(k, spec.T, spec.dt) for j in self.joints], x1)
        last, step = spec.samples - 1, self.plant.step
        for i in range(spec.samples):
            u_l, u_r = trial.sample(i, x1, x2)
            if i == last or trial.outcome is not None:
                break
            x1, x2 = step(u_l, u_r)
        return trial.finish()
