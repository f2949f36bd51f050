"""`pam_ros2 action` and `pam_ros2 topic` on the typed interfaces, as subprocesses against a real
lockstep stack (0.5-s trials, one stack for the module): the reference node's pam/run_trials in
`action list/info/type` as ros2cli prints them; `action send_goal --feedback` with ros2cli's
output (its result the summaries the trials published), a second goal rejected while one runs,
SIGINT cancelling the running goal, one-line refusals of bad input; `topic echo` printing the
typed records' fields (nested messages and arrays) as YAML and `--field` reaching into them;
`topic list -t` and `topic info` naming the types."""
from __future__ import annotations

import math
import re
import signal
import subprocess
import threading
import time

import pytest
import yaml

import cli_run
from pam_bringup.experiment import node_parameters
from pam_bringup.processes import executable, leftover_nodes
from pam_core.ilc.controllers import TrialSpec
from pam_interfaces.action import RunTrials
from pam_interfaces.msg import TrialStatus, TrialSummary
from pam_offline.config import load_config

pytestmark = pytest.mark.ros

PAM_ROS2 = executable("pam_tools", "pam_ros2")
ACTION, ACTION_TYPE = "/pam/run_trials", "pam_interfaces/action/RunTrials"


@pytest.fixture(scope="module")
def stack(tmp_path_factory, ros_domain_id, module_ros_stack):
    out = str(tmp_path_factory.mktemp("typed_tools"))
    cfg = load_config(None, trials=4, seed=5)
    cfg.spec = TrialSpec(T=0.5, dt=1e-3, t_delta=0.25, b_eps=0.15)
    cfg.validate()
    params = node_parameters(cfg, "lockstep", 1000.0, out, first_trial=0, fresh=True)
    params["ilc_node"]["auto_advance"] = False          # the goals ask for the trials
    nodes = module_ros_stack(params, out=out)
    try:
        driver = nodes.up("typed_tools_test", peers=True)
        yield nodes, driver
    finally:
        nodes.close()
        assert leftover_nodes(ros_domain_id) == []


def pam_ros2(*args) -> subprocess.CompletedProcess:
    return cli_run.run(PAM_ROS2, *args)


def blocks(out: str, title: str) -> list:
    """The YAML documents printed under each ``title:`` line (ros2cli's first line indented by 4)."""
    found = []
    for chunk in out.split(f"{title}:\n")[1:]:
        text = chunk.split("\n\n", 1)[0]
        found.append(yaml.safe_load(text[4:] if text.startswith("    ") else text))
    return found


def test_action_list_type_and_info_show_the_reference_nodes_server_as_ros2cli(stack):
    out = cli_run.run_until(PAM_ROS2, ["action", "list", "-t"], lambda o: ACTION in o)
    assert out.returncode == 0 and f"{ACTION} [{ACTION_TYPE}]" in out.stdout.splitlines()
    # a list is what one discovery window found (no daemon): asked again until the window held the server
    out = cli_run.run_until(PAM_ROS2, ["action", "list"], lambda o: ACTION in o.splitlines())
    assert ACTION in out.stdout.splitlines() and "[" not in out.stdout
    assert pam_ros2("action", "type", ACTION).stdout == f"{ACTION_TYPE}\n"
    out = cli_run.run_until(PAM_ROS2, ["action", "info", ACTION], lambda o: "Action servers: 1" in o)
    assert out.stdout == f"Action: {ACTION}\nAction clients: 0\nAction servers: 1\n    /reference_node\n"
    out = pam_ros2("action", "info", "-t", ACTION)
    assert f"    /reference_node [{ACTION_TYPE}]" in out.stdout.splitlines()
    out = pam_ros2("action", "info", "-c", ACTION)
    assert out.stdout == f"Action: {ACTION}\nAction clients: 0\nAction servers: 1\n"
    out = pam_ros2("action", "info", "/pam/no_such_action", "--timeout", "1")
    assert out.returncode == 0 and out.stdout == "Action: /pam/no_such_action\nAction clients: 0\nAction servers: 0\n"


def test_send_goal_with_feedback_prints_ros2clis_lines_and_the_summaries_of_its_trials(stack):
    _, driver = stack
    out = pam_ros2("action", "send_goal", ACTION, ACTION_TYPE, "{trials: 2, first_k: -1}", "--feedback")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert text.startswith("Waiting for an action server to become available...\n"
                           "Sending goal:\n     trials: 2\nfirst_k: -1\n\n"), text[:300]
    assert re.search(r"^Goal accepted with ID: [0-9a-f]{32}\n\n", text, re.M)
    assert text.endswith("Goal finished with status: SUCCEEDED\n")
    feedback = blocks(text, "Feedback")
    assert feedback and all(list(f) == list(RunTrials.Feedback.get_fields_and_field_types()) for f in feedback)
    assert {f["k"] for f in feedback} == {0, 1}
    assert any(f["phase"] == TrialStatus.RUNNING and f["sample"] >= 0 for f in feedback)
    (result,) = blocks(text, "Result")
    assert result["reason"] == "" and [s["k"] for s in result["summaries"]] == [0, 1]
    assert list(result["summaries"][0]) == list(TrialSummary.get_fields_and_field_types())
    # the result's summaries are the ones the trials published on pam/trial/summary
    assert driver.spin_until(lambda: {0, 1} <= set(driver.summaries), 30.0, stack[0].procs)
    for s in result["summaries"]:
        assert s["j"] == driver.summaries[s["k"]]["J"] and s["status"] == "ok"
        assert s["controller_loop"][0]["states"] == 501


