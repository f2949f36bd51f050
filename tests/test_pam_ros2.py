"""`pam_ros2` (pam_tools) against the three real node processes on the test module's ROS domain,
started from the paper's configs as the README's "Running the nodes by hand" does: every verb as
a subprocess (output in ros2cli's layout, exit status, one-line errors), the params dump that a
restarted node takes back with --params-file, and a trial started by one shell command.  First,
on the freshly started nodes: Driver.request_trial gets its answer even when it is called before
the trial reset service has been discovered."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time

import pytest
import yaml
from ament_index_python.packages import get_package_share_directory

import cli_run
from pam_bringup.experiment import Driver
from pam_bringup.processes import NodeProcess, clean_shared_memory, executable, ros_args, stop_all
from pam_contract import contract
from pam_interfaces.msg import TrialStatus

pytestmark = pytest.mark.ros

PAM_ROS2 = executable("pam_tools", "pam_ros2")
NODES = (("pam_plant", "plant_node", "plant_paper.yaml"), ("pam_reference", "reference_node", "reference_paper.yaml"),
         ("pam_ilc", "ilc_node", "ilc_paper.yaml"))
TRIAL_RESET, TRIAL_STATUS = "/" + contract.TRIAL_RESET, "/" + contract.TRIAL_STATUS


def config(pkg: str, name: str) -> str:
    return os.path.join(get_package_share_directory(pkg), "config", name)


class Stack:
    """The three nodes, started from the paper configs (the ILC's weights in a temporary dir)."""

    def __init__(self, tmp):
        self.tmp = tmp
        weights = {"weights_dir": str(tmp / "weights")}
        self.procs = [self.start(pkg, exe, ros_args(config(pkg, cfg), weights if exe == "ilc_node" else None))
                      for pkg, exe, cfg in NODES]

    def start(self, pkg: str, exe: str, args) -> NodeProcess:
        return NodeProcess(pkg, exe, args, log_path=str(self.tmp / f"{exe}_{time.monotonic_ns()}.log"))

    def restart(self, exe: str, args) -> None:
        old = next(p for p in self.procs if p.name == exe)
        old.stop()
        self.procs.remove(old)
        pkg = next(pkg for pkg, name, _ in NODES if name == exe)
        self.procs.append(self.start(pkg, exe, args))

    def logs(self) -> str:
        return "".join(f"\n--- {p.name}\n{p.log_text()[-2000:]}" for p in self.procs)

    def close(self) -> None:
        stop_all(self.procs)
        if any(p.killed for p in self.procs):
            clean_shared_memory()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("pam_ros2"))
    try:
        yield s
    finally:
        s.close()


def pam_ros2(*args) -> subprocess.CompletedProcess:
    return cli_run.run(PAM_ROS2, *args)


def run_until(args, ok) -> subprocess.CompletedProcess:
    return cli_run.run_until(PAM_ROS2, args, ok)


def one_line_error(out: subprocess.CompletedProcess, status: int, *words: str) -> None:
    assert out.returncode == status, (out.returncode, out.stdout, out.stderr)
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.startswith("pam_ros2 ") and all(w in out.stderr for w in words), out.stderr


def trial_status(k_at_least: int) -> dict:
    """The latched trial status (its fields as topic echo prints them) once it is about trial
    ``k_at_least`` or later."""
    out = run_until(["topic", "echo", TRIAL_STATUS, "--once", "--full-length", "--timeout", "60"],
                    lambda text: yaml.safe_load(text.split("---\n")[0])["k"] >= k_at_least)
    assert out.returncode == 0, out.stderr
    return yaml.safe_load(out.stdout.split("---\n")[0])


# -- first, on the nodes as they come up ----------------------------------------------------------

