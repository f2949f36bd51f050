"""The compiled step (pam_offline.compiled_step: every joint's per-sample work in one compiled call per
period) computes what the compiled kernel computes, bit for bit, and what the exact path computes, to
the kernel's tolerance (1e-9): for each law it runs, with learning, valve saturation and slew,
substeps, aborted and diverged trials; behind the controller side of one joint and of an arm (fed a
lockstep plant's states); with gaps and a frozen sensor it applies TrialRunner's rules.  A law it does
not run is refused in one line."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

import pam_offline.compiled_step as compiled_step
from pam_core.actuation import ValveLimits, ValveStage
from pam_core.ilc.arm_controller_side import ArmControllerSide
from pam_core.ilc.controller_side import ControllerConfig, ControllerSide
from pam_core.ilc.controllers import make_controller
from pam_core.ilc.safety import StateLimits
from pam_core.ilc.trial_runner import TrialRunner
from pam_core.ilc.weights_store import file_name
from pam_core.plant.simulator import PlantSimulator
from pam_core.trial_lifecycle import status_record
from pam_offline.compiled_step import COMPILED_CONTROLLERS, CompiledJointRunner, CompiledPlant
from pam_offline.kernel import KernelArm, kernel_joint, run_kernel_experiment
from pam_offline.runner import run_experiment
from test_arm_controller_side import NODE, LockstepArm, short_arm
from test_kernel import assert_same_trials, short

S, DT_NS = 1_000_000_000, 1_000_000
TRIAL_ID = "%016x" % 0xc0ffee


def same(a, b) -> bool:
    """Equal to the bit (NaN equal to NaN): their JSON texts, floats in repr, are the same."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def run_compiled(cfg):
    """cfg's trials on the compiled step and the compiled plant, as pam_offline's runner drives the
    exact path: the summary entries (pam_offline.runner's keys)."""
    spec = cfg.spec
    ctrl = make_controller(cfg.controller, cfg.controller_params, spec)
    valves = ValveStage(cfg.plant.u_o, cfg.plant.delta_u, cfg.valves, spec.dt)
    sim = PlantSimulator(cfg.plant, cfg.disturbance, dt=spec.dt, substeps=cfg.substeps, seed=cfg.seed,
                         x1_0_base=cfg.start_pose_rad, x1_0_spread=cfg.x1_0_spread)
    runner, plant = CompiledJointRunner(ctrl, valves, spec, cfg.limits), CompiledPlant([sim])
    entries = []
    for k in range(cfg.trials):
        x1, x2 = sim.reset(), 0.0
        plant.homed()
        runner.begin(k, cfg.trajectories.samples(k, spec.T, spec.dt), x1)
        for i in range(spec.samples):
            u_l, u_r = runner.sample(i, x1, x2)
            if i == spec.samples - 1 or runner.outcome is not None:
                break
            plant.step([u_l], [u_r])
            x1, x2 = sim.x1, sim.x2
        entry = runner.finish().entry
        entries.append({key: v for key, v in entry.items() if key != "filled_samples"})
    return entries, ctrl


