"""pam_experiment: the whole experiment over three node processes and real DDS.

    pam_experiment --trials N --controller NAME --mode {realtime,lockstep} --seed S --out DIR
                   [--config YAML] [--trajectories paper|FILE.yaml] [--set NAME=VALUE ...]
                   [--T SECONDS] [--rate-hz HZ] [--resume | --force] [--no-record | --record-loop-topics]
                   [--plant {sim,external}] [--via-action]

Starts plant_node, reference_node and ilc_node (on a ROS domain of their own unless
ROS_DOMAIN_ID is set; with ``--plant external``, reference_node and ilc_node only, on the
environment's domain, against a rig's drivers already running there, whose pam/joint_state must name
the run's joints, else the run stops before trial 0, exit 2: docs/hardware-contract.md), after
refusing (exit 2) a domain that already holds a pam stack (``check_domain``; docs/safety.md, "The
graph guard"), requests the first trial (the ILC node advances the others,
``auto_advance``; with ``--via-action`` every trial is one goal of the reference node's action
pam/run_trials instead, its feedback printed as it comes), shows progress per trial, and writes
DIR/summary.json in the offline format
(pam_offline.runner's header, entries and writer; realtime entries also carry the loop
figures; written again, whole, after every trial), DIR/traces/trial_KKK.npz (pam_offline's trace
writer, as each trial ends) and the learned weights in
DIR/weights (one file per trial, pam_core.ilc.weights_store).  Unless ``--no-record``, every topic of
the stack goes to the rosbag2 (MCAP) bag DIR/bag (pam_record, started before the first trial and
stopped after the nodes), but for the two per-period topics (``LOOP_TOPICS``): the bag holds every
sample's state and command in the ILC's blocks (pam/ilc/signals), and the recorder would be one
more reader of every period's two messages (docs/observability.md, "Every experiment records its bag");
``--record-loop-topics`` records them as well.  Every process is stopped at the end (SIGINT, then SIGTERM, then
SIGKILL); their logs are in DIR/logs.  A write that fails (its own or the recorder's) stops the run
the same way: one line ``[pam_experiment] stopped: cannot write <path>: <cause>``, exit status 4
(pam_core.durable.EXIT_WRITE_FAILED), summary.json holding the trials before it (docs/tools.md).

An arm's YAML (a ``joints:`` list, pam_offline.arm_config) runs on the simulated plant or a rig's, each trial's
record the arm's entry on pam/trial/arm_summary and every joint's trace, in pam_offline's arm layout
(pam_bringup.arm_experiment, docs/arm.md).
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import time

import yaml

from pam_core import durable, graph_guard, sections
from pam_ros.isolation import adopt, claim_domain, isolated_env, join_line
from pam_bringup.processes import (LOOP_PROCESSES, PLACEMENTS, CpuLatencyRequest, NodeProcess, check_cpu_latency_us,
                                   clean_shared_memory, loop_priorities, placement_cpus, ros_args, stop_all)

MODES = ("realtime", "lockstep")
# the per-period topics (fully qualified): recorded only on request (start_recorder)
LOOP_TOPICS = ("/pam/joint_state", "/pam/valve_command")
LOOP_TOPICS_RE = "^(" + "|".join(map(re.escape, LOOP_TOPICS)) + ")$"


# -- node parameters from one ExperimentConfig (the offline runner's settings) ----------------------
# the ILC node's sensor_timeout_s in a run of this command (s): a lockstep run on a loaded machine
# may hand over no state for longer than the node's own default (0.5 s) without any fault
SENSOR_TIMEOUT_S = 2.0


def check_rate(cfg, rate_hz: float) -> None:
    """ValueError unless ``rate_hz`` is the config's control rate (1 / dt)."""
    if abs(1.0 / rate_hz - cfg.spec.dt) > 1e-15:
        raise ValueError(f"rate_hz={rate_hz} does not match the trial period dt={cfg.spec.dt}")


def node_tables(controller: str) -> dict:
    """{node name: the ParamSpec entries it declares}: the three nodes, the plant over the simulator."""
    from pam_hardware.backends import backend_class, with_backend
    from pam_ilc.ilc_node import NODE_PARAMS, controller_param_table
    from pam_plant.plant_node import COMMON_PARAMS
    from pam_reference.reference_node import REFERENCE_PARAMS

    return {"plant_node": with_backend(COMMON_PARAMS, backend_class("sim")), "reference_node": REFERENCE_PARAMS,
            "ilc_node": NODE_PARAMS + controller_param_table(controller)}


def node_parameters(cfg, mode: str, rate_hz: float, out_dir: str, first_trial: int, fresh: bool,
                    priority: int = 0, archive_weights: bool = False,
                    sensor_timeout_s: float = SENSOR_TIMEOUT_S) -> dict:
    """{node name: {parameter: value}} that make the three nodes run ``cfg`` as pam_offline does: for
    each node the config's value (ExperimentConfig.parameter_values) of every name it declares, then
    the run's own settings (mode, first trial, weights, priority; ``rate_hz`` must be the config's)."""
    check_rate(cfg, rate_hz)
    values = cfg.parameter_values()
    traj = cfg.trajectory_spec
    if not isinstance(traj, str):            # an inline spec from the config: hand it over as a file
        traj = durable.write_atomic(os.path.join(out_dir, "trajectories.yaml"), yaml.safe_dump(traj))
    elif traj != "paper":
        traj = os.path.abspath(traj)
    values["trajectories"] = traj
    rt = loop_priorities(priority)       # the plant side one above the controller
    run = {"plant_node": {"mode": mode, "first_reset": first_trial, "realtime_priority": rt["plant_node"]},
           "reference_node": {"first_trial": first_trial},
           "ilc_node": {"weights_dir": os.path.abspath(os.path.join(out_dir, "weights")), "fresh_start": bool(fresh),
                        "archive_weights": bool(archive_weights),   # --force: the weights already in OUT go aside
                        "auto_advance": True, "last_trial": first_trial + cfg.trials - 1,
                        "sensor_timeout_s": sensor_timeout_s, "realtime_priority": rt["ilc_node"]}}
    return {node: {**{s.name: values[s.name] for s in table if s.name in values}, **run[node]}
            for node, table in node_tables(cfg.controller).items()}


def check_engine(cfg, engine: str) -> None:
    """ValueError (one line) for an engine that is not one, or ``compiled`` with a law it does not run."""
    from pam_offline.compiled_step import check_laws

    if sections.check_engine(engine) == "compiled":
        joints = getattr(cfg, "joints", None) or [cfg]
        check_laws([j.controller for j in joints], getattr(cfg, "names", None))


def write_params_file(path: str, params: dict, sim_time: bool) -> str:
    doc = {}
    for node, values in params.items():
        values = dict(values)
        if sim_time and node != "plant_node":
            values["use_sim_time"] = True
        doc[node] = {"ros__parameters": values}
    return durable.write_atomic(path, yaml.safe_dump(doc, sort_keys=False))


