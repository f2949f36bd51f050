"""The graph guard: a trial starts only in the stack's own graph, and a publisher that joins a loop
topic during a trial ends it.  The rule (pam_core.graph_guard) and the lifecycle's use of it
(pam_core.trial_lifecycle: the reset decision, the abort, when the check while a trial runs reads
the full view rather than the publisher counts) without processes; the counts and the full view
off a real rclpy graph (pam_ros.graph.LoopGraph); then through real node processes (lockstep): a second publisher on pam/valve_command refuses the reset naming it, one
that appears during a trial aborts it with the reason and shows in the reference node's
/diagnostics, and pam_experiment refuses a domain that already holds a plant_node (exit 2)."""
from __future__ import annotations

import os
import subprocess

import pytest

from pam_bringup.processes import executable
from pam_contract import contract
from pam_core import graph_guard
from pam_core.graph_guard import (GraphView, Publisher, appeared, expected, publisher_counts, refusal, shown,
                                  stack_found)
from pam_core.reference.trajectories import load_set
from pam_core.trial_lifecycle import TrialLifecycle, new_trial_id

S = 1_000_000_000
STACK = {graph_guard.JOINT_STATE: (Publisher("/plant_node", "g1"),),
         graph_guard.VALVE_COMMAND: (Publisher("/ilc_node", "g2"),),
         graph_guard.REFERENCE: (Publisher("/reference_node", "g3"),),
         graph_guard.TRIAL_STATUS: (Publisher("/reference_node", "g4"),)}
SERVERS = {graph_guard.PLANT_RESET: ("/plant_node",), graph_guard.TRIAL_RESET: ("/reference_node",)}


def graph(extra: dict | None = None, servers: dict | None = None) -> GraphView:
    """The stack's graph, with ``extra`` publishers added to their topics and ``servers`` replacing."""
    pubs = {t: tuple(p) for t, p in STACK.items()}
    for topic, more in (extra or {}).items():
        pubs[topic] = pubs.get(topic, ()) + tuple(more)
    return GraphView(pubs, {**SERVERS, **(servers or {})})


# -- the rule ----------------------------------------------------------------------------------------
def test_the_guards_names_are_the_contracts():
    assert (graph_guard.JOINT_STATE, graph_guard.VALVE_COMMAND, graph_guard.REFERENCE, graph_guard.TRIAL_STATUS,
            graph_guard.PLANT_RESET, graph_guard.TRIAL_RESET, graph_guard.PLANT_LOOP) == (
        contract.JOINT_STATE, contract.VALVE_COMMAND, contract.REFERENCE, contract.TRIAL_STATUS,
        contract.PLANT_RESET, contract.TRIAL_RESET, contract.PLANT_LOOP)


def test_the_stacks_own_graph_passes_and_a_rig_under_its_own_name_passes_when_expected():
    assert refusal(graph(), expected()) is None
    rig = GraphView({**STACK, graph_guard.JOINT_STATE: (Publisher("/rig/driver", "r"),)},
                    {**SERVERS, graph_guard.PLANT_RESET: ("/rig/driver",)})
    assert refusal(rig, expected(plant="/rig/driver")) is None
    assert refusal(rig, expected()) == (
        "graph not as expected: pam/joint_state has 1 publisher (/rig/driver), expected one from /plant_node; "
        "pam/plant/reset has 1 server (/rig/driver), expected one from /plant_node")


def test_a_second_valve_command_publisher_is_refused_naming_both_nodes():
    why = refusal(graph({graph_guard.VALVE_COMMAND: [Publisher("/stray", "x")]}), expected())
    assert why == ("graph not as expected: pam/valve_command has 2 publishers (/ilc_node, /stray), "
                   "expected one from /ilc_node")


def test_a_second_node_of_the_same_name_a_missing_publisher_and_two_servers_are_each_named():
    g = graph({graph_guard.JOINT_STATE: [Publisher("/plant_node", "other gid")]},
              {graph_guard.TRIAL_RESET: ("/reference_node", "/reference_node"), graph_guard.PLANT_RESET: ()})
    g.publishers[graph_guard.VALVE_COMMAND] = ()
    assert refusal(g, expected()) == (
        "graph not as expected: pam/joint_state has 2 publishers (/plant_node, /plant_node), expected one from "
        "/plant_node; pam/valve_command has no publisher: /ilc_node is not available; pam/plant/reset has no "
        "server: /plant_node is not available; pam/trial/reset has 2 servers (/reference_node, /reference_node), "
        "expected one from /reference_node")


