"""pam_core.ilc.replay: the recorded samples of the trials that taught, fed to a fresh controller,
give exactly the memory the run learned (offline runs here; the ILC node's records in
tests/test_safety_kill_during_write.py and in pam_soak)."""
from __future__ import annotations

import numpy as np
import pytest

from pam_core.ilc.controllers import TrialSpec, controller_names, make_controller
from pam_core.ilc.replay import RecordedTrial, ReplayError, memory_difference, replay, replay_memory
from pam_offline.config import load_config
from pam_offline.runner import build, run_experiment, run_trial


def recorded(cfg, res) -> RecordedTrial:
    """What the offline runner gave the controller in one trial (its trace, x1(0), reference)."""
    return RecordedTrial(k=res.k, status=res.status, x1_0=res.x1_0, x1=res.trace["x1"], x2=res.trace["x2"],
                         reference=cfg.trajectories.samples(res.k, cfg.spec.T, cfg.spec.dt), u=res.trace["u"])


def assert_same_memory(replayed: dict, learned: dict) -> None:
    assert sorted(replayed) == sorted(learned)
    for name in learned:
        np.testing.assert_array_equal(replayed[name], learned[name], err_msg=name)
    assert set(memory_difference(learned, replayed).values()) <= {0.0}


@pytest.mark.parametrize("controller", controller_names())
def test_replaying_an_offline_runs_traces_reproduces_its_learned_memory_exactly(controller):
    cfg = load_config(None, controller=controller, trials=5, seed=4)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    _, results, ctrl = run_experiment(cfg, keep_traces=True)
    trials = [recorded(cfg, r) for r in results]
    if controller == "pd_ilc":
        # (76) as printed drives the plant out of its limits in trials 1 and 2, and learns from those too
        assert [r.status for r in results] == ["ok", "diverged", "diverged", "ok", "ok"]
        assert ctrl.learns_from_diverged
    assert_same_memory(replay_memory(controller, cfg.controller_params, cfg.spec, trials), ctrl.memory())


def test_trials_that_do_not_teach_are_not_fed_and_every_step_matches_the_run():
    # b_eps = 50 mrad: trial 1 of this seed reaches the barrier guard and is aborted (not learned)
    cfg = load_config(None, controller="barrier", trials=4, seed=3)
    cfg.spec = TrialSpec(T=1.0, dt=1e-3, t_delta=0.5, b_eps=0.05)
    plant, ctrl, valves = build(cfg)
    runs, learned = [], []
    for k in range(cfg.trials):
        runs.append(run_trial(cfg, plant, ctrl, valves, k))
        learned.append(ctrl.memory())
    assert [r.status for r in runs] == ["ok", "aborted", "ok", "ok"]
    steps = list(replay(cfg.controller, cfg.controller_params, cfg.spec, [recorded(cfg, r) for r in runs]))
    assert [(k, taught) for k, taught, _ in steps] == [(0, True), (1, False), (2, True), (3, True)]
    for (_, _, memory), after in zip(steps, learned):       # the memory after each trial, as the run had it
        assert_same_memory(memory, after)
    # the aborted trial stopped at the guard: fed anyway, it would not replay as a trial that taught
    bad = recorded(cfg, runs[1])
    bad.status = "ok"
    with pytest.raises(ReplayError, match="trial 1 .*controller fault at sample"):
        list(replay(cfg.controller, cfg.controller_params, cfg.spec, [recorded(cfg, runs[0]), bad]))


def test_a_record_that_does_not_match_its_run_is_refused_naming_the_sample():
    cfg = load_config(None, controller="barrier", trials=1, seed=1)
    cfg.spec = TrialSpec(T=1.0, dt=1e-3, t_delta=0.5, b_eps=0.15)
    _, results, _ = run_experiment(cfg, keep_traces=True)
    assert results[0].status == "ok"
    tr = recorded(cfg, results[0])
    tr.x2 = tr.x2.copy()
    tr.x2[200] += 1e-9                                    # one measured sample other than the run's
    with pytest.raises(ReplayError, match="trial 0: sample 200 replays to u ="):
        replay_memory(cfg.controller, None, cfg.spec, [tr])


def test_memory_difference_per_entry_with_absent_entries_as_zeros():
    ctrl = make_controller("barrier", None, TrialSpec(T=0.1, t_delta=0.05))
    a = ctrl.memory()
    b = {n: v.copy() for n, v in a.items()}
    b["varpi"][3] = -2.5
    b["extra"] = np.zeros(4)
    a["only_here"] = np.full(2, 0.25)
    assert memory_difference(a, b) == {"epsN": 0.0, "eta": 0.0, "extra": 0.0, "only_here": 0.25, "varpi": 2.5}
    assert memory_difference({"x": np.zeros(3)}, {"x": np.zeros(4)}) == {"x": float("inf")}
