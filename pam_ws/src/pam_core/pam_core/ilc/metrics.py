"""Per-trial figures of merit, the same for the offline runner, the ILC node and the experiment.

    J       = max over [0, T]       of |eps1|     (Fig. 16: J_k; the constraint is J < b_eps)
    max_e1  = max over [t_delta, T] of |e1|       (Fig. 21: J_ek)
    rms_e1  = RMS over [t_delta, T] of e1
    max_e2  = max over [t_delta, T] of |e2|
    max_u   = max over [0, T]       of |u|
    tv_u    = sum_i |u_{i+1} - u_i|               (total variation of the input)
"""
from __future__ import annotations

import math

import numpy as np


def _f(v) -> float:
    v = float(v)
    return v if math.isfinite(v) else float("nan")


def trial_metrics(t, e1, e2, eps1, u, t_delta: float, b_eps: float, reached=None):
    """The figures of the module doc for one trial (1-D arrays: a dict of floats), or for many
    lanes at once (arrays of shape (samples, lanes): a list of dicts, one per lane), where lane l
    only reached its first ``reached[l]`` samples (default: all of them)."""
    t = np.asarray(t, dtype=float)
    one = np.ndim(e1) == 1
    e1, e2, eps1, u = (np.asarray(v, dtype=float) for v in (e1, e2, eps1, u))
    if one:
        e1, e2, eps1, u = (v[:, None] for v in (e1, e2, eps1, u))
    n, lanes = e1.shape
    t = t[:n]
    reached = np.full(lanes, n) if reached is None else np.minimum(np.asarray(reached, dtype=int), n)
    valid = np.arange(n)[:, None] < reached[None, :]                       # sample reached by the lane
    late = valid & (t >= t_delta - 1e-12)[:, None]                         # ... and in [t_delta, T]
    n_late = late.sum(axis=0)

    def peak(v, mask):   # max |v| over mask; -inf where the mask is empty, NaN where v is
        return np.max(np.where(mask, np.abs(v), -np.inf), axis=0, initial=-np.inf)

    with np.errstate(invalid="ignore", divide="ignore"):
        J = peak(eps1, valid)
        max_e1 = peak(e1, late)
        rms_e1 = np.sqrt(np.sum(np.where(late, e1 * e1, 0.0), axis=0) / n_late)
        max_e2 = peak(e2, late)
        max_u = peak(u, valid)
        tv_u = np.sum(np.where(valid[1:], np.abs(np.diff(u, axis=0)), 0.0), axis=0)
    out = []
    for lane in range(lanes):
        j = _f(J[lane])
        empty = reached[lane] == 0
        out.append({
            "J": j,
            "max_e1": _f(max_e1[lane]),
            "rms_e1": _f(rms_e1[lane]),
            "max_e2": _f(max_e2[lane]),
            "max_u": _f(max_u[lane]),
            "tv_u": float("nan") if empty else _f(tv_u[lane]),
            "constraint_ok": bool(math.isfinite(j) and j < b_eps),
        })
    return out[0] if one else out
