"""The compiled kernel (pam_offline.kernel) computes what the scalar path (run_experiment on the core
objects) computes: every per-trial entry of summary.json to 1e-9, on the same seeds, for each law it
covers, with learning, valve saturation and slew, aborted and diverged trials; and pam_offline says
which engine ran."""
from __future__ import annotations

import json
import math
import os
import re

import pytest

from pam_core.actuation import ValveLimits
from pam_core.ilc.controllers import TrialSpec
from pam_core.ilc.safety import StateLimits
from pam_offline import cli
from pam_offline.config import load_config
from pam_offline.kernel import KERNEL_CONTROLLERS, run_kernel_batch, run_kernel_experiment, run_kernel_parallel
from pam_offline.runner import load_trace, run_experiment


def short(controller, trials=4, seed=3, **changes):
    cfg = load_config(None, controller=controller, trials=trials, seed=seed)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=changes.pop("b_eps", 0.15))
    for key, value in changes.items():
        setattr(cfg, key, value)
    cfg.validate()
    return cfg


def assert_same_trials(kernel_trials, exact_trials):
    assert len(kernel_trials) == len(exact_trials)
    for a, b in zip(kernel_trials, exact_trials):
        assert set(a) == set(b)
        for key, want in b.items():
            got = a[key]
            if isinstance(want, float):
                if math.isnan(want):
                    assert math.isnan(got), (b["k"], key)
                else:
                    assert got == pytest.approx(want, rel=1e-9, abs=1e-12), (b["k"], key, got, want)
            else:
                assert got == want, (b["k"], key)


@pytest.mark.parametrize("controller", KERNEL_CONTROLLERS)
def test_kernel_equals_scalar_path_to_1e9_on_the_same_seed(controller):
    cfg = short(controller, trials=5)
    exact, _, _ = run_experiment(cfg)
    kernel = run_kernel_experiment(short(controller, trials=5))
    assert kernel["engine"] == "kernel"
    assert_same_trials(kernel["trials"], exact["trials"])
    assert all(t["status"] == "ok" for t in exact["trials"])
    # learning changed the trials (equality is not that of identical trials)
    assert len({round(t["max_e1"], 9) for t in exact["trials"]}) == 5


def test_kernel_equals_scalar_path_with_saturated_slew_limited_valves_and_substeps():
    changes = dict(valves=ValveLimits(v_min=0.0, v_max=4.0, rate_limit=200.0), substeps=3)
    exact, _, _ = run_experiment(short("barrier", **changes))
    kernel = run_kernel_experiment(short("barrier", **changes))
    assert sum(t["saturated"] for t in exact["trials"]) > 100
    assert_same_trials(kernel["trials"], exact["trials"])


def test_kernel_equals_scalar_path_on_aborted_and_diverged_trials():
    # a wide guard margin: the barrier guard aborts; a tight angle limit: PID diverges
    guard = dict(controller_params={"guard_margin": 0.97})
    exact, _, _ = run_experiment(short("barrier", **guard))
    kernel = run_kernel_experiment(short("barrier", **guard))
    assert "aborted" in {t["status"] for t in exact["trials"]}
    assert_same_trials(kernel["trials"], exact["trials"])
    lim = dict(limits=StateLimits(angle=0.75, velocity=20.0))
    exact, _, _ = run_experiment(short("pid", **lim))
    kernel = run_kernel_experiment(short("pid", **lim))
    assert "diverged" in {t["status"] for t in exact["trials"]}
    assert_same_trials(kernel["trials"], exact["trials"])


def test_kernel_batch_lanes_equal_one_scalar_run_per_seed():
    seeds = [0, 5, 11]
    cfg = short("barrier_rim", trials=3)
    lanes = run_kernel_batch(cfg, seeds)
    par = run_kernel_parallel(cfg, seeds, workers=2)
    for seed, lane, p in zip(seeds, lanes, par):
        exact, _, _ = run_experiment(short("barrier_rim", trials=3, seed=seed))
        assert lane["seed"] == seed
        assert_same_trials(lane["trials"], exact["trials"])
        assert p["trials"] == lane["trials"]


def test_kernel_traces_equal_the_scalar_traces(tmp_path):
    run_experiment(short("barrier", trials=2), out_dir=str(tmp_path / "exact"))
    run_kernel_experiment(short("barrier", trials=2), out_dir=str(tmp_path / "kernel"))
    for k in range(2):
        a = load_trace(str(tmp_path / "kernel" / "traces" / f"trial_{k:03d}.npz"))
        b = load_trace(str(tmp_path / "exact" / "traces" / f"trial_{k:03d}.npz"))
        assert set(a) == set(b)
        for f in b:
            assert a[f] == pytest.approx(b[f], rel=1e-9, abs=1e-12), f