def test_driver_request_trial_on_freshly_started_nodes_waits_for_the_service(stack):
    """Right after the three nodes start, Driver.request_trial gets trial 0 (it waits for
    the service, bounded, instead of sending a request nobody hears)."""
    driver = Driver("pam_ros2_test_driver")
    try:
        assert not driver.trial_reset.service_is_ready()       # nothing discovered yet: the case this test is for
        answer = driver.request_trial(timeout=60.0)
        assert answer["k"] == 0, answer
        assert driver.spin_until(lambda: any(s["k"] == 0 and s["phase"] == "running" for s in driver.statuses),
                                 30.0, stack.procs), (driver.statuses, stack.logs())
    finally:
        driver.close()


def test_driver_request_trial_names_the_missing_service_within_its_timeout():
    driver = Driver("pam_ros2_test_lonely_driver")
    try:
        driver.trial_reset = driver.node.create_client(driver.Trigger, "/pam_ros2_test/no_such_reset")
        started = time.monotonic()
        with pytest.raises(RuntimeError, match=r"not available within 1 s"):
            driver.request_trial(timeout=1.0)
        assert time.monotonic() - started < 5.0
    finally:
        driver.close()


# -- node -------------------------------------------------------------------------------------

def test_node_list_shows_the_three_nodes_sorted(stack):
    three = {"/ilc_node", "/plant_node", "/reference_node"}
    out = run_until(["node", "list"], lambda text: three <= set(text.splitlines()))
    lines = out.stdout.splitlines()
    assert three <= set(lines) and lines == sorted(lines), out.stdout + stack.logs()
    assert not any(n.startswith("/_") for n in lines)                  # hidden: this tool's own node
    assert any(n.startswith("/_pam_ros2_") for n in pam_ros2("node", "list", "-a").stdout.splitlines())
    count = run_until(["node", "list", "-c"], lambda text: int(text) >= 3)
    assert count.returncode == 0 and int(count.stdout) >= 3, count.stdout


def test_node_info_has_the_ros2_sections_and_the_contract_endpoints(stack):
    out = run_until(["node", "info", "/ilc_node"], lambda text: f"    {TRIAL_RESET}: " in text)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "/ilc_node"
    heads = [line for line in lines if line.startswith("  ") and not line.startswith("    ")]
    assert heads == ["  Subscribers:", "  Publishers:", "  Service Servers:", "  Service Clients:",
                     "  Action Servers:", "  Action Clients:"]
    section = {h: [] for h in heads}
    for line in lines[1:]:
        if line in section:
            current = line
        elif line:
            section[current].append(line)
    assert "    /pam/joint_state: sensor_msgs/msg/JointState" in section["  Subscribers:"]
    assert "    /pam/valve_command: sensor_msgs/msg/JointState" in section["  Publishers:"]
    assert "    /ilc_node/set_parameters: rcl_interfaces/srv/SetParameters" in section["  Service Servers:"]
    assert f"    {TRIAL_RESET}: std_srvs/srv/Trigger" in section["  Service Clients:"]
    relative = pam_ros2("node", "info", "ilc_node")
    assert relative.returncode == 0 and relative.stdout.splitlines()[0] == "/ilc_node"


def test_node_info_of_an_unknown_node_is_one_line_and_status_1(stack):
    one_line_error(pam_ros2("node", "info", "/no_such_node", "--timeout", "1"), 1, "'/no_such_node'", "not found")


# -- topic ------------------------------------------------------------------------------------

def test_topic_verbs_are_pam_topic_under_pam_ros2(stack):
    out = run_until(["topic", "list", "-t"], lambda text: "/pam/joint_state [sensor_msgs/msg/JointState]" in text)
    assert "/pam/trial/status [pam_interfaces/msg/TrialStatus]" in out.stdout.splitlines(), out.stdout
    # (the tool's own discovery of the ILC's publisher can take longer than the topic's: wait for it)
    info = run_until(["topic", "info", "/pam/valve_command", "--timeout", "60"],
                     lambda text: "Publisher count: 1\n" in text)
    assert info.stdout.startswith("Type: sensor_msgs/msg/JointState\nPublisher count: 1\n"), info.stdout
    one_line_error(pam_ros2("topic", "pub", "/x", "std_msgs/msg/String", "{text: hi}", "--once"), 2, "no field 'text'")


