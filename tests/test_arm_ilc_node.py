"""The three nodes on an arm in lockstep: plant_node, reference_node and ilc_node, each with the
arm's parameters from pam_offline.arm_config's YAML (``joints`` and ``joints.<name>.*``), run
trials of a 4-joint arm whose every joint's figures (the arm's summary on pam/trial/arm_summary,
a lone joint's entry per joint) equal pam_core.arm.Arm's, pam_offline's exact path, bit for bit;
the typed pam/trial/summary carries the arm's aggregate."""
from __future__ import annotations

import pytest
from std_msgs.msg import String

from pam_bringup.experiment import SENSOR_TIMEOUT_S
from pam_contract import contract
from pam_core import strict_json
from test_arm_reference import NAMES
from test_arm_reference_node import arm_params

pytestmark = pytest.mark.ros
TRIALS = 2


def ilc_params(cfg):
    from pam_ilc import arm_wire
    from pam_ilc.ilc_node import NODE_PARAMS, controller_param_table

    keys = [s.name for s in NODE_PARAMS + controller_param_table(cfg.controller)]
    per_joint = [s.name for s in arm_wire.arm_params(["j"], cfg.controller)]
    values = cfg.ilc_parameter_values(keys, [n[len("joints.j."):] for n in per_joint])
    # pam_experiment's stale-sensor bound, not the node's 0.5 s: a lockstep trial on a loaded host can go
    # 0.5 s without a state, and an abort would break the bit-for-bit equality
    return {**values, "auto_advance": True, "last_trial": TRIALS - 1, "sensor_timeout_s": SENSOR_TIMEOUT_S}


def test_three_nodes_on_a_four_joint_arm_in_lockstep_equal_pam_core_arm_bit_for_bit(ros_stack, tmp_path):
    import yaml

    from pam_offline.arm_config import load_arm_config
    from test_arm_reference import ARM4

    data = yaml.safe_load(open(ARM4))
    data["trial"].update(T=2.0)
    data["seed"] = 3
    path = tmp_path / "arm.yaml"
    path.write_text(yaml.safe_dump(data))
    _, params = arm_params(tmp_path)
    cfg = load_arm_config(str(path))
    params["reference_node"].update(T=2.0, graph_guard=True)
    params["ilc_node"] = ilc_params(cfg)
    assert params["plant_node"]["seed"] == 3 and params["ilc_node"]["T"] == 2.0
    stack = ros_stack(params)
    stack.launch()
    driver = stack.connect("arm_ilc_test")
    summaries = {}

    def on_arm(msg):
        entry = contract.json_from(msg)
        summaries[entry["k"]] = entry
    driver.node.create_subscription(String, "pam/trial/arm_summary", on_arm, contract.RECORD_QOS)
    stack.wait_for_graph(peers=False)
    assert driver.request_trial(timeout=30.0)["k"] == 0
    assert driver.spin_until(lambda: len(summaries) == TRIALS, 120.0, stack.procs), summaries.keys()
    offline = cfg.arm()
    for k in range(TRIALS):
        want = strict_json.loads(strict_json.dumps(offline.run_trial(k).entry()))
        got = summaries[k]
        assert {key: got[key] for key in want} == want, k
        assert got["status"] == "ok" and [e["joint"] for e in got["joints"]] == list(NAMES)
        typed = driver.summaries[k]
        assert typed["J"] == want["J"] and typed["status"] == "ok"