def test_a_publisher_is_news_during_a_trial_only_by_a_gid_the_reset_did_not_see():
    start = graph()
    assert appeared(start, graph()) is None
    gone = GraphView({**STACK, graph_guard.JOINT_STATE: ()}, SERVERS)
    assert appeared(start, gone) is None                    # a plant that went away: its own watchdogs
    assert appeared(gone, start) == ("a new publisher during the trial: pam/joint_state from /plant_node "
                                     "(publishers now: /plant_node)")   # back with a new gid (a restart)
    assert appeared(start, graph({graph_guard.VALVE_COMMAND: [Publisher("/intruder", "x")]})) == (
        "a new publisher during the trial: pam/valve_command from /intruder (publishers now: /ilc_node, /intruder)")
    assert appeared(start, graph({"pam/ilc/state": [Publisher("/intruder", "x")]})) is None   # not a loop topic


def test_an_endpoint_whose_node_the_graph_does_not_know_is_unnamed_and_still_counts():
    assert graph_guard.full_name("/", "plant_node") == "/plant_node"
    assert graph_guard.full_name("/rig/", "driver") == "/rig/driver"
    unnamed = graph_guard.full_name("_NODE_NAMESPACE_UNKNOWN_", "_NODE_NAME_UNKNOWN_")
    assert unnamed == graph_guard.UNNAMED
    start = graph()
    now = graph({graph_guard.VALVE_COMMAND: [Publisher(unnamed, "x")]})
    assert appeared(start, now) == (f"a new publisher during the trial: pam/valve_command from {unnamed} "
                                    f"(publishers now: /ilc_node, {unnamed})")
    assert "pam/valve_command has 2 publishers" in refusal(now, expected())


def test_names_from_the_graph_are_shown_printable_and_short():
    assert shown("/plant_node") == "/plant_node"
    assert shown("/a\nb\x1b[2J") == "/a?b?[2J"
    long = shown("/" + "n" * 500)
    assert len(long) == graph_guard.NAME_CHARS and long.endswith("...")
    why = refusal(graph({graph_guard.VALVE_COMMAND: [Publisher("/x\n" + "y" * 300, "x")]}), expected())
    assert "\n" not in why and len(why) < 300


def test_a_domain_holds_a_stack_when_a_node_publishes_or_serves_a_pam_name_or_has_a_stack_nodes_name():
    assert stack_found(["/pam_live", "/viewer"], {"/rosout": ["/viewer"], "/parameter_events": ["/viewer"]},
                       {"/viewer/get_parameters": ["/viewer"]}) is None
    assert stack_found(["/plant_node"], {"/pam/joint_state": ["/plant_node"], "/rosout": ["/plant_node"]},
                       {"/pam/plant/reset": ["/plant_node"]}) == (
        "/plant_node (publishes /pam/joint_state, serves /pam/plant/reset, a node name of the stack)")
    assert stack_found(["/script"], {"/pam/valve_command": ["/script"]}, {}) == "/script (publishes /pam/valve_command)"
    assert stack_found(["/ns/ilc_node"], {}, {}) == "/ns/ilc_node (a node name of the stack)"


def test_with_a_rig_its_drivers_topics_and_service_are_expected_and_anything_else_is_a_stack():
    rig = {"/pam/joint_state": ["/plant_node"], "/pam/plant/loop": ["/plant_node"]}
    assert stack_found(["/plant_node"], rig, {"/pam/plant/reset": ["/plant_node"]}, plant_side=True) is None
    assert stack_found(["/plant_node", "/reference_node"], {**rig, "/pam/trial/status": ["/reference_node"]},
                       {}, plant_side=True) == "/reference_node (publishes /pam/trial/status, a node name of the stack)"
    two = {"/pam/joint_state": ["/driver_a", "/driver_b"]}
    assert stack_found(["/driver_a", "/driver_b"], two, {}, plant_side=True) == (
        "/driver_a (publishes /pam/joint_state); /driver_b (publishes /pam/joint_state)")