CASES = {
    "barrier": ("barrier", {}),
    "pid": ("pid", {}),
    "barrier_saturated_slew_substeps": ("barrier", dict(valves=ValveLimits(v_min=0.0, v_max=4.0, rate_limit=200.0),
                                                        substeps=3)),
    "barrier_guard_aborts": ("barrier", dict(controller_params={"guard_margin": 0.97})),
    "pid_diverges": ("pid", dict(limits=StateLimits(angle=0.75, velocity=20.0))),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_compiled_step_equals_the_kernel_bit_for_bit_and_the_exact_path_to_1e9(case):
    law, changes = CASES[case]
    kernel = run_kernel_experiment(short(law, trials=4, **changes))["trials"]
    exact, _, _ = run_experiment(short(law, trials=4, **changes))
    mine, _ = run_compiled(short(law, trials=4, **changes))
    assert same(mine, kernel)                                   # every entry, every key, to the bit
    assert_same_trials(mine, exact["trials"])                  # the exact path's, to 1e-9
    statuses = {t["status"] for t in exact["trials"]}
    want = {"barrier_guard_aborts": "aborted", "pid_diverges": "diverged", "barrier": "ok", "pid": "ok"}.get(case)
    assert want is None or want in statuses
    if case == "barrier_saturated_slew_substeps":
        assert sum(t["saturated"] for t in exact["trials"]) > 100
    if case == "barrier":       # learning changed the trials: equality is not that of identical trials
        assert len({round(t["max_e1"], 9) for t in exact["trials"]}) == 4


def lone_side(cfg, engine, weights_dir=""):
    values = {**cfg.parameter_values(), **NODE, "weights_dir": weights_dir}
    settings = {"sensor_timeout_s": 30.0, "auto_advance": True, "last_trial": -1}
    return ControllerSide(ControllerConfig.from_values(values), settings, engine=engine)


def lockstep_lone(cfg, side, trials, compiled_plant):
    """Trials fed to ``side`` as plant_node in lockstep sends them (the compiled plant, or the exact one)."""
    spec = cfg.spec
    sim = PlantSimulator(cfg.plant, cfg.disturbance, dt=spec.dt, substeps=cfg.substeps, seed=cfg.seed,
                         x1_0_base=cfg.start_pose_rad, x1_0_spread=cfg.x1_0_spread)
    plant = CompiledPlant([sim]) if compiled_plant else None
    entries = []
    for k in range(trials):
        x1, x2 = sim.reset(), 0.0
        if plant:
            plant.homed()
        start, tid = (10 + 10 * k) * S, "%016x" % (0xabc0 + k)
        ref = cfg.trajectories.samples(k, spec.T, spec.dt)
        side.trial_status(status_record(k, "running", start_ns=start, T=spec.T, dt=spec.dt, reference=ref.name,
                                        trial_id=tid, x1_0=x1))
        side.reference(k, ref, tid)
        sent = []
        for i in range(spec.samples + 2):
            outs = side.state(start + i * DT_NS, x1, x2, lambda st, a, b: sent.append((a, b)))
            done = [o.finished for o in outs if o.finished is not None]
            if done:
                entries.append(done[0].entry)
                break
            if plant:
                plant.step([sent[-1][0]], [sent[-1][1]])
                x1, x2 = sim.x1, sim.x2
            else:
                x1, x2 = sim.step(*sent[-1])
    return entries


@pytest.mark.parametrize("law", COMPILED_CONTROLLERS)
def test_the_controller_side_on_the_compiled_step_gives_the_kernels_entries_and_stores_what_it_learned(law, tmp_path):
    cfg = short(law, trials=3)
    kernel = run_kernel_experiment(short(law, trials=3))["trials"]
    side = lone_side(cfg, compiled_step, str(tmp_path / "w"))
    got = lockstep_lone(cfg, side, 3, compiled_plant=True)
    assert same([{key: e[key] for key in kernel[0]} for e in got], kernel)
    assert all(e["status"] == "ok" and e["filled_samples"] == 0 for e in got)
    exact_side = lone_side(cfg, None)
    exact = lockstep_lone(cfg, exact_side, 3, compiled_plant=False)
    assert_same_trials([{key: e[key] for key in kernel[0]} for e in got], [{key: e[key] for key in kernel[0]} for e in exact])
    mine, theirs = side.ctrl.memory(), exact_side.ctrl.memory()       # the learning went back into the controller
    assert mine.keys() == theirs.keys() and (bool(mine) or law == "pid")          # pid learns nothing
    assert all(np.allclose(mine[n], theirs[n], rtol=1e-9, atol=1e-12) for n in mine)
    side.close()
    if law == "barrier":
        assert got[-1]["weights"].endswith(file_name(2)) and np.abs(mine["eta"]).max() > 0
        again = lone_side(cfg, compiled_step, str(tmp_path / "w"))      # a restart resumes from what was stored
        assert again.next_k == 3 and all(np.array_equal(again.ctrl.memory()[n], mine[n]) for n in mine)
        again.close()


class CompiledLockstepArm(LockstepArm):
    """ArmPlant's joints stepped by the compiled plant (their draws, the coupling), as plant_node on
    engine=compiled steps them in lockstep."""

    def __init__(self, cfg, side):
        super().__init__(cfg, side)
        arm_plant, compiled = self.plant, CompiledPlant(self.plant.sims, cfg.arm().coupling)

        class Plant:
            def reset(self):
                x1 = arm_plant.reset()
                compiled.homed()
                return x1

            def step(self, u_l, u_r):
                compiled.step(u_l, u_r)
                return [s.x1 for s in arm_plant.sims], [s.x2 for s in arm_plant.sims]

        self.plant = Plant()


def arm_side(cfg, engine):
    configs = [ControllerConfig.from_values({**c.parameter_values(), **NODE, "weights_dir": ""}) for c in cfg.joints]
    return ArmControllerSide(cfg.names, configs, {"sensor_timeout_s": 30.0, "auto_advance": True, "last_trial": -1},
                             engine=engine)


def close_value(got, want, what) -> None:
    """``got`` within 1e-9 of ``want``, or both absent (None) or both not finite alike."""
    if want is None or not math.isfinite(want):
        assert got is None if want is None else (got is not None and not math.isfinite(got)
                                                 and (got != got) == (want != want)), (what, got, want)
    else:
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12), what


