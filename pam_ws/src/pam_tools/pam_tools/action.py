"""`pam_ros2 action`: the `ros2 action` verbs list, info, type and send_goal, with ros2cli's output.

    pam_ros2 action list [-t] [-c] [--spin-time S]
    pam_ros2 action info ACTION [-t] [-c] [--timeout S]
    pam_ros2 action type ACTION [--timeout S]
    pam_ros2 action send_goal ACTION TYPE [GOAL | --stdin] [-f] [--timeout S]

send_goal prints what ros2cli prints (``Waiting for an action server to become available...``,
``Sending goal:``, ``Goal accepted with ID: <hex>``, each ``Feedback:`` with ``-f``, ``Result:``,
``Goal finished with status: SUCCEEDED|ABORTED|CANCELED``) and ends with status 0 once the goal
finished, whatever its status, or was rejected (``Goal was rejected.``), as ros2cli does.  SIGINT
or SIGTERM while the goal runs cancels it (``Canceling goal...``, ``Goal canceled.``) and ends with
the signal's number, as ros2cli.  A server that does not appear, or does not answer the goal
within ``--timeout``, is status 1; a bad type or goal is status 2 (pam_ros2's bad input).
"""
from __future__ import annotations

import signal
import sys

from action_msgs.msg import GoalStatus
from rclpy.action import ActionClient
from rclpy.action.graph import (get_action_client_names_and_types_by_node, get_action_names_and_types,
                                get_action_server_names_and_types_by_node)

from pam_core import yaml_input
from pam_tools.introspection import fill_message, import_action_type, message_to_dict, to_yaml
from pam_tools.tool import SPIN_TIME, GraphTool, ToolError, UsageError, add_discovery_arguments, positive

STATUS_NAMES = {GoalStatus.STATUS_ACCEPTED: "ACCEPTED", GoalStatus.STATUS_EXECUTING: "EXECUTING",
                GoalStatus.STATUS_CANCELING: "CANCELING", GoalStatus.STATUS_SUCCEEDED: "SUCCEEDED",
                GoalStatus.STATUS_CANCELED: "CANCELED", GoalStatus.STATUS_ABORTED: "ABORTED"}
DEFAULT_TIMEOUT = 10.0    # s to wait for the server and for its answer to the goal (ros2cli: forever)


def message_yaml(msg) -> str:
    """rosidl_runtime_py.message_to_yaml: every field, nothing cut, block style."""
    return to_yaml(message_to_dict(msg, truncate_length=None))


def node_full_name(name: str, namespace: str) -> str:
    return namespace.rstrip("/") + "/" + name


