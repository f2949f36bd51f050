"""The compiled part of :mod:`pam_offline.compiled_step` (numba, ``cache=True``): one control period
of every joint of a trial in one call, the controller side's (:func:`law_period`) and the plant's
(:func:`plant_period`).  Imported only where ``engine=compiled`` runs.

A joint here is a lane of :func:`pam_offline.kernel_jit.trial_kernel`: the same floating-point
operations in the same order, the kernel's own functions (its per-sample law, barrier_errors ..
sample_metrics, which its lane loops call too; its RK4 substep with sin and cos carried by rotation
and libm's sin where a stage's offset exceeds SMALL_ANGLE), so that a node that runs this step and a
plant that runs this plant give pam_offline's kernel's numbers bit for bit.  What the kernel does
over lanes in one trial (sample after sample), these functions do for one sample, given the
measured state: the trial's rules around them (gap filling, the frozen sensor, the arm's one end,
the record) are :mod:`pam_offline.compiled_step`'s.

The arrays (columns by the constants below; J joints, n samples, m RBF centres):
``X`` (J, 2) the joints' states of the sample; ``P`` (CENTRES + 3 m, J) each joint's parameters:
the kernel's rows of pam_offline.kernel.LawParams (kernel_jit.LAW_ROWS of them, read by kernel_jit's
row constants), then the steps of (38)'s two-exp form, m, and the centres (a_j, b1_j, b2_j); ``S`` (J, S_COLUMNS) each joint's state within the trial (its e1(0), the
valves' last voltages, the PID integral, the metrics accumulated as the kernel accumulates them,
its outcome); ``TAB`` (J, TAB_ROWS + 2 m, n): x1d, x2d, h1, h2, late, then K_j and exp(K_j) of
(38); ``MEM`` (2, n, m + 2, J): the memories in the kernel's layout (eta = MEM[., :, :m], varpi =
MEM[., :, m], epsN = MEM[., :, m + 1]: pam_offline.kernel.Memories' (n, m, lanes) and (n, lanes),
a lane per joint), [0] what the trial reads, [1] what it writes; ``REC`` (J, n, REC_COLUMNS): the
record of each computed sample; ``psi`` (m) scratch.  They are views of one buffer
(:func:`layout`, :func:`views`).
"""
import math

from pam_offline import kernel_jit  # noqa: F401  (sets NUMBA_CACHE_DIR and numba's start-up before numba loads)
from pam_offline.kernel_jit import (LAW_ROWS, SIN_REFRESH, _ANGLE, _B_EPS, _C, _DELTA_U, _DT, _EPSN_BAR, _ETA_BAR,
                                    _GAMMA_1, _GAMMA_2, _GAMMA_3, _GUARD_MARGIN, _I_DELTA, _LAMBDA_D, _LAMBDA_I,
                                    _LAMBDA_P, _LAMBDA_S, _MAX_STEP, _PID, _U_O, _V_MAX, _V_MIN, _VARPI_BAR, _VELOCITY,
                                    _plant_step, barrier_errors, barrier_input, coupling_term, eta_centre,
                                    pid_input, psi_centre, psi_two_exp, robust_term, sample_metrics, tanh_42,
                                    valve_voltages, within_limits)
from pam_offline.kernel_jit import metric_values  # noqa: F401  (pam_offline.compiled_step's, at a trial's end)

import numba  # noqa: E402

# P's rows after the kernel's: (38)'s two-exp steps and m of a joint, then its 3 m centres
B1_STEP, B2_STEP, M, CENTRES = range(LAW_ROWS, LAW_ROWS + 4)
# S: a joint's state within the trial
(E1_0, UPS, TWO_EXP, LAST_L, LAST_R, INTEGRAL, SATURATED, J, MAX_E1, SUM_E1_SQ, N_LATE, MAX_E2, MAX_U, TV_U,
 U_PREV, NAN_J, NAN_E1, NAN_E2, NAN_U, FAULT_EPS1, OUTCOME, RAN, S_COLUMNS) = range(23)
