"""The compiled part of :mod:`pam_offline.kernel` (numba, ``cache=True``): one trial of plant +
valve stage + law on many lanes.  Imported only when a kernel runs (numba takes a while to load).
Equation numbers as in pam_core; the operations are in the order of the core objects' code
(PlantSimulator.step, ValveStage.apply, BarrierController.step, PidController.step, trial_metrics).
"""
import math
import os

if "NUMBA_CACHE_DIR" not in os.environ:      # before numba is imported: it reads it once
    # the install tree may be read-only: a per-user cache
    os.environ["NUMBA_CACHE_DIR"] = os.path.join(os.path.expanduser("~"), ".cache", "pam_offline", "numba")

import sys  # noqa: E402

import numpy as np  # noqa: E402

# numba's first dispatch loads its whole typing registry, whose numpy.linalg part imports SciPy's BLAS
# to see whether np.dot & co. can compile (0.5-0.8 s here).  This kernel uses no linear algebra, so
# that probe is answered "no BLAS" while numba starts, unless SciPy is loaded already; the entry is
# removed again once the kernel is loaded (see pam_offline.kernel.load_kernel).
_BLAS = "scipy.linalg.cython_blas"
_BLOCKED_BLAS = _BLAS not in sys.modules
if _BLOCKED_BLAS:
    sys.modules[_BLAS] = None
import numba  # noqa: E402


@numba.njit(cache=True, nogil=True)
def _sign(v):
    return (v > 0.0) - (v < 0.0)



