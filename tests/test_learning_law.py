"""barrier_rim: reference-indexed memory, learned initial-error term, Q-filter.

The closed-loop tests run the real plant (1)-(6) with the Section VI disturbance on a shorter
horizon (T = 3 s) so that a dozen trials per law take seconds; the full 40/100-trial figures
come from ``pam_bench_law``.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

from pam_core.ilc.controllers import TrialSpec, make_controller
from pam_core.ilc.controllers.barrier_rim import (FIELDS, ReferenceIndexedBarrierController, gaussian_kernel,
                                             memory_key, zero_phase_filter)
from pam_offline.bench_law import per_trial
from pam_offline.config import load_config
from pam_offline.runner import build, run_batch, run_trial
from pam_core.reference.trajectories import paper_pair

SHORT = TrialSpec(T=3.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
STORE_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")      # what the weights store accepts


def short_config(controller: str, trials: int, **params):
    return load_config(None, controller=controller, trials=trials, controller_params=params, spec=SHORT)


# -- closed loop: the constraint and the improvement ------------------------------------------

@pytest.fixture(scope="module")
def short_runs():
    seeds, trials = [0, 1], 12
    paper = per_trial(run_batch(short_config("barrier", trials), seeds), trials)
    new = per_trial(run_batch(short_config("barrier_rim", trials), seeds), trials)
    return paper, new


def test_barrier_rim_keeps_eps1_inside_the_barrier_without_a_guard_clip_in_every_trial(short_runs):
    _, new = short_runs
    for r in new:
        assert r["status"] == ["ok"], f"trial {r['k']}: {r['status']}"
        assert r["constraint_ok"] and r["J"]["worst"] < SHORT.b_eps


def test_barrier_rim_tracks_far_better_than_the_paper_law_after_a_few_trials(short_runs):
    paper, new = short_runs
    for k in (10, 11):              # the 6th trial of each reference
        assert new[k]["max_e1"]["worst"] < paper[k]["max_e1"]["worst"] / 5.0, (k, new[k], paper[k])
        assert new[k]["rms_e1"]["worst"] < paper[k]["rms_e1"]["worst"] / 5.0
        assert new[k]["tv_u"]["worst"] <= paper[k]["tv_u"]["worst"]
        assert new[k]["max_u"]["worst"] <= paper[k]["max_u"]["worst"]
    # and it keeps learning: the last trials beat the first ones of the same reference
    assert new[10]["max_e1"]["worst"] < new[2]["max_e1"]["worst"]
    assert new[11]["max_e1"]["worst"] < new[3]["max_e1"]["worst"]


def test_one_lane_and_many_lanes_run_the_same_law():
    cfg = short_config("barrier_rim", 3)
    lanes = run_batch(cfg, [4, 5])
    for lane, seed in enumerate([4, 5]):
        cfg.seed = seed
        plant, ctrl, valves = build(cfg)
        for k in range(3):
            one = run_trial(cfg, plant, ctrl, valves, k).metrics
            many = lanes[lane]["trials"][k]
            for m in ("J", "max_e1", "rms_e1", "tv_u", "max_u"):
                assert one[m] == pytest.approx(many[m], rel=1e-7, abs=1e-12), (seed, k, m)


# -- the memory: keyed per reference, persisted, restored -------------------------------------

def test_each_trial_learns_into_the_memory_of_its_own_reference_only():
    cfg = short_config("barrier_rim", 3)
    plant, ctrl, valves = build(cfg)
    names = [t.name for t in paper_pair().trajectories]
    keys = [memory_key(n) for n in names]
    run_trial(cfg, plant, ctrl, valves, 0)                      # reference 0
    after0 = ctrl.memory()
    assert {n.split(".", 1)[1] for n in after0} == {keys[0]}
    assert np.any(after0[f"eta.{keys[0]}"] != 0.0) and np.any(after0[f"theta.{keys[0]}"] != 0.0)
    run_trial(cfg, plant, ctrl, valves, 1)                      # reference 1: a memory of its own
    after1 = ctrl.memory()
    assert {n.split(".", 1)[1] for n in after1} == set(keys)
    for f in FIELDS:                                            # reference 0's memory untouched
        np.testing.assert_array_equal(after1[f"{f}.{keys[0]}"], after0[f"{f}.{keys[0]}"])
    assert all(STORE_NAME.match(n) for n in after1)
    # trial 2 (reference 0) starts from what trial 0 left, read through sat (46)
    ref2 = cfg.trajectories.samples(2, SHORT.T, SHORT.dt)
    ctrl.begin_trial(2, ref2, 0.75)
    eta_bar = ctrl.params["eta_bar"]
    np.testing.assert_allclose(np.asarray(ctrl._eta_prev).reshape(-1),
                               np.clip(after0[f"eta.{keys[0]}"], -eta_bar, eta_bar).reshape(-1))


def test_memory_round_trip_through_npz_resumes_every_reference_exactly(tmp_path):
    cfg = short_config("barrier_rim", 5)
    plant, ctrl, valves = build(cfg)
    for k in range(4):
        run_trial(cfg, plant, ctrl, valves, k)
    path = tmp_path / "memory.npz"
    np.savez(path, **ctrl.memory())
    with np.load(path, allow_pickle=False) as z:
        arrays = {n: z[n] for n in z.files}
    fresh = make_controller("barrier_rim", None, cfg.spec)
    fresh.load_memory(arrays, 3)
    assert fresh.k == 3
    for n, a in ctrl.memory().items():
        np.testing.assert_array_equal(fresh.memory()[n], a)
    plant2, _, valves2 = build(cfg)
    plant2.resets = 4                  # the restarted plant's 5th trial: same x1(0), same rand_1
    for k in (4, 5):                   # one trial of each reference after the "restart"
        a = run_trial(cfg, plant, ctrl, valves, k)
        b = run_trial(cfg, plant2, fresh, valves2, k)
        np.testing.assert_array_equal(a.trace["u"], b.trace["u"])
        assert a.metrics == b.metrics


def test_load_memory_refuses_incomplete_misshapen_or_foreign_entries():
    ctrl = make_controller("barrier_rim", None, SHORT)
    n = SHORT.samples
    good = {"eta.a": np.zeros((ctrl.rbf.m, n)), "varpi.a": np.zeros(n), "epsN.a": np.zeros(n),
            "theta.a": np.zeros((3, n))}
    ctrl.load_memory(good, 0)
    with pytest.raises(ValueError, match="lacks"):
        ctrl.load_memory({k: v for k, v in good.items() if k != "theta.a"}, 0)
    with pytest.raises(ValueError, match="shape"):
        ctrl.load_memory({**good, "varpi.a": np.zeros(n - 1)}, 0)
    with pytest.raises(ValueError, match="unexpected"):
        ctrl.load_memory({**good, "eta": np.zeros((ctrl.rbf.m, n))}, 0)
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.load_memory({**good, "epsN.a": np.full(n, np.nan)}, 0)


def test_memory_keys_are_store_safe_and_keep_distinct_names_apart():
    names = ["paper_even_0.5cos(0.4pi t)", "a b", "a_b", "a/b", "", "x" * 200, "slow"]
    keys = [memory_key(n) for n in names]
    assert len(set(keys)) == len(keys)
    assert memory_key("slow") == "slow"
    for k in keys:
        assert re.fullmatch(r"[A-Za-z0-9_-]{1,64}", k)
        assert STORE_NAME.match(f"theta.{k}")


# -- the Q-filter ------------------------------------------------------------------------------

def test_q_filter_is_zero_phase_with_unit_dc_gain_and_minus_3_db_at_its_cutoff():
    dt, fc = 1e-3, 5.0
    kernel = gaussian_kernel(fc, dt)
    assert kernel.sum() == pytest.approx(1.0) and np.all(kernel > 0.0)
    np.testing.assert_allclose(kernel, kernel[::-1])
    t = np.arange(0, 8.0 + dt / 2, dt)
    mid = (t > 2.0) & (t < 6.0)

    def through(f):
        x = np.sin(2 * np.pi * f * t + 0.3)
        y = zero_phase_filter(x, kernel, axis=-1)
        # least-squares gain and phase of y against the input's in-phase and quadrature parts
        basis = np.stack([np.sin(2 * np.pi * f * t[mid] + 0.3), np.cos(2 * np.pi * f * t[mid] + 0.3)], 1)
        a, b = np.linalg.lstsq(basis, y[mid], rcond=None)[0]
        return np.hypot(a, b), np.arctan2(b, a)

    for f in (0.2, 1.0, fc, 12.0):
        gain, phase = through(f)
        assert abs(phase) < 1e-6, (f, phase)                   # zero phase: no delay
        expected = 2.0 ** (-0.5 * (f / fc) ** 2)                # Gaussian: 1/sqrt(2) at fc
        assert gain == pytest.approx(expected, rel=2e-3), f
    assert through(fc)[0] == pytest.approx(1 / np.sqrt(2), rel=2e-3)
    assert through(0.2)[0] > 0.999 and through(30.0)[0] < 1e-4      # 6 fc: 2^-18, kernel cut at 4 sigma
    # a causal filter of the same length would delay by half its length; this one keeps the peak
    x = np.exp(-0.5 * ((t - 4.0) / 0.2) ** 2)
    assert np.argmax(zero_phase_filter(x, kernel, axis=-1)) == np.argmax(x)


def test_q_filter_keeps_end_values_and_never_raises_a_profile_peak():
    kernel = gaussian_kernel(5.0, 1e-3)
    rng = np.random.default_rng(3)
    prof = np.cumsum(rng.normal(size=(4, 3001)), axis=1) * 1e-2
    out = zero_phase_filter(prof, kernel, axis=-1)
    np.testing.assert_allclose(out[:, 0], prof[:, 0], atol=1e-12)
    np.testing.assert_allclose(out[:, -1], prof[:, -1], atol=1e-12)
    inner = slice(len(kernel), -len(kernel))
    assert np.all(np.max(np.abs(out[:, inner]), axis=1) <= np.max(np.abs(prof), axis=1) + 1e-12)
    # lanes on the last axis, time on axis -2 (the batch layout) give the same numbers
    lanes = zero_phase_filter(prof.T[None], kernel, axis=-2)[0].T
    np.testing.assert_allclose(lanes, out, atol=1e-12)


def test_q_filter_smooths_only_the_lanes_that_learned():
    cfg = short_config("barrier_rim", 1)
    _, ctrl, _ = build(cfg, seeds=[0, 1])
    ref = cfg.trajectories.samples(0, SHORT.T, SHORT.dt)
    ctrl.begin_trial(0, ref, np.full(2, ref.x1d[0]))          # e1(0) = 0: eps1 = e1
    for i in range(SHORT.samples):
        ctrl.step(i, ref.x1d[i] + 0.01 * np.sin(40.0 * i * SHORT.dt) * np.ones(2), ref.x2d[i] * np.ones(2))
    raw = np.asarray(ctrl._varpi_new).copy()
    ctrl.end_trial(learn=np.array([True, False]))
    varpi = ctrl.memory()[f"varpi.{memory_key(ref.name)}"]
    np.testing.assert_allclose(varpi[:, 0], zero_phase_filter(raw[:, 0], ctrl._kernel, -1), atol=1e-12)
    assert np.all(varpi[:, 1] == 0.0)


# -- parameters --------------------------------------------------------------------------------

def test_every_new_parameter_has_a_range_and_a_description_and_bad_values_are_refused():
    base = {s.name for s in make_controller("barrier", None, SHORT).PARAMS}
    new = [s for s in ReferenceIndexedBarrierController.PARAMS if s.name not in base]
    assert {s.name for s in new} == {"gamma_4", "theta_bar", "theta_mode", "q_cutoff_hz"}
    for s in new:
        assert s.description and (s.choices or (s.low is not None and s.high is not None))
    for bad in ({"q_cutoff_hz": -1.0}, {"gamma_4": 1e9}, {"theta_mode": "nope"}, {"theta_bar": float("nan")}):
        with pytest.raises(ValueError):
            make_controller("barrier_rim", bad, SHORT)
    off = make_controller("barrier_rim", {"q_cutoff_hz": 0.0}, SHORT)
    assert off._kernel is None