# OUTCOME: running, or how the joint's trial ended at its last computed sample
RUNNING, ABORTED, DIVERGED, DONE = 0.0, 1.0, 2.0, 3.0
# TAB rows (then K_j, m rows, and exp(K_j), m rows)
X1D, X2D, H1, H2, LATE, TAB_ROWS = range(6)
# REC: a computed sample's record (the barrier law's signals after the trace's fields)
(R_X1, R_X2, R_U, R_UL, R_UR, R_EPS1, R_EPS2, R_E1S, R_E2S, R_S, R_UI, R_URB, R_MARGIN, REC_COLUMNS) = range(14)
# plant_period's PP columns: a joint's pam_offline.kernel.PlantParams (kernel_jit.PLANT_FIELDS' order), then
# its end stop
PP_SUBSTEPS, PP_KF, PP_Q0, PP_Q1, PP_Q2, PP_DAMP, PP_A_SIN, PP_A_SGN, PP_A_RAND, PP_INERTIA, PP_STOP, PP_COLUMNS = range(12)
# plant_period's X columns: the state and the sin and cos of x1 the kernel carries
X_X1, X_X2, X_SIN, X_COS = range(4)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _psi(P, S, TAB, g, i, x1, x2, m, psi):
    """(38) at sample i of joint g into psi: the kernel's two-exp form where it applies and no factor
    could under/overflow, libm's exp per centre elsewhere."""
    ok = False
    if S[g, TWO_EXP] != 0.0:
        ok, psi_0, ratio = psi_two_exp(x1, x2, P[CENTRES, g], P[CENTRES + 1, g], P[CENTRES + 2, g], P[B1_STEP, g],
                                       P[B2_STEP, g], m)
        for j in range(m):
            psi[j] = psi_0 * TAB[g, TAB_ROWS + m + j, i]
            psi_0 = psi_0 * ratio
    if not ok:
        for j in range(m):
            c = CENTRES + 3 * j
            psi[j] = psi_centre(P[c, g], P[c + 1, g], P[c + 2, g], TAB[g, TAB_ROWS + j, i], x1, x2)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _barrier(P, S, TAB, MEM, REC, g, i, x1, x2, psi):
    """The barrier law (29)-(46) at sample i of joint g (kernel_jit's per-sample law): (u, fault,
    |eps1|), its signals into REC and this trial's eta, varpi, epsN into MEM[1]."""
    b = P[_B_EPS, g]
    eps1, eps2, e1s, e2s, s, fault = barrier_errors(x1, x2, TAB[g, X1D, i], TAB[g, X2D, i], S[g, E1_0],
                                                    TAB[g, H1, i], TAB[g, H2, i], i < P[_I_DELTA, g], P[_C, g],
                                                    (1.0 - P[_GUARD_MARGIN, g]) * b)
    m = int(P[M, g])
    _psi(P, S, TAB, g, i, x1, x2, m, psi)
    learned, new = MEM[0, i], MEM[1, i]
    eta_psi = 0.0
    g1s = P[_GAMMA_1, g] * s
    for j in range(m):                                                            # (46) (43)
        e = eta_centre(learned[j, g], P[_ETA_BAR, g], g1s, psi[j])
        new[j, g] = e
        eta_psi += e * psi[j]
    u_i, vp, en, vw, x_a, x_b = barrier_input(x1, eps1, s, eta_psi, learned[m, g], learned[m + 1, g], b * b,
                                              P[_LAMBDA_S, g], P[_GAMMA_2, g], P[_GAMMA_3, g], P[_VARPI_BAR, g],
                                              P[_EPSN_BAR, g], S[g, UPS])
    new[m, g] = vp
    new[m + 1, g] = en
    u_r = robust_term(vw, en, tanh_42(x_a), tanh_42(x_b))                       # (42)
    if fault:                                      # the guard: u = 0, as BarrierController records it
        u_i = u_r = 0.0
    u = 0.0 if fault else u_i + u_r                                               # (40)
    a = abs(eps1)
    rec = REC[g, i]
    rec[R_EPS1], rec[R_EPS2], rec[R_E1S], rec[R_E2S], rec[R_S] = eps1, eps2, e1s, e2s, s
    rec[R_UI], rec[R_URB], rec[R_MARGIN] = u_i, u_r, b - a
    return u, fault, a


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _pid(P, S, TAB, g, i, x1, x2):
    """u of the PID law (77) at sample i of joint g."""
    u, S[g, INTEGRAL] = pid_input(x1, x2, TAB[g, X1D, i], TAB[g, X2D, i], S[g, INTEGRAL], P[_LAMBDA_P, g],
                                  P[_LAMBDA_I, g], P[_LAMBDA_D, g], P[_DT, g])
    return u


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _valves_and_metrics(P, S, TAB, REC, g, i, x1, x2, u, fault, a, last):
    """ValveStage.apply (1) with the kernel's clip, slew and count, a fault's preload, and sample i
    into the joint's metrics as the kernel accumulates them (trial_metrics)."""
    u_o = P[_U_O, g]
    ul, ur, clipped = valve_voltages(u, u_o, P[_DELTA_U, g], P[_V_MIN, g], P[_V_MAX, g], P[_MAX_STEP, g],
                                     S[g, LAST_L], S[g, LAST_R])
    if fault:
        ul = ur = u_o
        S[g, OUTCOME] = ABORTED
        S[g, FAULT_EPS1] = a
    else:
        if clipped:
            S[g, SATURATED] += 1.0
        S[g, LAST_L] = ul
        S[g, LAST_R] = ur
    rec = REC[g, i]
    rec[R_X1], rec[R_X2], rec[R_U], rec[R_UL], rec[R_UR] = x1, x2, u, ul, ur
    st = S[g]
    (st[J], nan_J, st[MAX_E1], nan_e1, st[SUM_E1_SQ], st[N_LATE], st[MAX_E2], nan_e2, st[MAX_U], nan_u, st[TV_U],
     st[U_PREV]) = sample_metrics(True, i, TAB[g, LATE, i] != 0.0, x1, x2, TAB[g, X1D, i], TAB[g, X2D, i], st[E1_0],
                                  TAB[g, H1, i], u, st[J], st[NAN_J] != 0.0, st[MAX_E1], st[NAN_E1] != 0.0,
                                  st[SUM_E1_SQ], st[N_LATE], st[MAX_E2], st[NAN_E2] != 0.0, st[MAX_U],
                                  st[NAN_U] != 0.0, st[TV_U], st[U_PREV])
    st[NAN_J] = 1.0 if nan_J else 0.0
    st[NAN_E1] = 1.0 if nan_e1 else 0.0
    st[NAN_E2] = 1.0 if nan_e2 else 0.0
    st[NAN_U] = 1.0 if nan_u else 0.0
    S[g, RAN] = i + 1.0
    if i == last and not fault:
        S[g, OUTCOME] = DONE


