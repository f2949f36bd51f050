"""Trials of plant + reference + controller, no ROS: the same core objects the nodes run.

Sample convention (shared with the nodes): at t_i the state (x1, x2) is measured, the
controller returns u, (1) with the valve limits gives u_l, u_r, and the plant integrates
[t_i, t_{i+1}] with those voltages held.  A trial has N + 1 samples (t_0 = 0 ... t_N = T); the
plant steps N times.  A trial stops early when the controller flags a fault (status
``aborted``) or the state leaves its limits or stops being finite (``diverged``); the valves go
to the preload voltage, nothing of that trial is learned, and the next trial runs normally.
"""
from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass

import numpy as np

from pam_core import durable, strict_json
from pam_core.actuation import ValveStage
from pam_core.ilc.controllers import make_controller
from pam_core.ilc.trial import (TRACE_FIELDS, METRIC_FIELDS, learns_from, make_trace,  # noqa: F401 (re-exported)
                           single_trial_metrics)
from pam_core.ilc.trial_runner import TrialRunner
from pam_offline.config import ExperimentConfig
from pam_core.plant.simulator import PlantSimulator


@dataclass
class TrialResult:
    k: int
    x1_0: float
    status: str
    reason: str
    metrics: dict
    trace: dict
    saturated: int
    reference: str

    def summary_entry(self) -> dict:
        return {"k": self.k, "x1_0": self.x1_0, **self.metrics, "status": self.status,
                "reason": self.reason, "saturated": self.saturated, "reference": self.reference}


def build(cfg: ExperimentConfig, seeds=None, stream: int = 0):
    """The plant, controller and valve stage of an experiment (many lanes when ``seeds``); ``stream``:
    the plant draws of joint ``stream`` of an arm (pam_core.plant.simulator)."""
    plant = PlantSimulator(cfg.plant, cfg.disturbance, dt=cfg.spec.dt, substeps=cfg.substeps,
                           seed=cfg.seed, seeds=seeds, x1_0_base=cfg.start_pose_rad, x1_0_spread=cfg.x1_0_spread,
                           stream=stream)
    ctrl = make_controller(cfg.controller, cfg.controller_params, cfg.spec,
                           lanes=None if seeds is None else len(seeds))
    valves = ValveStage(cfg.plant.u_o, cfg.plant.delta_u, cfg.valves, cfg.spec.dt)
    return plant, ctrl, valves


def run_trial(cfg: ExperimentConfig, plant, ctrl, valves, k: int) -> TrialResult:
    """One trial on one lane: the plant simulator stepped between the samples of a
    :class:`~pam_core.ilc.trial_runner.TrialRunner` (the object the ILC node drives too)."""
    spec = cfg.spec
    runner = TrialRunner(ctrl, valves, spec, cfg.limits)
    x1_0 = plant.reset()
    runner.begin(k, cfg.trajectories.samples(k, spec.T, spec.dt), x1_0)
    x1, x2 = x1_0, 0.0
    sample, plant_step, last = runner.sample, plant.step, spec.samples - 1
    for i in range(spec.samples):
        u_l, u_r = sample(i, x1, x2)
        if runner.outcome is not None or i == last:
            break
        x1, x2 = plant_step(u_l, u_r)
    rec = runner.finish()
    return TrialResult(k, float(x1_0), rec.status, rec.reason, rec.metrics, rec.trace,
                       rec.entry["saturated"], rec.entry["reference"])


def summary_header(cfg: ExperimentConfig, config: dict | None = None) -> dict:
    s = cfg.spec
    return {"controller": cfg.controller, "seed": cfg.seed, "dt": s.dt, "T": s.T, "t_delta": s.t_delta,
            "b_eps": s.b_eps, "config": cfg.describe() if config is None else config, "trials": []}


def summary_headers(cfg: ExperimentConfig, seeds, **fields) -> list[dict]:
    """One summary header per seed of a batch, with ``fields`` set; they share one (read-only)
    description of the config, which is the same for every seed (a tenth of a kernel batch's time
    went to describing it once per seed)."""
    config = cfg.describe()
    heads = []
    for s in seeds:
        h = summary_header(cfg, config)
        h["seed"] = s
        h.update(fields)
        heads.append(h)
    return heads


