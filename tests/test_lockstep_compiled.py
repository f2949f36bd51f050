"""The three nodes on ``engine=compiled`` (the ILC node's compiled step, the simulated plant's
compiled plant period) in lockstep give pam_offline's compiled kernel's numbers bit for bit: one
joint (barrier, pid: every figure of every trial's entry), and the 4-joint arm4 (every figure of
every joint: the kernel's arm, pam_offline.kernel.KernelArm; the aggregates: the compiled step and
plant driven offline; the exact path's to 1e-9); summary.json says which engine ran."""
from __future__ import annotations

import json
import math

import pytest
import yaml

from pam_bringup.experiment import run
from pam_core.arm import ArmPlant
from pam_core.ilc.controllers import make_controller
from pam_core.actuation import ValveStage
from pam_offline.arm_config import load_arm_config
from pam_offline.compiled_step import CompiledArmRunner, CompiledPlant
from pam_offline.kernel import run_kernel_experiment
from test_arm_reference import ARM4, NAMES
from test_compiled_step import kernel_arm_entries
from test_kernel import short

pytestmark = pytest.mark.ros


def same(a, b) -> bool:
    """Equal to the bit (NaN equal to NaN): their JSON texts, floats in repr, are the same."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


@pytest.mark.parametrize("law,trials", [("barrier", 3), ("pid", 2)])
def test_one_joint_in_lockstep_on_the_compiled_engine_equals_pam_offline_engine_kernel_bit_for_bit(law, trials, tmp_path):
    summary = run(short(law, trials=trials), "lockstep", str(tmp_path / "nodes"), quiet=True, engine="compiled")
    kernel = run_kernel_experiment(short(law, trials=trials))["trials"]
    assert summary["engine"] == "compiled" and [t["k"] for t in summary["trials"]] == list(range(trials))
    got = [{key: t[key] for key in kernel[0]} for t in summary["trials"]]
    assert same(got, kernel)
    assert all(t["status"] == "ok" and t["filled_samples"] == 0 for t in summary["trials"])
    with open(tmp_path / "nodes" / "summary.json") as fh:
        assert json.load(fh)["engine"] == "compiled"


def short_arm4(tmp_path) -> str:
    data = yaml.safe_load(open(ARM4))
    data["trial"].update(T=2.0)
    data.update(trials=2, seed=3)
    path = tmp_path / "arm4.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def compiled_arm_offline(cfg) -> list:
    """The arm's trials on the compiled step and plant, driven as pam_core.arm.Arm drives the exact path."""
    arm, spec = cfg.arm(), cfg.spec
    plant = ArmPlant(arm.joints, arm.coupling, spec.dt, seed=cfg.seed)
    stepper = CompiledPlant(plant.sims, arm.coupling)
    ctrls = [make_controller(j.controller, j.controller_params, spec) for j in arm.joints]
    valves = [ValveStage(j.plant.u_o, j.plant.delta_u, j.valves, spec.dt) for j in arm.joints]
    runner = CompiledArmRunner(arm.names, ctrls, valves, spec, [j.limits for j in arm.joints],
                               frozen_limit=round(0.25 / spec.dt))
    entries = []
    for k in range(cfg.trials):
        x1, x2 = plant.reset(), [0.0] * len(ctrls)
        stepper.homed()
        runner.begin(k, [j.trajectories.samples(k, spec.T, spec.dt) for j in arm.joints], x1)
        for i in range(spec.samples):
            u_l, u_r = runner.sample(i, x1, x2)
            if i == spec.samples - 1 or runner.outcome is not None:
                break
            stepper.step(u_l, u_r)
            x1, x2 = [s.x1 for s in plant.sims], [s.x2 for s in plant.sims]
        entries.append(runner.finish().entry())
    return entries


def test_the_arm4_in_lockstep_on_the_compiled_engine_equals_the_kernels_arm_bit_for_bit(tmp_path):
    config = short_arm4(tmp_path)
    cfg = load_arm_config(config)
    summary = run(cfg, "lockstep", str(tmp_path / "nodes"), quiet=True, record=False, engine="compiled")
    want = compiled_arm_offline(load_arm_config(config))
    kernel = kernel_arm_entries(load_arm_config(config))
    exact = [load_arm_config(config).arm()]
    exact = [exact[0].run_trial(k).entry() for k in range(2)]
    assert summary["engine"] == "compiled" and [t["k"] for t in summary["trials"]] == [0, 1]
    for got, w, e, kj in zip(summary["trials"], want, exact, kernel):
        assert got["status"] == w["status"] == "ok" and [j["joint"] for j in got["joints"]] == list(NAMES)
        assert same({key: got[key] for key in w if key != "joints"}, {k: v for k, v in w.items() if k != "joints"})
        for g, wj, ej, kernel_j in zip(got["joints"], w["joints"], e["joints"], kj):
            assert same({key: g[key] for key in wj}, wj), (got["k"], wj["joint"])
            assert same({key: g[key] for key in kernel_j}, kernel_j), (got["k"], wj["joint"])
            for key, v in ej.items():            # and the exact path's, to the kernel's tolerance
                if isinstance(v, float) and math.isfinite(v):
                    assert g[key] == pytest.approx(v, rel=1e-9, abs=1e-12), (got["k"], wj["joint"], key)
    assert summary["trials"][0]["joints"][0]["J"] != summary["trials"][1]["joints"][0]["J"]
