"""A compiled kernel (numba) of whole trials: plant + valve stage + law, many lanes, one call per trial.

The lanes are the seeds of one joint (KernelLanes) or the joints of an arm times the seeds
(KernelArm: lane l is joint l // S of seed l % S, each joint its own parameters, references and RBF
layer, the arm's held coupling and one end, pam_core.arm).  The per-sample work is callable one
sample at a time (load_stages: begin_lanes, sample_stage, plant_stage, finish_lanes of
:mod:`pam_offline.kernel_jit` over a LaneState), the very code the compiled trial runs.

It computes what :func:`pam_offline.runner.run_trial` computes with the core objects, in the same
order of floating-point operations except where it takes cheaper forms of libm's functions
(:mod:`pam_offline.kernel_jit`): the plant's sin by rotation between its RK4 stages, (38) as two exp
per sample for the paper's centre layout, computed without a call, and tanh by its series for small
arguments and glibc's algorithm on expm1 elsewhere.  It equals
the scalar path to 1e-9 (tests/test_kernel.py; in practice to a few ulps):

- plant: :meth:`pam_core.plant.simulator.PlantSimulator.step`, RK4 with the voltages held (ZOH),
  ``substeps`` stages per period, the Section VI disturbance with rand_1 drawn once per period.
  The draws come from the simulator itself: x1(0) and the rand_1 streams of ``reset()``
  (``SeedSequence([seed, reset index])``), so a lane here is the experiment with that seed;
- valves: :class:`pam_core.actuation.ValveStage` (1), clipping to [v_min, v_max], slew limit;
- laws: ``barrier`` (29)-(46), ``barrier_rim`` (the same per sample plus the initial-error weights
  theta; its between-trial steps, theta's mean and the Q-filter, run in numpy with the functions of
  :mod:`pam_core.ilc.controllers.barrier_rim`) and ``pid`` (77).  ``pd_ilc`` is not compiled;
- metrics: :func:`pam_core.ilc.metrics.trial_metrics` of the trial's record (J, max_e1, rms_e1,
  max_e2, max_u, tv_u, constraint_ok), computed on the fly.

Parameters, RBF constants, error-shape tables and the reference come from the very core objects
(make_controller, PlantSimulator, ValveStage), so the kernel holds only the per-sample arithmetic.
A joint's law side (:class:`KernelLaw`: LawParams, the RBF exponents, the (29)-(30) shapes, the
memories' layout, the metrics and end reasons) and the per-sample law of :mod:`pam_offline.kernel_jit`
are also those of the nodes' compiled step (:mod:`pam_offline.compiled_step`).
Compiled functions are cached on disk (``cache=True``) in ``NUMBA_CACHE_DIR`` or, when unset,
in ``~/.cache/pam_offline/numba`` (the install tree may be read-only).
"""
from __future__ import annotations

import math
import os
import time
import typing
from typing import NamedTuple

import numpy as np

from pam_core.actuation import ValveStage
from pam_core.ilc.controllers import make_controller
from pam_core.ilc.controllers.barrier_rim import FIELDS as RIM_FIELDS, memory_key, zero_phase_filter
from pam_core.ilc.error_tracking import shapes
from pam_core.plant.simulator import PlantSimulator

KERNEL_CONTROLLERS = ("barrier", "barrier_rim", "pid")
_LAW = {"barrier": 0, "barrier_rim": 1, "pid": 2}
STATUS = ("ok", "aborted", "diverged", "stopped")   # a lane's status in the kernel: OK, ABORTED, DIVERGED, STOPPED of kernel_jit


# -- the kernel's inputs and outputs, by name: namedtuples, which numba passes by value.  A field's
# type is part of the compiled signature (the on-disk cache holds the one load_kernel compiles), so
# the records are built with these types.
def _typed(cls, values: dict):
    """The record ``cls`` of ``values`` with each converted to its field's type."""
    kinds = typing.get_type_hints(cls)
    return cls(**{f: kinds[f](values[f]) for f in cls._fields})


class LawParams(NamedTuple):
    """One joint's scalar parameters of the law side (its law, valves and state limits), from its core
    objects (:class:`KernelLaw`): the first rows of the kernel's parameter array (:func:`joint_params`)
    and the compiled step's (pam_offline.compiled_step_jit), read by kernel_jit's row constants."""
    pid: bool               # the law: PID (77); else the barrier law (29)-(46)
    rim: bool               # barrier_rim: the barrier law plus the initial-error term theta^T z
    dt: float               # the control period
    angle: float            # StateLimits: |x1| <= angle and |x2| <= velocity, or the trial diverged
    velocity: float
    # the valves, ValveStage: u_l,r = u_o +- delta_u u (1), clipped to [v_min, v_max], slew max_step
    u_o: float
    delta_u: float
    v_min: float
    v_max: float
    max_step: float         # V per period; 0: no slew limit
    # the barrier law, BarrierController
    b_eps: float            # the barrier b of (41) on |eps1|
    guard_margin: float     # u = 0 and abort where |eps1| >= (1 - guard_margin) b
    i_delta: int            # the samples with t <= t_delta: (29)-(30) and theta^T z act there
    c: float                # (34)
    lambda_s: float         # (41)
    mu: float               # upsilon = mu (k+1)(k+2), (42)
    gamma_1: float          # (43)
    gamma_2: float          # (44)
    gamma_3: float          # (45)
    eta_bar: float          # the bounds of sat(), (46)
    varpi_bar: float
    epsN_bar: float
    gamma_4: float          # barrier_rim's theta_k = sat(theta_k') + gamma_4 s z
    theta_bar: float
    # the PID, PidController (77)
    lambda_p: float
    lambda_i: float
    lambda_d: float

    @classmethod
    def of(cls, **values):
        return _typed(cls, values)