def write_trace(out_dir: str, k: int, trace: dict, fmt: str = "npz") -> str:
    """OUT/traces/trial_KKK.npz (or .csv), whole or not at all (pam_core.durable.write_atomic;
    :class:`~pam_core.durable.WriteFailed` naming the path when it cannot be written)."""
    folder = durable.make_folder(os.path.join(out_dir, "traces"))
    if fmt == "csv":
        path = os.path.join(folder, f"trial_{k:03d}.csv")
        cols = np.column_stack([trace[f] for f in TRACE_FIELDS])
        return durable.write_atomic(path, lambda fh: np.savetxt(fh, cols, delimiter=",", header=",".join(TRACE_FIELDS),
                                                                comments="", fmt="%.10g"))
    path = os.path.join(folder, f"trial_{k:03d}.npz")
    # uncompressed: compressing float64 traces shrinks them by a few % and costs far more time to
    # write (the timing: docs/results-log.md)
    return durable.write_atomic(path, lambda fh: np.savez(fh, **{f: trace[f] for f in TRACE_FIELDS}))


def load_trace(path: str) -> dict:
    """A trace written by :func:`write_trace` (npz, no pickle; or csv)."""
    if path.endswith(".csv"):
        data = np.genfromtxt(path, delimiter=",", names=True)
        return {f: data[f] for f in data.dtype.names}
    with np.load(path, allow_pickle=False) as z:
        return {f: z[f] for f in z.files}


def run_experiment(cfg: ExperimentConfig, out_dir: str | None = None, trace_format: str = "npz",
                   progress=None, keep_traces: bool = False):
    """N trials on one lane.  Writes ``out_dir/summary.json`` and traces when ``out_dir``."""
    plant, ctrl, valves = build(cfg)
    summary = summary_header(cfg)
    results = []
    t0 = time.perf_counter()
    for k in range(cfg.trials):
        res = run_trial(cfg, plant, ctrl, valves, k)
        if out_dir:
            with stop_on_write_failure(out_dir, summary):
                write_trace(out_dir, k, res.trace, trace_format)
        summary["trials"].append(res.summary_entry())
        if progress:
            progress(k, cfg.trials, res, time.perf_counter() - t0)
        if not keep_traces:
            res.trace = None
        results.append(res)
    summary["wall_s"] = time.perf_counter() - t0
    if out_dir:
        write_summary(out_dir, summary)
    return summary, results, ctrl


def write_summary(out_dir: str, summary: dict) -> str:
    """OUT/summary.json, atomically: the old file stays whole when this one cannot be written
    (:class:`~pam_core.durable.WriteFailed`)."""
    durable.make_folder(out_dir)
    # strict JSON: a metric that is missing or not finite (an aborted trial's) is written as null
    return strict_json.write(os.path.join(out_dir, "summary.json"), summary)


def add_trial(out_dir: str, summary: dict, entry: dict) -> str:
    """Append ``entry`` to ``summary`` and write summary.json with it; when that write fails
    (:class:`~pam_core.durable.WriteFailed`), ``summary`` and the file on disk keep the trials
    before it."""
    path = write_summary(out_dir, {**summary, "trials": summary["trials"] + [entry]})
    summary["trials"].append(entry)
    return path


@contextlib.contextmanager
def stop_on_write_failure(out_dir: str, summary: dict):
    """A block whose failed write (:class:`~pam_core.durable.WriteFailed`) ends the run: summary.json
    is written with the trials so far and ``stopped_early`` naming the write, then the failure goes
    on up.  Should summary.json itself not be writable, the one on disk stays as it was."""
    try:
        yield
    except durable.WriteFailed as exc:
        summary["stopped_early"] = f"{type(exc).__name__}: {exc}"
        with contextlib.suppress(durable.WriteFailed):
            write_summary(out_dir, summary)
        raise


# -- many seeds at once ---------------------------------------------------------------------

# lanes per block of the end-of-trial metrics: a block's temporaries (samples x lanes floats, about
# 14 MB at 7001 x 256) stay below glibc's largest mmap threshold, so that they reuse heap memory
# instead of page-faulting fresh memory for each of them
_METRICS_CHUNK = 256