def test_topic_echo_prints_the_typed_fields_and_field_reaches_into_nested_messages(stack):
    out = cli_run.run_until(PAM_ROS2, ["topic", "list", "-t"], lambda o: "/pam/trial/summary" in o)
    lines = out.stdout.splitlines()
    assert "/pam/trial/status [pam_interfaces/msg/TrialStatus]" in lines
    assert "/pam/trial/summary [pam_interfaces/msg/TrialSummary]" in lines
    assert pam_ros2("topic", "info", "/pam/trial/summary").stdout.startswith("Type: pam_interfaces/msg/TrialSummary\n")
    # the summaries are kept for late joiners: echo hears one of the trials run so far
    _, driver = stack
    out = pam_ros2("topic", "echo", "/pam/trial/summary", "--once", "--timeout", "20")
    assert out.returncode == 0, out.stderr
    doc = yaml.safe_load(out.stdout.split("---\n")[0])
    assert list(doc) == list(TrialSummary.get_fields_and_field_types())
    assert doc["j"] == driver.summaries[doc["k"]]["J"] and math.isfinite(doc["j"])
    assert doc["verdict"] == [] and doc["plant_loop"] == [] and doc["plant_loop_due"] is False
    assert list(doc["controller_loop"][0]) == ["states", "longest_gap", "period_jitter_p99_ms", "period_max_ms",
                                               "compute_p50_ms", "compute_p99_ms", "compute_max_ms"]
    out = pam_ros2("topic", "echo", "/pam/trial/summary", "--once", "--timeout", "20",
                   "--field", "controller_loop.0.states")
    assert out.returncode == 0 and out.stdout == "501\n---\n", out.stdout
    out = pam_ros2("topic", "echo", "/pam/trial/status", "--once", "--timeout", "20", "--field", "phase")
    assert out.returncode == 0 and int(out.stdout.split("\n")[0]) in (TrialStatus.ENDED, TrialStatus.ABORTED)
    out = pam_ros2("topic", "echo", "/pam/trial/summary", "--once", "--timeout", "20", "--field", "controller_loop.0.nope")
    assert out.returncode == 2 and "field 'nope'" in out.stderr and "ControllerLoop" in out.stderr
    assert len(out.stderr.splitlines()) == 1


def test_send_goal_refuses_bad_input_and_a_missing_server_in_one_line(stack):
    out = pam_ros2("action", "send_goal", ACTION, "pam_interfaces/action/Nope", "{trials: 1}")
    assert out.returncode == 2 and out.stderr.startswith("pam_ros2 action send_goal: The passed action type is invalid")
    out = pam_ros2("action", "send_goal", ACTION, ACTION_TYPE, "{trials: 1, laps: 3}")
    assert out.returncode == 2 and "Failed to populate message fields" in out.stderr and "laps" in out.stderr
    assert len(out.stderr.splitlines()) == 1 and out.stdout == ""
    out = pam_ros2("action", "send_goal", "/pam/no_such_action", ACTION_TYPE, "{trials: 1}", "--timeout", "1")
    assert out.returncode == 1 and "no action server '/pam/no_such_action'" in out.stderr


class Running:
    """A `pam_ros2 action send_goal` process whose output is read as it comes."""

    def __init__(self, *args):
        self.proc = subprocess.Popen([PAM_ROS2, "action", "send_goal", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
        self.out = []
        self.reader = threading.Thread(target=lambda: self.out.extend(iter(self.proc.stdout.readline, "")), daemon=True)
        self.reader.start()

    def text(self) -> str:
        return "".join(self.out)

    def wait_for(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self.text()) or self.proc.poll() is not None:
                return predicate(self.text())
            time.sleep(0.05)
        return False


def test_a_second_goal_is_rejected_while_one_runs_and_sigint_cancels_the_running_goal(stack):
    nodes, driver = stack
    first = Running(ACTION, ACTION_TYPE, "{trials: 1000, first_k: -1}", "--feedback")
    try:
        assert first.wait_for(lambda t: "Goal accepted with ID:" in t and "Feedback:" in t, 60.0), first.text()
        second = pam_ros2("action", "send_goal", ACTION, ACTION_TYPE, "{trials: 1, first_k: -1}")
        assert second.returncode == 0 and second.stdout.endswith("Goal was rejected.\n"), second.stdout
        first.proc.send_signal(signal.SIGINT)
        status = first.proc.wait(30)
    finally:
        if first.proc.poll() is None:
            first.proc.kill()
        first.reader.join(5)
    assert status == signal.SIGINT, (status, first.proc.stderr.read())
    text = first.text()           # (feedback of the cancelled trial may come while the cancel is answered)
    assert "\nCanceling goal...\n" in text and text.endswith("\nGoal canceled.\n"), text[-400:]
    assert "Result:" not in text
    # the running trial ended aborted "cancelled"
    def cancelled():
        return any(s.get("phase") == "aborted" and s.get("reason") == "cancelled" for s in driver.statuses)
    assert driver.spin_until(cancelled, 30.0, nodes.procs), driver.statuses[-3:]