class PlantParams(NamedTuple):
    """One joint's plant constants for the kernel, PlantSimulator.step: theta'' = kF [u_l f(theta) -
    u_r f(-theta)] + damp omega + d_s, (2)-(4), f(theta) = q0 + q1 theta + q2 theta^2; the rows after
    LawParams' in the kernel's parameter array."""
    substeps: int           # RK4 steps per period
    kF: float
    q0: float
    q1: float
    q2: float
    damp: float             # -b_v / J
    a_sin: float            # Section VI: d_s = a_sin sin(x1) x2 + a_sgn sgn(x1 x2) + a_rand rand_1
    a_sgn: float
    a_rand: float
    inertia: float          # J in the units (4) uses: an arm's coupling adds tau / J to theta''

    @classmethod
    def of(cls, **values):
        return _typed(cls, values)


def joint_params(laws, plants=None) -> np.ndarray:
    """The parameters of the joints: a float64 array (fields, joints) of a list of LawParams (one per
    joint, in the lanes' joint order) and, for the kernel, their PlantParams, a row per field
    (kernel_jit.PARAM_FIELDS: LawParams' then PlantParams'; bools as 0/1).  One array, so that the
    compiled loop reads a joint's parameter as ``P[field, joint]`` without taking an array out of a
    record."""
    rows = [[float(v) for v in values] for values in zip(*laws)]
    if plants is not None:
        rows += [[float(v) for v in values] for values in zip(*plants)]
    return np.array(rows, dtype=np.float64)


class LaneLayout(NamedTuple):
    """How the lanes are laid out: lane l is joint l // per_joint of seed l % per_joint (joint-major),
    and an arm's coupling between neighbouring joints of one seed (pam_core.arm.Coupling)."""
    per_joint: int          # S: lanes (seeds) per joint; one joint: every lane
    k_c: float              # coupling_stiffness
    d_c: float              # coupling_damping
    coupled: bool           # k_c or d_c != 0: the held torque enters theta'' (else nothing is added)

    @classmethod
    def of(cls, per_joint: int, coupling=None) -> "LaneLayout":
        k_c = float(coupling.stiffness) if coupling is not None else 0.0
        d_c = float(coupling.damping) if coupling is not None else 0.0
        return cls(int(per_joint), k_c, d_c, bool(coupling is not None and coupling.active))


class SampleTables(NamedTuple):
    """What sample i reads, per joint: (joints, n)."""
    x1d: np.ndarray         # the reference
    x2d: np.ndarray
    late: np.ndarray        # bool: t >= t_delta, the samples of max_e1, rms_e1 and max_e2
    h1: np.ndarray          # (29)-(30): e1* = e1(0) h1, e2* = e1(0) h2; barrier_rim's z = e1(0) (h1, h2, h3)
    h2: np.ndarray
    h3: np.ndarray


class RbfLayer(NamedTuple):
    """(38) per joint g: psi_j = exp(a_j q + b1_j x1 + b2_j x2 + K_j), q = x1^2 + x2^2, K_j of the
    reference.  When the centres' (a, b1, b2) step evenly in j (a the same for all: the paper's
    diagonal layout), psi_j = exp(a q + b1_0 x1 + b2_0 x2) * exp(b1_step x1 + b2_step x2)^j * exp(K_j):
    two exp per sample (``two_exp``), ``expK`` = exp(K) then.  Every joint has the same m (a PID
    joint's rows are never read)."""
    a: np.ndarray           # (joints, m)
    b1: np.ndarray
    b2: np.ndarray
    b1_step: np.ndarray     # (joints,)
    b2_step: np.ndarray
    two_exp: np.ndarray     # (joints,) bool
    K: np.ndarray           # (joints, m, n)
    expK: np.ndarray        # (joints, m, n), or (joints, 1, 1) where no joint takes the two-exp form


class Memories(NamedTuple):
    """The law's memories, sample-major with the lanes last: (43)-(46) and barrier_rim's theta."""
    eta: np.ndarray         # (n, m, lanes)
    varpi: np.ndarray       # (n, lanes)
    epsN: np.ndarray        # (n, lanes)
    theta: np.ndarray       # (n, 3, lanes)


class LaneState(NamedTuple):
    """The lanes' state from sample to sample (arrays over the lanes; ``psi`` (m, lanes)): what
    kernel_jit.begin_lanes starts, sample_stage and plant_stage carry and finish_lanes ends into
    LaneResults.  A caller that runs one sample at a time allocates it once (:meth:`empty`) and holds
    it between the calls; after sample_stage(i), ``u_left``, ``u_right`` are the valves of sample i
    and ``running``, ``status`` (an index in STATUS), ``ran`` (samples computed) say where each lane is."""
    # the plant's state (plant_stage), sin and cos of x1 carried by rotation (kernel_jit.SIN_REFRESH)
    x1: np.ndarray
    x2: np.ndarray
    sin_x1: np.ndarray
    cos_x1: np.ndarray
    # the trial
    e1_0: np.ndarray        # e1(0), (28)
    last_l: np.ndarray      # the voltages of the last period the valves ran
    last_r: np.ndarray
    integral: np.ndarray    # the PID's integral of e_p, (77)
    running: np.ndarray     # bool
    status: np.ndarray      # OK, ABORTED (the guard), DIVERGED (the state limits), STOPPED (an arm's one end)
    saturated: np.ndarray   # int64: periods in which (1) was clipped
    ran: np.ndarray         # int64: samples computed
    fault_eps1: np.ndarray  # |eps1| at the sample the guard aborted
    # trial_metrics of the record, accumulated sample by sample (NaN flags: np.max propagates NaN)
    J: np.ndarray
    max_e1: np.ndarray
    max_e2: np.ndarray
    max_u: np.ndarray
    sum_e1_sq: np.ndarray
    n_late: np.ndarray      # int64
    tv_u: np.ndarray
    u_prev: np.ndarray
    nan_J: np.ndarray       # bool
    nan_e1: np.ndarray
    nan_e2: np.ndarray
    nan_u: np.ndarray
    # sample i: the law's output and the valves'
    u: np.ndarray           # (40) or (77)
    u_left: np.ndarray      # (1), what the valves hold over [t_i, t_i+1]
    u_right: np.ndarray
    fault: np.ndarray       # bool: |eps1| >= the guard's limit: u = 0, abort
    # the stages' scratch (one sample's values from loop to loop)
    eps1: np.ndarray        # (29)
    s: np.ndarray           # (34)
    psi: np.ndarray         # (m, lanes), (38)
    psi_0: np.ndarray       # the two-exp form: psi_0, then psi_j by psi_ratio
    psi_ratio: np.ndarray
    libm_psi: np.ndarray    # bool: (38) by libm's exp on this lane
    gamma_1_s: np.ndarray
    eta_psi: np.ndarray     # eta_k^T psi (+ theta^T z)
    theta_z: np.ndarray
    u_i: np.ndarray         # (41)
    varpi_w: np.ndarray     # (42)
    epsN_l: np.ndarray      # (45)
    x_a: np.ndarray         # (42)'s two tanh arguments and values
    x_b: np.ndarray
    tanh_a: np.ndarray
    tanh_b: np.ndarray
    B: np.ndarray           # a control period's RK4 constants and the state it steps
    C: np.ndarray
    Aq2: np.ndarray
    th: np.ndarray
    om: np.ndarray
    sn: np.ndarray
    cs: np.ndarray
    far: np.ndarray         # bool: a stage offset exceeded SMALL_ANGLE

    @classmethod
    def empty(cls, lanes: int, m: int) -> "LaneState":
        kinds = {f: np.bool_ for f in ("running", "nan_J", "nan_e1", "nan_e2", "nan_u", "fault", "libm_psi", "far")}
        kinds.update((f, np.int64) for f in ("status", "saturated", "ran", "n_late"))
        return cls(**{f: np.zeros((m, lanes) if f == "psi" else lanes, dtype=kinds.get(f, np.float64))
                      for f in cls._fields})