def run_batch(cfg: ExperimentConfig, seeds, trials: int | None = None):
    """The experiment for every seed in ``seeds`` at once, vectorised over seeds.

    Returns one summary per seed, with the same per-trial entries as :func:`run_experiment`
    (lane s is the experiment with ``seed = seeds[s]``).
    """
    seeds = list(seeds)
    lanes = len(seeds)
    trials = cfg.trials if trials is None else trials
    plant, ctrl, valves = build(cfg, seeds=seeds)
    spec = cfg.spec
    limits = cfg.limits
    xp = plant.xp
    summaries = summary_headers(cfg, seeds)
    n = spec.samples
    X1, X2, U, UL, UR = (np.empty((n, lanes)) for _ in range(5))   # one row per sample, reused
    for k in range(trials):
        ref = cfg.trajectories.samples(k, spec.T, spec.dt)
        x1_0 = plant.reset().copy()
        x1, x2 = x1_0, np.zeros(lanes)
        valves.reset()
        ctrl.begin_trial(k, ref, x1_0)
        stopped = np.zeros(lanes, dtype=bool)
        any_stopped = False
        stop_at = np.full(lanes, n)
        status = np.array(["ok"] * lanes, dtype=object)
        reason = np.array([""] * lanes, dtype=object)
        saturated = np.zeros(lanes, dtype=int)
        for i in range(n):
            X1[i], X2[i] = x1, x2
            u = ctrl.step(i, x1, x2)
            if ctrl.fault is not None:
                newly = ctrl.faulted & ~stopped
                if newly.any():
                    status[newly], reason[newly] = "aborted", ctrl.fault
                    stop_at[newly] = i + 1
                    stopped |= newly
                    any_stopped = True
            if any_stopped:
                u = np.where(stopped, 0.0, u)   # stopped lanes: valves at the preload voltage
            u_l, u_r, clipped = valves.apply(u, xp)
            saturated += clipped
            U[i], UL[i], UR[i] = u, u_l, u_r
            if i == n - 1 or (any_stopped and stopped.all()):
                break
            x1, x2 = plant.step(u_l, u_r)
            bad = limits.violations(x1, x2)
            if bad.any():
                bad &= ~stopped
                status[bad], reason[bad] = "diverged", "state beyond its limits or non-finite"
                stop_at[bad] = i + 1
                stopped |= bad
                any_stopped = True
                x1 = np.where(stopped, np.nan_to_num(x1), x1)
                x2 = np.where(stopped, np.nan_to_num(x2), x2)
        ctrl.end_trial(learn=learns_from(ctrl, status), reached=stop_at)
        ran = i + 1
        metrics = []
        for lo in range(0, lanes, _METRICS_CHUNK):
            hi = lo + _METRICS_CHUNK
            trace = make_trace(spec, ref, x1_0[lo:hi], X1[:ran, lo:hi], X2[:ran, lo:hi], U[:ran, lo:hi],
                               UL[:ran, lo:hi], UR[:ran, lo:hi], METRIC_FIELDS)
            metrics += single_trial_metrics(spec, trace, list(status[lo:hi]), reached=stop_at[lo:hi])
        name = cfg.trajectories.for_trial(k).name
        for lane in range(lanes):
            summaries[lane]["trials"].append({"k": k, "x1_0": float(x1_0[lane]), **metrics[lane],
                                              "status": str(status[lane]), "reason": str(reason[lane]),
                                              "saturated": int(saturated[lane]), "reference": name})
    return summaries


def _batch_worker(args):
    cfg, seeds, trials = args
    return run_batch(cfg, seeds, trials)


def run_batch_parallel(cfg: ExperimentConfig, seeds, trials: int | None = None, workers: int | None = None):
    """:func:`run_batch` with the seeds split over ``workers`` processes (default: one per core);
    same results, in the order of ``seeds``."""
    import concurrent.futures
    import multiprocessing

    seeds = list(seeds)
    workers = max(1, min(workers or os.cpu_count() or 1, len(seeds)))
    if workers == 1:
        return run_batch(cfg, seeds, trials)
    chunks = [seeds[w::workers] for w in range(workers)]
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        parts = list(pool.map(_batch_worker, [(cfg, c, trials) for c in chunks]))
    by_seed = {}
    for chunk, part in zip(chunks, parts):
        by_seed.update({s: summ for s, summ in zip(chunk, part)})
    return [by_seed[s] for s in seeds]
