"""The Section III example: traditional ILC against error tracking, eqs. (7)-(23).

    chi' = theta(t) sin(chi) + u,   theta(t) = 2 e^{0.01 t} + sin(0.2 pi t),  t in [0, 5]     (7)

Traditional law (8)-(9):   u_k = -iota chi_k - theta_k sin(chi_k),   theta_k = theta_{k-1} + chi_k sin(chi_k)
Error tracking (18)-(23):  chi*_k = chi_k(0) h(t) cos(pi t / (2 t_delta)),  chi_z = chi - chi*        (18)-(20)
                           u_k = -iota chi_z - theta_k sin(chi_k) + dchi*/dt,
                           theta_k = theta_{k-1} + chi_z sin(chi_k)                                   (22)-(23)
(22) as printed omits the known feed-forward dchi*/dt that (21) calls for; without it chi_z
cannot vanish on [0, t_delta] (docs/paper-notes.md).  ``--as-printed`` runs it without.
Every trial starts from a non-zero chi_k(0) (default 0.5 + 0.5 rand, seeded): the initial
position problem.  The state is integrated by RK4 with u and theta_k held over each period.
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np


def theta_true(t):
    return 2.0 * np.exp(0.01 * t) + np.sin(0.2 * np.pi * t)   # (7)


def run(law: str, trials: int = 40, iota: float = 5.0, t_delta: float = 0.5, T: float = 5.0,
        dt: float = 1e-3, seed: int = 0, chi0_base: float = 0.5, chi0_spread: float = 0.5,
        feedforward: bool = True):
    """Trials of (7) under ``law`` in {"traditional", "error_tracking"}; per-trial figures."""
    if law not in ("traditional", "error_tracking"):
        raise ValueError(f"law must be traditional or error_tracking, got {law!r}")
    n = int(round(T / dt)) + 1
    t = np.arange(n) * dt
    th = theta_true(t).tolist()
    th_mid = theta_true(t + dt / 2).tolist()
    inside = t <= t_delta
    shape = np.where(inside, np.cos(np.pi * t / (2 * t_delta)), 0.0)                  # (18)-(19)
    dshape = np.where(inside, -np.pi / (2 * t_delta) * np.sin(np.pi * t / (2 * t_delta)), 0.0)
    shape, dshape = shape.tolist(), dshape.tolist()
    rng = np.random.default_rng(seed)
    theta_k = [0.0] * n                       # theta_{-1} = 0
    late = t >= t_delta
    rows = []
    for k in range(trials):
        chi0 = chi0_base + chi0_spread * rng.random()
        chi = chi0
        chis, zs = [], []
        new_theta = [0.0] * n
        for i in range(n):
            if law == "traditional":
                z = chi
                ff = 0.0
            else:
                z = chi - chi0 * shape[i]                                             # (20)
                ff = chi0 * dshape[i] if feedforward else 0.0
            sn = math.sin(chi)
            est = theta_k[i] + z * sn                                                 # (9) / (23)
            new_theta[i] = est
            u = -iota * z - est * sn + ff                                             # (8) / (22)
            chis.append(chi)
            zs.append(z)
            if i == n - 1:
                break
            f = lambda c, tt: tt * math.sin(c) + u                                    # (7)
            k1 = f(chi, th[i])
            k2 = f(chi + dt / 2 * k1, th_mid[i])
            k3 = f(chi + dt / 2 * k2, th_mid[i])
            k4 = f(chi + dt * k3, th[i + 1])
            chi = chi + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        theta_k = new_theta
        chis, zs = np.abs(np.array(chis)), np.abs(np.array(zs))
        rows.append({"k": k, "chi0": chi0, "max_chi_late": float(chis[late].max()),
                     "max_chi": float(chis.max()), "max_tracked_error": float(zs.max()),
                     "theta_k_at_0": theta_k[0]})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_section3", description="Section III: traditional ILC vs error tracking")
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--iota", type=float, default=5.0)
    ap.add_argument("--t-delta", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--as-printed", action="store_true", help="(22) without the feed-forward dchi*/dt")
    args = ap.parse_args(argv)
    trad = run("traditional", args.trials, args.iota, args.t_delta, seed=args.seed)
    et = run("error_tracking", args.trials, args.iota, args.t_delta, seed=args.seed,
             feedforward=not args.as_printed)
    print(f"{'k':>3} {'chi_k(0)':>8} | traditional: max|chi| [t_d,T]  theta_k(0) | "
          f"error tracking: max|chi| [t_d,T]  max|chi_z| [0,T]")
    for a, b in zip(trad, et):
        print(f"{a['k']:3d} {a['chi0']:8.3f} | {a['max_chi_late']:24.3e} {a['theta_k_at_0']:11.2f} | "
              f"{b['max_chi_late']:27.3e} {b['max_tracked_error']:16.3e}")
    print(f"last trial: traditional max|chi| on [t_delta, T] = {trad[-1]['max_chi_late']:.3e}, its learned "
          f"theta_k(0) = {trad[-1]['theta_k_at_0']:.1f} grows without bound (the sum of chi_i(0)^2 in (17)); "
          f"error tracking max|chi| on [t_delta, T] = {et[-1]['max_chi_late']:.3e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