class LaneResults(NamedTuple):
    """What a trial gives per lane: trial_metrics of its record, how it ended, and traces."""
    J: np.ndarray
    max_e1: np.ndarray
    rms_e1: np.ndarray
    max_e2: np.ndarray
    max_u: np.ndarray
    tv_u: np.ndarray
    fault_eps1: np.ndarray  # |eps1| where the guard aborted
    x1_end: np.ndarray      # the state at the stop
    x2_end: np.ndarray
    status: np.ndarray      # an index in STATUS
    saturated: np.ndarray   # periods in which (1) was clipped
    ran: np.ndarray         # samples run
    trace: np.ndarray       # (joints traced, 5, n) when recorded, else (joints, 5, 0): x1, x2, u, u_l, u_r
                            # of seed 0's lane of each joint traced

    @classmethod
    def empty(cls, lanes: int, trace_samples: int, traced: int = 1) -> "LaneResults":
        ints = {"status", "saturated", "ran"}
        return cls(**{f: np.empty(lanes, dtype=np.int64 if f in ints else float) for f in cls._fields[:-1]},
                   trace=np.empty((traced, 5, trace_samples)))


def _finite(v: float) -> float:
    v = float(v)
    return v if math.isfinite(v) else float("nan")


def _progression(rbf_abc):
    """(db1, db2) when the centres' (a_j, b1_j, b2_j) step evenly in j with a the same for all
    (the paper's diagonal layout with one width): the kernel's two-exp form of (38); else None."""
    a, b1, b2 = rbf_abc
    m = a.shape[0]
    if m < 2:
        return None
    j = np.arange(m)
    steps = []
    for v in (b1, b2):
        dv = (v[-1] - v[0]) / (m - 1)
        if np.max(np.abs(v - (v[0] + j * dv))) > 1e-13 * (np.max(np.abs(v)) + 1e-300):
            return None
        steps.append(dv)
    if np.max(np.abs(a - a[0])) > 1e-13 * abs(a[0]):
        return None
    return tuple(steps)