# -- the lifecycle's use of it ----------------------------------------------------------------------
class Guarded:
    """A TrialLifecycle with the guard, its clocks and its log."""

    def __init__(self):
        self.clock_ns, self.wall_s, self.logs = 10 * S, 100.0, []
        self.life = TrialLifecycle(load_set("paper"), 2.0, 1e-3, 0, 1.0, plant_service="/pam/plant/reset",
                                   clock=lambda: self.clock_ns, wall=lambda: self.wall_s,
                                   log=lambda level, text: self.logs.append((level, text)), guard=expected())

    def run_trial(self, g: GraphView):
        step = self.life.trial_reset(True, g)
        assert step.answer[0], step.answer
        return self.life.plant_reset_answered(step.reset_plant, {"x1_0": 0.1, "start_ns": self.clock_ns,
                                                                 "trial_id": new_trial_id()})


def test_a_reset_in_a_graph_not_the_stacks_is_refused_with_the_line_and_nothing_changes():
    t = Guarded()
    stray = graph({graph_guard.VALVE_COMMAND: [Publisher("/stray", "x")]})
    step = t.life.trial_reset(True, stray)
    assert step.answer == (False, "trial refused: " + refusal(stray, expected()))
    assert step.reset_plant is None and step.statuses == []
    assert t.life.phase == "idle" and t.life.k == -1 and t.life.pending is None
    assert ("error", "trial 0 refused: " + refusal(stray, expected())) in t.logs
    values = t.life.diagnostic_values()
    assert values["graph"] == refusal(stray, expected()) and values["graph_refusals"] == 1
    assert ("error", "trial reset refused: " + refusal(stray, expected())) in t.life.problems()
    assert t.life.trial_reset(True, stray).answer == step.answer            # asked again: counted, not logged again
    assert len(t.logs) == 1 and t.life.graph_refusals == 2
    assert t.life.trial_reset(True, None).answer == (False, "trial refused: graph not read")
    # the stray gone: the next reset starts trial 0, and the problem is gone with it
    assert t.life.trial_reset(True, graph()).answer[0] and t.life.pending.k == 0
    assert t.life.diagnostic_values()["graph"] == "as expected" and t.life.problems() == []


def test_a_publisher_that_appears_during_a_trial_aborts_it_at_once_with_the_reason():
    t = Guarded()
    t.run_trial(graph())
    assert t.life.phase == "running"
    assert t.life.graph_check(graph()).statuses == []        # the same graph: nothing
    intruder = graph({graph_guard.VALVE_COMMAND: [Publisher("/intruder", "x")]})
    step = t.life.graph_check(intruder)
    why = appeared(graph(), intruder)
    assert [(s["k"], s["phase"], s["reason"]) for s in step.statuses] == [(0, "aborted", why)]
    assert t.life.supervisor.k is None and t.life.graph_aborts == 1
    assert t.life.diagnostic_values()["graph"] == why and t.life.problems() == [("error", f"trial 0 aborted: {why}")]
    assert t.life.graph_check(intruder).statuses == []       # once: the trial is over
    assert t.life.verdicts[0]["lifecycle_reason"] == why


# -- how often the check while a trial runs reads the full view ---------------------------------------
def test_a_count_that_differs_from_the_last_full_views_makes_the_full_view_due_at_once():
    views = graph_guard.FullViewSchedule()
    assert views.due(publisher_counts(graph()), 0.0)            # no full view yet
    views.viewed(graph(), 50.0)
    assert not views.due(publisher_counts(graph()), 50.1)
    joined = publisher_counts(graph({graph_guard.VALVE_COMMAND: [Publisher("/intruder", "x")]}))
    assert views.due(joined, 50.1)                              # one more publisher: now, not after the bound
    assert views.due(publisher_counts(GraphView({**STACK, graph_guard.JOINT_STATE: ()})), 50.1)    # one fewer
    assert views.due({graph_guard.JOINT_STATE: 1}, 50.1)       # counts of some topics only: not trusted
    views.viewed(graph({graph_guard.VALVE_COMMAND: [Publisher("/intruder", "x")]}), 50.2)
    assert not views.due(joined, 50.3)                          # the counts of the last full view


