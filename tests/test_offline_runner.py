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