NODES = (("pam_plant", "plant_node"), ("pam_reference", "reference_node"), ("pam_ilc", "ilc_node"))


PLANTS = ("sim", "external")   # plant_node started here, or a rig's drivers already on the graph


# the placement the main job and pam_experiment use unless told otherwise: the one measured best
# (docs/results-log.md: pam_loop_bench --placements one-core,split,spread)
DEFAULT_PLACEMENT = "one-core"


class DomainHeld(ValueError):
    """The ROS domain already holds a pam stack: the run does not start (exit 2)."""


def check_domain(env: dict, sim_plant: bool = True, wait_s: float | None = None) -> str | None:
    """Refuse (DomainHeld, one line naming what was found and how to choose another domain) a
    domain that already holds a pam stack: any node publishing or serving a pam/ name, or named as
    one of the stack's nodes (pam_core.graph_guard.stack_found).  With a rig (``sim_plant``
    False) its driver is expected there: returns the full name of the one node publishing
    pam/joint_state (None when there is none yet), the plant the reference node's guard expects."""
    from pam_ros.graph import SURVEY_S, survey_domain
    from pam_ros.isolation import DOMAIN_RANGE

    nodes, publishers, servers = survey_domain(SURVEY_S if wait_s is None else wait_s, "pam_experiment_survey")
    found = graph_guard.stack_found(nodes, publishers, servers, plant_side=not sim_plant)
    domain = env.get("ROS_DOMAIN_ID", "0")
    if found is not None:
        how = ("start the rig's drivers and pam_experiment with another ROS_DOMAIN_ID" if not sim_plant else
               "set ROS_DOMAIN_ID to a domain of its own (0-232), or unset it: pam_experiment then claims a "
               f"free one of {DOMAIN_RANGE[0]}-{DOMAIN_RANGE[1]} on this machine")
        raise DomainHeld(f"ROS domain {domain} already holds a pam stack: {found}; {how}")
    rig = publishers.get("/" + graph_guard.JOINT_STATE, [])
    return rig[0] if rig else None


class TrialNotStored(RuntimeError):
    """A trial whose learning the ILC node could not store: the run stops after it."""


def not_stored_stop(entry: dict) -> str | None:
    """The one line that stops the run after this trial summary entry, for a trial whose learning
    the ILC node could not store (status ``not_stored``), or None."""
    from pam_core.trial_lifecycle import NOT_STORED

    if entry.get("status") != NOT_STORED:
        return None
    return (f"trial {entry['k']}: {entry.get('reason', 'weights not stored')}; the run stops here "
            f"(--resume runs trial {entry['k']} again from the weights stored)")


def start_nodes(params_file: str, env: dict, log_dir: str, extra_args=(), nodes=NODES,
                placement: str = "spread") -> list[NodeProcess]:
    durable.make_folder(log_dir)
    cpus = placement_cpus(placement)
    procs = []
    try:
        for pkg, exe in nodes:
            procs.append(NodeProcess(pkg, exe, ros_args(params_file) + list(extra_args), env=env,
                                     log_path=os.path.join(log_dir, f"{exe}.log"), cpus=cpus[exe]))
    except BaseException:
        stop_all(procs)
        raise
    return procs