def test_pam_offline_engine_is_in_summary_json_and_kernel_refuses_pd_ilc(tmp_path, capsys):
    for engine, want in (("kernel", "kernel"), ("exact", "exact"), ("auto", "kernel")):
        out = str(tmp_path / engine)
        assert cli.main(["--controller", "pid", "--trials", "2", "--engine", engine, "--out", out, "--quiet"]) == 0
        with open(os.path.join(out, "summary.json")) as fh:
            assert json.load(fh)["engine"] == want
    assert cli.main(["--controller", "pd_ilc", "--trials", "1", "--engine", "kernel"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pd_ilc" in err[0]


def test_kernel_equals_scalar_path_where_a_period_turns_the_joint_beyond_the_sine_series_range(tmp_path):
    # 12.5 Hz with a stiff PID from x1(0) = 1.5 rad: half a period turns the joint by up to 0.16 rad,
    # past SMALL_ANGLE, where the kernel's rotated sin gives way to libm's
    from pam_offline import kernel_jit

    changes = dict(limits=StateLimits(angle=2.5, velocity=200.0), controller_params={"lambda_p": 200.0},
                   start_pose_rad=1.5)
    cfg = short("pid", trials=2, **changes)
    cfg.spec = TrialSpec(T=2.0, dt=0.08, t_delta=1.0, b_eps=0.15)
    exact, _, _ = run_experiment(cfg, out_dir=str(tmp_path))
    kernel = run_kernel_experiment(cfg)
    assert_same_trials(kernel["trials"], exact["trials"])
    assert all(t["status"] == "ok" for t in exact["trials"])
    x2 = load_trace(str(tmp_path / "traces" / "trial_000.npz"))["x2"]
    assert 0.5 * cfg.spec.dt * max(abs(x2)) > kernel_jit.SMALL_ANGLE


def test_kernel_two_exp_form_is_used_for_the_paper_layout_and_a_centre_grid_takes_one_exp_each():
    from pam_offline.kernel import KernelLanes

    assert KernelLanes(short("barrier"), [3]).rbf_step is not None
    grid = dict(controller_params={"rbf_layout": "axis_x1x2", "rbf_m": 9})
    assert KernelLanes(short("barrier", **grid), [3]).rbf_step is None
    exact, _, _ = run_experiment(short("barrier", **grid))
    kernel = run_kernel_experiment(short("barrier", **grid))
    assert_same_trials(kernel["trials"], exact["trials"])


@pytest.mark.skipif(__import__("platform").libc_ver()[0] != "glibc", reason="bit equality is glibc's")
def test_kernel_tanh_is_glibc_tanh_to_the_bit():
    import numpy as np
    from pam_offline import kernel_jit

    x = np.concatenate([np.random.default_rng(0).normal(0.0, s, 20000) for s in (1e-17, 1e-6, 0.3, 1.0, 3.0, 30.0)]
                       + [np.array([0.0, -0.0, 1.0, -1.0, 22.0, -22.0, np.inf, -np.inf])])
    got = np.array([kernel_jit._tanh(v) for v in x])
    want = np.array([math.tanh(v) for v in x])
    assert np.array_equal(got.view(np.int64), want.view(np.int64))


def test_kernel_exp_is_within_an_ulp_of_libm_and_nan_stays_nan():
    import numpy as np
    from pam_offline import kernel_jit

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-700.0, 700.0, 50000), rng.normal(0.0, 3.0, 50000), [0.0, 1.0, -1.0, 699.0]])
    got = np.array([kernel_jit._exp(v) for v in x])
    want = np.array([math.exp(v) for v in x])
    assert np.max(np.abs(got - want) / np.spacing(want)) <= 1.0
    assert math.isnan(kernel_jit._exp(float("nan")))
    # outside |x| < 700 the value is not exp's, but the table is read within its bounds (an exponent
    # taken as an int64 would index NaN and these at INT64_MIN); the bounds-checked run below holds
    # them to that
    for v in (math.inf, -math.inf, 1e300, -1e300, 1e20):
        kernel_jit._exp(v)


def test_every_laws_trial_calls_the_one_signature_the_warm_up_compiles():
    # scripts/setup.sh warms the on-disk cache with load_kernel's call: a trial whose records had
    # other field types (an int for a float, a bool for an int) would compile the kernel again
    from pam_offline.kernel import load_kernel

    for controller in KERNEL_CONTROLLERS:
        run_kernel_experiment(short(controller, trials=1))
    assert len(load_kernel().signatures) == 1


def test_kernel_status_codes_name_the_statuses_of_the_summary():
    from pam_offline import kernel_jit
    from pam_offline.kernel import STATUS

    codes = (kernel_jit.OK, kernel_jit.ABORTED, kernel_jit.DIVERGED)
    assert [STATUS[c] for c in codes] == ["ok", "aborted", "diverged"]


@pytest.mark.ros
def test_every_kernel_test_passes_again_with_numbas_bounds_checks_on(tmp_path):
    # numba indexes without bounds checks: an index out of range reads or writes memory it does not
    # own, which crashes (or not) depending on the layout. The same tests, compiled afresh with checks
    # on, turn any such index into an IndexError.
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:rerunfailures",
                          __file__, "-k", "not bounds_checks"], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert re.search(r"^14 passed\b", run.stdout, re.M), run.stdout[-2000:]