def test_with_the_same_counts_the_full_view_is_due_only_on_the_check_nearest_the_bound():
    views = graph_guard.FullViewSchedule()
    assert (views.bound_s, views.period_s) == (graph_guard.GUARD_FULL_VIEW_S, graph_guard.CHECK_PERIOD_S) == (1.0, 0.1)
    views.viewed(graph(), 50.0)
    same = publisher_counts(graph())
    checks = [50.0 + 0.1 * i for i in range(1, 12)]             # the 10 Hz checks after that full view
    assert [t for t in checks if views.due(same, t)][0] == pytest.approx(51.0)
    assert not views.due(same, 50.94) and views.due(same, 50.96) and views.due(same, 57.0)
    assert views.due(same, 49.0)                                # a time before the last full view's
    with pytest.raises(ValueError):
        graph_guard.FullViewSchedule(bound_s=0.1, period_s=0.5)


class Readers:
    """The shell's two reads of the graph, off a GraphView the test sets, and how often each ran."""

    def __init__(self, g: GraphView):
        self.graph, self.counted, self.viewed = g, 0, 0

    def counts(self) -> dict:
        self.counted += 1
        return publisher_counts(self.graph)

    def view(self) -> GraphView:
        self.viewed += 1
        return self.graph


def test_a_swap_with_equal_counts_is_caught_by_the_bounded_full_view_and_aborts_the_trial_naming_it():
    t = Guarded()
    t.run_trial(graph())                        # the reset's full view at wall 100.0
    swapped = GraphView({**STACK, graph_guard.VALVE_COMMAND: (Publisher("/impostor", "y"),)}, SERVERS)
    g = Readers(swapped)                         # the ILC's publisher gone, another in its place: same counts
    for _ in range(9):
        t.wall_s += 0.1
        assert t.life.graph_tick(g.counts, g.view).statuses == []
    assert (g.counted, g.viewed) == (9, 0) and t.life.phase == "running"
    t.wall_s += 0.1                              # 1 s after the reset's full view
    step = t.life.graph_tick(g.counts, g.view)
    why = ("a new publisher during the trial: pam/valve_command from /impostor (publishers now: /impostor)")
    assert appeared(graph(), swapped) == why
    assert [(s["k"], s["phase"], s["reason"]) for s in step.statuses] == [(0, "aborted", why)]
    assert g.viewed == 1 and t.life.graph_aborts == 1


def test_a_new_publisher_is_read_in_full_on_the_check_that_counts_it_and_aborts_the_trial():
    t = Guarded()
    t.run_trial(graph())
    g = Readers(graph())
    t.wall_s += 0.1
    assert t.life.graph_tick(g.counts, g.view).statuses == [] and g.viewed == 0
    g.graph = graph({graph_guard.JOINT_STATE: [Publisher("/plant_node", "a restarted plant")]})
    t.wall_s += 0.1
    step = t.life.graph_tick(g.counts, g.view)
    assert g.viewed == 1 and [s["reason"] for s in step.statuses] == [appeared(graph(), g.graph)]
    assert t.life.graph_tick(g.counts, g.view).statuses == [] and g.counted == 2      # over: nothing read


def test_a_publisher_gone_and_back_with_its_gid_is_read_in_full_each_time_and_no_news():
    t = Guarded()
    t.run_trial(graph())
    g = Readers(GraphView({**STACK, graph_guard.JOINT_STATE: ()}, SERVERS))
    for shown_graph in (g.graph, graph(), graph()):
        g.graph = shown_graph
        t.wall_s += 0.1
        assert t.life.graph_tick(g.counts, g.view).statuses == []
    assert (g.counted, g.viewed) == (3, 2) and t.life.phase == "running"


def test_the_graph_is_not_read_while_no_trial_runs_under_the_guard():
    def unread():
        raise AssertionError("read the graph")
    t = Guarded()
    assert t.life.graph_tick(unread, unread).statuses == []     # idle
    assert t.life.trial_reset(True, graph()).answer[0]
    assert t.life.graph_tick(unread, unread).statuses == []     # the plant reset pending
    life = TrialLifecycle(load_set("paper"), 2.0, 1e-3, 0, 1.0, plant_service="/pam/plant/reset")
    step = life.trial_reset(True)
    life.plant_reset_answered(step.reset_plant, {"x1_0": 0.1, "start_ns": 0, "trial_id": new_trial_id()})
    assert life.phase == "running" and life.graph_tick(unread, unread).statuses == []    # no guard