@numba.njit(cache=True, nogil=True)
def trial_kernel(law, k, fp, x1_0, rand, x1d, x2d, late, K, h1, h2, h3, i_delta, rbf_a, rbf_b1, rbf_b2,
                  eta, varpi, epsN, theta, eta_new, varpi_new, epsN_new, theta_new,
                  out, status, saturated, ran, rec):
    """Trial k on every lane.  ``fp``: the float parameters (:func:`_float_params`); the memories
    eta (lanes, m, n), varpi, epsN (lanes, n), theta (lanes, 3, n) are updated in place on the lanes
    that ran whole; ``out`` (lanes, 9): J, max_e1, rms_e1, max_e2, max_u, tv_u, |eps1| at a fault,
    x1 and x2 at the stop; ``rec`` (5, n), when it has n columns: x1, x2, u, u_l, u_r of lane 0."""
    lanes = x1_0.shape[0]
    n = x1d.shape[0]
    m = rbf_a.shape[0]
    dt, t_delta, b, kF, q0, q1, q2, damp = fp[0], fp[1], fp[2], fp[3], fp[4], fp[5], fp[6], fp[7]
    a_sin, a_sgn, a_rand, substeps = fp[8], fp[9], fp[10], int(fp[11])
    u_o, delta_u, v_min, v_max, max_step = fp[12], fp[13], fp[14], fp[15], fp[16]
    angle, velocity = fp[17], fp[18]
    c, lambda_s, mu, gamma_1, gamma_2, gamma_3 = fp[19], fp[20], fp[21], fp[22], fp[23], fp[24]
    eta_bar, varpi_bar, epsN_bar, guard, gamma_4, theta_bar = fp[25], fp[26], fp[27], fp[28], fp[29], fp[30]
    lambda_p, lambda_i, lambda_d = fp[31], fp[32], fp[33]
    record = rec.shape[1] == n
    h = dt / substeps
    hh = 0.5 * h
    h6 = h / 6.0
    ups = mu * (k + 1) * (k + 2)                                              # (42)
    limit = (1.0 - guard) * b
    b2 = b * b
    for lane in range(lanes):
        x1 = x1_0[lane]
        x2 = 0.0
        e1_0 = x1_0[lane] - x1d[0]                                            # e1(0), (28)
        last_l = u_o
        last_r = u_o
        integral = 0.0
        st = 0
        sat_n = 0
        fault_a = 0.0
        # trial_metrics of the record, accumulated sample by sample (NaN flags: np.max propagates NaN)
        J = -np.inf
        max_e1 = -np.inf
        max_e2 = -np.inf
        max_u = -np.inf
        sq = 0.0
        n_late = 0
        tv = 0.0
        u_prev = 0.0
        nan_J = False
        nan_e1 = False
        nan_e2 = False
        nan_u = False
        r = 0
        for i in range(n):
            u = 0.0
            fault = False
            if law == 2:                                                      # PID, (77)
                e_p = x1d[i] - x1
                u = lambda_p * e_p + lambda_i * integral + lambda_d * (x2d[i] - x2)
                integral = integral + e_p * dt
            else:                                                             # barrier (29)-(46)
                if i < i_delta:
                    e1s = e1_0 * h1[i]                                        # (29)
                    e2s = e1_0 * h2[i]                                        # (30)
                    eps1 = x1 - x1d[i] - e1s
                    eps2 = x2 - x2d[i] - e2s
                else:                                                         # e1* = e2* = 0
                    eps1 = x1 - x1d[i]
                    eps2 = x2 - x2d[i]
                s = c * eps1 + eps2                                           # (34)
                if abs(eps1) >= limit:                                        # the guard: u = 0, abort
                    fault = True
                    fault_a = abs(eps1)
                else:
                    den = b2 - eps1 * eps1
                    g1s = gamma_1 * s
                    q = x1 * x1 + x2 * x2
                    eta_psi = 0.0
                    for j in range(m):
                        psi = math.exp(rbf_a[j] * q + rbf_b1[j] * x1 + rbf_b2[j] * x2 + K[j, i])   # (38)
                        e = min(max(eta[lane, j, i], -eta_bar), eta_bar) + g1s * psi          # (46) (43)
                        eta_new[j, i] = e
                        eta_psi += e * psi
                    if law == 1 and i < i_delta:                              # barrier_rim: theta^T z
                        g4s = gamma_4 * s
                        total = 0.0
                        for j in range(3):
                            hz = h1[i] if j == 0 else (h2[i] if j == 1 else h3[i])
                            z = hz * e1_0
                            th = min(max(theta[lane, j, i], -theta_bar), theta_bar) + g4s * z
                            theta_new[j, i] = th
                            total = total + th * z
                        eta_psi = eta_psi + total
                    u_i = -b2 * eps1 / (den * den) - lambda_s * s - eta_psi                 # (41)
                    w = x1 * x1 * u_i
                    vp = min(max(varpi[lane, i], -varpi_bar), varpi_bar) + gamma_2 * s * w  # (44)
                    en = min(max(epsN[lane, i], -epsN_bar), epsN_bar) + gamma_3 * abs(s)    # (45)
                    varpi_new[i] = vp
                    epsN_new[i] = en
                    vw = vp * w
                    s_ups = s * ups
                    u_r = -vw * math.tanh(s_ups * vw) - en * math.tanh(s_ups * en)          # (42)
                    u = u_i + u_r                                                           # (40)
            if fault:
                ul = u_o
                ur = u_o
                st = 1
            else:                                                             # (1) with the valve limits
                want_l = u_o + delta_u * u
                want_r = u_o - delta_u * u
                ul = v_min if want_l < v_min else (v_max if want_l > v_max else want_l)
                ur = v_min if want_r < v_min else (v_max if want_r > v_max else want_r)
                if max_step != 0.0:
                    lo = last_l - max_step
                    hi = last_l + max_step
                    ul = lo if ul < lo else (hi if ul > hi else ul)
                    lo = last_r - max_step
                    hi = last_r + max_step
                    ur = lo if ur < lo else (hi if ur > hi else ur)
                if ul != want_l or ur != want_r:
                    sat_n += 1
                last_l = ul
                last_r = ur
            # -- the record of sample i, into the metrics --------------------------------------
            e1 = x1 - x1d[i]
            a = abs(e1 - e1_0 * h1[i])                                        # make_trace's eps1
            if a != a:
                nan_J = True
            elif a > J:
                J = a
            if late[i]:
                a = abs(e1)
                if a != a:
                    nan_e1 = True
                elif a > max_e1:
                    max_e1 = a
                sq += e1 * e1
                n_late += 1
                a = abs(x2 - x2d[i])
                if a != a:
                    nan_e2 = True
                elif a > max_e2:
                    max_e2 = a
            a = abs(u)
            if a != a:
                nan_u = True
            elif a > max_u:
                max_u = a
            if i > 0:
                tv += abs(u - u_prev)
            u_prev = u
            if record and lane == 0:
                rec[0, i] = x1
                rec[1, i] = x2
                rec[2, i] = u
                rec[3, i] = ul
                rec[4, i] = ur
            r = i + 1
            if fault or i == n - 1:
                break
            # -- plant: RK4 over [t_i, t_i+1] with the voltages held (ZOH), PlantSimulator.step -----
            A = kF * (ul - ur)
            B = kF * (ul + ur) * q1
            C = A * q0 + a_rand * rand[lane, i]
            Aq2 = A * q2
            th_ = x1
            om = x2
            for _ in range(substeps):
                a1 = C + th_ * (B + Aq2 * th_) + om * (damp + a_sin * math.sin(th_)) + a_sgn * _sign(th_ * om)
                t2 = th_ + hh * om
                o2 = om + hh * a1
                a2 = C + t2 * (B + Aq2 * t2) + o2 * (damp + a_sin * math.sin(t2)) + a_sgn * _sign(t2 * o2)
                t3 = th_ + hh * o2
                o3 = om + hh * a2
                a3 = C + t3 * (B + Aq2 * t3) + o3 * (damp + a_sin * math.sin(t3)) + a_sgn * _sign(t3 * o3)
                t4 = th_ + h * o3
                o4 = om + h * a3
                a4 = C + t4 * (B + Aq2 * t4) + o4 * (damp + a_sin * math.sin(t4)) + a_sgn * _sign(t4 * o4)
                th_ = th_ + h6 * (om + 2.0 * o2 + 2.0 * o3 + o4)
                om = om + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            x1 = th_
            x2 = om
            if not (-angle <= x1 <= angle and -velocity <= x2 <= velocity):   # false for NaN too
                st = 2
                break
        out[lane, 0] = np.nan if nan_J else J
        out[lane, 1] = np.nan if nan_e1 else max_e1
        out[lane, 2] = math.sqrt(sq / n_late) if n_late > 0 else np.nan
        out[lane, 3] = np.nan if nan_e2 else max_e2
        out[lane, 4] = np.nan if nan_u else max_u
        out[lane, 5] = tv
        out[lane, 6] = fault_a
        out[lane, 7] = x1
        out[lane, 8] = x2
        status[lane] = st
        saturated[lane] = sat_n
        ran[lane] = r
        # only a trial that ran whole teaches barrier / barrier_rim (end_trial), (43)-(45)
        if st == 0 and law != 2:
            for i in range(n):
                varpi[lane, i] = varpi_new[i]
                epsN[lane, i] = epsN_new[i]
                for j in range(m):
                    eta[lane, j, i] = eta_new[j, i]
            if law == 1:                 # theta: sat(theta_k') with this trial's update up to t_delta
                for j in range(3):
                    for i in range(n):
                        if i < i_delta:
                            theta[lane, j, i] = theta_new[j, i]
                        else:
                            theta[lane, j, i] = min(max(theta[lane, j, i], -theta_bar), theta_bar)
