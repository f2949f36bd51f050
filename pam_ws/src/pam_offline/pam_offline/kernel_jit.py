"""The compiled part of :mod:`pam_offline.kernel` (numba, ``cache=True``): one trial of plant +
valve stage + law on many lanes.  Imported only when a kernel runs (numba takes a while to load).
Equation numbers as in pam_core; the operations are in the order of the core objects' code
(PlantSimulator.step, ValveStage.apply, BarrierController.step, PidController.step, trial_metrics),
but for the three cheaper forms of libm's functions below.  The kernel's inputs are the joints'
parameters (one array, PARAM_FIELDS) and the records of :mod:`pam_offline.kernel` (SampleTables,
RbfLayer, Memories, LaneResults: namedtuples, read by field name).  The per-sample law (one lane's
arithmetic of one sample: barrier_errors .. metric_values) is also pam_offline.compiled_step_jit's.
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
def _rk4_substep(damp, a_sin, a_sgn, th_, om, sn_, cs_, B, C, Aq2, h, hh, h6, libm_far):
    """One RK4 substep of PlantSimulator.step with the voltages held (ZOH), sn_ and cs_ the sin and
    cos of th_: (th, om, sin th, cos th) after it and whether a stage offset exceeded SMALL_ANGLE.
    theta'' = A (q0 + q2 th^2) + B th + (damp + a_sin sin th) om + a_sgn sgn(th om) + a_rand rand_1,
    (2)-(4) with the Section VI disturbance, where C = A q0 + a_rand rand_1 and Aq2 = A q2 are held
    over the period.  Without ``libm_far`` it is straight-line code (the lanes' loop is vectorised);
    with it, libm's sin takes those stages."""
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


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def tanh_42(x):
    """(42)'s tanh: the series for small |x|, glibc's way elsewhere (the kernel's lane loops take the
    two in turn, so that the series' loop is vectorised)."""
    t = _tanh_small(x)
    return _tanh(x) if t != t else t


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _clip(v, bound):
    return min(max(v, -bound), bound)


# a lane's status: its index in pam_offline.kernel.STATUS.  STOPPED: a lane of an arm whose trial another
# joint of the same seed ended (an aborted trial: pam_core.arm's one end)
OK, ABORTED, DIVERGED, STOPPED = 0, 1, 2, 3

# the joints' parameters: one float64 array P (fields, joints), a row per field of
# pam_offline.kernel.LawParams and then of PlantParams, in this order (bool and int fields as 0/1 and
# whole numbers); the compiled step's P is the LawParams rows alone (LAW_ROWS)
LAW_FIELDS = ("pid", "rim", "dt", "angle", "velocity", "u_o", "delta_u", "v_min", "v_max", "max_step", "b_eps",
              "guard_margin", "i_delta", "c", "lambda_s", "mu", "gamma_1", "gamma_2", "gamma_3", "eta_bar", "varpi_bar",
              "epsN_bar", "gamma_4", "theta_bar", "lambda_p", "lambda_i", "lambda_d")
PLANT_FIELDS = ("substeps", "kF", "q0", "q1", "q2", "damp", "a_sin", "a_sgn", "a_rand", "inertia")
PARAM_FIELDS = LAW_FIELDS + PLANT_FIELDS
LAW_ROWS = len(LAW_FIELDS)
(_PID, _RIM, _DT, _ANGLE, _VELOCITY, _U_O, _DELTA_U, _V_MIN, _V_MAX, _MAX_STEP, _B_EPS, _GUARD_MARGIN, _I_DELTA, _C,
 _LAMBDA_S, _MU, _GAMMA_1, _GAMMA_2, _GAMMA_3, _ETA_BAR, _VARPI_BAR, _EPSN_BAR, _GAMMA_4, _THETA_BAR, _LAMBDA_P,
 _LAMBDA_I, _LAMBDA_D) = range(LAW_ROWS)
(_SUBSTEPS, _KF, _Q0, _Q1, _Q2, _DAMP, _A_SIN, _A_SGN, _A_RAND, _INERTIA) = range(LAW_ROWS, len(PARAM_FIELDS))


# -- the per-sample law: one lane's arithmetic of one sample, scalars in and out, called by the kernel's lane
# loops below and by pam_offline.compiled_step_jit's joint loop (the same operations in the same order
# on both; inlined, so that a lane loop of them is still vectorised).


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def barrier_errors(x1, x2, x1d, x2d, e1_0, h1, h2, ramp, c, limit):
    """The barrier law's errors at one sample: (eps1, eps2, e1*, e2*, s, the guard's fault).
    (29)-(30) up to t_delta (``ramp``), e1* = e2* = 0 after it; s (34); fault where |eps1| >= limit."""
    if ramp:
        e1s = e1_0 * h1                                                           # (29)
        e2s = e1_0 * h2                                                           # (30)
        eps1 = x1 - x1d - e1s
        eps2 = x2 - x2d - e2s
    else:                                                                         # e1* = e2* = 0
        e1s = e2s = 0.0
        eps1 = x1 - x1d
        eps2 = x2 - x2d
    return eps1, eps2, e1s, e2s, c * eps1 + eps2, abs(eps1) >= limit              # (34), the guard


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def psi_two_exp(x1, x2, a_0, b1_0, b2_0, b1_step, b2_step, m):
    """(38)'s two-exp form at one sample: (whether it holds, psi_0 without exp(K_0), the ratio), psi_j
    = psi_0 ratio^j exp(K_j); it does not hold (the caller takes psi_centre) where a factor could
    under/overflow."""
    q = x1 * x1 + x2 * x2
    base = a_0 * q + b1_0 * x1 + b2_0 * x2
    step = b1_step * x1 + b2_step * x2
    ok = abs(base) + (m - 1) * abs(step) < 600.0
    return ok, _exp(base if ok else 0.0), _exp(step if ok else 0.0)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def psi_centre(a, b1, b2, K, x1, x2):
    """psi_j of (38) by libm's exp."""
    q = x1 * x1 + x2 * x2
    return math.exp(a * q + b1 * x1 + b2 * x2 + K)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def eta_centre(eta_prev, eta_bar, gamma_1_s, psi_j):
    """eta_k of one centre: sat(eta_k-1) + gamma_1 s psi_j, (46) (43)."""
    return _clip(eta_prev, eta_bar) + gamma_1_s * psi_j


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def barrier_input(x1, eps1, s, eta_psi, varpi_prev, epsN_prev, b2, lambda_s, gamma_2, gamma_3, varpi_bar,
                  epsN_bar, ups):
    """u_i (41), varpi_k (44), epsN_k (45), varpi_k w and the two tanh arguments of (42)."""
    den = b2 - eps1 * eps1
    u_i = -b2 * eps1 / (den * den) - lambda_s * s - eta_psi                       # (41)
    w = x1 * x1 * u_i
    vp = _clip(varpi_prev, varpi_bar) + gamma_2 * s * w                           # (44)
    en = _clip(epsN_prev, epsN_bar) + gamma_3 * abs(s)                            # (45)
    vw = vp * w
    s_ups = s * ups
    return u_i, vp, en, vw, s_ups * vw, s_ups * en


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def robust_term(vw, en, tanh_a, tanh_b):
    """u_r, (42), of varpi_k w, epsN_k and the two tanh."""
    return -vw * tanh_a - en * tanh_b


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def pid_input(x1, x2, x1d, x2d, integral, lambda_p, lambda_i, lambda_d, dt):
    """u of the PID law (77) and its integral of e_p after the sample."""
    e_p = x1d - x1
    return lambda_p * e_p + lambda_i * integral + lambda_d * (x2d - x2), integral + e_p * dt


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def valve_voltages(u, u_o, delta_u, v_min, v_max, max_step, last_l, last_r):
    """ValveStage.apply: (u_l, u_r) of (1) clipped to [v_min, v_max], slew-limited to max_step from
    the last voltages (max_step 0: no limit), and whether (1) was clipped."""
    want_l = u_o + delta_u * u                                                    # (1)
    want_r = u_o - delta_u * u
    ul = v_min if want_l < v_min else (v_max if want_l > v_max else want_l)
    ur = v_min if want_r < v_min else (v_max if want_r > v_max else want_r)
    if max_step != 0.0:
        lo_ = last_l - max_step
        hi_ = last_l + max_step
        ul = lo_ if ul < lo_ else (hi_ if ul > hi_ else ul)
        lo_ = last_r - max_step
        hi_ = last_r + max_step
        ur = lo_ if ur < lo_ else (hi_ if ur > hi_ else ur)
    return ul, ur, (ul != want_l) | (ur != want_r)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def sample_metrics(r, i, late, x1, x2, x1d, x2d, e1_0, h1, u, J, nan_J, max_e1, nan_e1, sum_e1_sq, n_late,
                   max_e2, nan_e2, max_u, nan_u, tv_u, u_prev):
    """Sample i into trial_metrics' accumulators (returned in the order given), where ``r`` (the lane
    runs; selects, not branches): J of make_trace's eps1, max_e1, sum_e1^2, n_late and max_e2 over
    the ``late`` samples, max_u, tv_u; a NaN sets its flag (np.max propagates NaN)."""
    e1 = x1 - x1d
    a = abs(e1 - e1_0 * h1)                                                       # make_trace's eps1
    nan_J = nan_J | (r & (a != a))
    J = a if r & (a > J) else J
    if late:
        a = abs(e1)
        nan_e1 = nan_e1 | (r & (a != a))
        max_e1 = a if r & (a > max_e1) else max_e1
        sum_e1_sq += e1 * e1 if r else 0.0
        n_late += 1 if r else 0
        a = abs(x2 - x2d)
        nan_e2 = nan_e2 | (r & (a != a))
        max_e2 = a if r & (a > max_e2) else max_e2
    a = abs(u)
    nan_u = nan_u | (r & (a != a))
    max_u = a if r & (a > max_u) else max_u
    if i > 0:
        tv_u += abs(u - u_prev) if r else 0.0
    u_prev = u if r else u_prev
    return J, nan_J, max_e1, nan_e1, sum_e1_sq, n_late, max_e2, nan_e2, max_u, nan_u, tv_u, u_prev


@numba.njit(cache=True, nogil=True, error_model="numpy")
def metric_values(J, nan_J, max_e1, nan_e1, sum_e1_sq, n_late, max_e2, nan_e2, max_u, nan_u):
    """trial_metrics' (J, max_e1, rms_e1, max_e2, max_u) of the accumulators: NaN where a flag is set,
    rms_e1 NaN without a late sample."""
    return (np.nan if nan_J else J, np.nan if nan_e1 else max_e1,
            math.sqrt(sum_e1_sq / n_late) if n_late > 0 else np.nan,
            np.nan if nan_e2 else max_e2, np.nan if nan_u else max_u)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def within_limits(x1, x2, angle, velocity):
    """StateLimits: |x1| <= angle and |x2| <= velocity (false for NaN too)."""
    return -angle <= x1 <= angle and -velocity <= x2 <= velocity


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def coupling_term(k_c, d_c, x1, x2, x1_n, x2_n):
    """A neighbour n's term of the arm's coupling torque tau = - sum over n of it (pam_core.arm):
    k_c (x1 - x1_n) + d_c (x2 - x2_n)."""
    return k_c * (x1 - x1_n) + d_c * (x2 - x2_n)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _plant_step(damp, a_sin, a_sgn, substeps, th_, om, sn_, cs_, B, C, Aq2, h, hh, h6):
    """One period of the plant for one lane whose stage offsets exceed SMALL_ANGLE somewhere: the
    substeps with libm's sin at those stages."""
    for _ in range(substeps):
        th_, om, sn_, cs_, _far = _rk4_substep(damp, a_sin, a_sgn, th_, om, sn_, cs_, B, C, Aq2, h, hh, h6, True)
    return th_, om, sn_, cs_


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _block(g, S):
    """The lanes of joint g, [lo, hi), as unsigned integers: a lane loop over a range of signed bounds
    indexes with a wraparound check for negative indices (the compiler cannot prove lo >= 0), which
    keeps the loop from being vectorised."""
    return np.uint64(g * S), np.uint64(g * S + S)


# -- The lanes: lane l is joint l // S of seed l % S (S lanes per joint, joint-major), so that the lanes of
# a joint are one block, over which each stage's loop runs with that joint's parameters held in scalars.
# One joint (G = 1) is one block of every lane.
# The stages of a sample are the body of one function, _samples, which the trial kernel calls once per
# trial and the record-taking entries (sample_stage, plant_stage) once per sample.


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _begin(P, S, x1d, x1_0, x1, x2, sin_x1, cos_x1, e1_0, last_l, last_r, integral, running, status, saturated,
           ran, fault_eps1, fault, u):
    for l in range(x1_0.shape[0]):
        g = l // S
        x1[l] = x1_0[l]
        x2[l] = 0.0
        sin_x1[l] = 0.0
        cos_x1[l] = 1.0
        e1_0[l] = x1_0[l] - x1d[g, 0]                                             # e1(0), (28)
        last_l[l] = P[_U_O, g]
        last_r[l] = P[_U_O, g]
        integral[l] = 0.0
        running[l] = True
        status[l] = OK
        saturated[l] = 0
        ran[l] = 0
        fault_eps1[l] = 0.0
        fault[l] = False
        u[l] = 0.0


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _begin_metrics(J, max_e1, max_e2, max_u, sum_e1_sq, n_late, tv_u, u_prev, nan_J, nan_e1, nan_e2, nan_u):
    for l in range(J.shape[0]):
        J[l] = -np.inf
        max_e1[l] = -np.inf
        max_e2[l] = -np.inf
        max_u[l] = -np.inf
        sum_e1_sq[l] = 0.0
        n_late[l] = 0
        tv_u[l] = 0.0
        u_prev[l] = 0.0
        nan_J[l] = False
        nan_e1[l] = False
        nan_e2[l] = False
        nan_u[l] = False


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _samples(k, i0, i1, law, plant, P, lay, tables, rbf, learned, new, st, rand, trace):
    """Samples i0 .. i1 - 1 of trial k on every lane (:func:`_lane_samples`), compiled twice: for one
    lane per joint, with S = 1 a constant, so that no lane loop is vectorised (a vectorised loop of
    one lane costs several times its scalar form: about 0.5 us per sample of one lane), and for S
    lanes per joint."""
    if lay.per_joint == 1:
        _lane_samples(k, i0, i1, law, plant, P, lay, tables, rbf, learned, new, st, rand, trace, 1)
    else:
        _lane_samples(k, i0, i1, law, plant, P, lay, tables, rbf, learned, new, st, rand, trace, lay.per_joint)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _lane_samples(k, i0, i1, law, plant, P, lay, tables, rbf, learned, new, st, rand, trace, S):
    """Samples i0 .. i1 - 1 of trial k on every lane, S lanes per joint: with ``law``, the stages of
    sample_stage at each sample (from the state in ``st.x1``, ``st.x2``), with ``plant``, then
    plant_stage's period (but after the last sample).  ``trace`` (joints traced, 5, n or 0) gets seed
    0's lane of each joint traced.  One function, its arrays taken out of the records once per call:
    numba counts a reference (an atomic operation) for every array a function takes from a record or
    an inlined call is handed, which per sample and array would cost more than a lane's whole sample."""
    n = tables.x1d.shape[1]
    L = st.x1.shape[0]
    G = L // S
    m = rbf.a.shape[1]
    x1d, x2d, late, h1, h2, h3 = tables.x1d, tables.x2d, tables.late, tables.h1, tables.h2, tables.h3
    rbf_a, rbf_b1, rbf_b2, b1_step, b2_step, two_exp, K, expK = (rbf.a, rbf.b1, rbf.b2, rbf.b1_step, rbf.b2_step,
                                                                 rbf.two_exp, rbf.K, rbf.expK)
    eta, varpi, epsN, theta = learned.eta, learned.varpi, learned.epsN, learned.theta
    eta_new, varpi_new, epsN_new, theta_new = new.eta, new.varpi, new.epsN, new.theta
    k_c, d_c, coupled = lay.k_c, lay.d_c, lay.coupled
    traced = trace.shape[0] if trace.shape[2] == n else 0
    x1, x2, sin_x1, cos_x1 = st.x1, st.x2, st.sin_x1, st.cos_x1
    e1_0, last_l, last_r, integral, running, status = st.e1_0, st.last_l, st.last_r, st.integral, st.running, st.status
    saturated, ran, fault_eps1 = st.saturated, st.ran, st.fault_eps1
    J, max_e1, max_e2, max_u, sum_e1_sq, n_late = st.J, st.max_e1, st.max_e2, st.max_u, st.sum_e1_sq, st.n_late
    tv_u, u_prev, nan_J, nan_e1, nan_e2, nan_u = st.tv_u, st.u_prev, st.nan_J, st.nan_e1, st.nan_e2, st.nan_u
    u, u_left, u_right, fault = st.u, st.u_left, st.u_right, st.fault
    eps1_l, s_l, psi, psi_0, psi_ratio, libm_psi = st.eps1, st.s, st.psi, st.psi_0, st.psi_ratio, st.libm_psi
    gamma_1_s, eta_psi, theta_z, u_i_l, varpi_w, epsN_l = st.gamma_1_s, st.eta_psi, st.theta_z, st.u_i, st.varpi_w, st.epsN_l
    x_a, x_b, tanh_a, tanh_b = st.x_a, st.x_b, st.tanh_a, st.tanh_b
    B_l, C_l, Aq2_l, th_l, om_l, sn_l, cs_l, far = st.B, st.C, st.Aq2, st.th, st.om, st.sn, st.cs, st.far
    for i in range(i0, i1):
        if law:
            # == the law: u of the PID (77); the barrier law's eps1, s, the guard's fault and psi (29)-(38)
            for g in range(G):
                lo, hi = _block(g, S)
                if P[_PID, g] != 0.0:
                    # -- u of the PID law, (77).
                    x1di = x1d[g, i]
                    x2di = x2d[g, i]
                    lambda_p, lambda_i, lambda_d, dt = P[_LAMBDA_P, g], P[_LAMBDA_I, g], P[_LAMBDA_D, g], P[_DT, g]
                    for l in range(lo, hi):
                        u[l], integral[l] = pid_input(x1[l], x2[l], x1di, x2di, integral[l], lambda_p, lambda_i,
                                                      lambda_d, dt)
                        fault[l] = False
                    continue
                # -- the barrier law (29)-(46); eps1, s and the guard: (29)-(30) up to t_delta, e1* = e2* = 0
                # after it, (34).
                limit = (1.0 - P[_GUARD_MARGIN, g]) * P[_B_EPS, g]                        # the guard's
                c = P[_C, g]
                i_delta = int(P[_I_DELTA, g])
                x1di = x1d[g, i]
                x2di = x2d[g, i]
                h1i = h1[g, i]
                h2i = h2[g, i]
                ramp = i < i_delta
                for l in range(lo, hi):
                    eps1_l[l], _eps2, _e1s, _e2s, s_l[l], fault[l] = barrier_errors(x1[l], x2[l], x1di, x2di, e1_0[l],
                                                                                    h1i, h2i, ramp, c, limit)
                # -- psi_j, (38): two exp per lane in the two-exp form, libm's exp per centre on a lane where a
                # factor of that form could under/overflow and wherever the form does not apply.
                two = two_exp[g]
                if two:
                    a_0, b1_0, b2_0 = rbf_a[g, 0], rbf_b1[g, 0], rbf_b2[g, 0]
                    s1, s2 = b1_step[g], b2_step[g]
                    for l in range(lo, hi):
                        ok, psi_0[l], psi_ratio[l] = psi_two_exp(x1[l], x2[l], a_0, b1_0, b2_0, s1, s2, m)
                        libm_psi[l] = not ok
                    for j in range(m):
                        ek = expK[g, j, i]
                        for l in range(lo, hi):
                            psi[j, l] = psi_0[l] * ek
                            psi_0[l] = psi_0[l] * psi_ratio[l]
                for l in range(lo, hi):
                    if two and not libm_psi[l]:
                        continue
                    for j in range(m):                                                    # (38), libm's exp
                        psi[j, l] = psi_centre(rbf_a[g, j], rbf_b1[g, j], rbf_b2[g, j], K[g, j, i], x1[l], x2[l])
                # == eta (43) (46) and barrier_rim's theta into the *_new memories; eta_k^T psi (+ theta_k^T z)
                # -- eta_k = sat(eta_k-1) + gamma_1 s psi into eta_new, (46) (43); eta_k^T psi.
                gamma_1, eta_bar = P[_GAMMA_1, g], P[_ETA_BAR, g]
                for l in range(lo, hi):
                    eta_psi[l] = 0.0
                    gamma_1_s[l] = gamma_1 * s_l[l]
                for j in range(m):
                    for l in range(lo, hi):
                        e = eta_centre(eta[i, j, l], eta_bar, gamma_1_s[l], psi[j, l])
                        eta_new[i, j, l] = e
                        eta_psi[l] += e * psi[j, l]
                if P[_RIM, g] != 0.0 and i < i_delta:
                    # -- barrier_rim's initial-error term (up to t_delta): theta_k = sat(theta_k') + gamma_4 s z,
                    # z = (h1, h2, h3) e1(0), into theta_new; theta_k^T z is added to eta_k^T psi.
                    gamma_4, theta_bar = P[_GAMMA_4, g], P[_THETA_BAR, g]
                    for l in range(lo, hi):
                        theta_z[l] = 0.0
                    for j in range(3):
                        hz = h1[g, i] if j == 0 else (h2[g, i] if j == 1 else h3[g, i])
                        for l in range(lo, hi):
                            z = hz * e1_0[l]
                            g4s = gamma_4 * s_l[l]
                            th = _clip(theta[i, j, l], theta_bar) + g4s * z
                            theta_new[i, j, l] = th
                            theta_z[l] = theta_z[l] + th * z
                    for l in range(lo, hi):
                        eta_psi[l] = eta_psi[l] + theta_z[l]
                # == u (40)-(42), varpi (44) and epsN (45) into the *_new memories
                b_eps = P[_B_EPS, g]
                ups = P[_MU, g] * (k + 1) * (k + 2)                                       # upsilon, (42)
                b2 = b_eps * b_eps
                # -- u from eps1, s and eta_k^T psi: (41), varpi_k (44) and epsN_k (45) into varpi_new and
                # epsN_new, the robust term (42), u = u_i + u_r (40), u = 0 where the guard aborts.
                lambda_s, gamma_2, gamma_3 = P[_LAMBDA_S, g], P[_GAMMA_2, g], P[_GAMMA_3, g]
                varpi_bar, epsN_bar = P[_VARPI_BAR, g], P[_EPSN_BAR, g]
                for l in range(lo, hi):
                    u_i, vp, en, vw, x_a[l], x_b[l] = barrier_input(x1[l], eps1_l[l], s_l[l], eta_psi[l], varpi[i, l],
                                                                    epsN[i, l], b2, lambda_s, gamma_2, gamma_3,
                                                                    varpi_bar, epsN_bar, ups)
                    varpi_new[i, l] = vp
                    epsN_new[i, l] = en
                    u_i_l[l] = u_i
                    varpi_w[l] = vw
                    epsN_l[l] = en
                for l in range(lo, hi):                                                   # tanh_42: small |x|
                    tanh_a[l] = _tanh_small(x_a[l])
                    tanh_b[l] = _tanh_small(x_b[l])
                for l in range(lo, hi):                                                   # the others: libm's way
                    if tanh_a[l] != tanh_a[l]:
                        tanh_a[l] = _tanh(x_a[l])
                    if tanh_b[l] != tanh_b[l]:
                        tanh_b[l] = _tanh(x_b[l])
                for l in range(lo, hi):
                    u_r = robust_term(varpi_w[l], epsN_l[l], tanh_a[l], tanh_b[l])                 # (42)
                    u[l] = 0.0 if fault[l] else u_i_l[l] + u_r                                     # (40)
            # == ValveStage.apply: (1), clipped to [v_min, v_max], slew-limited to max_step, counted where
            # clipped, a fault holds both valves at u_o (u = 0, abort).  Straight-line over the lanes, a lane
            # that has stopped keeps its values (selects, not branches: vectorised).  Then sample i into the
            # metrics (trial_metrics of the record), and a lane stops at a fault or at the last sample.
            # Then an arm's one end: a seed whose joint ended its trial (aborted here, or diverged at the
            # period before) stops all its other joints here, STOPPED.
            tail = i == x1d.shape[1] - 1
            for g in range(G):
                lo, hi = _block(g, S)
                u_o, v_min, v_max, max_step, delta_u = P[_U_O, g], P[_V_MIN, g], P[_V_MAX, g], P[_MAX_STEP, g], P[_DELTA_U, g]
                x1di = x1d[g, i]
                x2di = x2d[g, i]
                h1i = h1[g, i]
                late_i = late[g, i]
                for l in range(lo, hi):
                    r = running[l]
                    f = fault[l]
                    ul_prev = last_l[l]
                    ur_prev = last_r[l]
                    u_l = u[l]
                    ul, ur, clipped = valve_voltages(u_l, u_o, delta_u, v_min, v_max, max_step, ul_prev, ur_prev)
                    valves = r & (not f)
                    saturated[l] += 1 if valves & clipped else 0
                    ul = ul if valves else u_o
                    ur = ur if valves else u_o
                    last_l[l] = ul if valves else ul_prev
                    last_r[l] = ur if valves else ur_prev
                    u_left[l] = ul
                    u_right[l] = ur
                    status[l] = ABORTED if r & f else status[l]
                    fault_eps1[l] = abs(eps1_l[l]) if r & f else fault_eps1[l]
                    # the record of sample i into the metrics
                    (J[l], nan_J[l], max_e1[l], nan_e1[l], sum_e1_sq[l], n_late[l], max_e2[l], nan_e2[l], max_u[l],
                     nan_u[l], tv_u[l], u_prev[l]) = sample_metrics(
                        r, i, late_i, x1[l], x2[l], x1di, x2di, e1_0[l], h1i, u_l, J[l], nan_J[l], max_e1[l],
                        nan_e1[l], sum_e1_sq[l], n_late[l], max_e2[l], nan_e2[l], max_u[l], nan_u[l], tv_u[l],
                        u_prev[l])
                    ran[l] = i + 1 if r else ran[l]
                    running[l] = r & (not f) & (not tail)
            if G > 1:
                for s in range(S):
                    ended = False
                    for g in range(G):
                        c = status[g * S + s]
                        ended = ended | (c == ABORTED) | (c == DIVERGED)
                    if ended:
                        for g in range(G):
                            l = g * S + s
                            status[l] = STOPPED if status[l] == OK else status[l]
                            running[l] = False
            for t in range(traced):
                l = t * S
                if ran[l] == i + 1:
                    trace[t, 0, i] = x1[l]
                    trace[t, 1, i] = x2[l]
                    trace[t, 2, i] = u[l]
                    trace[t, 3, i] = u_left[l]
                    trace[t, 4, i] = u_right[l]
        if plant and i < n - 1:
            # == PlantSimulator.step over [t_i, t_i+1] (plant_stage's docstring)
            if i % SIN_REFRESH == 0:
                for l in range(L):
                    sin_x1[l] = math.sin(x1[l])
                    cos_x1[l] = math.cos(x1[l])
            for g in range(G):
                lo, hi = _block(g, S)
                kF, q0, q1, q2, a_rand = P[_KF, g], P[_Q0, g], P[_Q1, g], P[_Q2, g], P[_A_RAND, g]
                for l in range(lo, hi):
                    A = kF * (u_left[l] - u_right[l])
                    B_l[l] = kF * (u_left[l] + u_right[l]) * q1
                    C_l[l] = A * q0 + a_rand * rand[l, i]
                    Aq2_l[l] = A * q2
                    th_l[l] = x1[l]
                    om_l[l] = x2[l]
                    sn_l[l] = sin_x1[l]
                    cs_l[l] = cos_x1[l]
                    far[l] = False
                if coupled:
                    # the held coupling, pam_core.arm: tau = - sum over the neighbours n of
                    # [k_c (x1 - x1_n) + d_c (x2 - x2_n)] at the sampled states, theta'' gains tau / J
                    inertia = P[_INERTIA, g]
                    for s in range(S):
                        l = g * S + s
                        tau = 0.0
                        if g > 0:
                            tau -= coupling_term(k_c, d_c, x1[l], x2[l], x1[l - S], x2[l - S])
                        if g < G - 1:
                            tau -= coupling_term(k_c, d_c, x1[l], x2[l], x1[l + S], x2[l + S])
                        C_l[l] = C_l[l] + tau / inertia
            for g in range(G):                  # every lane's held terms are set: now the states move
                lo, hi = _block(g, S)
                damp, a_sin, a_sgn, substeps = P[_DAMP, g], P[_A_SIN, g], P[_A_SGN, g], int(P[_SUBSTEPS, g])
                h = P[_DT, g] / substeps
                hh = 0.5 * h
                h6 = h / 6.0
                for _ in range(substeps):
                    for l in range(lo, hi):
                        th_, om, sn_, cs_, big = _rk4_substep(damp, a_sin, a_sgn, th_l[l], om_l[l], sn_l[l], cs_l[l],
                                                              B_l[l], C_l[l], Aq2_l[l], h, hh, h6, False)
                        th_l[l] = th_
                        om_l[l] = om
                        sn_l[l] = sn_
                        cs_l[l] = cs_
                        far[l] = far[l] | big
                angle, velocity = P[_ANGLE, g], P[_VELOCITY, g]
                for l in range(lo, hi):
                    if not running[l]:
                        continue
                    if far[l]:
                        th_, om, sn_, cs_ = _plant_step(damp, a_sin, a_sgn, substeps, x1[l], x2[l], sin_x1[l], cos_x1[l],
                                                        B_l[l], C_l[l], Aq2_l[l], h, hh, h6)
                    else:
                        th_, om, sn_, cs_ = th_l[l], om_l[l], sn_l[l], cs_l[l]
                    x1[l] = th_
                    x2[l] = om
                    sin_x1[l] = sn_
                    cos_x1[l] = cs_
                    if not within_limits(th_, om, angle, velocity):
                        status[l] = DIVERGED
                        running[l] = False


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _finish(res, x1, x2, status, saturated, ran, fault_eps1, J, max_e1, max_e2, max_u, sum_e1_sq, n_late, tv_u,
            nan_J, nan_e1, nan_e2, nan_u):
    for l in range(x1.shape[0]):
        res.J[l], res.max_e1[l], res.rms_e1[l], res.max_e2[l], res.max_u[l] = metric_values(
            J[l], nan_J[l], max_e1[l], nan_e1[l], sum_e1_sq[l], n_late[l], max_e2[l], nan_e2[l], max_u[l], nan_u[l])
        res.tv_u[l] = tv_u[l]
        res.fault_eps1[l] = fault_eps1[l]
        res.x1_end[l] = x1[l]
        res.x2_end[l] = x2[l]
        res.status[l] = status[l]
        res.saturated[l] = saturated[l]
        res.ran[l] = ran[l]


# -- the record-taking entries: a caller that runs one sample at a time (the ILC node) holds a LaneState
# and calls begin_lanes at the trial's start, sample_stage at every sample (and plant_stage, to simulate),
# finish_lanes at its end.


@numba.njit(cache=True, nogil=True, error_model="numpy")
def begin_lanes(P, lay, tables, x1_0, st):
    """The lanes' state ``st`` (LaneState) at the start of a trial from x1(0) of every lane: x2 = 0,
    e1(0) (28), the valves at u_o, the PID's integral 0, every lane running, the metrics empty."""
    _begin(P, lay.per_joint, tables.x1d, x1_0, st.x1, st.x2, st.sin_x1, st.cos_x1, st.e1_0, st.last_l, st.last_r,
           st.integral, st.running, st.status, st.saturated, st.ran, st.fault_eps1, st.fault, st.u)
    _begin_metrics(st.J, st.max_e1, st.max_e2, st.max_u, st.sum_e1_sq, st.n_late, st.tv_u, st.u_prev, st.nan_J,
                   st.nan_e1, st.nan_e2, st.nan_u)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def sample_stage(k, i, P, lay, tables, rbf, learned, new, st, x1, x2):
    """Sample i of trial k on every lane, given the measured state (x1, x2) of each (arrays over the
    lanes, copied into ``st.x1``, ``st.x2``): the law ((77), or (29)-(46) with barrier_rim's theta),
    this sample's memories into ``new``, ValveStage.apply (1) into ``st.u_left``, ``st.u_right`` (u in
    ``st.u``), sample i into the metrics (trial_metrics) and the lanes' state ``st``: a lane stops at a
    guard fault (u = 0, valves at u_o) or at the last sample; in an arm, a seed whose joint ended its
    trial stops its other joints (STOPPED).  A lane that has stopped keeps its values: its valves at u_o."""
    for l in range(x1.shape[0]):
        st.x1[l] = x1[l]
        st.x2[l] = x2[l]
    _samples(k, i, i + 1, True, False, P, lay, tables, rbf, learned, new, st, np.zeros((1, 1)),
             np.zeros((1, 5, 0)))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def plant_stage(i, P, lay, tables, rbf, learned, new, st, rand):
    """PlantSimulator.step over [t_i, t_i+1] on every running lane of ``st`` (its x1, x2, sin and cos of
    x1), the voltages ``st.u_left``, ``st.u_right`` held (ZOH), ``rand`` (lanes, n - 1) the rand_1 draws;
    an arm's coupling torque (``lay``: k_c, d_c between joints g -+ 1 of the same seed) at the sampled
    state of t_i, held over the period as PlantSimulator.step's ``held_acceleration``.  RK4 on every
    lane at once (straight-line code, vectorised); a lane whose stage offsets exceed SMALL_ANGLE is
    stepped again by _plant_step, which takes libm's sin there; sin and cos of x1 from libm every
    SIN_REFRESH samples.  A lane beyond the state limits (or NaN) diverged: it stops.  (``tables``,
    ``rbf``, ``learned``, ``new`` are sample_stage's: the plant reads none of them.)"""
    _samples(0, i, i + 1, False, True, P, lay, tables, rbf, learned, new, st, rand, np.zeros((1, 5, 0)))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def finish_lanes(st, res):
    """The lanes' state at the end of a trial into ``res`` (LaneResults; its trace is the caller's)."""
    _finish(res, st.x1, st.x2, st.status, st.saturated, st.ran, st.fault_eps1, st.J, st.max_e1, st.max_e2,
            st.max_u, st.sum_e1_sq, st.n_late, st.tv_u, st.nan_J, st.nan_e1, st.nan_e2, st.nan_u)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def trial_kernel(k, P, lay, x1_0, rand, tables, rbf, learned, new, st, res):
    """Trial k on every lane: ``P`` the joints' parameters ((fields, joints), PARAM_FIELDS), ``lay`` the
    lanes' layout (LaneLayout: lane l is joint l // lay.per_joint), ``x1_0`` the lanes' x1(0), ``rand``
    (lanes, n - 1) their rand_1 draws, ``tables`` what each sample reads per joint (SampleTables),
    ``rbf`` the joints' RBF layers (RbfLayer), ``learned`` the memories (Memories), ``st`` the lanes'
    state (LaneState, begun here), ``res`` (LaneResults) what the trial gives.  This trial's memories
    go to ``new`` (the same shapes; theta up to t_delta) on every sample a lane computed; which lanes
    keep them is the caller's (a trial that ran whole, end_trial).  ``res.trace`` (joints traced, 5, n
    or 0) gets x1, x2, u, u_l, u_r of seed 0's lane of each of the first joints when it has n columns.

    The lanes advance together, sample by sample: sample_stage's stages (the law, the valves and the
    metrics of sample i on every lane), then plant_stage's (one control period of every lane's
    plant).  A lane's trial is one long chain of dependent operations and the lanes' chains are
    independent, so the core overlaps them (and vectorises the simple stages)."""
    begin_lanes(P, lay, tables, x1_0, st)
    _samples(k, 0, tables.x1d.shape[1], True, True, P, lay, tables, rbf, learned, new, st, rand, res.trace)
    finish_lanes(st, res)