def test_without_a_guard_the_lifecycle_does_not_read_the_graph():
    life = TrialLifecycle(load_set("paper"), 2.0, 1e-3, 0, 1.0, plant_service="/pam/plant/reset")
    assert life.trial_reset(True).answer[0]
    assert "graph" not in life.diagnostic_values()


# -- through the processes ---------------------------------------------------------------------------
def _params(tmp_path, trials: int = 1, T: float = 2.0) -> dict:
    from pam_bringup.experiment import node_parameters
    from pam_core.ilc.controllers import TrialSpec
    from pam_offline.config import load_config

    cfg = load_config(None, controller="barrier", trials=trials, seed=5)
    cfg.spec = TrialSpec(T=T, dt=1e-3, t_delta=1.0, b_eps=0.15)
    params = node_parameters(cfg, "lockstep", 1000.0, str(tmp_path), first_trial=0, fresh=True)
    params["ilc_node"]["auto_advance"] = False
    params["reference_node"]["diagnostics.period_s"] = 0.2
    return params


def _stray(driver, name: str):
    """A node in the driver's process with an idle publisher on pam/valve_command."""
    import rclpy
    from sensor_msgs.msg import JointState

    node = rclpy.create_node(name, context=driver.context)
    node.create_publisher(JointState, contract.VALVE_COMMAND, contract.LOOP_QOS)
    return node


