"""The control and learning laws, sample by sample: (38), (40)-(46), (76), (77)."""
import math

import numpy as np
import pytest

from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.controllers.barrier import sat
from pam_core.ilc.rbf import RbfLayer, activations, centres_for
from pam_core.reference.trajectories import paper_pair

SPEC = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)


def test_saturation_46_clips_each_component_to_its_bound():
    assert sat(np.array([-3.0, -0.5, 0.0, 0.7, 9.0]), 1.0) == pytest.approx([-1.0, -0.5, 0.0, 0.7, 1.0])
    assert sat(2.5, 3.0) == 2.5 and sat(-4.0, 3.0) == -3.0


def test_rbf_expansion_used_in_the_loop_equals_38_evaluated_directly():
    layer = RbfLayer(centres_for("diagonal"), [3.0, 2.0, 1.5, 2.5, 4.0])   # unequal widths too
    rng = np.random.default_rng(0)
    x1d, x2d, dx2d = rng.normal(size=(3, 50))
    K = layer.exponent_offsets(x1d, x2d, dx2d)
    for i in range(50):
        x1, x2 = rng.normal(size=2)
        X = np.array([x1, x2, x1d[i], x2d[i], dx2d[i]])
        direct = activations(X, layer.centres, layer.widths)
        q = x1 * x1 + x2 * x2
        looped = [math.exp(layer.a[j] * q + layer.b1[j] * x1 + layer.b2[j] * x2 + K[j][i]) for j in range(layer.m)]
        assert looped == pytest.approx(direct, rel=1e-12)


def test_diagonal_layout_spaces_five_centres_evenly_on_minus2_to_2():
    c = centres_for("diagonal", 5, -2, 2)
    assert c.shape == (5, 5)
    assert c[:, 0] == pytest.approx([-2, -1, 0, 1, 2])
    assert np.all(c == c[:, :1])


def test_barrier_first_sample_has_zero_tracked_errors_32_and_u_from_41_42():
    ref = paper_pair().samples(0, SPEC.T, SPEC.dt)
    ctrl = make_controller("barrier", None, SPEC)
    x1_0 = 0.75
    ctrl.begin_trial(0, ref, x1_0)
    u = ctrl.step(0, x1_0, 0.0)
    last = ctrl.last()
    assert last["eps1"] == pytest.approx(0.0, abs=1e-15) and last["eps2"] == pytest.approx(0.0, abs=1e-15)
    assert last["e1s"] == pytest.approx(x1_0 - 0.5)
    # with eps = 0 and eta_{-1} = 0: eta_0 = gamma_1 * 0 * psi = 0, so u_i = 0 and u_r = 0 (41)-(42)
    assert u == 0.0


def test_barrier_law_at_one_sample_matches_a_hand_evaluation_of_40_to_45():
    p = {"c": 5.0, "lambda_s": 5.0, "mu": 0.1, "gamma_1": 5.0, "gamma_2": 1.0, "gamma_3": 0.05}
    ref = paper_pair().samples(1, SPEC.T, SPEC.dt)
    ctrl = make_controller("barrier", p, SPEC)
    k, i, x1_0 = 3, 1200, 0.76
    x1, x2 = ref.x1d[i] + 0.05, ref.x2d[i] - 0.4   # inside the barrier: |eps1| = 0.05 < b_eps
    rng = np.random.default_rng(2)
    ctrl.load_memory({"eta": rng.normal(size=ctrl.eta.shape) * 30, "varpi": rng.normal(size=ctrl.varpi.shape) * 15,
                      "epsN": np.abs(rng.normal(size=ctrl.epsN.shape)) * 3}, last_trial=k - 1)
    prev_eta = np.clip(ctrl.eta[:, i], -20, 20)
    prev_varpi = np.clip(ctrl.varpi[i], -10, 10)
    prev_epsN = np.clip(ctrl.epsN[i], -2, 2)
    ctrl.begin_trial(k, ref, x1_0)
    u = ctrl.step(i, x1, x2)
    # by hand: t = 1.2 > t_delta so e1* = e2* = 0
    eps1, eps2 = x1 - ref.x1d[i], x2 - ref.x2d[i]
    s = 5.0 * eps1 + eps2
    X = np.array([x1, x2, ref.x1d[i], ref.x2d[i], ref.dx2d[i]])
    psi = activations(X, ctrl.rbf.centres, ctrl.rbf.widths)
    eta = prev_eta + 5.0 * s * psi                                      # (43)
    b2 = 0.15 ** 2
    u_i = -b2 * eps1 / (b2 - eps1 ** 2) ** 2 - 5.0 * s - eta @ psi     # (41)
    varpi = prev_varpi + 1.0 * s * x1 ** 2 * u_i                        # (44)
    epsN = prev_epsN + 0.05 * abs(s)                                    # (45)
    ups = 0.1 * (k + 1) * (k + 2)
    w = varpi * x1 ** 2 * u_i
    u_r = -w * math.tanh(s * w * ups) - epsN * math.tanh(s * epsN * ups)   # (42)
    assert ctrl.last()["u_i"] == pytest.approx(u_i, rel=1e-12)
    assert u == pytest.approx(u_i + u_r, rel=1e-12)                       # (40)