# -- the driver (a small rclpy node inside this process) --------------------------------------------
# how long a trial reset the graph guard refuses is asked again (s): longer than Fast DDS's default
# participant lease (20 s), the time a node killed with kill -9 stays in the graph
GRAPH_SETTLE_S = 30.0
class Driver:
    """Watches the contract topics of one experiment and asks for trials (``arm``: an arm's joint
    names; its entries and every joint's traces are kept too)."""

    def __init__(self, node_name: str = "pam_experiment", arm=()):
        import rclpy
        from rclpy.experimental import EventsExecutor
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        from pam_contract import contract, records

        self.contract, self.records = contract, records
        self.rclpy = rclpy
        from rclpy.signals import SignalHandlerOptions

        self.context = rclpy.Context()
        # signals are this process's own business (see interrupt_on_signals): it must stop its nodes
        rclpy.init(context=self.context, args=["--ros-args", "-p", "use_sim_time:=false"],
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(node_name, context=self.context)
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.summaries, self.traces, self.loops, self.statuses = {}, {}, {}, []
        self.arm_summaries = {}         # an arm's entries (pam/trial/arm_summary), by k
        self.arm, self.joint_traces = tuple(arm), {}        # an arm's traces: {k: {joint: columns}}
        from pam_core.refusals import RefusalLog
        self.refusals = RefusalLog(contract.BAD_KINDS, log=lambda level, text: print(f"[{node_name}] {text}",
                                                                               file=sys.stderr, flush=True))
        self.node.create_subscription(contract.TYPES[contract.TRIAL_SUMMARY], contract.TRIAL_SUMMARY, self._on_summary,
                                      contract.RECORD_QOS)
        self.node.create_subscription(contract.TYPES[contract.PLANT_LOOP], contract.PLANT_LOOP, self._on_loop,
                                      contract.RECORD_QOS)
        # every status heard is kept (a reader history of RECORD_QOS's depth): the end of trial k and the
        # start of k+1 come milliseconds apart, and a one-deep reader would lose the end while busy
        self.node.create_subscription(contract.TYPES[contract.TRIAL_STATUS], contract.TRIAL_STATUS, self._on_status,
                                      contract.RECORD_QOS)
        self.node.create_subscription(Float64MultiArray, contract.TRIAL_TRACE, self._on_trace,
                                      contract.trace_qos(len(self.arm) or 1))
        if arm:                         # an arm's ILC node: the whole entry, per joint
            from std_msgs.msg import String

            self.node.create_subscription(String, contract.ARM_SUMMARY, self._on_arm_summary, contract.RECORD_QOS)
        self.trial_reset = self.node.create_client(Trigger, contract.TRIAL_RESET)
        self._param_clients = {}
        self._run_client = self._run_result = None      # pam/run_trials: the client, the last goal's result
        self._run_heard = False         # its server has discovered this process's readers (discovered_by)
        self.Trigger = Trigger

    def _record(self, decode, msg, what: str):
        """The record ``decode`` (pam_contract.records) reads from ``msg``, or None: refused, counted
        by kind and logged on stderr (pam_core.refusals.RefusalLog)."""
        try:
            return decode(msg)
        except self.contract.BadMessage as exc:
            self.refusals.refuse(what, exc.kind, str(exc))
            return None

    def _on_summary(self, msg):
        s = self._record(self.records.summary_from, msg, "trial summary")
        if s is not None:
            self.summaries[s["k"]] = s

    def _on_arm_summary(self, msg):
        s = self._record(self.contract.json_from, msg, "arm trial summary")
        if s is None:
            return
        if not isinstance(s.get("k"), int) or not isinstance(s.get("joints"), list):
            self.refusals.refuse("arm trial summary", "record", "an arm's entry needs an integer k and joints")
            return
        self.arm_summaries[s["k"]] = s

    def _on_loop(self, msg):
        s = self._record(self.records.plant_loop_from, msg, "plant loop record")
        if s is None:
            return
        # a plant that outlives the experiment (a rig's) keeps the latched figures of an earlier run's
        # trial k: only figures of a trial this driver has seen running are this run's
        if not any(st.get("phase") == "running" and st["k"] == s["k"] for st in self.statuses):
            self.refusals.refuse("plant loop record", "record", f"trial {s['k']} has not run in this experiment "
                                 "(figures of an earlier run)")
            return
        self.loops[s["k"]] = s

    def _on_status(self, msg):
        s = self._record(self.records.status_from, msg, "trial status")
        if s is not None:
            self.statuses.append(s)

    def _on_trace(self, msg):
        got = self._record(self.contract.joint_trace_from, msg, "trace")
        if got is None:
            return
        k, joint, cols = got
        if joint is None:
            self.traces[k] = cols
        elif joint in self.arm:         # a joint of this arm: one message per joint
            self.joint_traces.setdefault(k, {})[joint] = cols
        else:
            self.refusals.refuse("trace", "names", f"a trace of joint {joint!r}, not of this stack's joints")

    def spin_until(self, predicate, timeout: float, procs=()) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            for p in procs:
                if not p.alive():
                    raise p.write_failure() or RuntimeError(f"{p.name} exited with status {p.proc.returncode}:\n"
                                                            f"{p.log_text()[-3000:]}")
            _SPINNING[0] = True          # a signal now is raised after spin_once (interrupt_on_signals)
            try:
                self.executor.spin_once(timeout_sec=0.05)
            finally:
                _SPINNING[0] = False
            if _INTERRUPTED:
                raise KeyboardInterrupt(_INTERRUPTED[0])
        return True

    def wait_for_graph(self, timeout: float, procs=(), sim_plant: bool = True) -> None:
        """Every node up and matched: trial reset service, the loop topics' both ends, records.
        ``sim_plant=False``: the plant side is a rig's driver, which need not publish the plant's
        loop figures nor follow the trial status."""
        contract, n = self.contract, self.node

        def ready():
            return (self.trial_reset.service_is_ready() and n.count_publishers(contract.JOINT_STATE) >= 1
                    and n.count_subscribers(contract.JOINT_STATE) >= 1
                    and n.count_publishers(contract.ILC_STATE) >= 1 and n.count_publishers(contract.VALVE_COMMAND) >= 1
                    and n.count_subscribers(contract.VALVE_COMMAND) >= 1
                    and n.count_publishers(contract.TRIAL_SUMMARY) >= 1
                    and n.count_subscribers(contract.TRIAL_STATUS) >= (3 if sim_plant else 2)
                    and n.count_subscribers(contract.REFERENCE) >= 1
                    and (n.count_publishers(contract.PLANT_LOOP) >= 1 or not sim_plant))
        if not self.spin_until(ready, timeout, procs):
            raise RuntimeError("the three nodes did not come up and match within "
                               f"{timeout} s (see the logs)")

    def set_parameters(self, node: str, values: dict, procs=(), timeout: float = 20.0) -> list:
        """``set_parameters`` on the running node ``node`` (its full name: ``/plant_node``, or a
        remapped one); each value's Python type (bool, int, float, str) is its parameter type.
        Returns the SetParametersResult of each value, in order."""
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        client = self._param_clients.get(node)
        if client is None:
            client = self._param_clients[node] = self.node.create_client(SetParameters, f"{node}/set_parameters")
        # (each time: after a restart the service is a new process's)
        if not self.spin_until(client.service_is_ready, timeout, procs):
            raise RuntimeError(f"{node}/set_parameters is not there after {timeout} s")

        def value(v):
            if isinstance(v, bool):
                return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=v)
            if isinstance(v, int):
                return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=v)
            if isinstance(v, str):
                return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=v)
            return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(v))

        request = SetParameters.Request(parameters=[Parameter(name=k, value=value(v)) for k, v in values.items()])
        return list(self.call(client, request, timeout, procs).results)

    def call(self, client, request, timeout: float = 20.0, procs=(), attempt_s: float = 2.0):
        """An idempotent service call; the response.  Sent again after ``attempt_s`` without an
        answer: a request the server received before it had discovered this client is never
        answered (Fast DDS), and waiting longer does not help."""
        deadline = time.monotonic() + timeout
        while True:
            fut = client.call_async(request)
            if self.spin_until(fut.done, max(0.1, min(attempt_s, deadline - time.monotonic())), procs):
                return fut.result()
            client.remove_pending_request(fut)
            if time.monotonic() > deadline:
                raise RuntimeError(f"{client.srv_name} did not answer within {timeout} s")

    def wait_for_peers(self, timeout: float, procs=()) -> None:
        """Until the ILC node hears a joint-state publisher and the plant a valve-command publisher,
        by their own count (their /diagnostics, about 1 Hz): after a node restarts, this process's
        view of the graph (wait_for_graph) can be ahead of theirs, and a trial started then aborts
        on a stale sensor."""
        from diagnostic_msgs.msg import DiagnosticArray

        from pam_ros import diagnostics

        heard = {}

        def on_diagnostics(msg):
            for st in msg.status:
                values = {kv.key: kv.value for kv in st.values}
                for node, key in (("ilc_node", "joint_state_publishers"), ("plant_node", "valve_command_publishers")):
                    if st.name.startswith(f"{node}:") and key in values:
                        heard[node] = values[key] not in ("0", diagnostics.NOT_APPLICABLE)

        sub = self.node.create_subscription(DiagnosticArray, diagnostics.DIAGNOSTICS, on_diagnostics,
                                            diagnostics.DIAGNOSTICS_QOS)
        try:
            if not self.spin_until(lambda: heard.get("ilc_node") and heard.get("plant_node"), timeout, procs):
                raise RuntimeError(f"the ILC and plant nodes did not hear each other within {timeout} s "
                                   f"(by their /diagnostics: {heard})")
        finally:
            self.node.destroy_subscription(sub)

    def discovered_by(self, node: str, timeout: float, procs=()) -> None:
        """Until the running ``node`` (``reference_node``, ...) has discovered every reader this
        process made before this call.  A participant announces its readers in the order it makes
        them (one reliable stream), and a subscription made here hears ``node``'s /diagnostics (about
        1 Hz) only once ``node`` has discovered it, so the earlier readers too.  For a client made
        after the graph was up: this side matches the server at once (its endpoints are known), the
        server this side's reply reader only when that announcement arrives, and an answer sent
        before then is lost (a goal accepted, its acceptance never heard)."""
        from diagnostic_msgs.msg import DiagnosticArray

        from pam_ros import diagnostics

        heard = []
        sub = self.node.create_subscription(
            DiagnosticArray, diagnostics.DIAGNOSTICS,
            lambda msg: heard.extend(st.name for st in msg.status if st.name.startswith(f"{node}:")),
            diagnostics.DIAGNOSTICS_QOS)
        try:
            if not self.spin_until(lambda: heard, timeout, procs):
                raise RuntimeError(f"{node} did not discover this process's new readers within {timeout:g} s "
                                   "(no /diagnostics of it heard)")
        finally:
            self.node.destroy_subscription(sub)

    def wait_for_recorder(self, timeout: float, procs=(), recorder: str = "pam_record",
                          loop_topics: bool = False) -> None:
        """Until ``recorder`` subscribes to every topic of the graph that has a publisher (other
        than itself; the per-period LOOP_TOPICS only with ``loop_topics``; not the hidden ones, e.g.
        an action's ``_action/`` topics, which it leaves out as `ros2 bag record` does): from then on
        it records everything the stack publishes."""
        from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

        n = self.node
        skip = () if loop_topics else LOOP_TOPICS

        def ready():
            for topic, _ in n.get_topic_names_and_types():
                if topic in skip or topic_or_service_is_hidden(topic) or not any(i.node_name != recorder for i in n.get_publishers_info_by_topic(topic)):
                    continue
                if not any(i.node_name == recorder for i in n.get_subscriptions_info_by_topic(topic)):
                    return False
            return not loop_topics or n.count_subscribers(self.contract.JOINT_STATE) >= 2
        if not self.spin_until(ready, timeout, procs):
            raise RuntimeError(f"{recorder} did not subscribe to every topic within {timeout} s")

    def request_trial(self, timeout: float = 10.0, attempt_s: float = 2.0) -> dict:
        """Trial reset; the answer ({"k", "reference"}).  A request sent before the service's server
        has discovered this client is never answered (Fast DDS): so wait for the service first, then
        give each request ``attempt_s``; an unanswered one is sent again, unless the latched status
        shows that it was served (a new trial running: its answer was what got lost).  A refusal by the
        graph guard is asked again for up to GRAPH_SETTLE_S in all: a node killed with kill -9 stays
        in the graph until its DDS lease runs out, and so does the reset refusal its restart brings."""
        start = time.monotonic()
        deadline = start + timeout
        if not self.spin_until(self.trial_reset.service_is_ready, timeout):
            raise RuntimeError(f"trial reset refused: {self.contract.TRIAL_RESET} not available within {timeout:g} s")
        while True:
            seen = len(self.statuses)
            before = max((st["k"] for st in self.statuses if st.get("phase") == "running"), default=-1)
            fut = self.trial_reset.call_async(self.Trigger.Request())
            self.spin_until(fut.done, max(0.1, min(attempt_s, deadline - time.monotonic())))
            if fut.done() and fut.result().success:
                return self.contract.json_from(fut.result().message)
            if not fut.done():
                started = [st for st in self.statuses[seen:] if st.get("phase") == "running" and st["k"] > before]
                if started:
                    return {"k": started[-1]["k"], "reference": started[-1].get("reference", "")}
            if fut.done() and graph_guard.REFUSED in fut.result().message:
                deadline = max(deadline, start + GRAPH_SETTLE_S)
            if time.monotonic() > deadline:
                why = fut.result().message if fut.done() else "no answer"
                raise RuntimeError(f"trial reset refused: {why}")
            if fut.done():
                self.spin_until(lambda: False, 0.2)      # the reference may not see the plant yet

    def run_trials(self, trials: int, first_k: int, on_feedback=None, timeout: float = 30.0, procs=()):
        """A goal of the reference node's action pam/run_trials (``trials`` from ``first_k``); its
        goal handle once accepted, RuntimeError when rejected (the reason is in the reference
        node's log and /diagnostics ``run_rejected``).  ``on_feedback(feedback)`` for each feedback."""
        from rclpy.action import ActionClient

        from pam_interfaces.action import RunTrials

        if self._run_client is None:
            self._run_client = ActionClient(self.node, RunTrials, "pam/run_trials")
        if not self.spin_until(self._run_client.server_is_ready, timeout, procs):
            raise RuntimeError(f"pam/run_trials is not there after {timeout:g} s")
        if not self._run_heard:         # (a client made after the graph was up: see discovered_by)
            server = self.node.get_publishers_info_by_topic("/pam/run_trials/_action/status")[0].node_name
            self.discovered_by(server, timeout, procs)
            self._run_heard = True
        fut = self._run_client.send_goal_async(RunTrials.Goal(trials=trials, first_k=first_k),
                                               feedback_callback=lambda m: on_feedback and on_feedback(m.feedback))
        if not self.spin_until(fut.done, timeout, procs):
            raise RuntimeError(f"pam/run_trials did not answer the goal within {timeout:g} s")
        if not fut.result().accepted:
            raise RuntimeError("pam/run_trials rejected the goal (the reason: the reference node's log)")
        self._run_result = fut.result().get_result_async()
        return fut.result()

    def run_ended_without(self, k: int) -> str | None:
        """Why the pam/run_trials goal sent last ended without trial k (its result came, and holds no
        summary of k), or None (no result yet, or k among its summaries)."""
        fut = self._run_result
        if fut is None or not fut.done() or k in [s.k for s in fut.result().result.summaries]:
            return None
        answer = fut.result()
        return f"pam/run_trials ended (status {answer.status}) before trial {k}: {answer.result.reason or 'no reason'}"

    def run_result(self, timeout: float, procs=()):
        """The result of a pam/run_trials goal (RuntimeError unless it succeeded in ``timeout`` s)."""
        from action_msgs.msg import GoalStatus

        fut = self._run_result
        if not self.spin_until(fut.done, timeout, procs):
            raise RuntimeError(f"pam/run_trials gave no result within {timeout:g} s")
        answer = fut.result()
        if answer.status != GoalStatus.STATUS_SUCCEEDED:
            raise RuntimeError(f"pam/run_trials ended with status {answer.status}: {answer.result.reason}")
        return answer.result

    def close(self) -> None:
        from pam_ros import graph
        graph.leave(self.executor, self.node, self.rclpy, self.context)