@numba.njit(cache=True, nogil=True, error_model="numpy")
def layout(J, m, n):
    """The offsets of X (J, 2), P, S, TAB, MEM, REC and psi (m) in the one buffer of a trial of J
    joints, m centres and n samples, and its length: one array per call (numba's dispatch takes
    about a microsecond per array argument, the step itself less)."""
    o_x = 0
    o_p = o_x + J * 2
    o_s = o_p + (CENTRES + 3 * m) * J
    o_tab = o_s + J * S_COLUMNS
    o_mem = o_tab + J * (TAB_ROWS + 2 * m) * n
    o_rec = o_mem + 2 * n * (m + 2) * J
    o_psi = o_rec + J * n * REC_COLUMNS
    return o_x, o_p, o_s, o_tab, o_mem, o_rec, o_psi, o_psi + m


@numba.njit(cache=True, nogil=True, error_model="numpy")
def views(buf, J, m, n):
    """(X, P, S, TAB, MEM, REC, psi) of the buffer (the module docstring's arrays)."""
    o_x, o_p, o_s, o_tab, o_mem, o_rec, o_psi, end = layout(J, m, n)
    return (buf[o_x:o_p].reshape((J, 2)), buf[o_p:o_s].reshape((CENTRES + 3 * m, J)),
            buf[o_s:o_tab].reshape((J, S_COLUMNS)),
            buf[o_tab:o_mem].reshape((J, TAB_ROWS + 2 * m, n)), buf[o_mem:o_rec].reshape((2, n, m + 2, J)),
            buf[o_rec:o_psi].reshape((J, n, REC_COLUMNS)), buf[o_psi:end])