def close_entries(a: dict, b: dict) -> None:
    assert a["status"] == b["status"] and a["reason"] == b["reason"]
    for key in ("J", "max_e1", "rms_e1", "max_e2", "max_u", "tv_u"):
        close_value(a[key], b[key], key)
    assert len(a["joints"]) == len(b["joints"])
    for ea, eb in zip(a["joints"], b["joints"]):
        assert {k: v for k, v in ea.items() if not isinstance(v, float)} == \
               {k: v for k, v in eb.items() if not isinstance(v, float)}
        for key, v in eb.items():
            if isinstance(v, float):
                close_value(ea[key], v, (eb["joint"], key))


def test_the_arm_on_the_compiled_step_and_plant_equals_the_exact_arm_to_1e9(tmp_path):
    cfg = short_arm(tmp_path)
    offline = cfg.arm()
    side = arm_side(cfg, compiled_step)
    run = CompiledLockstepArm(cfg, side)
    for k in range(3):
        want = offline.run_trial(k).entry()
        got = run.trial(k).entry
        assert got["status"] == "ok" and len(got["joints"]) == 4
        close_entries(got, want)
    for a, b in zip(side.ctrl, offline.ctrls):
        assert all(np.allclose(a.memory()[n], b.memory()[n], rtol=1e-9, atol=1e-12) for n in b.memory())
    assert len({round(e["J"], 9) for e in got["joints"]}) == 4


def kernel_arm_entries(cfg, trials=None) -> list:
    """Each trial's lone-joint entries of the arm ``cfg`` on pam_offline's compiled kernel (KernelArm: one
    seed, a lane per joint, the arm's coupling and one end)."""
    arm, spec = cfg.arm(), cfg.spec
    joints = [kernel_joint(j.controller, j.controller_params, spec,
                           PlantSimulator(j.plant, j.disturbance, dt=spec.dt, substeps=j.substeps, seeds=[cfg.seed],
                                          x1_0_base=j.start_pose_rad, x1_0_spread=j.x1_0_spread, stream=g),
                           ValveStage(j.plant.u_o, j.plant.delta_u, j.valves, spec.dt), j.limits, j.trajectories)
              for g, j in enumerate(arm.joints)]
    kernel = KernelArm(joints, arm.coupling, names=arm.names)
    out = []
    for k in range(cfg.trials if trials is None else trials):
        res, x1_0, refs = kernel.trial(k)
        out.append(kernel.entries(k, refs, x1_0, res))
    return out


def test_the_arm_on_the_compiled_step_and_plant_equals_the_kernels_arm_bit_for_bit(tmp_path):
    cfg = short_arm(tmp_path)
    side = arm_side(cfg, compiled_step)
    run = CompiledLockstepArm(cfg, side)
    got = [run.trial(k).entry for k in range(3)]
    for k, want in enumerate(kernel_arm_entries(cfg, 3)):
        assert got[k]["status"] == "ok"
        for mine, theirs in zip(got[k]["joints"], want):
            assert same({key: mine[key] for key in theirs}, theirs), (k, mine["joint"])


