"""The paper's Section VI claims, reproduced offline with the nodes' core code."""
import json
import math
import subprocess

import numpy as np
import pytest

from pam_offline.config import load_config
from pam_offline.runner import load_trace, run_batch, run_experiment


@pytest.fixture(scope="module")
def barrier30():
    summary, _, _ = run_experiment(load_config(controller="barrier", trials=30, seed=0))
    return summary["trials"]


@pytest.fixture(scope="module")
def pid30():
    summary, _, _ = run_experiment(load_config(controller="pid", trials=30, seed=0))
    return summary["trials"]


def test_barrier_ilc_keeps_J_below_b_eps_in_every_one_of_30_trials(barrier30):
    assert len(barrier30) == 30
    assert all(t["status"] == "ok" for t in barrier30)
    assert all(t["J"] < 0.15 and t["constraint_ok"] for t in barrier30)


def test_barrier_ilc_late_trials_track_clearly_better_than_early_ones(barrier30):
    early = np.mean([t["max_e1"] for t in barrier30[:4]])
    late = np.mean([t["max_e1"] for t in barrier30[-4:]])
    assert late < 0.75 * early
    early_rms = np.mean([t["rms_e1"] for t in barrier30[:4]])
    late_rms = np.mean([t["rms_e1"] for t in barrier30[-4:]])
    assert late_rms < 0.8 * early_rms


def test_barrier_ilc_beats_pid_by_a_wide_margin_over_t_delta_to_T(barrier30, pid30):
    late_barrier = max(t["max_e1"] for t in barrier30[-4:])
    pid = min(t["max_e1"] for t in pid30)
    assert late_barrier < pid / 3


def test_as_printed_pd_ilc_diverges_and_the_runner_carries_on():
    summary, _, _ = run_experiment(load_config(controller="pd_ilc", trials=4, seed=0))
    trials = summary["trials"]
    assert len(trials) == 4
    assert all(t["status"] == "diverged" and "beyond the limit" in t["reason"] for t in trials)
    assert all(math.isfinite(t["max_u"]) for t in trials)


@pytest.mark.ros
def test_offline_cli_writes_summary_and_traces_in_the_documented_format(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(["pam_offline", "--controller", "barrier", "--trials", "2", "--seed", "3",
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "trial   2/2" in proc.stdout
    s = json.loads((out / "summary.json").read_text())
    for key in ("controller", "seed", "dt", "T", "t_delta", "b_eps", "trials"):
        assert key in s
    assert (s["controller"], s["seed"], s["dt"], s["T"], s["t_delta"], s["b_eps"]) == ("barrier", 3, 1e-3, 7.0, 1.0, 0.15)
    entry = s["trials"][1]
    for key in ("k", "x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "constraint_ok", "status"):
        assert key in entry
    tr = load_trace(str(out / "traces" / "trial_001.npz"))
    assert set(tr) == {"t", "x1", "x2", "x1d", "x2d", "e1", "e2", "e1s", "e2s", "eps1", "eps2", "u", "u_l", "u_r"}
    assert len(tr["t"]) == 7001
    late = tr["t"] >= 1.0
    assert np.max(np.abs(tr["e1"][late])) == pytest.approx(entry["max_e1"], rel=1e-12)
    assert np.max(np.abs(tr["eps1"])) == pytest.approx(entry["J"], rel=1e-12)
    assert tr["eps1"][0] == 0.0 and tr["x1"][0] == pytest.approx(entry["x1_0"])
    assert tr["u_l"] - tr["u_r"] == pytest.approx(2 * tr["u"])           # (1) unclipped


@pytest.mark.ros
def test_offline_cli_refuses_a_bad_parameter_with_its_reason():
    proc = subprocess.run(["pam_offline", "--trials", "1", "--set", "gamma_1=-5"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "gamma_1=-5.0: below the allowed range" in proc.stderr


def test_batch_runner_vectorised_over_seeds_equals_one_run_per_seed():
    cfg = load_config(controller="barrier", trials=3)
    batch = run_batch(cfg, seeds=[11, 12], trials=3)
    for lane, seed in enumerate([11, 12]):
        single, _, _ = run_experiment(load_config(controller="barrier", trials=3, seed=seed))
        for a, b in zip(batch[lane]["trials"], single["trials"]):
            for key in ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u"):
                assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-12), (seed, a["k"], key)


def test_batch_runner_equals_one_run_per_seed_when_lanes_stop_at_different_samples():
    # the as-printed PD-ILC (76) drives each seed out of its limits at its own sample: the batch
    # must stop each lane there, compute its metrics over the samples it ran only, and learn (76
    # learns from a diverged trial) exactly as the one-lane runner does
    seeds = [3, 4, 5]
    cfg = load_config(controller="pd_ilc", trials=3)
    batch = run_batch(cfg, seeds=seeds, trials=3)
    stops = set()
    for lane, seed in enumerate(seeds):
        single, results, _ = run_experiment(load_config(controller="pd_ilc", trials=3, seed=seed), keep_traces=True)
        for a, b, res in zip(batch[lane]["trials"], single["trials"], results):
            assert (a["status"], a["reason"] != "") == (b["status"], b["reason"] != "")
            for key in ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u"):
                assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-12, nan_ok=True), (seed, a["k"], key)
            stops.add(len(res.trace["t"]))
    assert len(stops) > 1, "the seeds should stop at different samples"


def test_metrics_of_many_lanes_at_once_equal_each_lane_over_the_samples_it_reached():
    from pam_core.ilc.metrics import trial_metrics

    t = np.arange(0.0, 2.0005, 1e-3)
    rng = np.random.default_rng(7)
    e1, e2, eps1, u = rng.normal(size=(4, len(t), 4))
    e1[1700, 2] = np.nan                      # a lane whose state went non-finite late
    reached = [len(t), 1500, 1800, 0]         # all, stopped after t_delta, NaN inside, nothing
    many = trial_metrics(t, e1, e2, eps1, u, 1.0, 0.15, reached=reached)
    for lane, n in enumerate(reached):
        one = trial_metrics(t[:n], e1[:n, lane], e2[:n, lane], eps1[:n, lane], u[:n, lane], 1.0, 0.15)
        for key, value in one.items():
            assert many[lane][key] == pytest.approx(value, rel=1e-12, nan_ok=True), (lane, key)
    assert math.isnan(many[2]["max_e1"]) and math.isnan(many[3]["J"]) and many[3]["constraint_ok"] is False
    # and by the definitions of the module doc, for the first lane
    late = t >= 1.0
    assert many[0]["J"] == pytest.approx(np.max(np.abs(eps1[:, 0])))
    assert many[0]["rms_e1"] == pytest.approx(np.sqrt(np.mean(e1[late, 0] ** 2)))
    assert many[0]["tv_u"] == pytest.approx(np.sum(np.abs(np.diff(u[:, 0]))))