@numba.njit(cache=True, nogil=True, error_model="numpy")
def law_period(i, x1, x2, buf, J, m, n):
    """Sample i of every joint still running, joint 0's state (x1, x2) and the others' X[g]: the
    state limits (from sample 1: beyond them, or not finite, the joint has DIVERGED and nothing is
    computed), the law, the valve stage and the metrics.  Each joint's valve voltages are REC[g, i,
    R_UL], R_UR and its outcome S[g, OUTCOME]; returns (the joints not running, joint 0's u_l, u_r)."""
    X, P, S, TAB, MEM, REC, psi = views(buf, J, m, n)
    X[0, 0] = x1
    X[0, 1] = x2
    last = n - 1
    stopped = 0
    for g in range(J):
        if S[g, OUTCOME] != RUNNING:
            stopped += 1
            continue
        x1 = X[g, 0]
        x2 = X[g, 1]
        if i > 0 and not within_limits(x1, x2, P[_ANGLE, g], P[_VELOCITY, g]):
            S[g, OUTCOME] = DIVERGED
            stopped += 1
            continue
        if P[_PID, g] != 0.0:
            u = _pid(P, S, TAB, g, i, x1, x2)
            fault, a = False, 0.0
        else:
            u, fault, a = _barrier(P, S, TAB, MEM, REC, g, i, x1, x2, psi)
        _valves_and_metrics(P, S, TAB, REC, g, i, x1, x2, u, fault, a, last)
        stopped += 1 if S[g, OUTCOME] != RUNNING else 0
    return stopped, REC[0, i, R_UL], REC[0, i, R_UR]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def plant_views(buf, J, periods):
    """(X (J, 4), PP (J, PP_COLUMNS), u_l (J), u_r (J), held (J), rand (periods, J)) of a plant's buffer."""
    o_pp = J * 4
    o_ul = o_pp + J * PP_COLUMNS
    o_rand = o_ul + 3 * J
    return (buf[:o_pp].reshape((J, 4)), buf[o_pp:o_ul].reshape((J, PP_COLUMNS)), buf[o_ul:o_ul + J],
            buf[o_ul + J:o_ul + 2 * J], buf[o_ul + 2 * J:o_rand], buf[o_rand:o_rand + periods * J].reshape((periods, J)))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def plant_period(buf, J, periods, i, dt, k_c, d_c):
    """``periods`` control periods of every joint from sample i on, the voltages (u_l, u_r) held:
    kernel_jit's plant period (RK4 with sin x1 and cos x1 carried by rotation, from libm every
    SIN_REFRESH samples), ``rand[p, g]`` joint g's rand_1 of period p, and the coupling's torque of
    neighbouring joints (k_c, d_c: pam_core.arm.Coupling) at the sampled state held over the period.
    A state beyond a joint's range (3), or not finite, is first put at its end stop at rest."""
    X, PP, u_l, u_r, held, rand = plant_views(buf, J, periods)
    n_j = J
    coupled = k_c != 0.0 or d_c != 0.0
    for p in range(periods):
        for g in range(n_j):
            x1 = X[g, X_X1]
            stop = PP[g, PP_STOP]
            if not (math.isfinite(x1) and math.isfinite(X[g, X_X2])) or abs(x1) > stop:
                X[g, X_X1] = math.copysign(stop, x1) if math.isfinite(x1) else stop
                X[g, X_X2] = 0.0
                X[g, X_SIN] = math.sin(X[g, X_X1])
                X[g, X_COS] = math.cos(X[g, X_X1])
            if (i + p) % SIN_REFRESH == 0:
                X[g, X_SIN] = math.sin(X[g, X_X1])
                X[g, X_COS] = math.cos(X[g, X_X1])
        if coupled:
            for g in range(n_j):
                tau = 0.0
                for nb in (g - 1, g + 1):
                    if 0 <= nb < n_j:
                        tau -= coupling_term(k_c, d_c, X[g, X_X1], X[g, X_X2], X[nb, X_X1], X[nb, X_X2])
                held[g] = tau / PP[g, PP_INERTIA]
        for g in range(n_j):
            kF = PP[g, PP_KF]
            A = kF * (u_l[g] - u_r[g])
            B = kF * (u_l[g] + u_r[g]) * PP[g, PP_Q1]
            C = A * PP[g, PP_Q0] + PP[g, PP_A_RAND] * rand[p, g]
            if coupled:
                C = C + held[g]
            Aq2 = A * PP[g, PP_Q2]
            substeps = int(PP[g, PP_SUBSTEPS])
            h = dt / substeps
            th, om, sn, cs = _plant_step(PP[g, PP_DAMP], PP[g, PP_A_SIN], PP[g, PP_A_SGN], substeps, X[g, X_X1],
                                         X[g, X_X2], X[g, X_SIN], X[g, X_COS], B, C, Aq2, h, 0.5 * h, h / 6.0)
            X[g, X_X1] = th
            X[g, X_X2] = om
            X[g, X_SIN] = sn
            X[g, X_COS] = cs