# -- service ----------------------------------------------------------------------------------

def test_service_list_and_type(stack):
    out = run_until(["service", "list", "-t"], lambda text: f"{TRIAL_RESET} [std_srvs/srv/Trigger]" in text)
    assert f"{TRIAL_RESET} [std_srvs/srv/Trigger]" in out.stdout.splitlines(), out.stdout
    names = run_until(["service", "list"], lambda text: "/pam/plant/reset" in text.splitlines()).stdout.splitlines()
    assert "/pam/plant/reset" in names and names == sorted(names), names
    typ = pam_ros2("service", "type", TRIAL_RESET, "--timeout", "60")
    assert typ.returncode == 0 and typ.stdout == "std_srvs/srv/Trigger\n", typ.stderr


def test_one_shell_command_starts_a_trial_that_runs(stack):
    """`pam_ros2 service call /pam/trial/reset std_srvs/srv/Trigger`, as in the README."""
    k0 = trial_status(0)["k"]
    out = pam_ros2("service", "call", TRIAL_RESET, "std_srvs/srv/Trigger", "--timeout", "60")
    assert out.returncode == 0, out.stderr + stack.logs()
    assert "requester: making request: std_srvs.srv.Trigger_Request()\n\nresponse:\n" in out.stdout, out.stdout
    m = re.search(r"^std_srvs\.srv\.Trigger_Response\(success=True, message='(.*)'\)$", out.stdout, re.M)
    assert m, out.stdout
    k = json.loads(m.group(1))["k"]
    assert k == k0 + 1
    status = trial_status(k)
    # running, or already ran to its end: the paper's trial lasts 7 s, and the echo that reads the latched
    # status is a process of its own, which a loaded host can take longer than that to start
    assert status["k"] == k and status["phase"] in (TrialStatus.RUNNING, TrialStatus.ENDED), status
    assert status["start_ns"] > 0 and len(status["trial_id"]) == 16, status


