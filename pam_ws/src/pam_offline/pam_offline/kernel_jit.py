"""The compiled part of :mod:`pam_offline.kernel` (numba, ``cache=True``): one trial of plant +
valve stage + law on many lanes.  Imported only when a kernel runs (numba takes a while to load).
Equation numbers as in pam_core; the operations are in the order of the core objects' code
(PlantSimulator.step, ValveStage.apply, BarrierController.step, PidController.step, trial_metrics),
but for the three cheaper forms of libm's functions below.  The kernel's inputs are the records of
:mod:`pam_offline.kernel` (KernelParams, SampleTables, RbfLayer, Memories, LaneResults: namedtuples,
read by field name).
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
def _rk4_substep(p, th_, om, sn_, cs_, B, C, Aq2, h, hh, h6, libm_far):
    """One RK4 substep of PlantSimulator.step with the voltages held (ZOH), sn_ and cs_ the sin and
    cos of th_: (th, om, sin th, cos th) after it and whether a stage offset exceeded SMALL_ANGLE.
    theta'' = A (q0 + q2 th^2) + B th + (damp + a_sin sin th) om + a_sgn sgn(th om) + a_rand rand_1,
    (2)-(4) with the Section VI disturbance, where C = A q0 + a_rand rand_1 and Aq2 = A q2 are held
    over the period.  Without ``libm_far`` it is straight-line code (the lanes' loop is vectorised);
    with it, libm's sin takes those stages."""
    damp, a_sin, a_sgn = p.damp, p.a_sin, p.a_sgn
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
def _clip(v, bound):
    return min(max(v, -bound), bound)


OK, ABORTED, DIVERGED = 0, 1, 2           # a lane's status: its index in pam_offline.kernel.STATUS


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _plant_step(p, th_, om, sn_, cs_, B, C, Aq2, h, hh, h6):
    """One period of the plant for one lane whose stage offsets exceed SMALL_ANGLE somewhere: the
    substeps with libm's sin at those stages."""
    for _ in range(p.substeps):
        th_, om, sn_, cs_, _far = _rk4_substep(p, th_, om, sn_, cs_, B, C, Aq2, h, hh, h6, True)
    return th_, om, sn_, cs_


@numba.njit(cache=True, nogil=True, error_model="numpy")
def trial_kernel(k, p, x1_0, rand, tables, rbf, learned, new, res):
    """Trial k on every lane: ``p`` the parameters (KernelParams), ``x1_0`` the lanes' x1(0),
    ``rand`` (lanes, n - 1) their rand_1 draws, ``tables`` what each sample reads (SampleTables),
    ``rbf`` the RBF layer (RbfLayer), ``learned`` the memories (Memories), ``res`` (LaneResults)
    what the trial gives.  This trial's memories go to ``new`` (the same shapes; theta up to
    t_delta) on every sample a lane computed; which lanes keep them is the caller's (a trial that
    ran whole, end_trial).  ``res.trace``, when it has n columns, gets x1, x2, u, u_l, u_r of lane 0.

    The lanes advance together, sample by sample, each stage of a sample a loop over the lanes: a
    lane's trial is one long chain of dependent operations, and the lanes' chains are independent,
    so the core overlaps them (and vectorises the simple stages).  The stages stand in the sample
    loop, each under a comment "-- ..." with its equations, on arrays that are this function's own
    variables: a stage that were a function of its own (of records of arrays, or a closure) would
    take its arrays out of a record or a cell on every sample, and numba counts a reference for each
    (an atomic operation and an opaque call in the loop), which slows the kernel measurably."""
    L = x1_0.shape[0]
    n = tables.x1d.shape[0]
    m = rbf.a.shape[0]
    x1d, x2d, late, h1, h2, h3 = tables.x1d, tables.x2d, tables.late, tables.h1, tables.h2, tables.h3
    rbf_a, rbf_b1, rbf_b2, K, expK = rbf.a, rbf.b1, rbf.b2, rbf.K, rbf.expK
    eta, varpi, epsN, theta = learned.eta, learned.varpi, learned.epsN, learned.theta
    eta_new, varpi_new, epsN_new, theta_new = new.eta, new.varpi, new.epsN, new.theta
    trace = res.trace
    record = trace.shape[1] == n
    two_exp = expK.shape[1] == n                      # the two-exp form of (38) (RbfLayer)
    ups = p.mu * (k + 1) * (k + 2)                                            # upsilon, (42)
    limit = (1.0 - p.guard_margin) * p.b_eps                                  # the guard's
    b2 = p.b_eps * p.b_eps
    h = p.dt / p.substeps
    hh = 0.5 * h
    h6 = h / 6.0
    # -- the lanes' state from sample to sample (arrays over the lanes; eps1_l, s_l, u_i_l, epsN_l and
    # B_l ... cs_l hold, lane by lane, what the stages call eps1, s, u_i, en and B ... cs on one lane)
    x1, x2 = x1_0.copy(), np.zeros(L)
    sin_x1, cos_x1 = np.zeros(L), np.ones(L)          # sin and cos of x1, carried by rotation (SIN_REFRESH)
    e1_0 = np.empty(L)
    for l in range(L):
        e1_0[l] = x1_0[l] - x1d[0]                                            # e1(0), (28)
    last_l, last_r = np.full(L, p.u_o), np.full(L, p.u_o)    # the voltages of the last period the valves ran
    integral = np.zeros(L)                            # the PID's integral of e_p, (77)
    running = np.ones(L, dtype=np.bool_)
    status = np.full(L, OK, dtype=np.int64)           # OK, ABORTED (the guard) or DIVERGED (the state limits)
    saturated, ran = np.zeros(L, dtype=np.int64), np.zeros(L, dtype=np.int64)
    fault_eps1 = np.zeros(L)                          # |eps1| at the sample the guard aborted
    # trial_metrics of the lanes' records, accumulated sample by sample (NaN flags: np.max propagates NaN)
    J, max_e1, max_e2, max_u = np.full(L, -np.inf), np.full(L, -np.inf), np.full(L, -np.inf), np.full(L, -np.inf)
    sum_e1_sq, n_late, tv_u, u_prev = np.zeros(L), np.zeros(L, dtype=np.int64), np.zeros(L), np.zeros(L)
    nan_J, nan_e1 = np.zeros(L, dtype=np.bool_), np.zeros(L, dtype=np.bool_)
    nan_e2, nan_u = np.zeros(L, dtype=np.bool_), np.zeros(L, dtype=np.bool_)
    # -- one sample's values, from stage to stage
    fault = np.zeros(L, dtype=np.bool_)               # |eps1| >= the guard's limit: u = 0, abort
    eps1_l, s_l = np.empty(L), np.empty(L)                                    # (29), (34)
    psi = np.empty((m, L))                                                    # (38)
    psi_0, psi_ratio = np.empty(L), np.empty(L)       # the two-exp form: psi_0, then psi_j, by psi_ratio
    libm_psi = np.zeros(L, dtype=np.bool_)            # (38) by libm's exp on this lane
    gamma_1_s, eta_psi, theta_z = np.empty(L), np.empty(L), np.empty(L)       # eta_k^T psi (+ theta^T z)
    u_i_l, varpi_w, epsN_l = np.empty(L), np.empty(L), np.empty(L)            # (41), (42), (45)
    x_a, x_b, tanh_a, tanh_b = np.empty(L), np.empty(L), np.empty(L), np.empty(L)    # (42)'s two tanh
    u, u_left, u_right = np.zeros(L), np.empty(L), np.empty(L)                # (40) or (77); (1)
    # -- a control period of the plant: RK4's constants over it and the state it steps
    B_l, C_l, Aq2_l = np.empty(L), np.empty(L), np.empty(L)
    th_l, om_l, sn_l, cs_l = np.empty(L), np.empty(L), np.empty(L), np.empty(L)
    far = np.zeros(L, dtype=np.bool_)                 # a stage offset exceeded SMALL_ANGLE

    for i in range(n):
        if i % SIN_REFRESH == 0:
            for l in range(L):
                sin_x1[l] = math.sin(x1[l])
                cos_x1[l] = math.cos(x1[l])
        if p.pid:
            # -- u of the PID law, (77).
            x1di = x1d[i]
            x2di = x2d[i]
            for l in range(L):
                e_p = x1di - x1[l]
                u[l] = p.lambda_p * e_p + p.lambda_i * integral[l] + p.lambda_d * (x2di - x2[l])
                integral[l] = integral[l] + e_p * p.dt
        else:
            # -- the barrier law (29)-(46); eps1, s and the guard: (29)-(30) up to t_delta, e1* = e2* = 0
            # after it, (34).
            x1di = x1d[i]
            x2di = x2d[i]
            h1i = h1[i]
            h2i = h2[i]
            ramp = i < p.i_delta
            for l in range(L):
                if ramp:
                    e1s = e1_0[l] * h1i                                           # (29)
                    e2s = e1_0[l] * h2i                                           # (30)
                    eps1 = x1[l] - x1di - e1s
                    eps2 = x2[l] - x2di - e2s
                else:                                                             # e1* = e2* = 0
                    eps1 = x1[l] - x1di
                    eps2 = x2[l] - x2di
                eps1_l[l] = eps1
                s_l[l] = p.c * eps1 + eps2                                        # (34)
                fault[l] = abs(eps1) >= limit                                     # the guard: u = 0, abort
            # -- psi_j, (38): two exp per lane in the two-exp form, libm's exp per centre on a lane where a
            # factor of that form could under/overflow and wherever the form does not apply.
            if two_exp:
                a_0, b1_0, b2_0 = rbf_a[0], rbf_b1[0], rbf_b2[0]
                for l in range(L):
                    xa = x1[l]
                    xb = x2[l]
                    q = xa * xa + xb * xb
                    base = a_0 * q + b1_0 * xa + b2_0 * xb
                    step = rbf.b1_step * xa + rbf.b2_step * xb
                    ok = abs(base) + (m - 1) * abs(step) < 600.0                  # no factor under/overflows
                    libm_psi[l] = not ok
                    psi_0[l] = _exp(base if ok else 0.0)
                    psi_ratio[l] = _exp(step if ok else 0.0)
                for j in range(m):
                    for l in range(L):
                        psi[j, l] = psi_0[l] * expK[j, i]
                        psi_0[l] = psi_0[l] * psi_ratio[l]
            for l in range(L):
                if two_exp and not libm_psi[l]:
                    continue
                xa = x1[l]
                xb = x2[l]
                q = xa * xa + xb * xb
                for j in range(m):                                                # (38), libm's exp
                    psi[j, l] = math.exp(rbf_a[j] * q + rbf_b1[j] * xa + rbf_b2[j] * xb + K[j, i])
            # -- eta_k = sat(eta_k-1) + gamma_1 s psi into eta_new, (46) (43); eta_k^T psi.
            for l in range(L):
                eta_psi[l] = 0.0
                gamma_1_s[l] = p.gamma_1 * s_l[l]
            for j in range(m):
                for l in range(L):
                    e = _clip(eta[i, j, l], p.eta_bar) + gamma_1_s[l] * psi[j, l]
                    eta_new[i, j, l] = e
                    eta_psi[l] += e * psi[j, l]
            if p.rim and i < p.i_delta:
                # -- barrier_rim's initial-error term (up to t_delta): theta_k = sat(theta_k') + gamma_4 s z,
                # z = (h1, h2, h3) e1(0), into theta_new; theta_k^T z is added to eta_k^T psi.
                for l in range(L):
                    theta_z[l] = 0.0
                for j in range(3):
                    hz = h1[i] if j == 0 else (h2[i] if j == 1 else h3[i])
                    for l in range(L):
                        z = hz * e1_0[l]
                        g4s = p.gamma_4 * s_l[l]
                        th = _clip(theta[i, j, l], p.theta_bar) + g4s * z
                        theta_new[i, j, l] = th
                        theta_z[l] = theta_z[l] + th * z
                for l in range(L):
                    eta_psi[l] = eta_psi[l] + theta_z[l]
            # -- u from eps1, s and eta_k^T psi: (41), varpi_k (44) and epsN_k (45) into varpi_new and
            # epsN_new, the robust term (42), u = u_i + u_r (40), u = 0 where the guard aborts.
            for l in range(L):
                eps1 = eps1_l[l]
                s = s_l[l]
                den = b2 - eps1 * eps1
                u_i = -b2 * eps1 / (den * den) - p.lambda_s * s - eta_psi[l]                  # (41)
                w = x1[l] * x1[l] * u_i
                vp = _clip(varpi[i, l], p.varpi_bar) + p.gamma_2 * s * w                      # (44)
                en = _clip(epsN[i, l], p.epsN_bar) + p.gamma_3 * abs(s)                       # (45)
                varpi_new[i, l] = vp
                epsN_new[i, l] = en
                vw = vp * w
                s_ups = s * ups
                u_i_l[l] = u_i
                varpi_w[l] = vw
                epsN_l[l] = en
                x_a[l] = s_ups * vw
                x_b[l] = s_ups * en
            for l in range(L):                                                    # (42)'s tanh, small |x|
                tanh_a[l] = _tanh_small(x_a[l])
                tanh_b[l] = _tanh_small(x_b[l])
            for l in range(L):                                                    # the others: libm's way
                if tanh_a[l] != tanh_a[l]:
                    tanh_a[l] = _tanh(x_a[l])
                if tanh_b[l] != tanh_b[l]:
                    tanh_b[l] = _tanh(x_b[l])
            for l in range(L):
                u_r = -varpi_w[l] * tanh_a[l] - epsN_l[l] * tanh_b[l]                         # (42)
                u[l] = 0.0 if fault[l] else u_i_l[l] + u_r                                    # (40)
        # -- ValveStage.apply: (1), clipped to [v_min, v_max], slew-limited to max_step, counted where
        # clipped, a fault holds both valves at u_o (u = 0, abort); then sample i into the metrics
        # (trial_metrics), and a lane stops at a fault or at the last sample.  Straight-line over the lanes, a
        # lane that has stopped keeps its values (selects, not branches: vectorised).
        x1di = x1d[i]
        x2di = x2d[i]
        h1i = h1[i]
        late_i = late[i]
        tail = i == n - 1
        u_o, v_min, v_max, max_step = p.u_o, p.v_min, p.v_max, p.max_step
        for l in range(L):
            r = running[l]
            f = fault[l]
            ul_prev = last_l[l]
            ur_prev = last_r[l]
            u_l = u[l]
            want_l = u_o + p.delta_u * u_l                                    # (1)
            want_r = u_o - p.delta_u * u_l
            ul = v_min if want_l < v_min else (v_max if want_l > v_max else want_l)
            ur = v_min if want_r < v_min else (v_max if want_r > v_max else want_r)
            if max_step != 0.0:
                lo = ul_prev - max_step
                hi = ul_prev + max_step
                ul = lo if ul < lo else (hi if ul > hi else ul)
                lo = ur_prev - max_step
                hi = ur_prev + max_step
                ur = lo if ur < lo else (hi if ur > hi else ur)
            valves = r & (not f)
            saturated[l] += 1 if valves & ((ul != want_l) | (ur != want_r)) else 0
            ul = ul if valves else u_o
            ur = ur if valves else u_o
            last_l[l] = ul if valves else ul_prev
            last_r[l] = ur if valves else ur_prev
            u_left[l] = ul
            u_right[l] = ur
            status[l] = ABORTED if r & f else status[l]
            fault_eps1[l] = abs(eps1_l[l]) if r & f else fault_eps1[l]
            # the record of sample i into the metrics
            xa = x1[l]
            e1 = xa - x1di
            a = abs(e1 - e1_0[l] * h1i)                                       # make_trace's eps1
            nan_J[l] = nan_J[l] | (r & (a != a))
            J[l] = a if r & (a > J[l]) else J[l]
            if late_i:
                a = abs(e1)
                nan_e1[l] = nan_e1[l] | (r & (a != a))
                max_e1[l] = a if r & (a > max_e1[l]) else max_e1[l]
                sum_e1_sq[l] += e1 * e1 if r else 0.0
                n_late[l] += 1 if r else 0
                a = abs(x2[l] - x2di)
                nan_e2[l] = nan_e2[l] | (r & (a != a))
                max_e2[l] = a if r & (a > max_e2[l]) else max_e2[l]
            a = abs(u_l)
            nan_u[l] = nan_u[l] | (r & (a != a))
            max_u[l] = a if r & (a > max_u[l]) else max_u[l]
            if i > 0:
                tv_u[l] += abs(u_l - u_prev[l]) if r else 0.0
            u_prev[l] = u_l if r else u_prev[l]
            ran[l] = i + 1 if r else ran[l]
            running[l] = r & (not f) & (not tail)
        if record and ran[0] == i + 1:
            trace[0, i] = x1[0]
            trace[1, i] = x2[0]
            trace[2, i] = u[0]
            trace[3, i] = u_left[0]
            trace[4, i] = u_right[0]
        if i == n - 1:
            break
        # -- PlantSimulator.step over [t_i, t_i+1] with the voltages held (ZOH): RK4 on every lane at once
        # (straight-line code, vectorised); a lane whose stage offsets exceed SMALL_ANGLE is stepped again by
        # _plant_step, which takes libm's sin there.  A lane beyond the state limits (or NaN) diverged.
        for l in range(L):
            A = p.kF * (u_left[l] - u_right[l])
            B_l[l] = p.kF * (u_left[l] + u_right[l]) * p.q1
            C_l[l] = A * p.q0 + p.a_rand * rand[l, i]
            Aq2_l[l] = A * p.q2
            th_l[l] = x1[l]
            om_l[l] = x2[l]
            sn_l[l] = sin_x1[l]
            cs_l[l] = cos_x1[l]
            far[l] = False
        for _ in range(p.substeps):
            for l in range(L):
                th_, om, sn_, cs_, big = _rk4_substep(p, th_l[l], om_l[l], sn_l[l], cs_l[l], B_l[l], C_l[l],
                                                      Aq2_l[l], h, hh, h6, False)
                th_l[l] = th_
                om_l[l] = om
                sn_l[l] = sn_
                cs_l[l] = cs_
                far[l] = far[l] | big
        for l in range(L):
            if not running[l]:
                continue
            if far[l]:
                th_, om, sn_, cs_ = _plant_step(p, x1[l], x2[l], sin_x1[l], cos_x1[l], B_l[l], C_l[l], Aq2_l[l],
                                                h, hh, h6)
            else:
                th_, om, sn_, cs_ = th_l[l], om_l[l], sn_l[l], cs_l[l]
            x1[l] = th_
            x2[l] = om
            sin_x1[l] = sn_
            cos_x1[l] = cs_
            if not (-p.angle <= th_ <= p.angle and -p.velocity <= om <= p.velocity):   # false for NaN too
                status[l] = DIVERGED
                running[l] = False
    for l in range(L):
        res.J[l] = np.nan if nan_J[l] else J[l]
        res.max_e1[l] = np.nan if nan_e1[l] else max_e1[l]
        res.rms_e1[l] = math.sqrt(sum_e1_sq[l] / n_late[l]) if n_late[l] > 0 else np.nan
        res.max_e2[l] = np.nan if nan_e2[l] else max_e2[l]
        res.max_u[l] = np.nan if nan_u[l] else max_u[l]
        res.tv_u[l] = tv_u[l]
        res.fault_eps1[l] = fault_eps1[l]
        res.x1_end[l] = x1[l]
        res.x2_end[l] = x2[l]
        res.status[l] = status[l]
        res.saturated[l] = saturated[l]
        res.ran[l] = ran[l]
