"""The controller side of an arm, ROS-free (pam_core.ilc.arm_controller_side.ArmControllerSide):
fed the states of pam_core.arm's ArmPlant as a lockstep plant would send them, it computes what
pam_core.arm.Arm computes, bit for bit (every joint's commands, the arm's summary entry, what each
joint learned); a joint beyond its limits ends the trial of every joint with every valve at its
preload; its weights are stored per joint, resumed together, and a trial not stored for one joint
is stored for none."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import yaml

from pam_core import durable
from pam_core.arm import ArmPlant
from pam_core.ilc.arm_controller_side import ArmControllerSide
from pam_core.ilc.controller_side import ControllerConfig
from pam_core.ilc.weights_store import file_name
from pam_core.reference.arm_references import ArmSamples
from pam_core.trial_lifecycle import status_record
from pam_offline.arm_config import load_arm_config
from test_arm_reference import ARM4, NAMES

S, DT_NS = 1_000_000_000, 1_000_000
TRIAL_IDS = ["%016x" % (0xabc0 + k) for k in range(10)]
NODE = {"frozen_sensor_s": 0.25, "fresh_start": False, "archive_weights": False, "state_every": 10,
        "signals_block": 100}


def short_arm(tmp_path, T=2.0, coupling=None):
    data = yaml.safe_load(open(ARM4))
    data["trial"].update(T=T, t_delta=1.0)
    if coupling is not None:
        data["arm"] = coupling
    path = tmp_path / "arm.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_arm_config(str(path))


def side_of(cfg, weights_dir="", **node):
    configs = [ControllerConfig.from_values({**c.parameter_values(), **NODE, "weights_dir": weights_dir, **node})
               for c in cfg.joints]
    settings = {"sensor_timeout_s": 30.0, "auto_advance": True, "last_trial": -1}
    return ArmControllerSide(cfg.names, configs, settings)


def same(a, b) -> bool:
    """Equal to the bit (NaN equal to NaN): their JSON texts, floats in repr, are the same."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


class LockstepArm:
    """ArmPlant stepped on the side's commands, as plant_node in lockstep steps it."""

    def __init__(self, cfg, side):
        self.cfg, self.side = cfg, side
        arm = cfg.arm()
        self.plant = ArmPlant(arm.joints, arm.coupling, cfg.spec.dt, seed=cfg.seed)
        self.joints = arm.joints
        self.commands = []

    def trial(self, k: int, beyond=None):
        """Trial k: the reset, its status and reference, every state until the trial ends; the Finished."""
        spec, side = self.cfg.spec, self.side
        x1, x2 = self.plant.reset(), [0.0] * len(NAMES)
        start = (10 + 10 * k) * S
        refs = [j.trajectories.samples(k, spec.T, spec.dt) for j in self.joints]
        facts = {"x1_0": list(x1), "u_o": [j.plant.u_o for j in self.joints],
                 "valve_v_min": [j.valves.v_min for j in self.joints], "valve_v_max": [j.valves.v_max for j in self.joints]}
        status = status_record(k, "running", start_ns=start, T=spec.T, dt=spec.dt,
                               reference=",".join(r.name for r in refs), trial_id=TRIAL_IDS[k])
        assert side.trial_status(status) == ()
        assert side.reference(k, ArmSamples(tuple(NAMES), tuple(refs), facts), TRIAL_IDS[k]) == ()
        sent = []
        for i in range(spec.samples + 5):
            if beyond is not None and i == beyond[0]:
                x1 = list(x1)
                x1[beyond[1]] = 10.0
            outs = side.state(start + i * DT_NS, tuple(x1), tuple(x2), lambda st, a, b: sent.append((list(a), list(b))))
            done = [o.finished for o in outs if o.finished is not None]
            if done:
                self.commands.append(sent)
                return done[0]
            x1, x2 = self.plant.step(*sent[-1])
        raise AssertionError(f"trial {k} never ended")