@pytest.mark.ros
def test_the_loop_graphs_counts_are_of_the_topics_its_full_view_reads_under_a_remapping(ros_domain_id):
    import time

    import rclpy
    from sensor_msgs.msg import JointState

    from pam_ros import graph as ros_graph

    context = rclpy.Context()
    rclpy.init(context=context, args=[], signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        # the guard's node sees pam/valve_command as /rig/valves; one publisher there, one on /pam/valve_command
        me = rclpy.create_node("loop_graph_test", context=context, cli_args=["--ros-args", "-r",
                               "pam/valve_command:=/rig/valves"])
        other = rclpy.create_node("loop_graph_publisher", context=context)
        other.create_publisher(JointState, "/rig/valves", contract.LOOP_QOS)
        other.create_publisher(JointState, "/pam/valve_command", contract.LOOP_QOS)
        other.create_publisher(JointState, "/pam/valve_command", contract.LOOP_QOS)
        other.create_publisher(JointState, "/pam/joint_state", contract.LOOP_QOS)
        loop = ros_graph.LoopGraph(me)
        assert loop.names[graph_guard.VALVE_COMMAND] == "/rig/valves"
        want = {graph_guard.JOINT_STATE: 1, graph_guard.VALVE_COMMAND: 1, graph_guard.REFERENCE: 0,
                graph_guard.TRIAL_STATUS: 0}
        deadline = time.monotonic() + 10.0
        while loop.counts() != want and time.monotonic() < deadline:     # discovery, in this process
            time.sleep(0.02)
        assert loop.counts() == want
        full = loop.view()
        assert publisher_counts(full) == want and full.servers == {}
        assert [p.node for p in full.publishers[graph_guard.VALVE_COMMAND]] == ["/loop_graph_publisher"]
        assert full == GraphView(ros_graph.view(me, services=()).publishers, {})     # the reset's reading, less services
        other.destroy_node()
        me.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


@pytest.mark.ros
def test_a_second_valve_command_publisher_refuses_the_reset_naming_it_and_its_going_lets_trials_start(
        tmp_path, ros_domain_id, ros_stack):
    stack = ros_stack(_params(tmp_path))
    try:
        # the stray first: the reference node learns of it with the rest of the graph when it starts
        driver = stack.connect("guard_reset_test")
        stray = _stray(driver, "stray_ilc")
        stack.launch()
        stack.wait_for_graph(peers=True)
        line = ("trial refused: graph not as expected: pam/valve_command has 2 publishers (/ilc_node, /stray_ilc), "
                "expected one from /ilc_node")
        answers = []
        while line not in answers:       # (refused as "not available" while the reference misses a node)
            answer = driver.call(driver.trial_reset, driver.Trigger.Request(), procs=stack.procs)
            assert not answer.success, answer.message
            answers.append(answer.message)
            assert len(answers) < 100, answers[-3:]
            driver.spin_until(lambda: False, 0.1, stack.procs)
        assert "trial 0 refused: graph not as expected: pam/valve_command has 2 publishers" in \
            stack.node("reference_node").log_text()
        assert not any(s.get("phase") == "running" for s in driver.statuses)
        stray.destroy_node()
        assert driver.request_trial()["k"] == 0         # retried while the reference still sees it
        assert driver.spin_until(lambda: any(s["k"] == 0 and s["phase"] == "running" for s in driver.statuses),
                                 20.0, stack.procs)
    finally:
        stack.close()


@pytest.mark.ros
def test_a_publisher_appearing_during_a_trial_aborts_it_with_the_reason_shown_in_diagnostics(
        tmp_path, ros_domain_id, ros_stack):
    from test_diagnostics import DiagnosticsLog

    from pam_ros import diagnostics

    stack = ros_stack(_params(tmp_path, T=3.0))
    try:
        driver = stack.up("guard_trial_test", peers=True, follow_samples=True)
        log = DiagnosticsLog(driver)
        stack.trial_until_sample(0, 200)
        intruder = _stray(driver, "intruder")

        def aborted():
            return [s for s in driver.statuses if s["k"] == 0 and s["phase"] == "aborted"]
        assert driver.spin_until(aborted, 20.0, stack.procs)
        reason = aborted()[0]["reason"]
        assert reason == ("a new publisher during the trial: pam/valve_command from /intruder "
                          "(publishers now: /ilc_node, /intruder)"), reason
        # the controller stops the trial there (its summary says why) and learns nothing from it
        assert driver.spin_until(lambda: 0 in driver.summaries, 20.0, stack.procs)
        assert driver.summaries[0]["status"] == "aborted" and reason in driver.summaries[0]["reason"]
        assert max(stack.samples) < 3000                  # N = T / dt: the trial never reached its end
        # the plant heard the abort: valves at preload at once (not after the stale-command watchdog)
        plant = stack.node("plant_node")
        assert driver.spin_until(lambda: "trial 0 aborted by the reference node" in plant.log_text(), 10.0,
                                 stack.procs), plant.log_text()[-1500:]
        assert "valves at the preload voltage" in plant.log_text().split("trial 0 aborted by the reference node")[1]

        def shown_in_diagnostics():
            return [i for i in log.of("reference_node") if i[2].get("graph") == reason]
        assert driver.spin_until(shown_in_diagnostics, 10.0, stack.procs)
        _, level, values, message = shown_in_diagnostics()[-1]
        assert level == diagnostics.ERROR and f"trial 0 aborted: {reason}" in message
        assert values["graph_aborts"] == "1"
        intruder.destroy_node()
    finally:
        stack.close()


@pytest.mark.ros
def test_pam_experiment_refuses_a_domain_with_a_plant_node_already_running_with_exit_2(
        tmp_path, ros_domain_id, ros_stack):
    stack = ros_stack(_params(tmp_path))         # stopped by the fixture at the test's end
    plant = stack.start("plant_node")
    n = stack.connect("guard_domain_test").node
    assert stack.driver.spin_until(lambda: n.count_publishers(contract.JOINT_STATE) >= 1, 30.0, stack.procs)
    out = tmp_path / "run"
    done = subprocess.run([executable("pam_bringup", "pam_experiment"), "--trials", "1", "--mode", "lockstep",
                           "--T", "2.0", "--out", str(out), "--no-record", "--quiet"],
                          capture_output=True, text=True, timeout=120, env=dict(os.environ), stdin=subprocess.DEVNULL)
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    line = done.stderr.strip().splitlines()[-1]
    assert line.startswith(f"pam_experiment: ROS domain {ros_domain_id} already holds a pam stack: /plant_node ("), line
    assert "publishes /pam/joint_state" in line and "serves /pam/plant/reset" in line and "ROS_DOMAIN_ID" in line
    assert not (out / "logs").exists()              # no node was started
    assert plant.alive()