class KernelLaw:
    """One joint's law side for the compiled engines, from its core objects: its law ``controller`` (a
    name of KERNEL_CONTROLLERS) with the controller ``ctrl``, its ValveStage ``valves``, its
    StateLimits ``limits`` and the TrialSpec ``spec``: the parameters (LawParams), the RBF layer's
    constants and exponents, the (29)-(30) shapes, the memories' layout and a lane's outcome in
    words.  The kernel's joints (KernelJoint) and the compiled step's (pam_offline.compiled_step) are
    one each."""

    def __init__(self, controller: str, ctrl, valves, limits, spec):
        if controller not in KERNEL_CONTROLLERS:
            raise ValueError(f"the kernel runs {list(KERNEL_CONTROLLERS)}, not {controller!r}")
        self.controller, self.ctrl, self.valves, self.limits, self.spec = controller, ctrl, valves, limits, spec
        self.law = _LAW[controller]
        barrier = self.law != 2
        self.m = ctrl.rbf.m if barrier else 1
        # (29)-(30) shapes: the law's e1*, e2* (and barrier_rim's z), and make_trace's eps1 for J
        self.h1, self.h2, self.h3 = (np.ascontiguousarray(h) for h in shapes(spec.t, spec.t_delta))
        self.i_delta = ctrl._i_delta if barrier else 0
        self.rbf_abc = (tuple(np.array(v, dtype=float) for v in (ctrl.rbf.a, ctrl.rbf.b1, ctrl.rbf.b2))
                        if barrier else (np.zeros(1),) * 3)
        self.late = spec.t >= spec.t_delta - 1e-12
        self.rbf_step = _progression(self.rbf_abc) if barrier else None
        self.law_params = self._law_params(ctrl.params)

    def _law_params(self, p) -> LawParams:
        """The law side's parameters from the controller's ``p`` (a law's absent gains are 0), the
        valves, the limits and the spec."""
        valves, spec = self.valves, self.spec
        gains = ("c", "lambda_s", "mu", "gamma_1", "gamma_2", "gamma_3", "eta_bar", "varpi_bar", "epsN_bar",
                 "guard_margin", "gamma_4", "theta_bar", "lambda_p", "lambda_i", "lambda_d")
        return LawParams.of(
            pid=self.law == 2, rim=self.law == 1, dt=spec.dt, angle=self.limits.angle, velocity=self.limits.velocity,
            u_o=valves.u_o, delta_u=valves.delta_u, v_min=valves.limits.v_min, v_max=valves.limits.v_max,
            max_step=valves.max_step, b_eps=spec.b_eps, i_delta=self.i_delta,
            **{g: p.get(g, 0.0) for g in gains})

    def exponents(self, ref):
        """K_j(t) of the RBF layer for this reference and, for the two-exp form, exp(K) (None where
        that form does not apply or exp(K) could under/overflow)."""
        if self.law == 2:
            return np.zeros((1, self.spec.samples)), None
        K = np.ascontiguousarray(self.ctrl.rbf.exponent_offsets(ref.x1d, ref.x2d, ref.dx2d))
        if self.rbf_step is None or not np.max(np.abs(K), initial=0.0) < 600.0:
            return K, None
        return K, np.exp(K)

    def memory_key(self, name: str) -> str:
        return memory_key(name) if self.law == 1 else ""      # barrier_rim: one memory per reference

    def memory_into(self, memory: dict, mem: dict, lane: int) -> None:
        """A controller's ``memory()`` of one lane (eta (m, n), varpi, epsN (n,), barrier_rim's theta
        (3, n)) into lane ``lane`` of memories in the kernel's layout (Memories: eta (n, m, lanes),
        varpi and epsN (n, lanes), theta (n, 3, lanes); those given)."""
        for f, a in mem.items():
            v = np.asarray(memory[f], dtype=float)
            a[..., lane] = v.T if v.ndim == 2 else v

    def memory_of(self, mem: dict, lane: int) -> dict:
        """A controller's ``memory()`` of lane ``lane`` of memories in the kernel's layout (the
        inverse of :meth:`memory_into`); PID: none."""
        if self.law == 2:
            return {}
        fields = ("eta", "varpi", "epsN", "theta") if self.law == 1 else ("eta", "varpi", "epsN")
        return {f: (mem[f][:, :, lane].T if mem[f].ndim == 3 else mem[f][:, lane]).copy() for f in fields}

    def guard_limit(self) -> float:
        """The guard's limit on |eps1|: (1 - guard_margin) b_eps."""
        return (1.0 - self.ctrl.params.get("guard_margin", 0.0)) * self.spec.b_eps

    def end_reason(self, status: str, fault_eps1: float, x1: float, x2: float) -> str:
        """A lane's reason for its status, as TrialRunner words it (the guard's, the limits'; "" else)."""
        if status == "aborted":
            return (f"barrier margin: |eps1|={fault_eps1:.4f} >= {self.guard_limit():.4f}"
                    " = (1 - guard_margin) b_eps")
        if status == "diverged":
            return self.limits.violation(float(x1), float(x2)) or "state beyond its limits"
        return ""

    def metrics(self, values, ran: int, status: str) -> dict:
        """trial_metrics' entry of a lane: ``values`` (J, max_e1, rms_e1, max_e2, max_u, tv_u) as the
        compiled engines accumulate them (kernel_jit.metric_values), not finite as NaN (tv_u too
        without a sample); constraint_ok where the lane was not ended and J < b_eps."""
        J, max_e1, rms_e1, max_e2, max_u, tv_u = (_finite(v) for v in values)
        return {"J": J, "max_e1": max_e1, "rms_e1": rms_e1, "max_e2": max_e2, "max_u": max_u,
                "tv_u": tv_u if ran else float("nan"),
                "constraint_ok": bool(status not in ("aborted", "stopped") and math.isfinite(J) and J < self.spec.b_eps)}


class KernelJoint(KernelLaw):
    """One joint's constants for the kernel: its law side (KernelLaw) and its PlantSimulator ``plant``
    (its draws, for offline lanes; its coefficients, for the parameters) and TrajectorySet
    ``trajectories``."""

    def __init__(self, controller: str, ctrl, valves, plant, limits, spec, trajectories=None):
        super().__init__(controller, ctrl, valves, limits, spec)
        self.plant, self.trajectories = plant, trajectories
        self.plant_params = plant_params(plant)


def plant_params(sim, coefficients=None) -> PlantParams:
    """A PlantSimulator's constants for the compiled plant (the kernel's and pam_offline.compiled_step's):
    its coefficients, the disturbance's ``coefficients`` (default: its disturbance's now) and its inertia."""
    a_sin, a_sgn, a_rand = sim.disturbance.coefficients() if coefficients is None else coefficients
    return PlantParams.of(substeps=sim.substeps, kF=sim._kF, q0=sim._q0, q1=sim._q1, q2=sim._q2, damp=sim._damp,
                          a_sin=a_sin, a_sgn=a_sgn, a_rand=a_rand, inertia=sim.params.in_model_units()[2])


def kernel_joint(controller: str, controller_params: dict, spec, plant, valves, limits,
                 trajectories=None) -> KernelJoint:
    """A KernelJoint from a joint's settings (its law and gains, the PlantSimulator, ValveStage and
    StateLimits): the controller made as pam_core makes it."""
    return KernelJoint(controller, make_controller(controller, controller_params, spec), valves, plant, limits,
                       spec, trajectories)


def joint_records(joints):
    """(the joints' parameters (joint_params), m, RbfLayer without the reference's terms, SampleTables' constant rows) of a list of
    KernelJoints; refused in one line when their m differ."""
    ms = {j.m for j in joints if j.law != 2}
    if len(ms) > 1:
        raise ValueError(f"the kernel runs joints of one RBF size; these have rbf_m {sorted(ms)}")
    m = ms.pop() if ms else 1
    params = joint_params([j.law_params for j in joints], [j.plant_params for j in joints])
    rows = [(j.rbf_abc if j.law != 2 else (np.zeros(m),) * 3) for j in joints]
    a, b1, b2 = (np.ascontiguousarray(np.stack([r[c] for r in rows])) for c in range(3))
    steps = [j.rbf_step or (0.0, 0.0) for j in joints]
    return params, m, (a, b1, b2, np.array([s[0] for s in steps], dtype=float),
                       np.array([s[1] for s in steps], dtype=float))


