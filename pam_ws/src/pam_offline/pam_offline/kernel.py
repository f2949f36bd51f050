"""A compiled kernel (numba) of whole trials: plant + valve stage + law, many lanes, one call per trial.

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
STATUS = ("ok", "aborted", "diverged")      # a lane's status in the kernel: OK, ABORTED, DIVERGED of kernel_jit


# -- the kernel's inputs and outputs, by name: namedtuples, which numba passes by value.  A field's
# type is part of the compiled signature (the on-disk cache holds the one load_kernel compiles), so
# the records are built with these types.
class KernelParams(NamedTuple):
    """The scalar parameters of a trial, from the core objects (:meth:`KernelLanes._params`)."""
    pid: bool               # the law: PID (77); else the barrier law (29)-(46)
    rim: bool               # barrier_rim: the barrier law plus the initial-error term theta^T z
    # the plant, PlantSimulator.step: theta'' = kF [u_l f(theta) - u_r f(-theta)] + damp omega + d_s,
    # (2)-(4), f(theta) = q0 + q1 theta + q2 theta^2
    dt: float
    substeps: int           # RK4 steps per period
    kF: float
    q0: float
    q1: float
    q2: float
    damp: float             # -b_v / J
    a_sin: float            # Section VI: d_s = a_sin sin(x1) x2 + a_sgn sgn(x1 x2) + a_rand rand_1
    a_sgn: float
    a_rand: float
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
    def of(cls, **values) -> "KernelParams":
        """The record with each value converted to its field's type (a Python int or a numpy float
        where a float belongs would compile the kernel again)."""
        kinds = typing.get_type_hints(cls)
        return cls(**{f: kinds[f](values[f]) for f in cls._fields})


class SampleTables(NamedTuple):
    """What sample i reads, one entry per sample (n)."""
    x1d: np.ndarray         # the reference
    x2d: np.ndarray
    late: np.ndarray        # bool: t >= t_delta, the samples of max_e1, rms_e1 and max_e2
    h1: np.ndarray          # (29)-(30): e1* = e1(0) h1, e2* = e1(0) h2; barrier_rim's z = e1(0) (h1, h2, h3)
    h2: np.ndarray
    h3: np.ndarray


class RbfLayer(NamedTuple):
    """(38): psi_j = exp(a_j q + b1_j x1 + b2_j x2 + K_j), q = x1^2 + x2^2, K_j of the reference.
    When the centres' (a, b1, b2) step evenly in j (a the same for all: the paper's diagonal layout),
    psi_j = exp(a q + b1_0 x1 + b2_0 x2) * exp(b1_step x1 + b2_step x2)^j * exp(K_j): two exp per
    sample; ``expK`` = exp(K) then, else it has no columns."""
    a: np.ndarray           # (m,)
    b1: np.ndarray
    b2: np.ndarray
    b1_step: float
    b2_step: float
    K: np.ndarray           # (m, n)
    expK: np.ndarray        # (m, n), or (1, 0) where the two-exp form does not apply


class Memories(NamedTuple):
    """The law's memories, sample-major with the lanes last: (43)-(46) and barrier_rim's theta."""
    eta: np.ndarray         # (n, m, lanes)
    varpi: np.ndarray       # (n, lanes)
    epsN: np.ndarray        # (n, lanes)
    theta: np.ndarray       # (n, 3, lanes)


class LaneResults(NamedTuple):
    """What a trial gives per lane: trial_metrics of its record, how it ended, and lane 0's trace."""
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
    trace: np.ndarray       # (5, n) when recorded, else (5, 0): x1, x2, u, u_l, u_r of lane 0

    @classmethod
    def empty(cls, lanes: int, trace_samples: int) -> "LaneResults":
        ints = {"status", "saturated", "ran"}
        return cls(**{f: np.empty(lanes, dtype=np.int64 if f in ints else float) for f in cls._fields[:-1]},
                   trace=np.empty((5, trace_samples)))


def _finite(v: float) -> float:
    v = float(v)
    return v if math.isfinite(v) else float("nan")