# -- the experiment --------------------------------------------------------------------------------
_SPINNING = [False]      # the driver's executor is in spin_once (C++ calling Python callbacks)
_INTERRUPTED = []        # the name of the signal that arrived


def interrupt_on_signals() -> None:
    """SIGINT and SIGTERM raise KeyboardInterrupt here, so that ``run`` stops every node it started
    (its ``finally``), whether the signal comes from a terminal, a background job (where SIGINT
    starts ignored) or a supervisor's SIGTERM.  While the driver spins, the exception is raised
    right after spin_once returns: raised inside a callback that rclpy's C++ executor is calling,
    it would come out as a pybind11 conversion error ("Unable to convert call argument '0' to Python
    object") and the command would exit 1, not 130."""
    def interrupt(signum, frame):
        signal.signal(signal.SIGINT, signal.SIG_IGN)      # the clean-up runs to its end (bounded:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)     # SIGINT, SIGTERM, SIGKILL with timeouts)
        name = signal.Signals(signum).name
        _INTERRUPTED.append(name)
        if not _SPINNING[0]:
            raise KeyboardInterrupt(name)
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)


def progress_line(k_done: int, n: int, entry: dict, elapsed: float, loop: dict | None) -> str:
    from pam_core.strict_json import number      # the records are strict JSON: a missing figure is null

    remaining = elapsed / k_done * (n - k_done)
    extra = ""
    if loop:
        extra = (f"  on-time {number(loop['on_time']) * 100:6.2f}%  lat p99 {number(loop['latency_p99_ms']):.3f} ms"
                 f"  overruns {loop['overruns']}")
    flag = "" if entry["status"] == "ok" else f"  [{entry['status']}: {entry['reason']}]"
    if loop and loop.get("warning"):
        flag += f"  [missed deadlines: {loop['missed_run_max']} periods in a row]"
    return (f"[pam_experiment] trial {k_done:3d}/{n} (k={entry['k']})  J={number(entry['J']) * 1e3:8.3f} mrad  "
            f"max|e1|[t_d,T]={number(entry['max_e1']) * 1e3:8.3f} mrad{extra}  elapsed {elapsed:7.1f}s  "
            f"remaining {remaining:7.1f}s{flag}")