def test_service_call_fills_the_request_from_yaml_and_repeats_at_a_rate(stack):
    out = pam_ros2("service", "call", "/ilc_node/get_parameters", "rcl_interfaces/srv/GetParameters",
                   "{names: [controller, b_eps]}", "--timeout", "60")
    assert out.returncode == 0, out.stderr
    assert "requester: making request: rcl_interfaces.srv.GetParameters_Request(names=['controller', 'b_eps'])" \
        in out.stdout
    assert "string_value='barrier'" in out.stdout and "double_value=0.15" in out.stdout, out.stdout
    proc = subprocess.Popen([PAM_ROS2, "service", "call", "/ilc_node/get_parameters", "rcl_interfaces/srv/GetParameters",
                             "{names: [controller]}", "-r", "5", "--timeout", "60"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        seen = 0
        for line in proc.stdout:
            seen += line == "response:\n"
            if seen == 3:
                break
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=20) == 0 and seen == 3
        assert "Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_service_call_errors_are_one_line(stack):
    one_line_error(pam_ros2("service", "call", "/pam_ros2_test/none", "std_srvs/srv/Trigger", "--timeout", "1"), 1,
                   "'/pam_ros2_test/none'", "not available within 1 s")
    one_line_error(pam_ros2("service", "call", TRIAL_RESET, "std_srvs/srv/NoSuch"), 2, "no service 'NoSuch'")
    one_line_error(pam_ros2("service", "call", TRIAL_RESET, "std_srvs/srv/Trigger", "{a: [}"), 2)
    one_line_error(pam_ros2("service", "call", TRIAL_RESET, "std_srvs/srv/Trigger", "{data: 1}"), 2, "no field 'data'")
    one_line_error(pam_ros2("service", "call", TRIAL_RESET, "std_srvs/srv/SetBool", "--timeout", "5"), 2,
                   "has type std_srvs/srv/Trigger, not std_srvs/srv/SetBool")


# -- param ------------------------------------------------------------------------------------

def test_param_list_get_set_describe(stack):
    names = run_until(["param", "list", "/ilc_node", "--timeout", "60"], lambda text: "  auto_advance\n" in text)
    assert "  barrier.c\n" in names.stdout and names.stdout.startswith("  "), names.stdout
    typed = pam_ros2("param", "list", "/ilc_node", "--param-type")
    assert "  auto_advance (type: boolean)\n" in typed.stdout and "  b_eps (type: double)\n" in typed.stdout
    heads = {"/ilc_node:", "/plant_node:", "/reference_node:"}
    every = run_until(["param", "list"], lambda text: heads <= set(text.splitlines()))
    assert heads <= set(every.stdout.splitlines()), every.stdout
    assert pam_ros2("param", "get", "/ilc_node", "auto_advance").stdout == "Boolean value is: False\n"
    assert pam_ros2("param", "get", "/ilc_node", "b_eps").stdout == "Double value is: 0.15\n"
    assert pam_ros2("param", "get", "/ilc_node", "controller", "--hide-type").stdout == "barrier\n"
    assert pam_ros2("param", "get", "/ilc_node", "barrier.rbf_m").stdout == "Integer value is: 5\n"
    done = pam_ros2("param", "set", "/ilc_node", "auto_advance", "true")
    assert done.returncode == 0 and done.stdout == "Set parameter successful\n", done.stderr
    assert pam_ros2("param", "get", "/ilc_node", "auto_advance").stdout == "Boolean value is: True\n"
    assert pam_ros2("param", "set", "/ilc_node", "auto_advance", "false").returncode == 0
    described = pam_ros2("param", "describe", "/ilc_node", "b_eps")
    assert described.stdout.startswith("Parameter name: b_eps\n  Type: double\n  Description: ")
    assert "  Constraints:\n" in described.stdout and "    Min value: " in described.stdout


def test_param_errors_print_the_nodes_reason(stack):
    one_line_error(pam_ros2("param", "set", "/ilc_node", "auto_advance", "3"), 1,
                   "Setting parameter failed: ", "BOOL")
    one_line_error(pam_ros2("param", "set", "/reference_node", "T", "5.0"), 1, "Setting parameter failed: ", "read-only")
    one_line_error(pam_ros2("param", "get", "/ilc_node", "no_such_parameter"), 1, "'no_such_parameter'", "not set")
    one_line_error(pam_ros2("param", "get", "/no_such_node", "x", "--timeout", "1"), 1, "not found")


def test_param_dump_is_a_params_file_the_restarted_node_takes_back(stack):
    """dump -> --params-file -> dump gives the same parameters; a value set at runtime survives."""
    assert pam_ros2("param", "set", "/ilc_node", "auto_advance", "true").returncode == 0
    first = pam_ros2("param", "dump", "/ilc_node")
    assert first.returncode == 0, first.stderr
    dumped = yaml.safe_load(first.stdout)
    assert list(dumped) == ["/ilc_node"] and list(dumped["/ilc_node"]) == ["ros__parameters"]
    params = dumped["/ilc_node"]["ros__parameters"]
    assert params["auto_advance"] is True and params["b_eps"] == 0.15 and params["barrier"]["rbf_m"] == 5
    path = stack.tmp / "ilc_dump.yaml"
    path.write_text(first.stdout)
    stack.restart("ilc_node", ["--ros-args", "--params-file", str(path)])     # nothing but the dump
    again = run_until(["param", "dump", "/ilc_node", "--timeout", "60"], lambda text: "ros__parameters" in text)
    assert again.returncode == 0, again.stderr + stack.logs()
    assert yaml.safe_load(again.stdout) == dumped
    assert pam_ros2("param", "get", "/ilc_node", "auto_advance").stdout == "Boolean value is: True\n"
