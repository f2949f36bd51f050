"""The topic contract of docs/interfaces.md over the three real node processes: every topic and
service exists with its type and QoS, and a trial reset goes round (reference -> plant -> status
-> ILC -> summary) with the answers the contract promises."""
from __future__ import annotations

import pytest

from pam_bringup.experiment import node_parameters
from pam_bringup.processes import leftover_nodes
from pam_core.ilc.controllers import TrialSpec
from pam_offline.config import load_config
from pam_offline.runner import run_experiment

pytestmark = pytest.mark.ros

EXPECTED_TOPICS = {
    "/pam/joint_state": "sensor_msgs/msg/JointState",
    "/pam/valve_command": "sensor_msgs/msg/JointState",
    "/pam/reference": "trajectory_msgs/msg/JointTrajectory",
    "/pam/trial/status": "pam_interfaces/msg/TrialStatus",
    "/pam/ilc/state": "sensor_msgs/msg/JointState",
    "/pam/trial/summary": "pam_interfaces/msg/TrialSummary",
    "/pam/ilc/trace": "std_msgs/msg/Float64MultiArray",
    "/pam/ilc/signals": "std_msgs/msg/Float64MultiArray",
    "/pam/plant/loop": "pam_interfaces/msg/PlantLoop",
    "/clock": "rosgraph_msgs/msg/Clock",
}
EXPECTED_SERVICES = {"/pam/plant/reset": "std_srvs/srv/Trigger", "/pam/trial/reset": "std_srvs/srv/Trigger"}


@pytest.fixture(scope="module")
def stack(tmp_path_factory, ros_domain_id, module_ros_stack):
    out = str(tmp_path_factory.mktemp("contract"))
    cfg = load_config(None, trials=1, seed=7)
    cfg.spec = TrialSpec(T=1.5, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, out, first_trial=0, fresh=True)
    params["ilc_node"]["auto_advance"] = False
    nodes = module_ros_stack(params, out=out)
    try:
        driver = nodes.up("contract_test")
        yield driver, nodes.procs, cfg
    finally:
        nodes.close()
        assert leftover_nodes(ros_domain_id) == []


def test_contract_topics_and_services_exist_with_their_types(stack):
    driver, procs, _ = stack
    node = driver.node

    def all_there():
        topics = dict(node.get_topic_names_and_types())
        services = dict(node.get_service_names_and_types())
        return (all(t in topics and want in topics[t] for t, want in EXPECTED_TOPICS.items())
                and all(s in services and want in services[s] for s, want in EXPECTED_SERVICES.items()))
    assert driver.spin_until(all_there, 20.0, procs), dict(node.get_topic_names_and_types())
    # QoS as documented: the loop best-effort depth 1, status and reference latched
    for topic, reliability, durability in (("/pam/joint_state", "BEST_EFFORT", "VOLATILE"),
                                           ("/pam/valve_command", "BEST_EFFORT", "VOLATILE"),
                                           ("/pam/trial/status", "RELIABLE", "TRANSIENT_LOCAL"),
                                           ("/pam/reference", "RELIABLE", "TRANSIENT_LOCAL")):
        infos = node.get_publishers_info_by_topic(topic)
        assert infos, topic
        for info in infos:
            assert info.qos_profile.reliability.name == reliability, topic
            assert info.qos_profile.durability.name == durability, topic
    # the reference node is off the per-period path: no per-sample topic in or out
    per_period = ("/pam/joint_state", "/pam/valve_command", "/pam/ilc/state", "/pam/ilc/signals")
    # (an endpoint's node name arrives after the endpoint: _NODE_NAME_UNKNOWN_ until then)
    assert driver.spin_until(lambda: [i.node_name for i in node.get_publishers_info_by_topic("/pam/trial/status")]
                             == ["reference_node"], 20.0, procs), node.get_publishers_info_by_topic("/pam/trial/status")
    assert driver.spin_until(lambda: all(i.node_name != "_NODE_NAME_UNKNOWN_" for t in per_period
                                         for i in node.get_subscriptions_info_by_topic(t)
                                         + node.get_publishers_info_by_topic(t)), 20.0, procs)
    for topic in per_period:
        for info in node.get_subscriptions_info_by_topic(topic) + node.get_publishers_info_by_topic(topic):
            assert info.node_name != "reference_node", topic


def test_idle_status_is_latched_before_any_trial(stack):
    driver, procs, _ = stack
    assert driver.spin_until(lambda: bool(driver.statuses), 10.0, procs)
    first = driver.statuses[0]
    assert first["phase"] == "idle" and first["k"] == -1 and first["T"] == 1.5 and first["dt"] == 1e-3


def test_trial_reset_round_trip_answers_k_runs_the_trial_and_reports_it(stack):
    driver, procs, cfg = stack
    answer = driver.request_trial()
    assert answer["k"] == 0 and answer["reference"] == cfg.trajectories.for_trial(0).name
    assert driver.spin_until(lambda: 0 in driver.summaries, 60.0, procs)
    running = [s for s in driver.statuses if s["phase"] == "running"]
    assert running and running[-1]["k"] == 0
    # the plant answered x1(0) = 0.7 + 0.1 rand: the status says which, and so does the summary
    x1_0 = running[-1]["x1_0"]
    assert 0.7 <= x1_0 < 0.8
    summary = driver.summaries[0]
    assert summary["x1_0"] == x1_0 and summary["status"] == "ok"
    offline, _, _ = run_experiment(cfg)
    assert summary["J"] == pytest.approx(offline["trials"][0]["J"], rel=1e-9)
    # the trace crossed the process boundary with every sample of the trial
    assert 0 in driver.traces or driver.spin_until(lambda: 0 in driver.traces, 10.0, procs)
    assert len(driver.traces[0]["x1"]) == cfg.spec.samples
    # and the reference node marks the trial ended once the ILC's summary arrived
    assert driver.spin_until(lambda: driver.statuses[-1]["phase"] == "ended" and driver.statuses[-1]["k"] == 0,
                             10.0, procs)
    second = driver.request_trial()
    assert second["k"] == 1