class ActionVerbs(GraphTool):
    def actions(self) -> dict:
        return dict(get_action_names_and_types(self))

    def endpoints(self, action: str) -> tuple[list, list]:
        """(clients, servers) of ``action``: [(node, types)], as ros2action.api finds them."""
        clients, servers = [], []
        for name, ns in self.get_node_names_and_namespaces():
            node = node_full_name(name, ns)
            if node == self.get_fully_qualified_name():
                continue
            clients += [(node, t) for n, t in get_action_client_names_and_types_by_node(self, name, ns) if n == action]
            servers += [(node, t) for n, t in get_action_server_names_and_types_by_node(self, name, ns) if n == action]
        return clients, servers

    def cmd_list(self, args) -> int:
        self.spin_for(args.spin_time)
        return self.emit_list(self.actions(), args.show_types, args.count_actions)

    def cmd_info(self, args) -> int:
        name = self.full_name(args.action_name, "action")
        # (ros2cli reads the daemon's graph; here it is discovered: the action, then its endpoints)
        if self.spin_for(args.timeout, until=lambda: name in self.actions()):
            self.spin_for(args.spin_time)
        clients, servers = self.endpoints(name)
        text = f"Action: {args.action_name}\n"
        for title, found in (("Action clients", clients), ("Action servers", servers)):
            text += f"{title}: {len(found)}\n"
            if not args.count:
                text += "".join(f"    {node} [{', '.join(t)}]\n" if args.show_types else f"    {node}\n"
                                for node, t in sorted(found))
        self.emit(text)
        return 0

    def cmd_type(self, args) -> int:
        return self.emit_types(self.full_name(args.action_name, "action"), self.actions, "action", args.timeout)

    def cmd_send_goal(self, args) -> int:
        try:
            action_type = import_action_type(args.action_type)
        except ValueError as exc:
            raise UsageError(f"The passed action type is invalid: {exc}") from None
        text = sys.stdin.read() if args.stdin else args.goal
        try:
            values = yaml_input.load(text, where="goal") if text and text.strip() else None
            goal = fill_message(action_type.Goal, values)
        except ValueError as exc:
            raise UsageError("Failed to populate message fields: " + " ".join(str(exc).split())) from None
        name = self.full_name(args.action_name, "action")
        client = ActionClient(self, action_type, name)
        self.emit("Waiting for an action server to become available...\n")
        self.wait(client.server_is_ready, args.timeout,
                  f"no action server {name!r} ({args.action_type}) within {args.timeout:g} s")
        self.emit(f"Sending goal:\n     {message_yaml(goal)}\n")
        on_feedback = (lambda fb: self.emit(f"Feedback:\n    {message_yaml(fb.feedback)}\n")) if args.feedback else None
        sent = client.send_goal_async(goal, feedback_callback=on_feedback)
        self.wait(sent.done, args.timeout, f"{name}: no answer to the goal within {args.timeout:g} s")
        handle = sent.result()
        if not handle.accepted:
            self.emit("Goal was rejected.\n")
            return 0
        self.emit(f"Goal accepted with ID: {bytes(handle.goal_id.uuid).hex()}\n\n")
        return self.await_result(handle, args.timeout)

    def await_result(self, handle, timeout: float) -> int:
        """The goal's result printed; a SIGINT or SIGTERM before it cancels the goal instead
        (these handlers replace rclpy's while the goal runs, so the context stays up to cancel)."""
        stopped = []
        previous = {s: signal.signal(s, lambda signum, _frame: stopped.append(signum))
                    for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            result = handle.get_result_async()
            self.spin_for(None, until=lambda: result.done() or stopped)
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
        if not result.done():
            return self.cancel(handle, timeout, stopped[0] if stopped else signal.SIGINT)
        if result.exception() is not None:
            raise ToolError(f"Exception while getting result: {result.exception()!r}")
        self.emit(f"Result:\n    {message_yaml(result.result().result)}\n")
        self.emit(f"Goal finished with status: {STATUS_NAMES.get(result.result().status, 'UNKNOWN')}\n")
        return 0

    def cancel(self, handle, timeout: float, signum: int) -> int:
        self.emit("Canceling goal...\n")
        future = handle.cancel_goal_async()
        self.wait(future.done, timeout, f"no answer to the cancel request within {timeout:g} s")
        canceling = list(future.result().goals_canceling)
        if len(canceling) != 1 or bytes(canceling[0].goal_id.uuid) != bytes(handle.goal_id.uuid):
            raise ToolError(f"Failed to cancel goal ({len(canceling)} goals canceling)")
        self.emit("Goal canceled.\n")
        return int(signum)


def add_verbs(sub) -> None:
    """list, info, type, send_goal as sub-parsers of ``sub`` (`pam_ros2 action`)."""
    p = sub.add_parser("list", help="action names (and types)")
    p.add_argument("-t", "--show-types", action="store_true", help="also show each action's type")
    p.add_argument("-c", "--count-actions", action="store_true", help="only the number of actions")
    p.add_argument("--spin-time", type=positive(float), default=SPIN_TIME,
                   help=f"discovery window in s (default {SPIN_TIME:g})")
    p = sub.add_parser("info", help="an action's clients and servers")
    p.add_argument("action_name")
    p.add_argument("-t", "--show-types", action="store_true", help="also show the action's type")
    p.add_argument("-c", "--count", action="store_true", help="only the number of clients and servers")
    add_discovery_arguments(p, "action")
    p = sub.add_parser("type", help="an action's type")
    p.add_argument("action_name")
    p.add_argument("--timeout", type=positive(float), default=5.0, help="wait S s for the action (default 5)")
    p = sub.add_parser("send_goal", help="send a goal given as YAML and print its result")
    p.add_argument("action_name")
    p.add_argument("action_type", help="pkg/action/Type, e.g. pam_interfaces/action/RunTrials")
    group = p.add_mutually_exclusive_group()
    group.add_argument("goal", nargs="?", default="{}", help="goal fields as YAML, e.g. \"{trials: 2}\"")
    group.add_argument("--stdin", action="store_true", help="read the goal from standard input")
    p.add_argument("-f", "--feedback", action="store_true", help="print the goal's feedback messages")
    p.add_argument("--timeout", type=positive(float), default=DEFAULT_TIMEOUT,
                   help=f"wait S s for the server and for its answer to the goal (default {DEFAULT_TIMEOUT:g})")