class KernelArm:
    """Trials of G joints on S seeds each through the compiled kernel: lanes = joints x seeds,
    joint-major (lane j S + s: joint j of seed s), each joint its own parameters, references, RBF
    layer and memories, the seeds' joints in one trial with the arm's coupling and one end
    (pam_core.arm).  One joint (G = 1) is KernelLanes.  ``joints``: a KernelJoint per joint, whose
    ``plant`` is a PlantSimulator over the S seeds (stream j for joint j of an arm)."""

    def __init__(self, joints, coupling=None, references: dict | None = None, spare: dict | None = None,
                 names=None):
        self.joints = list(joints)
        self.G = len(self.joints)
        self.S = len(self.joints[0].plant.seeds)
        self.lanes = self.G * self.S
        self.names = list(names) if names is not None else [f"j{g}" for g in range(self.G)]
        self.spec = self.joints[0].spec
        self.n = self.spec.samples
        self.params, self.m, self._rbf_abc = joint_records(self.joints)
        self.layout = LaneLayout.of(self.S, coupling)
        self.lane_joint = np.repeat(np.arange(self.G), self.S)
        self.state = LaneState.empty(self.lanes, self.m)
        self._const = tuple(np.ascontiguousarray(np.stack(v)) for v in
                            zip(*((j.late, j.h1, j.h2, j.h3) for j in self.joints)))
        self._memories: dict = {}
        self._split = self.G > 1 and any(j.law == 1 for j in self.joints)   # a reference key per joint
        self._joint_store: list[dict] = [{} for _ in self.joints]
        self._spare = {} if spare is None else spare
        self._refs = {} if references is None else references

    # the kernel's memories are sample-major with the lanes last (the lanes of a sample side by side)
    _SHAPES = {"eta": lambda L, m, n: (n, m, L), "varpi": lambda L, m, n: (n, L),
               "epsN": lambda L, m, n: (n, L), "theta": lambda L, m, n: (n, 3, L)}

    def _used(self) -> set:
        laws = {j.law for j in self.joints}
        return ({"eta", "varpi", "epsN", "theta"} if 1 in laws else {"eta", "varpi", "epsN"} if 0 in laws
                else set())

    def _pair(self, L: int) -> tuple:
        used = self._used()
        # a memory no law has: one sample's worth, never read
        n = {f: self.n if f in used else 1 for f in self._SHAPES}
        mem = {f: self._array(shape(L, self.m, n[f]), zero=True) for f, shape in self._SHAPES.items()}
        new = {f: self._array(shape(L, self.m, n[f]), zero=False) for f, shape in self._SHAPES.items()}
        return mem, new

    def _memory(self, keys: tuple) -> tuple[dict, dict]:
        """The memories learned on these references (a key per joint) and the buffers the kernel
        writes a trial's into.  Joints of barrier_rim in an arm keep theirs per joint and reference,
        copied into the lanes' arrays for the trial (:meth:`_store_back`)."""
        if not self._split:
            key = keys[0] if self.G == 1 else keys
            if key not in self._memories:
                self._memories[key] = self._pair(self.lanes)
            return self._memories[key]
        if "all" not in self._memories:
            self._memories["all"] = self._pair(self.lanes)
        mem, _ = self._memories["all"]
        for g, key in enumerate(keys):
            store = self._joint_store[g]
            if key not in store:
                store[key] = {f: np.zeros(a.shape[:-1] + (self.S,)) for f, a in mem.items()}
            block = slice(g * self.S, (g + 1) * self.S)
            for f, a in store[key].items():
                mem[f][..., block] = a
        return self._memories["all"]

    def _store_back(self, keys: tuple) -> None:
        if self._split:
            mem, _ = self._memories["all"]
            for g, key in enumerate(keys):
                block = slice(g * self.S, (g + 1) * self.S)
                for f, a in self._joint_store[g][key].items():
                    a[...] = mem[f][..., block]

    def _array(self, shape: tuple, zero: bool) -> np.ndarray:
        pool = self._spare.get(shape)
        if not pool:
            return np.zeros(shape)
        a = pool.pop()
        if zero:
            a.fill(0.0)
        return a

    def give_back(self, spare: dict) -> None:
        """Hand this run's arrays to ``spare`` for the next KernelLanes; this one is done with them."""
        for pair in self._memories.values():
            for arrays in pair:
                for a in arrays.values():
                    spare.setdefault(a.shape, []).append(a)
        self._memories = {}

    def _end_trial(self, mem_key, keep: np.ndarray) -> None:
        """end_trial of the lanes that ran whole: this trial's values become their memories, (43)-(45);
        barrier_rim's theta is sat(theta_k') past t_delta, where this trial did not update it."""
        if all(j.law == 2 for j in self.joints) or not keep.any():
            return
        mem, new = self._memories[mem_key]
        for g, joint in enumerate(self.joints):
            if joint.law == 1:
                i0 = joint.i_delta
                bar = float(joint.ctrl.params["theta_bar"])
                lanes = keep if self.G == 1 else keep & (self.lane_joint == g)
                new["theta"][i0:, :, lanes] = np.clip(mem["theta"][i0:, :, lanes], -bar, bar)
        if keep.all():                                       # the common case: swap, no copy
            self._memories[mem_key] = (new, mem)
        else:
            for f in mem:
                mem[f][..., keep] = new[f][..., keep]

    def _rim_between_trials(self, mem: dict, keep: np.ndarray) -> None:
        """barrier_rim's end_trial on the lanes that learned: theta's mean over [0, t_delta]
        (``constant``) and the zero-phase Q-filter of the stored profiles."""
        for g, joint in enumerate(self.joints):
            lanes = keep if self.G == 1 else keep & (self.lane_joint == g)
            if joint.law != 1 or not lanes.any():
                continue
            ctrl = joint.ctrl
            if ctrl.params["theta_mode"] == "constant":
                th = mem["theta"][..., lanes]
                mem["theta"][..., lanes] = np.broadcast_to(th[:joint.i_delta].mean(axis=0, keepdims=True), th.shape)
            if ctrl._kernel is not None:
                for f in RIM_FIELDS:
                    if f == "theta" and ctrl.params["theta_mode"] == "constant":
                        continue
                    mem[f][..., lanes] = zero_phase_filter(mem[f][..., lanes], ctrl._kernel, 0)

    def references(self, k: int) -> list:
        """Each joint's ReferenceSamples of trial k (sampled once per name, T and dt)."""
        spec, out = self.spec, []
        for g, joint in enumerate(self.joints):
            name = joint.trajectories.for_trial(k).name
            key = (name, spec.T, spec.dt) if self.G == 1 else (g, name, spec.T, spec.dt)
            ref = self._refs.get(key)
            if ref is None:
                ref = self._refs[key] = joint.trajectories.samples(k, spec.T, spec.dt)
            out.append(ref)
        return out

    def tables(self, refs) -> tuple:
        """(SampleTables, RbfLayer) of these references, one per joint."""
        late, h1, h2, h3 = self._const
        if self.G == 1:
            x1d, x2d = refs[0].x1d[None], refs[0].x2d[None]
        else:
            x1d, x2d = np.stack([r.x1d for r in refs]), np.stack([r.x2d for r in refs])
        tables = SampleTables(x1d, x2d, late, h1, h2, h3)
        exps = [j.exponents(r) for j, r in zip(self.joints, refs)]
        m, n = self.m, self.n
        if self.G == 1:
            K = exps[0][0][None]
        else:
            K = np.stack([e[0] if e[0].shape[0] == m else np.zeros((m, n)) for e in exps])
        two = np.array([e[1] is not None for e in exps])
        if not two.any():
            expK = np.zeros((self.G, 1, 1))
        elif self.G == 1:
            expK = exps[0][1][None]
        else:
            expK = np.stack([e[1] if e[1] is not None else np.zeros((m, n)) for e in exps])
        a, b1, b2, s1, s2 = self._rbf_abc
        return tables, RbfLayer(a, b1, b2, s1, s2, two, K, expK)

    def trial(self, k: int, record: bool = False):
        """Trial k on every lane: (LaneResults, x1(0) of every lane, the joints' references); with
        ``record``, ``trace`` holds seed 0's trace of every joint."""
        n, L = self.n, self.lanes
        refs = self.references(k)
        x1_0 = np.concatenate([np.asarray(j.plant.reset(), dtype=float) for j in self.joints])
        # the rand_1 draws of PlantSimulator.step: consecutive doubles of each lane's stream
        rand = np.zeros((L, max(n - 1, 1)))
        if n > 1:
            streams = [g for j in self.joints for g in j.plant._rand_streams]
            for g, row in zip(streams, rand):
                g.random(n - 1, out=row)
        keys = tuple(j.memory_key(r.name) for j, r in zip(self.joints, refs))
        mem, new = self._memory(keys)
        mem_key = "all" if self._split else (keys[0] if self.G == 1 else keys)
        tables, rbf = self.tables(refs)
        res = LaneResults.empty(L, n if record else 0, self.G)
        load_kernel()(k, self.params, self.layout, x1_0, rand, tables, rbf, Memories(**mem), Memories(**new),
                      self.state, res)
        ran_whole = res.status == STATUS.index("ok")
        self._end_trial(mem_key, ran_whole)
        if any(j.law == 1 for j in self.joints):
            self._rim_between_trials(self._memories[mem_key][0], ran_whole)
        self._store_back(keys)
        return res, x1_0, refs

    def entries(self, k: int, refs, x1_0, res: LaneResults) -> list[dict]:
        """A lone joint's summary entry per lane (joint-major), as run_experiment's; a lane another
        joint of its seed stopped is ``aborted`` with pam_core.arm's reason."""
        entries = []
        for lane in range(self.lanes):
            g = lane // self.S
            joint = self.joints[g]
            st = STATUS[res.status[lane]]
            reason = joint.end_reason(st, res.fault_eps1[lane], res.x1_end[lane], res.x2_end[lane])
            metrics = joint.metrics([getattr(res, f)[lane] for f in _METRICS[:-1]], int(res.ran[lane]), st)
            entries.append({"k": k, "x1_0": float(x1_0[lane]), **metrics,
                            "status": st, "reason": reason, "saturated": int(res.saturated[lane]),
                            "reference": joint.trajectories.for_trial(k).name})
        self.outcomes = self._one_end(entries, res)
        return entries

    def _one_end(self, entries: list, res: LaneResults) -> list:
        """pam_core.arm's one end in the entries: the lanes a joint of their seed stopped are aborted,
        their reason naming the joints that ended the trial and the sample it ended at.  Returns each
        seed's trial verdict (status, reason), as pam_core.arm.ArmTrialRunner gives it."""
        from pam_core.arm import joint_label

        outcomes = []
        for s in range(self.S):
            lanes = [g * self.S + s for g in range(self.G)]
            stops = [(g, entries[l]["status"], entries[l]["reason"]) for g, l in enumerate(lanes)
                     if entries[l]["status"] in ("aborted", "diverged")]
            if not stops:
                outcomes.append(("ok", ""))
                continue
            reason = "; ".join(f"{joint_label(g, self.names[g])}: {why}" for g, _, why in stops)
            outcomes.append((stops[0][1], reason))
            for l in lanes:
                if entries[l]["status"] == "stopped":
                    entries[l]["status"] = "aborted"
                    entries[l]["reason"] = f"the trial ended at sample {int(res.ran[l]) - 1}: {reason}"
        return outcomes

    def arm_entries(self, k: int, entries: list) -> list[dict]:
        """The arm's summary entry of every seed (pam_core.arm.ArmTrialRecord.entry: the aggregate,
        the trial's verdict, a lone joint's entry per joint) from :meth:`entries` of this trial."""
        from pam_core.arm import ArmTrialRecord

        out = []
        for s, (status, reason) in enumerate(self.outcomes):
            joints = [_JointOutcome(e, {f: e[f] for f in _METRICS})
                      for e in (entries[g * self.S + s] for g in range(self.G))]
            out.append(ArmTrialRecord(k, status, reason, self.names, joints, []).entry())
        return out