def feedback_line(fb) -> str:
    """One line of a pam/run_trials feedback (pam_interfaces/action/RunTrials)."""
    from pam_core.trial_lifecycle import PHASES

    phase = PHASES[fb.phase] if fb.phase < len(PHASES) else str(fb.phase)
    on_time = "" if fb.on_time != fb.on_time else f"  on-time {fb.on_time * 100:6.2f}%"
    return (f"[pam_experiment] feedback: trial k={fb.k} {phase} sample {fb.sample}/{fb.samples}  "
            f"J={fb.j * 1e3:8.3f} mrad  margin={fb.margin * 1e3:8.3f} mrad{on_time}  ({fb.trials_done} done)")


def scheduling(procs) -> dict:
    """{process name: "SCHED_FIFO <priority>" or "normal"}, read from the running processes (what the
    kernel granted, not what was asked)."""
    out = {}
    for p in procs:
        try:
            fifo = os.sched_getscheduler(p.pid) == os.SCHED_FIFO
            out[p.name] = f"SCHED_FIFO {os.sched_getparam(p.pid).sched_priority}" if fifo else "normal"
        except OSError:
            out[p.name] = "unknown"
    return out


def note_scheduling(summary: dict, procs, priority: int, stream) -> None:
    """summary["scheduling"] as the kernel granted it while trial 0 ran (a node asks for SCHED_FIFO
    at the end of its start, after its topics are in the graph: a read before the first trial can
    see a node that is about to get it), and a warning for a loop process without the ``priority``
    asked for (0: none asked)."""
    summary["scheduling"] = scheduling(procs)
    missing = [n for n, how in summary["scheduling"].items() if n in LOOP_PROCESSES and how == "normal"]
    if priority > 0 and missing:
        asked = loop_priorities(priority)
        print(f"[pam_experiment] WARNING: SCHED_FIFO not granted to "
              f"{', '.join(f'{n} (asked {asked[n]})' for n in missing)}: needs root or CAP_SYS_NICE; the loop "
              "runs with normal scheduling, and its figures are those", file=stream, flush=True)


def e1_at_missed_run(trace: dict, loop: dict, after: int = 50) -> float | None:
    """What the longest run of missed deadlines did to the trial: max |e1| over that run and the
    ``after`` samples that follow it (None without a miss)."""
    start, run = loop.get("missed_run_start"), loop.get("missed_run_max") or 0
    if start is None or run <= 0:
        return None
    e1 = trace["e1"][start:start + run + after]
    return float(max(abs(float(v)) for v in e1)) if len(e1) else None


def bag_path(out_dir: str) -> str:
    """OUT/bag, or OUT/bag_2, OUT/bag_3, ... when a previous run (e.g. before a --resume) left one."""
    path, n = os.path.join(out_dir, "bag"), 1
    while os.path.exists(path):
        n += 1
        path = os.path.join(out_dir, f"bag_{n}")
    return path


def start_recorder(bag_dir: str, env: dict, log_dir: str, placement: str = "spread",
                   loop_topics: bool = False) -> NodeProcess:
    """pam_record on the experiment's domain: every topic into the bag ``bag_dir``; the per-period
    topics (LOOP_TOPICS) only with ``loop_topics``."""
    durable.make_folder(log_dir)
    exclude = [] if loop_topics else ["--exclude", LOOP_TOPICS_RE]
    return NodeProcess("pam_report", "pam_record", ["-o", bag_dir, "--discovery-period", "0.1", *exclude], env=env,
                       log_path=os.path.join(log_dir, "pam_record.log"), cpus=placement_cpus(placement)["pam_record"])


def start_live(port: int, env: dict, log_dir: str, placement: str = "spread") -> NodeProcess:
    """pam_live on the experiment's domain: the stack in Foxglove at ws://127.0.0.1:PORT."""
    durable.make_folder(log_dir)
    return NodeProcess("pam_live", "pam_live", ["--port", str(port)], env=env,
                       log_path=os.path.join(log_dir, "pam_live.log"), cpus=placement_cpus(placement)["pam_live"])


def write_last_summary(out_dir: str, summary: dict) -> None:
    """summary.json with the run's closing figures.  When the run is already stopping
    (``stopped_early``), a failure to write it is not the news: the summary.json of the trials
    so far stays on disk and the first failure goes on up."""
    from pam_offline.runner import write_summary

    try:
        write_summary(out_dir, summary)
    except durable.WriteFailed:
        if "stopped_early" not in summary:
            raise