class KernelLanes:
    """An experiment on many lanes (one per seed) through the compiled kernel: ``trial(k)`` runs
    trial k on every lane and returns the per-lane summary entries of :func:`run_experiment`."""

    def __init__(self, cfg, seeds, references: dict | None = None, spare: dict | None = None):
        """``references``: a dict shared by runs of the same trajectory set (e.g. one run per seed
        of a study with per-seed parameters), so that each reference is sampled once.  ``spare``:
        arrays a finished KernelLanes gave back (:meth:`give_back`), taken for the memories instead
        of new ones (a new array's pages are faulted in on first write: a tenth of a 2-trial batch here)."""
        if cfg.controller not in KERNEL_CONTROLLERS:
            raise ValueError(f"the kernel runs {list(KERNEL_CONTROLLERS)}, not {cfg.controller!r}")
        self.cfg = cfg
        self.seeds = [int(s) for s in seeds]
        lanes = len(self.seeds)
        spec = cfg.spec
        n = spec.samples
        # the core objects give every constant: parameters, RBF, (29)-(30) shapes, plant, valves
        self.ctrl = make_controller(cfg.controller, cfg.controller_params, spec)
        self.plant = PlantSimulator(cfg.plant, cfg.disturbance, dt=spec.dt, substeps=cfg.substeps,
                                    seeds=self.seeds, x1_0_base=cfg.start_pose_rad, x1_0_spread=cfg.x1_0_spread)
        self.valves = ValveStage(cfg.plant.u_o, cfg.plant.delta_u, cfg.valves, spec.dt)
        self.law = _LAW[cfg.controller]
        p = self.ctrl.params
        barrier = self.law != 2
        m = self.ctrl.rbf.m if barrier else 1
        # (29)-(30) shapes: the law's e1*, e2* (and barrier_rim's z), and make_trace's eps1 for J
        self.h1, self.h2, self.h3 = (np.ascontiguousarray(h) for h in shapes(spec.t, spec.t_delta))
        self.i_delta = self.ctrl._i_delta if barrier else 0
        self.rbf_abc = (tuple(np.array(v, dtype=float) for v in (self.ctrl.rbf.a, self.ctrl.rbf.b1, self.ctrl.rbf.b2))
                        if barrier else (np.zeros(1),) * 3)
        self.late = spec.t >= spec.t_delta - 1e-12
        self.rbf_step = self._progression() if barrier else None
        self.params = self._params(p)
        self.m, self.n, self.lanes = m, n, lanes
        self._memories: dict[str, dict] = {}
        self._spare = {} if spare is None else spare
        self.trials_done = 0
        self._refs = {} if references is None else references

    def _params(self, p) -> KernelParams:
        """The kernel's parameters from the controller's ``p`` (a law's absent gains are 0) and the
        plant, valves, disturbance and limits of the core objects."""
        cfg, pl, valves = self.cfg, self.plant, self.valves
        a_sin, a_sgn, a_rand = cfg.disturbance.coefficients()
        gains = ("c", "lambda_s", "mu", "gamma_1", "gamma_2", "gamma_3", "eta_bar", "varpi_bar", "epsN_bar",
                 "guard_margin", "gamma_4", "theta_bar", "lambda_p", "lambda_i", "lambda_d")
        return KernelParams.of(
            pid=cfg.controller == "pid", rim=cfg.controller == "barrier_rim",
            dt=cfg.spec.dt, substeps=cfg.substeps, kF=pl._kF, q0=pl._q0, q1=pl._q1, q2=pl._q2, damp=pl._damp,
            a_sin=a_sin, a_sgn=a_sgn, a_rand=a_rand, angle=cfg.limits.angle, velocity=cfg.limits.velocity,
            u_o=valves.u_o, delta_u=valves.delta_u, v_min=cfg.valves.v_min, v_max=cfg.valves.v_max,
            max_step=valves.max_step, b_eps=cfg.spec.b_eps, i_delta=self.i_delta,
            **{g: p.get(g, 0.0) for g in gains})

    def _progression(self):
        """(db1, db2) when the centres' (a_j, b1_j, b2_j) step evenly in j with a the same for all
        (the paper's diagonal layout with one width): the kernel's two-exp form of (38); else None."""
        a, b1, b2 = self.rbf_abc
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

    # the kernel's memories are sample-major with the lanes last (the lanes of a sample side by side)
    _SHAPES = {"eta": lambda L, m, n: (n, m, L), "varpi": lambda L, m, n: (n, L),
               "epsN": lambda L, m, n: (n, L), "theta": lambda L, m, n: (n, 3, L)}

    def _memory(self, name: str) -> tuple[dict, dict]:
        """The memories learned on this reference and the buffers the kernel writes a trial's into."""
        key = self._key(name)
        if key not in self._memories:
            L, m = self.lanes, self.m
            used = {"eta", "varpi", "epsN", "theta"} if self.law == 1 else {"eta", "varpi", "epsN"} if self.law == 0 else set()
            # a memory the law does not have: one sample's worth, never read
            n = {f: self.n if f in used else 1 for f in self._SHAPES}
            mem = {f: self._array(shape(L, m, n[f]), zero=True) for f, shape in self._SHAPES.items()}
            new = {f: self._array(shape(L, m, n[f]), zero=False) for f, shape in self._SHAPES.items()}
            self._memories[key] = (mem, new)
        return self._memories[key]

    def _key(self, name: str) -> str:
        return memory_key(name) if self.law == 1 else ""      # barrier_rim: one memory per reference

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

    def _end_trial(self, key_name: str, keep: np.ndarray) -> None:
        """end_trial of the lanes that ran whole: this trial's values become their memories, (43)-(45);
        barrier_rim's theta is sat(theta_k') past t_delta, where this trial did not update it."""
        if self.law == 2 or not keep.any():
            return
        key = self._key(key_name)
        mem, new = self._memories[key]
        if self.law == 1:
            i0 = self.i_delta
            bar = float(self.ctrl.params["theta_bar"])
            new["theta"][i0:, :, keep] = np.clip(mem["theta"][i0:, :, keep], -bar, bar)
        if keep.all():                                       # the common case: swap, no copy
            self._memories[key] = (new, mem)
        else:
            for f in mem:
                mem[f][..., keep] = new[f][..., keep]

    def trial(self, k: int, record: bool = False):
        """Trial k on every lane: (entries, record) with ``record`` the trace arrays of lane 0
        (x1, x2, u, u_l, u_r, cut to the samples it ran) when asked."""
        cfg, spec, n, L = self.cfg, self.cfg.spec, self.n, self.lanes
        key = (cfg.trajectories.for_trial(k).name, spec.T, spec.dt)
        ref = self._refs.get(key)
        if ref is None:
            ref = self._refs[key] = cfg.trajectories.samples(k, spec.T, spec.dt)
        x1_0 = np.array(self.plant.reset(), dtype=float)
        # the rand_1 draws of PlantSimulator.step: consecutive doubles of each lane's stream
        rand = np.zeros((L, max(n - 1, 1)))
        if n > 1:
            for g, row in zip(self.plant._rand_streams, rand):
                g.random(n - 1, out=row)
        mem, new = self._memory(ref.name)
        K, expK = self._exponents(ref) if self.law != 2 else (np.zeros((1, n)), np.zeros((1, 0)))
        b1_step, b2_step = self.rbf_step or (0.0, 0.0)
        rbf = RbfLayer(*self.rbf_abc, float(b1_step), float(b2_step), K, expK)
        tables = SampleTables(ref.x1d, ref.x2d, self.late, self.h1, self.h2, self.h3)
        res = LaneResults.empty(L, n if record else 0)
        load_kernel()(k, self.params, x1_0, rand, tables, rbf, Memories(**mem), Memories(**new), res)
        ran_whole = res.status == STATUS.index("ok")
        self._end_trial(ref.name, ran_whole)
        if self.law == 1:
            self._rim_between_trials(self._memory(ref.name)[0], ran_whole)
        self.trials_done += 1
        return self._entries(k, ref, x1_0, res), (res.trace[:, :res.ran[0]] if record else None)

    def _exponents(self, ref):
        """K_j(t) of the RBF layer for this reference and, for the two-exp form, exp(K) (shared by
        the lanes; an empty array where that form does not apply or exp(K) could under/overflow)."""
        K = np.ascontiguousarray(self.ctrl.rbf.exponent_offsets(ref.x1d, ref.x2d, ref.dx2d))
        if self.rbf_step is None or not np.max(np.abs(K), initial=0.0) < 600.0:
            return K, np.zeros((1, 0))
        return K, np.exp(K)

    def _rim_between_trials(self, mem: dict, keep: np.ndarray) -> None:
        """barrier_rim's end_trial on the lanes that learned: theta's mean over [0, t_delta]
        (``constant``) and the zero-phase Q-filter of the stored profiles."""
        if not keep.any():
            return
        ctrl = self.ctrl
        if ctrl.params["theta_mode"] == "constant":
            th = mem["theta"][..., keep]
            mem["theta"][..., keep] = np.broadcast_to(th[:self.i_delta].mean(axis=0, keepdims=True), th.shape)
        if ctrl._kernel is not None:
            for f in RIM_FIELDS:
                if f == "theta" and ctrl.params["theta_mode"] == "constant":
                    continue
                mem[f][..., keep] = zero_phase_filter(mem[f][..., keep], ctrl._kernel, 0)

    def _entries(self, k, ref, x1_0, res: LaneResults) -> list[dict]:
        b_eps = self.cfg.spec.b_eps
        limit = (1.0 - self.ctrl.params.get("guard_margin", 0.0)) * b_eps
        name = self.cfg.trajectories.for_trial(k).name
        entries = []
        for lane in range(self.lanes):
            st = STATUS[res.status[lane]]
            J = _finite(res.J[lane])
            if st == "aborted":
                reason = (f"barrier margin: |eps1|={res.fault_eps1[lane]:.4f} >= {limit:.4f}"
                          " = (1 - guard_margin) b_eps")
            elif st == "diverged":
                reason = (self.cfg.limits.violation(float(res.x1_end[lane]), float(res.x2_end[lane]))
                          or "state beyond its limits")
            else:
                reason = ""
            entries.append({"k": k, "x1_0": float(x1_0[lane]), "J": J, "max_e1": _finite(res.max_e1[lane]),
                            "rms_e1": _finite(res.rms_e1[lane]), "max_e2": _finite(res.max_e2[lane]),
                            "max_u": _finite(res.max_u[lane]), "tv_u": _finite(res.tv_u[lane]),
                            "constraint_ok": bool(st != "aborted" and math.isfinite(J) and J < b_eps),
                            "status": st, "reason": reason, "saturated": int(res.saturated[lane]),
                            "reference": name})
        return entries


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


def load_kernel():
    """The compiled trial kernel (compiled, or loaded from the on-disk cache, on first use)."""
    global _KERNEL
    if _KERNEL is None:
        import sys
        from pam_offline import kernel_jit
        L, n = 1, 2
        z = np.zeros
        # a two-sample trial on one lane, of the very types KernelLanes.trial passes
        params = KernelParams.of(**{f: 1 if f == "substeps" else 0 for f in KernelParams._fields})
        memories = lambda: Memories(z((n, 1, L)), z((n, L)), z((n, L)), z((n, 3, L)))  # noqa: E731
        tables = SampleTables(z(n), z(n), z(n, dtype=bool), z(n), z(n), z(n))
        rbf = RbfLayer(z(1), z(1), z(1), 0.0, 0.0, z((1, n)), z((1, n)))
        kernel_jit.trial_kernel(0, params, z(L), z((L, 1)), tables, rbf, memories(), memories(), LaneResults.empty(L, 0))
        if kernel_jit._BLOCKED_BLAS and sys.modules.get(kernel_jit._BLAS, 0) is None:
            del sys.modules[kernel_jit._BLAS]
        _KERNEL = kernel_jit.trial_kernel
    return _KERNEL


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