# a joint's trial as pam_core.arm.ArmTrialRecord reads it (TrialRecord's entry and metrics)
_METRICS = ("J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u", "constraint_ok")


class _JointOutcome(NamedTuple):
    entry: dict
    metrics: dict


def arm_refusal(cfg) -> str | None:
    """Why the kernel cannot run the arm ``cfg`` (pam_offline.arm_config.ArmConfig), or None."""
    laws = [c.controller for c in cfg.joints]
    if any(law not in KERNEL_CONTROLLERS for law in laws):
        return f"the kernel runs {list(KERNEL_CONTROLLERS)}, not {[law for law in laws if law not in KERNEL_CONTROLLERS][0]!r}"
    ms = {int(make_controller(c.controller, c.controller_params, c.spec).rbf.m)
          for c in cfg.joints if c.controller != "pid"}
    if len(ms) > 1:
        return f"the kernel runs joints of one RBF size; these have rbf_m {sorted(ms)}"
    return None


def kernel_arm(cfg, seeds=None, references: dict | None = None, spare: dict | None = None) -> KernelArm:
    """The KernelArm of an arm (pam_offline.arm_config.ArmConfig) on ``seeds`` (default: the arm's
    seed): joint j's plant over the seeds on stream j, its law, valves, limits and references."""
    seeds = [cfg.seed] if seeds is None else [int(s) for s in seeds]
    joints = []
    for j, c in enumerate(cfg.joints):
        plant = PlantSimulator(c.plant, c.disturbance, dt=c.spec.dt, substeps=c.substeps, seeds=seeds,
                               x1_0_base=c.start_pose_rad, x1_0_spread=c.x1_0_spread, stream=j)
        valves = ValveStage(c.plant.u_o, c.plant.delta_u, c.valves, c.spec.dt)
        joints.append(kernel_joint(c.controller, c.controller_params, c.spec, plant, valves, c.limits, c.trajectories))
    return KernelArm(joints, cfg.coupling, references, spare, names=cfg.names)


