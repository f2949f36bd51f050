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


def trial_metrics(t, e1, e2, eps1, u, t_delta: float, b_eps: float) -> dict:
    t = np.asarray(t, dtype=float)
    e1, e2, eps1, u = (np.asarray(v, dtype=float) for v in (e1, e2, eps1, u))
    if len(t) == 0:
        nan = float("nan")
        return {"J": nan, "max_e1": nan, "rms_e1": nan, "max_e2": nan, "max_u": nan, "tv_u": nan,
                "constraint_ok": False}
    late = t >= t_delta - 1e-12
    J = _f(np.max(np.abs(eps1)))
    out = {
        "J": J,
        "max_e1": _f(np.max(np.abs(e1[late]))) if late.any() else float("nan"),
        "rms_e1": _f(np.sqrt(np.mean(e1[late] ** 2))) if late.any() else float("nan"),
        "max_e2": _f(np.max(np.abs(e2[late]))) if late.any() else float("nan"),
        "max_u": _f(np.max(np.abs(u))),
        "tv_u": _f(np.sum(np.abs(np.diff(u)))),
        "constraint_ok": bool(math.isfinite(J) and J < b_eps),
    }
    return out
