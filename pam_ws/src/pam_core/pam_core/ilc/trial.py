"""What one trial's record is, shared by the offline runner and the ILC node (no ROS).

Moved here from pam_offline.runner (which re-exports it) so that the node computes a trial's
trace, metrics and learning decision with the very code the offline runner uses.
"""
from __future__ import annotations

import numpy as np

from pam_core.ilc.error_tracking import shapes
from pam_core.ilc.metrics import trial_metrics

TRACE_FIELDS = ("t", "x1", "x2", "x1d", "x2d", "e1", "e2", "e1s", "e2s", "eps1", "eps2", "u", "u_l", "u_r")
METRIC_FIELDS = ("t", "e1", "e2", "eps1", "u")     # what single_trial_metrics reads


def make_trace(spec, ref, x1_0, x1, x2, u, u_l, u_r, fields=TRACE_FIELDS) -> dict:
    """The per-sample record of a trial (``fields`` of it); e1*, e2*, eps1, eps2 are computed the
    same way for every controller (from the trial's own e1(0)), so that J is comparable across
    them.  x1 ... u_r: one lane (length n) or many (shape (n, lanes))."""
    n = len(x1)
    h1, h2, _ = shapes(spec.t[:n], spec.t_delta)
    x1 = np.asarray(x1, dtype=float)
    x2 = np.asarray(x2, dtype=float)
    x1d, x2d = ref.x1d[:n], ref.x2d[:n]
    if x1.ndim == 2:
        x1d, x2d, h1, h2 = x1d[:, None], x2d[:, None], h1[:, None], h2[:, None]
    e1_0 = np.asarray(x1_0) - ref.x1d[0]
    out = {"t": spec.t[:n], "x1": x1, "x2": x2, "x1d": ref.x1d[:n], "x2d": ref.x2d[:n], "e1": x1 - x1d,
           "e2": x2 - x2d, "u": np.asarray(u, dtype=float), "u_l": np.asarray(u_l, dtype=float),
           "u_r": np.asarray(u_r, dtype=float)}
    if {"e1s", "eps1"} & set(fields):
        out["e1s"] = e1_0 * h1                                               # (29)
        out["eps1"] = out["e1"] - out["e1s"]
    if {"e2s", "eps2"} & set(fields):
        out["e2s"] = e1_0 * h2                                               # (30)
        out["eps2"] = out["e2"] - out["e2s"]
    return {f: out[f] for f in fields}


def learns_from(ctrl, status):
    """Whether a trial with this status (str, or per-lane array) may teach the controller."""
    ok = np.asarray(status == "ok") if not isinstance(status, str) else status == "ok"
    if ctrl.learns_from_diverged:
        ok = ok | (np.asarray(status == "diverged") if not isinstance(status, str) else status == "diverged")
    return ok


def single_trial_metrics(spec, trace: dict, status, reached=None):
    """trial_metrics of one lane's trace (status a str: a dict), or of many lanes at once (trace
    arrays of shape (samples, lanes), a status per lane, ``reached`` the samples each lane ran:
    a list of dicts); an aborted trial never counts as meeting the constraint."""
    metrics = trial_metrics(trace["t"], trace["e1"], trace["e2"], trace["eps1"], trace["u"],
                            spec.t_delta, spec.b_eps, reached)
    for m, st in ((metrics, status),) if isinstance(status, str) else zip(metrics, status):
        if st == "aborted":
            m["constraint_ok"] = False
    return metrics


# what one trial may allocate (trace, reference, learned profiles), checked before anything is
MEMORY_BUDGET = 2 << 30
TRACE_ROWS = 16            # the trace's fields and the reference's, rounded up


def trial_bytes(T: float, dt: float, rows: int) -> tuple[int, int]:
    """(samples, bytes) of one trial of T s at dt with ``rows`` float64 profiles per sample."""
    samples = int(round(T / dt)) + 1
    return samples, samples * rows * 8


def trial_need(T: float, dt: float, controller: str, params: dict) -> tuple[int, int, int]:
    """(samples, RBF centres, bytes) of one trial's arrays (trace + learned profiles: one per RBF
    centre and sample); ValueError for a T or dt that is not > 0."""
    import math

    from pam_core.ilc.controllers import REGISTRY

    if not (T > 0.0 and dt > 0.0):
        raise ValueError(f"trial: need T > 0 and dt > 0, got T={T}, dt={dt}")
    table = {s.name: s.default for s in getattr(REGISTRY.get(controller), "PARAMS", ())}
    m = params.get("rbf_m", table.get("rbf_m", 0))
    try:
        m = int(m) if isinstance(m, (int, float)) and not isinstance(m, bool) and math.isfinite(m) else 0
    except OverflowError:       # an int beyond the floats: the parameter's own check refuses it
        m = 0
    samples, need = trial_bytes(T, dt, TRACE_ROWS + m)
    return samples, m, need


def trial_size_check(T: float, dt: float, controller: str, params: dict, budget: int = MEMORY_BUDGET) -> None:
    """ValueError, with the figure, for a trial whose arrays (trace + learned profiles: one per RBF
    centre and sample) would not fit ``budget``: refused before anything is allocated, by the
    offline tools and the ILC node alike."""
    samples, m, need = trial_need(T, dt, controller, params)
    if need > budget:
        raise ValueError(f"trial: T={T} s at dt={dt} s is {samples} samples; with {m} RBF centres a trial needs "
                         f"about {need / 2**30:.1f} GiB, over the budget of {budget / 2**30:.1f} GiB "
                         f"(shorten T, raise dt or lower rbf_m)")