def run_kernel_arm_batch(cfg, seeds, trials: int | None = None) -> list[dict]:
    """The arm ``cfg`` on the kernel for every seed (lanes = joints x seeds, KERNEL_CHUNK lanes per
    call at most): per seed the arm's summary (pam_offline.arm_runner's header, ``engine`` kernel),
    its trials' entries those ``pam_offline --engine kernel --seed S`` writes."""
    from pam_offline.arm_runner import arm_summary_header, with_run

    seeds = [int(s) for s in seeds]
    trials = cfg.trials if trials is None else int(trials)
    per_call = max(1, KERNEL_CHUNK // len(cfg.joints))
    out, spare = [], {}
    for lo in range(0, len(seeds), per_call):
        chunk = seeds[lo:lo + per_call]
        arm = kernel_arm(cfg, chunk, spare=spare)
        heads = []
        for seed in chunk:
            head = arm_summary_header(with_run(cfg, seed, trials))
            head["engine"] = "kernel"
            heads.append(head)
        for k in range(trials):
            res, x1_0, refs = arm.trial(k)
            for head, entry in zip(heads, arm.arm_entries(k, arm.entries(k, refs, x1_0, res))):
                head["trials"].append(entry)
        arm.give_back(spare)
        out += heads
    return out


class KernelLanes(KernelArm):
    """An experiment on many lanes (one per seed) through the compiled kernel: ``trial(k)`` runs
    trial k on every lane and returns the per-lane summary entries of :func:`run_experiment`."""

    def __init__(self, cfg, seeds, references: dict | None = None, spare: dict | None = None, stream: int = 0):
        """``references``: a dict shared by runs of the same trajectory set (e.g. one run per seed
        of a study with per-seed parameters), so that each reference is sampled once.  ``spare``:
        arrays a finished KernelLanes gave back (:meth:`give_back`), taken for the memories instead
        of new ones (a new array's pages are faulted in on first write: a tenth of a 2-trial batch here).
        ``stream``: the plant's draws of joint ``stream`` of an arm (pam_core.plant.simulator)."""
        if cfg.controller not in KERNEL_CONTROLLERS:
            raise ValueError(f"the kernel runs {list(KERNEL_CONTROLLERS)}, not {cfg.controller!r}")
        self.cfg = cfg
        self.seeds = [int(s) for s in seeds]
        spec = cfg.spec
        # the core objects give every constant: parameters, RBF, (29)-(30) shapes, plant, valves
        plant = PlantSimulator(cfg.plant, cfg.disturbance, dt=spec.dt, substeps=cfg.substeps,
                               seeds=self.seeds, x1_0_base=cfg.start_pose_rad, x1_0_spread=cfg.x1_0_spread,
                               stream=stream)
        valves = ValveStage(cfg.plant.u_o, cfg.plant.delta_u, cfg.valves, spec.dt)
        joint = kernel_joint(cfg.controller, cfg.controller_params, spec, plant, valves, cfg.limits, cfg.trajectories)
        super().__init__([joint], references=references, spare=spare)
        self.ctrl, self.plant, self.valves = joint.ctrl, plant, valves
        self.rbf_step = joint.rbf_step

    def trial(self, k: int, record: bool = False):
        """Trial k on every lane: (entries, record) with ``record`` the trace arrays of lane 0
        (x1, x2, u, u_l, u_r, cut to the samples it ran) when asked."""
        res, x1_0, refs = super().trial(k, record)
        return self.entries(k, refs, x1_0, res), (res.trace[0][:, :res.ran[0]] if record else None)


# lanes per kernel call: the per-trial draws (lanes x N doubles) and memories stay a few MB
KERNEL_CHUNK = 64


def run_kernel_batch(cfg, seeds, trials: int | None = None, references: dict | None = None):
    """:func:`pam_offline.runner.run_batch` through the kernel: one summary per seed, the same
    per-trial entries as :func:`pam_offline.runner.run_experiment` on that seed."""
    from pam_offline.runner import summary_headers

    seeds = [int(s) for s in seeds]
    trials = cfg.trials if trials is None else trials
    summaries = []
    references = {} if references is None else references
    spare: dict = {}
    for lo in range(0, len(seeds), KERNEL_CHUNK):
        chunk = seeds[lo:lo + KERNEL_CHUNK]
        lanes = KernelLanes(cfg, chunk, references, spare)
        heads = summary_headers(cfg, chunk, engine="kernel")
        for k in range(trials):
            entries, _ = lanes.trial(k)
            for h, e in zip(heads, entries):
                h["trials"].append(e)
        lanes.give_back(spare)
        summaries += heads
    return summaries


def _kernel_worker(args):
    cfg, seeds, trials = args
    return run_kernel_batch(cfg, seeds, trials)


def run_kernel_parallel(cfg, seeds, trials: int | None = None, workers: int | None = None):
    """:func:`run_kernel_batch` with the seeds cut into one contiguous part per process (default one
    per core; the kernel is loaded here, before the fork, so the workers load nothing); the same
    summaries, in the order of ``seeds``."""
    import concurrent.futures
    import multiprocessing

    seeds = [int(s) for s in seeds]
    workers = max(1, min(workers or os.cpu_count() or 1, len(seeds)))
    warm_up()
    if workers == 1:
        return run_kernel_batch(cfg, seeds, trials)
    step = -(-len(seeds) // workers)
    parts = [(cfg, seeds[lo:lo + step], trials) for lo in range(0, len(seeds), step)]
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        return [summary for part in pool.map(_kernel_worker, parts) for summary in part]


_KERNEL = None
_STAGES = None


def _two_sample_records():
    """A two-sample trial on one lane, of the very types KernelArm.trial passes:
    (P, layout, x1_0, rand, tables, rbf, learned, new, state, results)."""
    L, n = 1, 2
    z = np.zeros
    params = joint_params([LawParams.of(**{f: 0 for f in LawParams._fields})],
                          [PlantParams.of(**{f: 1 if f == "substeps" else 0 for f in PlantParams._fields})])
    memories = lambda: Memories(z((n, 1, L)), z((n, L)), z((n, L)), z((n, 3, L)))  # noqa: E731
    tables = SampleTables(z((1, n)), z((1, n)), z((1, n), dtype=bool), z((1, n)), z((1, n)), z((1, n)))
    rbf = RbfLayer(z((1, 1)), z((1, 1)), z((1, 1)), z(1), z(1), z(1, dtype=bool), z((1, 1, n)), z((1, 1, n)))
    return (params, LaneLayout.of(1), z(L), z((L, 1)), tables, rbf, memories(), memories(), LaneState.empty(L, 1),
            LaneResults.empty(L, 0))


def load_kernel():
    """The compiled trial kernel (compiled, or loaded from the on-disk cache, on first use)."""
    global _KERNEL
    if _KERNEL is None:
        import sys
        from pam_offline import kernel_jit
        kernel_jit.trial_kernel(0, *_two_sample_records())
        if kernel_jit.PARAM_FIELDS != LawParams._fields + PlantParams._fields:
            raise RuntimeError("kernel_jit.PARAM_FIELDS and LawParams + PlantParams differ")
        if kernel_jit._BLOCKED_BLAS and sys.modules.get(kernel_jit._BLAS, 0) is None:
            del sys.modules[kernel_jit._BLAS]
        _KERNEL = kernel_jit.trial_kernel
    return _KERNEL


def load_stages():
    """The compiled per-sample entries, for a caller that runs one sample at a time (compiled, or
    loaded from the on-disk cache, on first use: a cold compile takes tens of seconds): the module
    pam_offline.kernel_jit, whose begin_lanes, sample_stage, plant_stage and finish_lanes have then
    been called once with the types KernelArm's records have."""
    global _STAGES
    if _STAGES is None:
        load_kernel()
        from pam_offline import kernel_jit
        P, lay, x1_0, rand, tables, rbf, learned, new, st, res = _two_sample_records()
        kernel_jit.begin_lanes(P, lay, tables, x1_0, st)
        kernel_jit.sample_stage(0, 0, P, lay, tables, rbf, learned, new, st, st.x1.copy(), st.x2.copy())
        kernel_jit.plant_stage(0, P, lay, tables, rbf, learned, new, st, rand)
        kernel_jit.finish_lanes(st, res)
        _STAGES = kernel_jit
    return _STAGES


def warm_up() -> float:
    """Compile (or load from the cache) the kernel; returns the seconds it took."""
    t0 = time.perf_counter()
    load_kernel()
    return time.perf_counter() - t0


def run_kernel_experiment(cfg, out_dir: str | None = None, trace_format: str = "npz", progress=None):
    """:func:`pam_offline.runner.run_experiment` (one lane, seed ``cfg.seed``) through the kernel:
    the same summary.json (with ``"engine": "kernel"``) and traces."""
    from pam_core.ilc.trial import make_trace
    from pam_offline.runner import TrialResult, stop_on_write_failure, summary_header, write_summary, write_trace

    lanes = KernelLanes(cfg, [cfg.seed])
    summary = summary_header(cfg)
    summary["engine"] = "kernel"
    spec = cfg.spec
    t0 = time.perf_counter()
    for k in range(cfg.trials):
        (entry,), rec = lanes.trial(k, record=out_dir is not None)
        trace = None
        if out_dir:
            ref = cfg.trajectories.samples(k, spec.T, spec.dt)
            trace = make_trace(spec, ref, entry["x1_0"], *rec)
            with stop_on_write_failure(out_dir, summary):
                write_trace(out_dir, k, trace, trace_format)
        summary["trials"].append(entry)
        if progress:
            metrics = {f: entry[f] for f in ("J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u", "constraint_ok")}
            progress(k, cfg.trials, TrialResult(k, entry["x1_0"], entry["status"], entry["reason"], metrics,
                                                trace, entry["saturated"], entry["reference"]),
                     time.perf_counter() - t0)
    summary["wall_s"] = time.perf_counter() - t0
    if out_dir:
        write_summary(out_dir, summary)
    return summary