def test_barrier_never_evaluates_the_barrier_at_or_beyond_b_eps():
    ref = paper_pair().samples(0, SPEC.T, SPEC.dt)
    ctrl = make_controller("barrier", None, SPEC)
    ctrl.begin_trial(0, ref, 0.5)
    u = ctrl.step(500, 0.5 + 0.2, 0.0)   # |eps1| = 0.2 + ... > b_eps
    assert u == 0.0
    assert ctrl.fault is not None and "barrier margin" in ctrl.fault
    assert ctrl.last()["margin"] < 0


def test_barrier_learns_nothing_from_a_trial_it_must_not_learn_from():
    ref = paper_pair().samples(0, SPEC.T, SPEC.dt)
    ctrl = make_controller("barrier", None, SPEC)
    ctrl.begin_trial(0, ref, 0.6)
    for i in range(100):
        ctrl.step(i, 0.6 - 0.001 * i, 0.01)
    ctrl.end_trial(learn=False)
    assert not np.any(ctrl.eta) and not np.any(ctrl.varpi) and not np.any(ctrl.epsN)
    ctrl.begin_trial(0, ref, 0.6)
    for i in range(100):
        ctrl.step(i, 0.6 - 0.001 * i, 0.01)
    ctrl.end_trial(learn=True)
    assert np.any(ctrl.eta[:, :100]) and not np.any(ctrl.eta[:, 100:])


def test_pid_77_output():
    ref = paper_pair().samples(0, SPEC.T, SPEC.dt)
    ctrl = make_controller("pid", None, SPEC)
    ctrl.begin_trial(0, ref, 0.7)
    u0 = ctrl.step(0, 0.7, 0.0)
    assert u0 == pytest.approx(18.2 * (0.5 - 0.7) + 10 * (0.0 - 0.0))
    u1 = ctrl.step(1, 0.69, -0.1)
    integral = (0.5 - 0.7) * 1e-3
    assert u1 == pytest.approx(18.2 * (ref.x1d[1] - 0.69) + 0.5 * integral + 10 * (ref.x2d[1] + 0.1))


def test_pd_ilc_76_update_as_printed():
    ref = paper_pair().samples(0, SPEC.T, SPEC.dt)
    ctrl = make_controller("pd_ilc", None, SPEC)
    ctrl.begin_trial(0, ref, 0.7)
    xs = []
    for i in range(SPEC.samples):
        x1, x2 = 0.7 + 0.001 * i, 0.05
        xs.append((x1, x2))
        assert ctrl.step(i, x1, x2) == 0.5          # u_0 = u_k0, no feedback in the trial
    ctrl.end_trial(learn=True)
    lam_f = 2.0 ** -1
    x1 = np.array([x for x, _ in xs])
    expected = lam_f * 0.5 + (1 - lam_f) * 0.5 + 5 * (ref.x1d - x1) + 5 * (ref.x2d - 0.05)
    assert ctrl.memory()["u_ff"] == pytest.approx(expected)


def test_unknown_and_out_of_range_parameters_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="unknown parameter"):
        make_controller("barrier", {"gamma_9": 1.0}, SPEC)
    with pytest.raises(ValueError, match="lambda_s=-1.0: below the allowed range"):
        make_controller("barrier", {"lambda_s": -1.0}, SPEC)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("mpc", None, SPEC)
