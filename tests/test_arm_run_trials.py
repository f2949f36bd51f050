"""The run_trials action's running figures of an arm's trial without processes
(pam_core.trial_run.ArmFigures): each joint's J and margin from its own columns of the arm's
signals blocks, as pam_core.trial_run.TrialFigures computes a lone joint's; the feedback's J is
the worst joint's, its margin the smallest, its sample the one every joint reached."""
from __future__ import annotations

import numpy as np

from pam_core.trial_run import ArmFigures, TrialFigures

DT, T_DELTA = 1e-3, 0.05


def lone_block(i, x1, x1d, margin):
    return {"i": i, "x1": x1, "x1d": x1d, "margin": margin}


def test_an_arms_figures_are_each_joints_lone_figures_and_the_worst_of_them():
    rng = np.random.default_rng(7)
    names = ("shoulder", "elbow", "wrist")
    blocks = []
    for start in (0, 100):
        i = np.arange(start, start + 100, dtype=float)
        blocks.append({n: lone_block(i, rng.normal(0.7, 0.05, 100), np.full(100, 0.7), rng.uniform(0.1, 0.2, 100))
                       for n in names})
    arm = ArmFigures(names, 0, DT, T_DELTA)
    lone = {n: TrialFigures(0, DT, T_DELTA) for n in names}
    for block in blocks:
        cols = {"i": block[names[0]]["i"], "k": np.zeros(100)}
        for n in names:
            cols.update({f"{n}.{f}": v for f, v in block[n].items() if f != "i"})
            lone[n].block(block[n])
        arm.block(cols)
    for n in names:
        assert arm.joints[n].j == lone[n].j and arm.joints[n].margin == lone[n].margin
    assert arm.j == max(f.j for f in lone.values()) and arm.margin == min(f.margin for f in lone.values())
    assert arm.sample == 199 and len({f.j for f in lone.values()}) == 3


def test_an_arms_figures_are_unknown_before_its_first_block_and_a_joint_at_its_reference_adds_nothing():
    arm = ArmFigures(("a", "b"), 0, DT, T_DELTA)
    assert arm.j != arm.j and arm.margin != arm.margin and arm.sample == -1
    i = np.arange(0, 10, dtype=float)
    off = 0.7 + 0.01 * np.sin(i)
    arm.block({"i": i, "a.x1": np.ones(10), "a.x1d": np.ones(10), "b.x1": off, "b.x1d": np.full(10, 0.7)})
    lone = TrialFigures(0, DT, T_DELTA)
    lone.block({"i": i, "x1": off, "x1d": np.full(10, 0.7)})
    assert arm.joints["a"].j == 0.0 and arm.j == lone.j > 0.0 and arm.sample == 9
    assert arm.margin != arm.margin         # no margin column: none