def test_a_joint_beyond_its_limits_ends_the_compiled_arm_trial_as_it_ends_the_exact_one(tmp_path):
    cfg = short_arm(tmp_path)
    exact, compiled = LockstepArm(cfg, arm_side(cfg, None)), LockstepArm(cfg, arm_side(cfg, compiled_step))
    a, b = compiled.trial(0, beyond=(40, 2)), exact.trial(0, beyond=(40, 2))
    assert a.status == b.status == "diverged" and a.reason == b.reason and a.reason.startswith("joint 2 (elbow): ")
    close_entries(a.entry, b.entry)
    assert compiled.commands[-1][-1] == exact.commands[-1][-1]          # every valve at its joint's preload


def test_gaps_and_a_frozen_sensor_follow_the_trial_runners_rules():
    cfg = short("barrier", trials=1)
    spec = cfg.spec
    ref = cfg.trajectories.samples(0, spec.T, spec.dt)
    runners = []
    for make in (TrialRunner, CompiledJointRunner):
        ctrl = make_controller("barrier", {}, spec)
        valves = ValveStage(cfg.plant.u_o, cfg.plant.delta_u, cfg.valves, spec.dt)
        runners.append(make(ctrl, valves, spec, cfg.limits, frozen_limit=20))
    sim = PlantSimulator(cfg.plant, cfg.disturbance, dt=spec.dt, seed=3)
    x1, x2 = sim.reset(), 0.0
    for r in runners:
        r.begin(0, ref, x1)
    command = (cfg.plant.u_o, cfg.plant.u_o)
    arrivals = [i for i in range(400) if i % 7 != 3 and not 100 <= i < 130]      # gaps of 1 and of 30 samples
    for i in arrivals + [400 + n for n in range(30)]:
        if i < 400:
            while sim.t < i * spec.dt - 1e-12:
                sim.step(*command)
            x1, x2 = sim.x1, sim.x2                # from sample 400 on the sensor repeats one reading
        answers = [r.sample(i, x1, x2) for r in runners]
        command = answers[0]
        assert answers[1] == pytest.approx(answers[0], rel=1e-9, abs=1e-12), i
        if runners[0].outcome is not None:
            break
    exact, mine = runners[0].finish(), runners[1].finish()
    assert exact.status == mine.status == "aborted" and mine.reason == exact.reason and "frozen sensor" in mine.reason
    assert (mine.entry["filled_samples"], runners[1].longest_gap) == (exact.entry["filled_samples"], 30)
    for f in ("x1", "x2", "u", "u_l", "u_r"):
        np.testing.assert_allclose(mine.columns[f], exact.columns[f], rtol=1e-9, atol=1e-12, err_msg=f)
    names = ("i", "k", "x1", "x2", "x1d", "x2d", "eps1", "s", "u", "margin", "valve_left", "valve_right")
    (e0, rows0), (e1, rows1) = runners[0].signal_rows(0, names), runners[1].signal_rows(0, names)
    assert e0 == e1 and np.allclose(rows1, rows0, rtol=1e-9, atol=1e-12)


def test_a_state_of_a_sample_already_computed_gets_that_samples_command_and_computes_nothing():
    cfg = short("barrier", trials=1)
    spec = cfg.spec
    runner = CompiledJointRunner(make_controller("barrier", {}, spec),
                                 ValveStage(cfg.plant.u_o, cfg.plant.delta_u, cfg.valves, spec.dt), spec, cfg.limits)
    sim = PlantSimulator(cfg.plant, cfg.disturbance, dt=spec.dt, seed=3)
    x1 = sim.reset()
    runner.begin(0, cfg.trajectories.samples(0, spec.T, spec.dt), x1)
    answers = [runner.sample(i, x1 + 1e-4 * i, 0.01 * i) for i in range(6)]
    assert runner.sample(3, x1, 0.0) == answers[5] and runner.sample(5, 0.3, 0.2) == answers[5]
    assert runner.next_i == 6 and len(runner.runners[0].X1) == 6 and runner.filled == 0


