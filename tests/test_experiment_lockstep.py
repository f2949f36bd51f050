"""The distributed stack runs the same maths as pam_offline: three lockstep trials over three node
processes and real DDS give the offline per-trial metrics, traces and learned weights."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from pam_bringup.experiment import run
from pam_bringup.processes import leftover_nodes
from pam_core.ilc.controllers import TrialSpec
from pam_core.ilc.weights_store import WeightStore
from pam_offline.config import load_config
from pam_offline.runner import load_trace, run_experiment

pytestmark = pytest.mark.ros

METRICS = ("x1_0", "J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u")


def short_config(controller="barrier", trials=3, seed=3):
    cfg = load_config(None, controller=controller, trials=trials, seed=seed)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)   # 2 s trials: the point is equality
    cfg.validate()
    return cfg


@pytest.fixture(scope="module")
def lockstep_and_offline(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("lockstep"))
    cfg = short_config()
    summary = run(cfg, "lockstep", out, quiet=True)
    offline, _, ctrl = run_experiment(short_config(), out_dir=os.path.join(out, "offline"))
    return out, summary, offline, ctrl


def test_three_lockstep_trials_equal_offline_metrics_to_1e9(lockstep_and_offline):
    _, summary, offline, _ = lockstep_and_offline
    assert [t["k"] for t in summary["trials"]] == [0, 1, 2]
    for node_trial, off_trial in zip(summary["trials"], offline["trials"]):
        assert node_trial["status"] == off_trial["status"] == "ok"
        assert node_trial["reference"] == off_trial["reference"]
        assert node_trial["saturated"] == off_trial["saturated"]
        assert node_trial["filled_samples"] == 0
        for m in METRICS:
            assert node_trial[m] == pytest.approx(off_trial[m], rel=1e-9, abs=1e-12), (node_trial["k"], m)
    # learning happened (the trials differ), so equality is not that of three identical trials
    assert len({round(t["J"], 9) for t in summary["trials"]}) == 3


def test_lockstep_summary_json_and_traces_are_in_the_offline_format(lockstep_and_offline):
    out, _, _, _ = lockstep_and_offline
    with open(os.path.join(out, "summary.json")) as fh:
        on_disk = json.load(fh)
    with open(os.path.join(out, "offline", "summary.json")) as fh:
        offline = json.load(fh)
    assert set(offline) - {"wall_s"} <= set(on_disk)
    assert on_disk["config"] == offline["config"]
    for k in range(3):
        node = load_trace(os.path.join(out, "traces", f"trial_{k:03d}.npz"))
        off = load_trace(os.path.join(out, "offline", "traces", f"trial_{k:03d}.npz"))
        assert set(node) == set(off)
        for f in off:
            np.testing.assert_allclose(node[f], off[f], rtol=1e-12, atol=1e-15, err_msg=f"trial {k} field {f}")


def test_every_trial_entry_of_summary_json_is_one_trial_summary_message_and_back(lockstep_and_offline):
    """No field of summary.json's entry is missing from the typed message (pam_contract.records)."""
    from pam_contract import records
    from pam_core import strict_json

    out, _, _, _ = lockstep_and_offline
    with open(os.path.join(out, "summary.json")) as fh:
        entries = json.load(fh)["trials"]
    for entry in entries:
        msg = records.summary_msg(entry)
        assert msg.verdict[0].lifecycle_status == "ended" and msg.controller_loop[0].states == entry["ilc_states"]
        assert not msg.plant_loop_due and "loop" not in entry              # lockstep: no plant loop figures
        assert strict_json.dumps(records.summary_from(msg)) == strict_json.dumps(entry)


def test_lockstep_writes_the_weights_the_offline_controller_learned(lockstep_and_offline):
    out, _, _, ctrl = lockstep_and_offline
    store = WeightStore(os.path.join(out, "weights"))
    assert [os.path.basename(p) for p in store.list()] == [f"trial_{k:06d}.weights.npz" for k in range(3)]
    rec = store.load_latest(controller="barrier", params=ctrl.learning_params(),
                            shapes={n: a.shape for n, a in ctrl.memory().items()})
    assert rec.k == 2
    for name, arr in ctrl.memory().items():
        np.testing.assert_allclose(rec.memory[name], arr, rtol=1e-12, atol=1e-15)


def test_lockstep_experiment_stops_every_node_cleanly(lockstep_and_offline):
    _, summary, _, _ = lockstep_and_offline
    assert summary["processes"] == {n: {"exit": 0, "stopped_by": "SIGINT"}
                                    for n in ("plant_node", "reference_node", "ilc_node")}
    assert leftover_nodes(summary["domain_id"]) == []


@pytest.mark.parametrize("controller", ["pid", "pd_ilc"])
def test_lockstep_equals_offline_for_the_baselines_including_a_diverging_trial(tmp_path, controller):
    summary = run(short_config(controller, trials=2, seed=1), "lockstep", str(tmp_path), quiet=True)
    offline, _, _ = run_experiment(short_config(controller, trials=2, seed=1))
    for node_trial, off_trial in zip(summary["trials"], offline["trials"]):
        assert (node_trial["status"], node_trial["reason"]) == (off_trial["status"], off_trial["reason"])
        for m in METRICS:
            assert node_trial[m] == pytest.approx(off_trial[m], rel=1e-9, abs=1e-12), (controller, node_trial["k"], m)
    if controller == "pd_ilc":      # (76) as printed has no feedback: the open-loop unstable joint leaves
        assert offline["trials"][1]["status"] == "diverged"