def run(cfg, mode: str, out_dir: str, rate_hz: float = 1000.0, first_trial: int = 0, fresh: bool = True,
        quiet: bool = False, stream=sys.stdout, graph_timeout: float = 60.0, priority: int = 0,
        record: bool = False, plant: str = "sim", placement: str = DEFAULT_PLACEMENT,
        archive_weights: bool = False, live: int | None = None, cpu_latency_us: int | None = None,
        record_loop_topics: bool = False, node_params: dict | None = None, via_action: bool = False,
        engine: str = "exact") -> dict:
    """Run ``cfg.trials`` trials over the three nodes; returns the summary (also written to out_dir).
    With ``record`` (the command's default; off here so that benchmarks measure the loop alone),
    every topic goes to the bag ``summary["bag"]`` (OUT/bag), the per-period LOOP_TOPICS only with
    ``record_loop_topics`` (``summary["bag_topics"]`` says which).  ``node_params``: {node name:
    {parameter: value}} set over the ones derived from ``cfg`` (e.g. ``diagnostics.period_s``).  ``placement``: where the processes sit
    (pam_bringup.processes.PLACEMENTS).  ``plant="external"``: no plant_node
    is started; the rig's drivers on the environment's ROS domain are the plant (realtime only).
    ``live``: a port; pam_live serves the stack to Foxglove there (ws://127.0.0.1:PORT) while it runs.
    ``cpu_latency_us``: a CPU wake-up latency request held while the run lasts (0: idle CPUs poll
    instead of halting; pam_bringup.processes.CpuLatencyRequest), what the main job uses.
    ``via_action``: the trials run as one goal of the reference node's action pam/run_trials (the
    ILC node does not advance them), its feedback printed as it comes; summary.json is built from
    the same topics either way.  ``engine``: the ILC node's and the simulated plant's per-period step
    (``exact``, or ``compiled``: pam_offline.compiled_step, whose lockstep run equals ``pam_offline
    --engine kernel``); summary.json's ``engine`` says which ran."""
    from pam_core.ilc.trial import make_trace
    from pam_contract.records import summary_loop
    from pam_core.strict_json import number
    from pam_offline.runner import add_trial, summary_header, write_trace
    from pam_bringup import arm_experiment

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}")
    arm = arm_experiment.is_arm(cfg)     # an arm: pam_offline's arm layout (pam_bringup.arm_experiment)
    check_rate(cfg, rate_hz)
    cfg.check_reach(first_trial)        # every trial's reference, before any node starts
    # a resumed arm's summary.json carries on the trials it holds (one joint's starts afresh)
    earlier = arm_experiment.earlier_trials(out_dir, cfg, first_trial) if arm and not fresh else []
    if plant not in PLANTS:
        raise ValueError(f"plant must be one of {PLANTS}")
    check_cpu_latency_us(cpu_latency_us)        # before the domain claim: nothing to release yet
    sim_plant = plant == "sim"
    if not sim_plant and mode != "realtime":
        raise ValueError("an external plant (a rig) runs in realtime only: lockstep needs plant_node's clock")
    durable.make_folder(out_dir)
    claim = None
    env = dict(os.environ)
    if "ROS_DOMAIN_ID" not in env and sim_plant:     # a rig is found on the environment's domain
        claim = claim_domain()
        env = isolated_env(claim.domain_id, env)
    adopt(env)
    try:
        rig = check_domain(env, sim_plant)          # before any node starts
    except BaseException:
        if claim is not None:
            claim.release()
        raise
    params = (arm_experiment.arm_node_parameters if arm else node_parameters)(
        cfg, mode, rate_hz, out_dir, first_trial, fresh, priority, archive_weights)
    check_engine(cfg, engine)
    for node in ("ilc_node", "plant_node"):
        params[node]["engine"] = engine
    if via_action:                      # the goal asks for every trial
        params["ilc_node"]["auto_advance"] = False
    if rig is not None:                 # the rig's driver is the plant the reference node's guard expects
        params["reference_node"]["expected_plant_node"] = rig
    for node, values in (node_params or {}).items():
        params.setdefault(node, {}).update(values)
    if not sim_plant:
        params.pop("plant_node")        # the rig's drivers have their own parameters
    params_file = write_params_file(os.path.join(out_dir, "node_params.yaml"), params, mode == "lockstep")
    summary = arm_experiment.arm_header(cfg) if arm else summary_header(cfg)
    summary["trials"] += earlier
    summary["mode"] = mode
    summary["engine"] = engine
    summary["domain_id"] = int(env.get("ROS_DOMAIN_ID", 0))
    summary["plant"] = plant
    summary["placement"] = placement
    summary["ros_env"] = join_line(env)
    if not quiet:
        print(f"[pam_experiment] ROS graph: {summary['ros_env']}", file=stream, flush=True)
    procs, driver, recorder, bridge = [], None, None, None
    t_start = time.monotonic()
    latency = CpuLatencyRequest(cpu_latency_us)
    summary["cpu_latency"] = latency.note
    if cpu_latency_us is not None and not latency.granted:
        print(f"[pam_experiment] WARNING: CPU wake-up latency request {latency.note} (needs root): idle CPUs "
              "may halt between periods, and the loop's figures are those", file=stream, flush=True)
    try:
        procs = start_nodes(params_file, env, os.path.join(out_dir, "logs"),
                            nodes=NODES if sim_plant else [n for n in NODES if n[1] != "plant_node"],
                            placement=placement)
        if live is not None:
            bridge = start_live(live, env, os.path.join(out_dir, "logs"), placement)
        driver = Driver(arm=cfg.names if arm else ())
        driver.wait_for_graph(graph_timeout, procs, sim_plant=sim_plant)
        if not sim_plant:               # a rig of other joints is refused before its first reset
            arm_experiment.check_plant_joints(driver, arm_experiment.run_joints(cfg), graph_timeout, procs, rig)
        summary["scheduling"] = scheduling(procs)    # read again once trial 0 ran (note_scheduling)
        # the ILC must hear the plant and the plant the ILC before trial 0 (this process's view of the graph
        # can be ahead of theirs: the plant may not yet hear the ILC in trial 0, and in realtime the
        # trial's first samples would go unanswered); a rig's ILC likewise
        driver.wait_for_peers(graph_timeout, procs)
        if bridge is not None:
            if not driver.spin_until(lambda: "ws://" in bridge.log_text(), graph_timeout, procs + [bridge]):
                raise RuntimeError(f"pam_live did not start within {graph_timeout} s:\n{bridge.log_text()[-2000:]}")
            summary["live"] = bridge.log_text().split("pam_live: ", 1)[1].split(" ", 1)[0]
            if not quiet:
                print(f"[pam_experiment] live view: {summary['live']} (Foxglove / Lichtblick, docs/observability.md)",
                      file=stream, flush=True)
        if record:
            summary["bag"] = os.path.abspath(bag_path(out_dir))
            summary["bag_topics"] = "all" if record_loop_topics else "all but " + ", ".join(LOOP_TOPICS)
            recorder = start_recorder(summary["bag"], env, os.path.join(out_dir, "logs"), placement,
                                      loop_topics=record_loop_topics)
            driver.wait_for_recorder(graph_timeout, procs + [recorder], loop_topics=record_loop_topics)
        t0 = time.monotonic()
        cpu0 = {p.name: p.cpu_seconds() for p in procs}
        watched = procs + [recorder] if recorder is not None else procs  # a recorder that cannot write ends the run
        ks = list(range(first_trial, first_trial + cfg.trials))
        per_trial = cfg.spec.T * (1.5 if mode == "realtime" else 20.0) + 30.0
        goal = None
        if via_action:
            def told(fb):
                if not quiet:
                    print(feedback_line(fb), file=stream, flush=True)
            goal = driver.run_trials(cfg.trials, first_trial, told, graph_timeout, watched)
        else:
            driver.request_trial()
        for done, k in enumerate(ks, start=1):
            def have(k=k):
                heard = arm_experiment.has_trial(driver, cfg, k) if arm else k in driver.traces
                return k in driver.summaries and heard
            def refused(k=k):           # refused at its plant's reset (a plant of other joints): no summary comes
                return arm_experiment.refused_at_reset(driver.statuses, k)
            if not driver.spin_until(lambda: have() or (goal is not None and driver.run_ended_without(k))
                                     or refused(), per_trial, watched):
                raise RuntimeError(f"trial {k}: no summary within {per_trial:.0f} s")
            if not have():              # refused at its reset, or the goal ended before this trial: why
                raise refused() or RuntimeError(driver.run_ended_without(k))
            if mode == "realtime":      # plant_node's loop figures, with any backend (a foreign driver: none)
                driver.spin_until(lambda k=k: k in driver.loops, 2.0, watched)
            entry = trial_entry(driver, k, per_trial, watched, driver.arm_summaries if arm else None)
            if done == 1:
                note_scheduling(summary, procs, priority if mode == "realtime" else 0, stream)
            entry.pop("weights", None)
            loop = driver.loops.get(k) if mode == "realtime" else None
            if arm:                     # every joint's trace and summary.json, then the arm's
                arm_experiment.add_arm_trial(out_dir, cfg, summary, entry, driver.joint_traces.pop(k), loop,
                                             mode == "realtime")
            else:
                cols = driver.traces[k]
                ref = cfg.trajectories.samples(k, cfg.spec.T, cfg.spec.dt)
                trace = make_trace(cfg.spec, ref, number(entry["x1_0"]), cols["x1"], cols["x2"], cols["u"],
                                   cols["u_l"], cols["u_r"])
                write_trace(out_dir, k, trace)
                if mode == "realtime":
                    # "missed": periods the plant ran on the previous command (samples - on time)
                    entry["loop"] = summary_loop(loop, e1_at_missed_run(trace, loop)) if loop else None
                add_trial(out_dir, summary, entry)      # summary.json after every trial, whole
            if not quiet:
                print(progress_line(done, len(ks), entry, time.monotonic() - t0, loop), file=stream, flush=True)
            stop = not_stored_stop(entry)
            if stop:
                raise TrialNotStored(stop)
        if goal is not None:
            result = driver.run_result(per_trial, watched)
            if [s.k for s in result.summaries] != ks:
                raise RuntimeError(f"pam/run_trials ran trials {[s.k for s in result.summaries]}, not {ks}")
        wall = time.monotonic() - t0
        summary["wall_s"] = wall
        summary["speed_vs_realtime"] = cfg.trials * cfg.spec.T / wall
        summary["cpu"] = {p.name: (p.cpu_seconds() - cpu0[p.name]) / wall for p in procs}
        if arm:                         # every joint's summary.json with the run's wall time, as pam_offline's
            from pam_offline.arm_runner import write_joint_summaries
            write_joint_summaries(out_dir, cfg, summary)
    except BaseException as exc:
        summary["stopped_early"] = f"{type(exc).__name__}: {exc}"    # the trials so far are kept
        raise
    finally:
        if driver is not None:
            driver.close()
        stop_all(procs + ([bridge] if bridge is not None else []))
        if bridge is not None:
            procs = procs + [bridge]
        if recorder is not None:          # after the nodes: it records up to their last message, then closes the bag
            recorder.stop(timeouts=(60.0, 5.0, 2.0))
            procs = procs + [recorder]
            if recorder.killed:
                clean_shared_memory()
        latency.close()
        if claim is not None:
            claim.release()
        summary["processes"] = {p.name: {"exit": p.proc.returncode, "stopped_by": p.stopped_by} for p in procs}
        summary["weights_dir"] = params["ilc_node"]["weights_dir"]
        write_last_summary(out_dir, summary)
    summary["setup_s"] = t0 - t_start
    return summary