def test_the_arm_controller_side_fed_arm_plant_states_equals_pam_core_arm_bit_for_bit(tmp_path):
    cfg = short_arm(tmp_path)
    offline = cfg.arm()
    side = side_of(cfg)
    run = LockstepArm(cfg, side)
    for k in range(3):
        rec = offline.run_trial(k)
        want = rec.entry()
        got = run.trial(k).entry
        assert same({key: got[key] for key in want}, want), k       # every figure of every joint, to the bit
        assert got["status"] == "ok" and [e["joint"] for e in got["joints"]] == list(NAMES), got["reason"]
        assert got["ilc_states"] == cfg.spec.samples           # the controller's loop figures beside them
        for a, b in zip(side.ctrl, offline.ctrls):
            mine, theirs = a.memory(), b.memory()
            assert mine.keys() == theirs.keys() and all(np.array_equal(mine[n], theirs[n]) for n in mine)
    # one command per sample, and the answer to sample N every valve at its joint's preload
    last, u_o = run.commands[-1], [j.plant.u_o for j in offline.joints]
    assert len(last) == cfg.spec.samples and last[-1] == (u_o, u_o) and last[-2] != (u_o, u_o)


def test_a_joint_beyond_its_limits_ends_the_trial_for_every_joint_with_every_valve_at_preload(tmp_path):
    cfg = short_arm(tmp_path)
    side = side_of(cfg)
    run = LockstepArm(cfg, side)
    f = run.trial(0, beyond=(40, 2))
    assert f.status == "diverged" and f.reason.startswith("joint 2 (elbow): ")
    joints = {e["joint"]: e for e in f.entry["joints"]}
    assert joints["elbow"]["status"] == "diverged"
    assert all(joints[n]["status"] == "aborted" and "the trial ended at sample 40: joint 2 (elbow)" in
               joints[n]["reason"] for n in ("shoulder", "upper_arm", "wrist"))
    u_o = [c.u_o for c in side.configs]
    assert run.commands[-1][-1] == (u_o, u_o) and len(run.commands[-1]) == 41
    fresh = side_of(cfg)                                  # nothing learned by any joint: a fresh memory
    for a, b in zip(side.ctrl, fresh.ctrl):
        assert all(np.array_equal(a.memory()[n], b.memory()[n]) for n in b.memory())


def test_weights_are_stored_per_joint_resumed_together_and_a_trial_is_stored_for_all_joints_or_none(tmp_path):
    cfg = short_arm(tmp_path)
    weights = str(tmp_path / "weights")
    side = side_of(cfg, weights)
    run = LockstepArm(cfg, side)
    f = run.trial(0)
    assert f.status == "ok" and [os.path.dirname(p) for p in f.entry["weights"]] == \
        [os.path.realpath(os.path.join(weights, n)) for n in NAMES]
    side.close()
    again = side_of(cfg, weights)                       # a restart: every joint from trial 0's weights
    assert again.next_k == 1 and "resumed from" in again.describe_start()
    for a, b in zip(again.ctrl, side.ctrl):
        assert all(np.array_equal(a.memory()[n], b.memory()[n]) for n in a.memory())
    # trial 1 cannot be stored for the wrist: stored for none, and the arm goes back to trial 0's
    run2 = LockstepArm(cfg, again)
    run2.plant.reset()                                   # the plant's reset 1 for trial 1
    with durable.inject(os.path.join(os.path.realpath(weights), "wrist", "*")):
        f = run2.trial(1)
    assert f.status == "not_stored" and "joint 3 (wrist): cannot write" in f.reason and "weights" not in f.entry
    assert not any(os.path.exists(os.path.join(weights, n, file_name(1))) for n in NAMES), \
        [os.listdir(os.path.join(weights, n)) for n in NAMES]
    assert again.next_k == 1
    again.close()
    # joints whose newest trials differ refuse the start, naming each
    os.rename(os.path.join(weights, "elbow"), os.path.join(weights, "elbow_gone"))
    os.makedirs(os.path.join(weights, "elbow"))
    with pytest.raises(ValueError, match=r"newest stored trials differ \(joint 0 \(shoulder\): trial 0, .*"
                                         r"joint 2 \(elbow\): none"):
        side_of(cfg, weights)
