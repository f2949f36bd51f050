"""The compiled part of :mod:`pam_offline.kernel` (numba, ``cache=True``): one trial of plant +
valve stage + law on many lanes.  Imported only when a kernel runs (numba takes a while to load).
Equation numbers as in pam_core; the operations are in the order of the core objects' code
(PlantSimulator.step, ValveStage.apply, BarrierController.step, PidController.step, trial_metrics),
but for the three cheaper forms of libm's functions below.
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _sign(v):
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


# -- cheaper forms of the libm calls: 8-16 ns each here, and a loop that calls one is not vectorised --
# (pip's llvmlite has no SVML).
# The plant's sin(x1) at the four RK4 stages of a period: sin and cos of x1 are carried from stage to
# stage by rotation, sin(x + d) = sin x cos d + cos x sin d, with sin d and cos d of the small stage
# offsets from their Taylor series, and computed by libm afresh every SIN_REFRESH samples.  The
# rotated values are those of the unrounded angle: they differ from libm's by a few ulps.
SIN_REFRESH = 16
SMALL_ANGLE = 0.1          # |d| up to which the series below are exact to 1e-18 (d^11 / 11!, d^12 / 12!)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _sin_cos_small(d):
    d2 = d * d
    sd = d * (1.0 - d2 * (1.0 / 6.0) * (1.0 - d2 * (1.0 / 20.0) * (1.0 - d2 * (1.0 / 42.0) * (1.0 - d2 * (1.0 / 72.0)))))
    cd = 1.0 - d2 * 0.5 * (1.0 - d2 * (1.0 / 12.0) * (1.0 - d2 * (1.0 / 30.0) * (1.0 - d2 * (1.0 / 56.0)
                                                                                 * (1.0 - d2 * (1.0 / 90.0)))))
    return sd, cd


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _sin_at(t, sn, cs, d, libm_far):
    """sin(t) for t = x + d, given sn = sin x and cs = cos x, by rotation; with ``libm_far``, libm's
    where |d| > SMALL_ANGLE (NaN too)."""
    if libm_far and not abs(d) <= SMALL_ANGLE:
        return math.sin(t)
    sd, cd = _sin_cos_small(d)
    return sn * cd + cs * sd


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _rk4_substep(th_, om, sn_, cs_, B, C, Aq2, damp, a_sin, a_sgn, h, hh, h6, libm_far):
    """One RK4 substep of PlantSimulator.step with the voltages held (ZOH), sn_ and cs_ the sin and
    cos of th_: (th, om, sin th, cos th) after it and whether a stage offset exceeded SMALL_ANGLE.
    Without ``libm_far`` it is straight-line code (the lanes' loop is vectorised); with it, libm's
    sin takes those stages."""
    a1 = C + th_ * (B + Aq2 * th_) + om * (damp + a_sin * sn_) + a_sgn * _sign(th_ * om)
    d = hh * om
    far = abs(d) > SMALL_ANGLE
    t2 = th_ + d
    o2 = om + hh * a1
    a2 = C + t2 * (B + Aq2 * t2) + o2 * (damp + a_sin * _sin_at(t2, sn_, cs_, d, libm_far)) + a_sgn * _sign(t2 * o2)
    d = hh * o2
    far = far | (abs(d) > SMALL_ANGLE)
    t3 = th_ + d
    o3 = om + hh * a2
    a3 = C + t3 * (B + Aq2 * t3) + o3 * (damp + a_sin * _sin_at(t3, sn_, cs_, d, libm_far)) + a_sgn * _sign(t3 * o3)
    d = h * o3
    far = far | (abs(d) > SMALL_ANGLE)
    t4 = th_ + d
    o4 = om + h * a3
    a4 = C + t4 * (B + Aq2 * t4) + o4 * (damp + a_sin * _sin_at(t4, sn_, cs_, d, libm_far)) + a_sgn * _sign(t4 * o4)
    d = h6 * (om + 2.0 * o2 + 2.0 * o3 + o4)
    far = far | (abs(d) > SMALL_ANGLE)
    th_ = th_ + d
    om = om + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    if libm_far and far:
        sn_ = math.sin(th_)
        cs_ = math.cos(th_)
    else:
        sd, cd = _sin_cos_small(d)
        sn_, cs_ = sn_ * cd + cs_ * sd, cs_ * cd - sn_ * sd
    return th_, om, sn_, cs_, far


# exp for |x| < 700 without a call (vectorised): x = k ln2 + r, |r| <= ln2 / 2, exp(r) by its series
# to r^13 (the r^14 term is below 1e-18), times 2^k from a table; within 2 ulps of libm's (a test).
_LN2_HI = 6.93147180369123816490e-01        # fdlibm's split of ln 2: k * _LN2_HI is exact for |k| < 2^11
_LN2_LO = 1.90821492927058770002e-10
_POW2_BIAS = 1022
_POW2 = np.array([math.ldexp(1.0, e) for e in range(-_POW2_BIAS, _POW2_BIAS + 1)])
_EXP_COEF = tuple(1.0 / math.factorial(n) for n in range(14))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _exp(x):
    # np.floor keeps a float: numba's math.floor returns an int64, and NaN or a huge x would turn into
    # INT64_MIN, which passes the bound below (abs(INT64_MIN) < 0) and indexes far outside the table
    kf = np.floor(x * 1.4426950408889634 + 0.5)
    kf = kf if abs(kf) <= 1010.0 else 0.0      # outside |x| < 700 (NaN too): the table's bounds hold
    r = (x - kf * _LN2_HI) - kf * _LN2_LO
    c = _EXP_COEF
    p = c[13]
    p = c[12] + r * p
    p = c[11] + r * p
    p = c[10] + r * p
    p = c[9] + r * p
    p = c[8] + r * p
    p = c[7] + r * p
    p = c[6] + r * p
    p = c[5] + r * p
    p = c[4] + r * p
    p = c[3] + r * p
    p = c[2] + r * p
    p = 1.0 + r * p
    p = 1.0 + r * p
    return p * _POW2[int(kf) + _POW2_BIAS]


TANH_SERIES = 0.05         # |x| below which tanh's series to x^13 is exact to 1e-21 (x^15 term)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _tanh_small(x):
    """tanh(x) by its series for |x| < TANH_SERIES (within an ulp of libm's), NaN elsewhere."""
    x2 = x * x
    t = x + x * x2 * (-1.0 / 3.0 + x2 * (2.0 / 15.0 + x2 * (-17.0 / 315.0 + x2 * (62.0 / 2835.0 + x2 * (
        -1382.0 / 155925.0 + x2 * (21844.0 / 6081075.0))))))
    return t if abs(x) < TANH_SERIES else np.nan


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _tanh(x):
    """glibc's tanh (sysdeps/ieee754/dbl-64/s_tanh.c) written out on expm1, without its call overhead:
    equal to math.tanh to the bit under glibc (tests/test_kernel.py), to an ulp under another libm."""
    a = abs(x)
    if a < 22.0:
        if a < 2.0 ** -55:
            return x * (1.0 + x)
        if a >= 1.0:
            z = 1.0 - 2.0 / (math.expm1(2.0 * a) + 2.0)
        else:
            t = math.expm1(-2.0 * a)
            z = -t / (t + 2.0)
    elif a == a:
        z = 1.0
    else:
        return x                       # NaN
    return z if x >= 0.0 else -z



@numba.njit(cache=True, nogil=True, error_model="numpy")
def _plant_step(th_, om, sn_, cs_, B, C, Aq2, damp, a_sin, a_sgn, h, hh, h6, substeps):
    """One period of the plant for one lane whose stage offsets exceed SMALL_ANGLE somewhere: the
    substeps with libm's sin at those stages."""
    for _ in range(substeps):
        th_, om, sn_, cs_, _far = _rk4_substep(th_, om, sn_, cs_, B, C, Aq2, damp, a_sin, a_sgn, h, hh, h6, True)
    return th_, om, sn_, cs_


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clip(v, bound):
    return min(max(v, -bound), bound)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def trial_kernel(law, k, fp, x1_0, rand, x1d, x2d, late, K, expK, h1, h2, h3, i_delta, rbf_a, rbf_b1, rbf_b2,
                 eta, varpi, epsN, theta, eta_new, varpi_new, epsN_new, theta_new,
                 out, status, saturated, ran, rec):
    """Trial k on every lane.  ``fp``: the float parameters (:func:`_float_params`).  The memories
    are sample-major, lanes last: eta (n, m, lanes), varpi, epsN (n, lanes), theta (n, 3, lanes);
    this trial's values go to eta_new, varpi_new, epsN_new, theta_new (the same shapes; theta_new
    up to t_delta) on every sample a lane computed; which lanes keep them is the caller's (a trial
    that ran whole, end_trial).  ``out`` (lanes, 9): J, max_e1, rms_e1, max_e2, max_u, tv_u,
    |eps1| at a fault, x1 and x2 at the stop; ``rec`` (5, n), when it has n columns: x1, x2, u,
    u_l, u_r of lane 0.  ``expK`` (m, n) = exp(K), when it has n columns: the centres' (a, b1, b2)
    step evenly in j (steps fp[34], fp[35] of b1, b2; a the same for all), so (38) is
    psi_j = exp(a q + b1_0 x1 + b2_0 x2) * exp(db1 x1 + db2 x2)^j * exp(K_j): two exp per sample.

    The lanes advance together, sample by sample, each stage of a sample a loop over the lanes: a
    lane's trial is one long chain of dependent operations, and the lanes' chains are independent,
    so the core overlaps them (and vectorises the simple stages)."""
    L = x1_0.shape[0]
    n = x1d.shape[0]
    m = rbf_a.shape[0]
    dt, t_delta, b, kF, q0, q1, q2, damp = fp[0], fp[1], fp[2], fp[3], fp[4], fp[5], fp[6], fp[7]
    a_sin, a_sgn, a_rand, substeps = fp[8], fp[9], fp[10], int(fp[11])
    u_o, delta_u, v_min, v_max, max_step = fp[12], fp[13], fp[14], fp[15], fp[16]
    angle, velocity = fp[17], fp[18]
    c, lambda_s, mu, gamma_1, gamma_2, gamma_3 = fp[19], fp[20], fp[21], fp[22], fp[23], fp[24]
    eta_bar, varpi_bar, epsN_bar, guard, gamma_4, theta_bar = fp[25], fp[26], fp[27], fp[28], fp[29], fp[30]
    lambda_p, lambda_i, lambda_d = fp[31], fp[32], fp[33]
    progression = expK.shape[1] == n
    db1, db2 = (fp[34], fp[35]) if progression else (0.0, 0.0)
    a_0, b1_0, b2_0 = rbf_a[0], rbf_b1[0], rbf_b2[0]
    record = rec.shape[1] == n
    h = dt / substeps
    hh = 0.5 * h
    h6 = h / 6.0
    ups = mu * (k + 1) * (k + 2)                                              # (42)
    limit = (1.0 - guard) * b
    b2 = b * b
    # the lanes' state between samples
    x1 = x1_0.copy()
    x2 = np.zeros(L)
    e1_0 = np.empty(L)
    for l in range(L):
        e1_0[l] = x1_0[l] - x1d[0]                                            # e1(0), (28)
    last_l = np.full(L, u_o)
    last_r = np.full(L, u_o)
    integral = np.zeros(L)
    running = np.ones(L, dtype=np.bool_)
    st = np.zeros(L, dtype=np.int64)
    sat_n = np.zeros(L, dtype=np.int64)
    fault_a = np.zeros(L)
    ran_n = np.zeros(L, dtype=np.int64)
    sn = np.zeros(L)                        # sin and cos of x1 (see SIN_REFRESH)
    cs = np.ones(L)
    # trial_metrics of the record, accumulated sample by sample (NaN flags: np.max propagates NaN)
    J = np.full(L, -np.inf)
    max_e1 = np.full(L, -np.inf)
    max_e2 = np.full(L, -np.inf)
    max_u = np.full(L, -np.inf)
    sq = np.zeros(L)
    n_late = np.zeros(L, dtype=np.int64)
    tv = np.zeros(L)
    u_prev = np.zeros(L)
    nan_J = np.zeros(L, dtype=np.bool_)
    nan_e1 = np.zeros(L, dtype=np.bool_)
    nan_e2 = np.zeros(L, dtype=np.bool_)
    nan_u = np.zeros(L, dtype=np.bool_)
    # one sample's intermediate values
    fault = np.zeros(L, dtype=np.bool_)
    eps1_s = np.empty(L)
    s_s = np.empty(L)
    psi = np.empty((m, L))
    eta_psi = np.empty(L)
    u_i_s = np.empty(L)
    vw_s = np.empty(L)
    en_s = np.empty(L)
    generic = np.zeros(L, dtype=np.bool_)
    p_s = np.empty(L)
    ratio_s = np.empty(L)
    x_a = np.empty(L)
    x_b = np.empty(L)
    tanh_a = np.empty(L)
    tanh_b = np.empty(L)
    total = np.empty(L)
    u = np.zeros(L)
    u_left = np.empty(L)
    u_right = np.empty(L)
    A_s = np.empty(L)
    B_s = np.empty(L)
    C_s = np.empty(L)
    Aq2_s = np.empty(L)
    th_s = np.empty(L)
    om_s = np.empty(L)
    sn_s = np.empty(L)
    cs_s = np.empty(L)
    far = np.zeros(L, dtype=np.bool_)
    for i in range(n):
        x1di = x1d[i]
        x2di = x2d[i]
        h1i = h1[i]
        h2i = h2[i]
        ramp = i < i_delta
        if i % SIN_REFRESH == 0:
            for l in range(L):
                sn[l] = math.sin(x1[l])
                cs[l] = math.cos(x1[l])
        if law == 2:                                                          # PID, (77)
            for l in range(L):
                e_p = x1di - x1[l]
                u[l] = lambda_p * e_p + lambda_i * integral[l] + lambda_d * (x2di - x2[l])
                integral[l] = integral[l] + e_p * dt
        else:                                                                 # barrier (29)-(46)
            for l in range(L):
                if ramp:
                    e1s = e1_0[l] * h1i                                       # (29)
                    e2s = e1_0[l] * h2i                                       # (30)
                    eps1 = x1[l] - x1di - e1s
                    eps2 = x2[l] - x2di - e2s
                else:                                                         # e1* = e2* = 0
                    eps1 = x1[l] - x1di
                    eps2 = x2[l] - x2di
                eps1_s[l] = eps1
                s_s[l] = c * eps1 + eps2                                      # (34)
                fault[l] = abs(eps1) >= limit                                 # the guard: u = 0, abort
            if progression:                                                   # (38), two exp per lane
                for l in range(L):
                    xa = x1[l]
                    xb = x2[l]
                    q = xa * xa + xb * xb
                    base = a_0 * q + b1_0 * xa + b2_0 * xb
                    step = db1 * xa + db2 * xb
                    ok = abs(base) + (m - 1) * abs(step) < 600.0              # no factor under/overflows
                    generic[l] = not ok
                    p_s[l] = _exp(base if ok else 0.0)
                    ratio_s[l] = _exp(step if ok else 0.0)
                for j in range(m):
                    for l in range(L):
                        psi[j, l] = p_s[l] * expK[j, i]
                        p_s[l] = p_s[l] * ratio_s[l]
            for l in range(L):
                if progression and not generic[l]:
                    continue
                xa = x1[l]
                xb = x2[l]
                q = xa * xa + xb * xb
                for j in range(m):                                            # (38), libm's exp
                    psi[j, l] = math.exp(rbf_a[j] * q + rbf_b1[j] * xa + rbf_b2[j] * xb + K[j, i])
            for l in range(L):
                eta_psi[l] = 0.0
                total[l] = gamma_1 * s_s[l]
            for j in range(m):                                                # eta_k^T psi, (46) (43)
                for l in range(L):
                    e = _clip(eta[i, j, l], eta_bar) + total[l] * psi[j, l]
                    eta_new[i, j, l] = e
                    eta_psi[l] += e * psi[j, l]
            if law == 1 and ramp:                                             # barrier_rim: theta^T z
                for l in range(L):
                    total[l] = 0.0
                for j in range(3):
                    hz = h1i if j == 0 else (h2i if j == 1 else h3[i])
                    for l in range(L):
                        z = hz * e1_0[l]
                        g4s = gamma_4 * s_s[l]
                        th = _clip(theta[i, j, l], theta_bar) + g4s * z
                        theta_new[i, j, l] = th
                        total[l] = total[l] + th * z
                for l in range(L):
                    eta_psi[l] = eta_psi[l] + total[l]
            for l in range(L):
                eps1 = eps1_s[l]
                s = s_s[l]
                den = b2 - eps1 * eps1
                u_i = -b2 * eps1 / (den * den) - lambda_s * s - eta_psi[l]                  # (41)
                w = x1[l] * x1[l] * u_i
                vp = _clip(varpi[i, l], varpi_bar) + gamma_2 * s * w                         # (44)
                en = _clip(epsN[i, l], epsN_bar) + gamma_3 * abs(s)                          # (45)
                varpi_new[i, l] = vp
                epsN_new[i, l] = en
                vw = vp * w
                s_ups = s * ups
                u_i_s[l] = u_i
                vw_s[l] = vw
                en_s[l] = en
                x_a[l] = s_ups * vw
                x_b[l] = s_ups * en
            for l in range(L):                                                # (42)'s tanh, small |x|
                tanh_a[l] = _tanh_small(x_a[l])
                tanh_b[l] = _tanh_small(x_b[l])
            for l in range(L):                                                # the others: libm's way
                if tanh_a[l] != tanh_a[l]:
                    tanh_a[l] = _tanh(x_a[l])
                if tanh_b[l] != tanh_b[l]:
                    tanh_b[l] = _tanh(x_b[l])
            for l in range(L):
                u_r = -vw_s[l] * tanh_a[l] - en_s[l] * tanh_b[l]                           # (42)
                u[l] = 0.0 if fault[l] else u_i_s[l] + u_r                                 # (40)
        # -- valves (1) and the record of sample i into the metrics: straight-line over the lanes, a
        # lane that has stopped keeps its values (selects, not branches: the loop is vectorised)
        late_i = late[i]
        tail = i == n - 1
        for l in range(L):
            r = running[l]
            f = fault[l]
            ul_prev = last_l[l]
            ur_prev = last_r[l]
            u_l = u[l]
            want_l = u_o + delta_u * u_l
            want_r = u_o - delta_u * u_l
            ul = v_min if want_l < v_min else (v_max if want_l > v_max else want_l)
            ur = v_min if want_r < v_min else (v_max if want_r > v_max else want_r)
            if max_step != 0.0:
                lo = ul_prev - max_step
                hi = ul_prev + max_step
                ul = lo if ul < lo else (hi if ul > hi else ul)
                lo = ur_prev - max_step
                hi = ur_prev + max_step
                ur = lo if ur < lo else (hi if ur > hi else ur)
            valves = r & (not f)                      # a fault holds both valves at u_o: u = 0, abort
            sat_n[l] += 1 if valves & ((ul != want_l) | (ur != want_r)) else 0
            ul = ul if valves else u_o
            ur = ur if valves else u_o
            last_l[l] = ul if valves else ul_prev
            last_r[l] = ur if valves else ur_prev
            u_left[l] = ul
            u_right[l] = ur
            st[l] = 1 if r & f else st[l]
            fault_a[l] = abs(eps1_s[l]) if r & f else fault_a[l]
            xa = x1[l]
            e1 = xa - x1di
            a = abs(e1 - e1_0[l] * h1i)                                       # make_trace's eps1
            nan_J[l] = nan_J[l] | (r & (a != a))
            J[l] = a if r & (a > J[l]) else J[l]
            if late_i:
                a = abs(e1)
                nan_e1[l] = nan_e1[l] | (r & (a != a))
                max_e1[l] = a if r & (a > max_e1[l]) else max_e1[l]
                sq[l] += e1 * e1 if r else 0.0
                n_late[l] += 1 if r else 0
                a = abs(x2[l] - x2di)
                nan_e2[l] = nan_e2[l] | (r & (a != a))
                max_e2[l] = a if r & (a > max_e2[l]) else max_e2[l]
            a = abs(u_l)
            nan_u[l] = nan_u[l] | (r & (a != a))
            max_u[l] = a if r & (a > max_u[l]) else max_u[l]
            if i > 0:
                tv[l] += abs(u_l - u_prev[l]) if r else 0.0
            u_prev[l] = u_l if r else u_prev[l]
            ran_n[l] = i + 1 if r else ran_n[l]
            running[l] = r & (not f) & (not tail)
        if record and ran_n[0] == i + 1:
            rec[0, i] = x1[0]
            rec[1, i] = x2[0]
            rec[2, i] = u[0]
            rec[3, i] = u_left[0]
            rec[4, i] = u_right[0]
        if i == n - 1:
            break
        # -- plant: RK4 over [t_i, t_i+1] with the voltages held (ZOH), PlantSimulator.step ---------
        # on every lane at once (straight-line code, vectorised); a lane whose stage offsets exceed
        # SMALL_ANGLE is stepped again by _plant_step, which takes libm's sin there
        for l in range(L):
            A = kF * (u_left[l] - u_right[l])
            A_s[l] = A
            B_s[l] = kF * (u_left[l] + u_right[l]) * q1
            C_s[l] = A * q0 + a_rand * rand[l, i]
            Aq2_s[l] = A * q2
            th_s[l] = x1[l]
            om_s[l] = x2[l]
            sn_s[l] = sn[l]
            cs_s[l] = cs[l]
            far[l] = False
        for _ in range(substeps):
            for l in range(L):
                th_, om, sn_, cs_, big = _rk4_substep(th_s[l], om_s[l], sn_s[l], cs_s[l], B_s[l], C_s[l], Aq2_s[l],
                                                      damp, a_sin, a_sgn, h, hh, h6, False)
                th_s[l] = th_
                om_s[l] = om
                sn_s[l] = sn_
                cs_s[l] = cs_
                far[l] = far[l] | big
        for l in range(L):
            if not running[l]:
                continue
            if far[l]:
                th_, om, sn_, cs_ = _plant_step(x1[l], x2[l], sn[l], cs[l], B_s[l], C_s[l], Aq2_s[l],
                                                damp, a_sin, a_sgn, h, hh, h6, substeps)
            else:
                th_, om, sn_, cs_ = th_s[l], om_s[l], sn_s[l], cs_s[l]
            x1[l] = th_
            x2[l] = om
            sn[l] = sn_
            cs[l] = cs_
            if not (-angle <= th_ <= angle and -velocity <= om <= velocity):   # false for NaN too
                st[l] = 2
                running[l] = False
    for l in range(L):
        out[l, 0] = np.nan if nan_J[l] else J[l]
        out[l, 1] = np.nan if nan_e1[l] else max_e1[l]
        out[l, 2] = math.sqrt(sq[l] / n_late[l]) if n_late[l] > 0 else np.nan
        out[l, 3] = np.nan if nan_e2[l] else max_e2[l]
        out[l, 4] = np.nan if nan_u[l] else max_u[l]
        out[l, 5] = tv[l]
        out[l, 6] = fault_a[l]
        out[l, 7] = x1[l]
        out[l, 8] = x2[l]
        status[l] = st[l]
        saturated[l] = sat_n[l]
        ran[l] = ran_n[l]