def first_trial_of(args, arm=None) -> int:
    """k of the run's first trial: --first-trial, else 0, or with --resume the trial after the newest
    weights in OUT/weights (an arm, ``arm`` its joint names: the newest every joint stored in
    OUT/weights/<joint>/, pam_bringup.arm_experiment.resume_first_trial)."""
    if args.first_trial is not None:
        return args.first_trial
    if not args.resume:
        return 0
    if arm is not None:
        from pam_bringup.arm_experiment import resume_first_trial
        return resume_first_trial(args.out, arm)
    newest = newest_stored(os.path.join(args.out, "weights"))
    return 0 if newest is None else newest + 1


def newest_stored(folder: str) -> int | None:
    """k of the newest trial whose weights file ``folder`` holds (its file names), None when none."""
    from pam_core.ilc.weights_store import FILE_RE
    ks = [int(m.group(1)) for m in map(FILE_RE.match, os.listdir(folder) if os.path.isdir(folder) else []) if m]
    return max(ks) if ks else None


def trial_entry(driver, k: int, timeout: float, procs=(), entries: dict | None = None) -> dict:
    """The summary.json entry of trial k: the controller's summary (``entries[k]`` when given: an
    arm's entry, its aggregate's status the verdict's) with the one verdict of
    pam_core.trial_lifecycle.trial_verdict over it and the lifecycle's end of k (waited for up to
    ``timeout`` s; not heard when a later trial's status came first or the time ran out)."""
    from pam_core.trial_lifecycle import NOT_HEARD, end_of, trial_verdict

    driver.spin_until(lambda: end_of(driver.statuses, k) is not None, timeout, procs)
    end = end_of(driver.statuses, k)
    entry = dict((driver.summaries if entries is None else entries)[k])
    entry.update(trial_verdict(entry, None if end in (None, NOT_HEARD) else end))
    return entry


