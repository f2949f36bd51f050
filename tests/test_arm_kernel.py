"""An arm on the compiled kernel (pam_offline.kernel.KernelArm: lanes = joints x seeds): it equals the
exact arm (pam_core.arm) within the kernel's tolerance, coupled or not, through aborted and diverged
trials (the one end) and with barrier_rim's memories per joint and reference; an uncoupled kernel arm
is N lone kernel joints (joint j on stream j) and a one-joint arm today's kernel, bit for bit; many
seeds at once equal one run per seed bit for bit; the per-sample stages called one sample at a time
equal the compiled trial bit for bit; pam_offline's --engine picks it for an arm."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pam_core.arm import Coupling
from pam_core.ilc.controllers import TrialSpec
from pam_offline import cli
from pam_offline.arm_config import ArmConfig, load_arm_config
from pam_offline.arm_runner import run_arm_experiment, with_run
from pam_offline.config import load_config
from pam_offline.kernel import (KernelLanes, LaneResults, LaneState, Memories, kernel_arm, run_kernel_arm_batch,
                                run_kernel_experiment)
from pam_offline.runner import load_trace
from test_arm import THREE_JOINTS

# test_arm's three joints, in one trial of 2 s, coupled, the elbow's references of another period (3)
ARM = THREE_JOINTS.replace("seed: 5\n", "seed: 5\ntrial: {rate_hz: 1000.0, T: 2.0, t_delta: 1.0, b_eps: 0.15}\n"
                           "arm: {coupling_stiffness: 0.5, coupling_damping: 0.05}\n").replace(
    "        - {type: sinusoids, name: slow, terms: [{amplitude: 0.8, frequency_hz: 0.1}]}\n",
    "        - {type: sinusoids, name: slow, terms: [{amplitude: 0.8, frequency_hz: 0.1}]}\n"
    "        - {type: sinusoids, name: calm2, terms: [{amplitude: 0.5, frequency_hz: 0.2}]}\n")


def _arm(tmp_path, text=ARM, **kw):
    path = tmp_path / "arm.yaml"
    path.write_text(text)
    return load_arm_config(str(path), **kw)


def _with_joint(cfg, j, **changes):
    joints = list(cfg.joints)
    joints[j] = __import__("dataclasses").replace(joints[j], **changes)
    joints[j].validate()
    return ArmConfig(list(cfg.names), joints, cfg.coupling)


def assert_close(kernel_entry, exact_entry, where):
    assert set(kernel_entry) == set(exact_entry), where
    for key, want in exact_entry.items():
        got = kernel_entry[key]
        if key == "joints":
            for a, b in zip(got, want):
                assert_close(a, b, (where, b["joint"]))
        elif isinstance(want, float) and not isinstance(want, bool):
            assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want, rel=1e-9, abs=1e-12), \
                (where, key, got, want)
        else:
            assert got == want, (where, key, got, want)


def assert_arm_close(kernel, exact):
    assert kernel["engine"] == "kernel" and exact["engine"] == "exact"
    assert len(kernel["trials"]) == len(exact["trials"])
    for a, b in zip(kernel["trials"], exact["trials"]):
        assert_close(a, b, b["k"])


@pytest.mark.parametrize("law", ["barrier", "barrier_rim", "pid"])
def test_a_coupled_kernel_arm_equals_the_exact_arm_to_1e9(tmp_path, law):
    cfg = _arm(tmp_path, controller=law)
    assert cfg.coupling.active
    exact, _, _ = run_arm_experiment(cfg)
    kernel, arm, _ = run_arm_experiment(cfg, engine="kernel")
    assert arm is None
    assert_arm_close(kernel, exact)
    assert all(t["status"] == "ok" for t in exact["trials"])
    # the coupling and the learning change the figures (equality is not that of identical joints or trials)
    free, _, _ = run_arm_experiment(ArmConfig(cfg.names, cfg.joints, Coupling()), engine="kernel")
    assert free["trials"][1]["joints"][1]["J"] != kernel["trials"][1]["joints"][1]["J"]
    assert len({round(t["joints"][0]["max_e1"], 9) for t in exact["trials"]}) == 3


def test_the_kernel_arms_traces_equal_the_exact_arms(tmp_path):
    cfg = _arm(tmp_path, trials=2)
    run_arm_experiment(cfg, out_dir=str(tmp_path / "exact"))
    run_arm_experiment(cfg, out_dir=str(tmp_path / "kernel"), engine="kernel")
    for name in cfg.names:
        for k in range(2):
            a = load_trace(str(tmp_path / "kernel" / "joints" / name / "traces" / f"trial_{k:03d}.npz"))
            b = load_trace(str(tmp_path / "exact" / "joints" / name / "traces" / f"trial_{k:03d}.npz"))
            assert set(a) == set(b) and len(a["x1"]) == 2001
            for f in b:
                assert a[f] == pytest.approx(b[f], rel=1e-9, abs=1e-12), (name, k, f)
    joint = json.loads((tmp_path / "kernel" / "joints" / "elbow" / "summary.json").read_text())
    assert joint["engine"] == "kernel" and joint["joint"] == "elbow"


def test_a_joints_guard_fault_ends_the_kernel_arms_trial_as_the_exact_arm_ends_it(tmp_path):
    # the elbow's wide guard margin aborts; the other joints are stopped there, nothing is learned
    cfg = _with_joint(_arm(tmp_path, trials=3), 2, controller_params={"guard_margin": 0.97})
    exact, _, _ = run_arm_experiment(cfg)
    kernel, _, _ = run_arm_experiment(cfg, engine="kernel")
    assert "aborted" in {t["status"] for t in exact["trials"]}
    stopped = [e for t in exact["trials"] for e in t["joints"] if e["reason"].startswith("the trial ended at sample")]
    assert stopped and all("joint 2 (elbow): barrier margin" in e["reason"] for e in stopped)
    assert_arm_close(kernel, exact)


def test_a_joint_that_diverges_ends_the_kernel_arms_trial_as_the_exact_arm_ends_it(tmp_path):
    from pam_core.ilc.safety import StateLimits

    cfg = _with_joint(_arm(tmp_path, trials=2, controller="pid"), 1, limits=StateLimits(angle=0.75, velocity=20.0))
    exact, _, _ = run_arm_experiment(cfg)
    kernel, _, _ = run_arm_experiment(cfg, engine="kernel")
    assert "diverged" in {t["status"] for t in exact["trials"]}
    assert_arm_close(kernel, exact)


def test_an_uncoupled_kernel_arm_equals_each_joint_alone_on_the_kernel_on_its_stream_bit_for_bit(tmp_path):
    cfg = _arm(tmp_path, text=ARM.replace("arm: {coupling_stiffness: 0.5, coupling_damping: 0.05}\n", ""),
               controller="barrier_rim")
    assert not cfg.coupling.active
    kernel, _, _ = run_arm_experiment(cfg, engine="kernel")
    for j, joint_cfg in enumerate(cfg.joints):
        lanes = KernelLanes(joint_cfg, [joint_cfg.seed], stream=j)
        alone = [lanes.trial(k)[0][0] for k in range(cfg.trials)]
        assert [{f: v for f, v in t["joints"][j].items() if f != "joint"} for t in kernel["trials"]] == alone


def test_a_one_joint_arm_on_the_kernel_is_todays_kernel_bit_for_bit():
    cfg = load_config(None, controller="barrier", trials=3, seed=2)
    cfg.spec = TrialSpec(T=2.0, dt=1e-3, t_delta=1.0, b_eps=0.15)
    today = run_kernel_experiment(cfg)
    summary, _, _ = run_arm_experiment(ArmConfig(["only"], [cfg], Coupling()), engine="kernel")
    assert [{f: v for f, v in t["joints"][0].items() if f != "joint"} for t in summary["trials"]] == today["trials"]


def test_many_seeds_of_a_kernel_arm_at_once_equal_one_run_per_seed_bit_for_bit(tmp_path):
    cfg = _arm(tmp_path, trials=2)
    seeds = [5, 9, 12]
    batch = run_kernel_arm_batch(cfg, seeds)
    for seed, summary in zip(seeds, batch):
        one, _, _ = run_arm_experiment(with_run(cfg, seed, 2), engine="kernel")
        assert summary["seed"] == seed
        assert summary["trials"] == one["trials"]
        assert {k: v for k, v in summary.items() if k not in ("trials", "wall_s")} == \
            {k: v for k, v in one.items() if k not in ("trials", "wall_s")}


def test_the_stages_called_one_sample_at_a_time_equal_the_compiled_trial_bit_for_bit(tmp_path):
    # what the ILC node runs: begin_lanes, then sample_stage (and here plant_stage) per sample, finish_lanes
    from pam_offline.kernel import load_stages

    kernel_jit = load_stages()

    cfg = _arm(tmp_path, trials=2)
    whole, stepped = kernel_arm(cfg, [5, 6]), kernel_arm(cfg, [5, 6])
    for k in range(2):
        res_whole, _, _ = whole.trial(k)
        refs = stepped.references(k)
        x1_0 = np.concatenate([np.asarray(j.plant.reset(), dtype=float) for j in stepped.joints])
        rand = np.zeros((stepped.lanes, stepped.n - 1))
        for g, row in zip([g for j in stepped.joints for g in j.plant._rand_streams], rand):
            g.random(stepped.n - 1, out=row)
        keys = tuple(j.memory_key(r.name) for j, r in zip(stepped.joints, refs))
        mem, new = stepped._memory(keys)
        learned, fresh = Memories(**mem), Memories(**new)
        tables, rbf = stepped.tables(refs)
        st = LaneState.empty(stepped.lanes, stepped.m)
        kernel_jit.begin_lanes(stepped.params, stepped.layout, tables, x1_0, st)
        for i in range(stepped.n):
            kernel_jit.sample_stage(k, i, stepped.params, stepped.layout, tables, rbf, learned, fresh, st,
                                    st.x1.copy(), st.x2.copy())
            if i < stepped.n - 1:
                kernel_jit.plant_stage(i, stepped.params, stepped.layout, tables, rbf, learned, fresh, st, rand)
        res = LaneResults.empty(stepped.lanes, 0, stepped.G)
        kernel_jit.finish_lanes(st, res)
        for f in LaneResults._fields[:-1]:
            assert np.array_equal(getattr(res, f), getattr(res_whole, f), equal_nan=True), (k, f)
        stepped._end_trial(keys[0] if stepped.G == 1 else keys, res.status == 0)
    for f in Memories._fields:
        assert np.array_equal(stepped._memory(keys)[0][f], whole._memory(keys)[0][f]), f
    # the node's calls are of the types the warm-up compiles (one signature each: nothing compiles again)
    assert all(len(f.signatures) == 1 for f in (kernel_jit.begin_lanes, kernel_jit.sample_stage,
                                                 kernel_jit.plant_stage, kernel_jit.finish_lanes))


def test_pam_offline_runs_an_arm_on_the_engine_asked_and_refuses_the_kernel_for_a_law_it_does_not_cover(
        tmp_path, capsys):
    path = tmp_path / "arm.yaml"
    path.write_text(ARM)
    for engine, want in (("kernel", "kernel"), ("auto", "kernel"), ("exact", "exact")):
        out = tmp_path / engine
        assert cli.main(["--config", str(path), "--trials", "1", "--engine", engine, "--out", str(out), "--quiet"]) == 0
        assert json.loads((out / "summary.json").read_text())["engine"] == want
    other = tmp_path / "pd.yaml"
    other.write_text(ARM.replace("  - {name: upper_arm, plant: {J: 12.0}", "  - {name: upper_arm, controller: "
                                                                             "{name: pd_ilc}, plant: {J: 12.0}"))
    capsys.readouterr()
    assert cli.main(["--config", str(other), "--trials", "1", "--engine", "kernel", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pd_ilc" in err[0] and "--engine kernel" in err[0], err
    out = tmp_path / "pd_auto"
    assert cli.main(["--config", str(other), "--trials", "1", "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "summary.json").read_text())["engine"] == "exact"