def test_a_law_the_compiled_step_does_not_run_is_refused_in_one_line():
    cfg = short("pd_ilc", trials=1)
    with pytest.raises(ValueError) as err:
        lone_side(cfg, compiled_step)
    assert str(err.value) == ("engine=compiled: controller 'pd_ilc' is not compiled (it runs ['barrier', 'pid']); "
                              "engine=exact runs every law")


def test_a_reference_of_another_grid_ends_the_compiled_trial_unbegun_as_on_the_exact_path():
    cfg = short("barrier", trials=1)
    ref = cfg.trajectories.samples(0, 1.5, 1e-3)            # 1501 samples against the trial's 2001
    ends = []
    for engine in (None, compiled_step):
        side = lone_side(cfg, engine)
        side.trial_status(status_record(0, "running", start_ns=S, T=2.0, dt=1e-3, reference=ref.name, trial_id=TRIAL_ID))
        out = side.reference(0, ref, TRIAL_ID)
        ends.append([o.finished for o in out if o.finished is not None][0])
    exact, mine = ends
    assert mine.status == exact.status == "aborted" and mine.reason == exact.reason and mine.entry["x1_0"] != 0.0
    assert same({k: v for k, v in mine.entry.items()}, {k: v for k, v in exact.entry.items()})


@pytest.mark.parametrize("end", ["diverged", "aborted"])
def test_an_arm_trial_a_joint_ends_equals_the_kernels_arm_bit_for_bit(end, tmp_path):
    """The kernel checks a state's limits after the plant period, the node when the state arrives: the
    same samples, statuses and reasons (a joint beyond its angle limit from sample 1; a guard fault)."""
    import yaml
    from pam_offline.arm_config import load_arm_config
    from test_arm_reference import ARM4

    data = yaml.safe_load(open(ARM4))
    data["trial"].update(T=2.0, t_delta=1.0)
    if end == "diverged":
        data["joints"][2]["limits"] = {"angle_limit": 0.62}
    else:
        data["joints"][1]["controller"] = {"params": {"guard_margin": 0.9}}
    path = tmp_path / "arm.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = load_arm_config(str(path))
    run = CompiledLockstepArm(cfg, arm_side(cfg, compiled_step))
    for k, want in enumerate(kernel_arm_entries(cfg, 2)):
        got = run.trial(k).entry
        assert got["status"] == end and got["reason"].startswith("joint 2 (elbow)" if end == "diverged" else "joint 1")
        for mine, theirs in zip(got["joints"], want):
            assert same({key: mine[key] for key in theirs}, theirs), (k, mine["joint"])


def test_a_controllers_memory_goes_into_its_lane_of_the_kernels_layout_and_back_unchanged():
    from pam_offline.kernel import KernelLaw

    cfg = short("barrier")
    spec, n = cfg.spec, cfg.spec.samples
    ctrl = make_controller("barrier", cfg.controller_params, spec)
    law = KernelLaw("barrier", ctrl, ValveStage(cfg.plant.u_o, cfg.plant.delta_u, cfg.valves, spec.dt), cfg.limits, spec)
    rng = np.random.default_rng(5)
    memory = {"eta": rng.standard_normal((law.m, n)), "varpi": rng.standard_normal(n), "epsN": rng.standard_normal(n)}
    lanes = {"eta": np.zeros((n, law.m, 3)), "varpi": np.zeros((n, 3)), "epsN": np.zeros((n, 3))}
    law.memory_into(memory, lanes, 1)
    back = law.memory_of(lanes, 1)
    assert back.keys() == memory.keys() and all(np.array_equal(back[f], memory[f]) for f in memory)
    assert np.array_equal(lanes["eta"][:, 3, 1], memory["eta"][3])          # sample-major, the lanes last
    assert not any(lanes[f][..., [0, 2]].any() for f in lanes)              # the other lanes untouched