def main(argv=None) -> int:
    from pam_core import results_folder
    from pam_offline.cli import final_summary, parse_sets, prepare_out, print_final
    from pam_offline.arm_config import load_arm_config
    from pam_core.ilc.controllers import controller_names
    from pam_bringup import arm_experiment
    from pam_bringup.arm_experiment import PlantRefused, is_arm

    ap = argparse.ArgumentParser(prog="pam_experiment", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--controller", choices=controller_names(), default=None)
    ap.add_argument("--mode", choices=MODES, default="realtime")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--out", required=True, help="output folder (summary.json, traces/, weights/, logs/)")
    ap.add_argument("--config", default=None, help="experiment YAML (the pam_offline format; an arm's "
                    "joints: list, docs/arm.md)")
    ap.add_argument("--trajectories", default=None, help="'paper' or a trajectory-set YAML")
    ap.add_argument("--set", action="append", metavar="NAME=VALUE", help="controller parameter")
    ap.add_argument("--T", type=float, default=None, help="trial length (s), overrides the config")
    ap.add_argument("--rate-hz", type=float, default=None, help="control rate (default 1 / dt of the config)")
    ap.add_argument("--resume", action="store_true",
                    help="continue from the newest weights in OUT/weights (default: fresh start)")
    ap.add_argument("--first-trial", type=int, default=None,
                    help="k of the first trial (default 0; with --resume the trial after the newest weights)")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="P",
                    help="SCHED_FIFO priority 1-98 for the ILC node, the plant node one above it (at most 98; "
                         "pam_bringup.processes.loop_priorities); 0: normal scheduling")
    rec = ap.add_mutually_exclusive_group()
    rec.add_argument("--no-record", action="store_true", help="do not record the topics to OUT/bag")
    rec.add_argument("--record-loop-topics", action="store_true",
                     help="record the per-period topics too (pam/joint_state, pam/valve_command: one more reader "
                          "of every period's messages); without it the bag holds every sample in pam/ilc/signals")
    ap.add_argument("--plant", choices=PLANTS, default="sim",
                    help="sim: start plant_node (default); external: a rig's drivers already running on "
                         "this ROS_DOMAIN_ID are the plant (realtime only; docs/hardware-contract.md)")
    ap.add_argument("--placement", choices=PLACEMENTS, default=DEFAULT_PLACEMENT,
                    help="CPU placement: one-core (every process on one CPU), split (plant and ILC on one, the "
                         "rest on the other), spread (the kernel decides); default %(default)s, the measured best")
    ap.add_argument("--live", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                    help="serve the running stack to Foxglove/Lichtblick at ws://127.0.0.1:PORT (default 8765; pam_live)")
    ap.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                    help="hold a CPU wake-up latency request of US microseconds while the run lasts "
                         "(/dev/cpu_dma_latency, needs root; 0: idle CPUs poll instead of halting, what the main "
                         "job passes; README 'Running the nodes by hand')")
    ap.add_argument("--via-action", action="store_true",
                    help="run the trials as one goal of the reference node's action pam/run_trials and print its "
                         "feedback (default: the trial reset service, the ILC node advancing the trials)")
    ap.add_argument("--engine", choices=sections.ENGINES, default="exact",
                    help="the ILC node's and the simulated plant's per-period step: exact (every law) or compiled "
                         "(one compiled call per period for every joint; barrier, pid: lockstep equals pam_offline "
                         "--engine kernel)")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--force", action="store_true",
                    help="without --resume: replace an OUT that holds results (its weights/ moved to an archive)")
    args = ap.parse_args(argv)
    try:
        check_cpu_latency_us(args.cpu_latency_us)
        cfg = load_arm_config(args.config, controller=args.controller, trials=args.trials, seed=args.seed,
                              controller_params=parse_sets(args.set), trajectories=args.trajectories)
        if args.T is not None or args.rate_hz is not None:
            from pam_core.ilc.controllers import TrialSpec
            from pam_core.ilc.trial import trial_size_check
            dt = 1.0 / args.rate_hz if args.rate_hz else cfg.spec.dt
            for joint in cfg.joints if is_arm(cfg) else [cfg]:      # an arm: one trial, every joint's
                # before the grid is built: a tiny dt must be refused, not allocated
                trial_size_check(args.T if args.T is not None else joint.spec.T, dt, joint.controller,
                                 joint.controller_params)
                joint.spec = TrialSpec(T=args.T if args.T is not None else joint.spec.T, dt=dt,
                                       t_delta=joint.spec.t_delta, b_eps=joint.spec.b_eps)
                joint.validate()
        check_engine(cfg, args.engine)
        first = first_trial_of(args, cfg.names if is_arm(cfg) else None)
        cfg.check_reach(first)          # the references of this run's trials, before OUT is touched
        if is_arm(cfg) and args.resume:     # summary.json must be this arm's run
            arm_experiment.earlier_trials(args.out, cfg, first)
        if not args.resume:             # learned weights are never deleted: the ILC node archives them
            prepare_out(args.out, args.force, keep=("weights",), tool="pam_experiment")
        else:                           # resumed where this command wrote before, never in another tool's folder
            results_folder.claim(args.out, "pam_experiment")
    except durable.WriteFailed as exc:
        print(f"[pam_experiment] stopped: {exc}", file=sys.stderr, flush=True)
        return durable.EXIT_WRITE_FAILED
    except (ValueError, OSError) as exc:
        print(f"pam_experiment: {exc}", file=sys.stderr)
        return 2
    rate = 1.0 / cfg.spec.dt
    interrupt_on_signals()
    print(f"[pam_experiment] {cfg.controller}, {cfg.trials} trials of T={cfg.spec.T} s at {rate:g} Hz, "
          f"mode {args.mode}, seed {cfg.seed} -> {args.out}", flush=True)
    try:
        summary = run(cfg, args.mode, args.out, rate_hz=rate, first_trial=first,
                      fresh=not args.resume, priority=args.rt_priority, record=not args.no_record,
                      plant=args.plant, placement=args.placement,
                      archive_weights=args.force and not args.resume, live=args.live,
                      cpu_latency_us=args.cpu_latency_us, record_loop_topics=args.record_loop_topics,
                      via_action=args.via_action, engine=args.engine)
    except (durable.WriteFailed, TrialNotStored) as exc:     # every node stopped (run's finally); what was written is whole
        print(f"[pam_experiment] stopped: {exc}", file=sys.stderr, flush=True)
        return durable.EXIT_WRITE_FAILED
    except (DomainHeld, PlantRefused) as exc:                 # no trial started, or one refused at its reset
        print(f"pam_experiment: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, ValueError) as exc:
        print(f"pam_experiment: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("pam_experiment: interrupted; every node stopped", file=sys.stderr)
        return 130
    print_final(final_summary(summary), cfg.spec.b_eps)
    print(f"[pam_experiment] {summary['wall_s']:.1f} s wall for {cfg.trials * cfg.spec.T:.1f} s of trials "
          f"({summary['speed_vs_realtime']:.2f}x real time); CPU per node: "
          + ", ".join(f"{n} {c * 100:.0f}%" for n, c in summary["cpu"].items()), flush=True)
    print(f"summary: {os.path.join(args.out, 'summary.json')}")
    if "bag" in summary:
        print(f"bag: {summary['bag']} (pam_bag_info {summary['bag']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
