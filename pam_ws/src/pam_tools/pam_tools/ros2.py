"""`pam_ros2`: the `ros2` verbs people use on a running stack, with ros2cli's names, arguments and
output formats (ros2cli is not installable here; docs/tools.md lists what differs).

    pam_ros2 node list [-a] [-c] [--spin-time S]
    pam_ros2 node info NODE [--include-hidden] [--timeout S]
    pam_ros2 topic list|echo|hz|info|pub ...          (the very code of `pam_topic`)
    pam_ros2 service list [-t] [-c] [--include-hidden-services] [--spin-time S]
    pam_ros2 service type SERVICE [--timeout S]
    pam_ros2 service call SERVICE TYPE [YAML] [--timeout S] [-r HZ]
    pam_ros2 param list [NODE] [--param-type] [--param-prefixes P ...] [--filter REGEX] [--timeout S]
    pam_ros2 param get NODE NAME [--hide-type] [--timeout S]
    pam_ros2 param set NODE NAME VALUE [--timeout S]
    pam_ros2 param dump NODE [--timeout S]        (> file.yaml; the node takes it back with --params-file)
    pam_ros2 param describe NODE NAME ... [--timeout S]
    pam_ros2 action list|info|type|send_goal ...        (pam_tools.action)
    pam_ros2 interface list [-m] [-s] [-a]
    pam_ros2 interface show TYPE [--all-comments | --no-comments]     (TYPE "-": read from stdin)
    pam_ros2 interface packages [-m] [-s] [-a]
    pam_ros2 interface package PACKAGE

Exit status 0; 1 with one line on stderr when the graph lacks or refuses something (node or
service not found within the timeout, parameter refused: the node's reason); 2 for bad input
(bad YAML, unknown type or field, usage); 1 for an interface or package not installed.
`action send_goal` ends as ros2cli's does (pam_tools.action).
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time

import yaml
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters
from rclpy.action.graph import get_action_client_names_and_types_by_node, get_action_server_names_and_types_by_node
from rclpy.parameter import parameter_value_to_python
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

from pam_core import yaml_input
from pam_tools import action, interfaces, topic
from pam_tools.introspection import fill_message, import_service_type
from pam_tools.tool import SPIN_TIME, GraphTool, ToolError, UsageError, add_list_arguments, positive, run

PROG = "pam_ros2"
DEFAULT_TIMEOUT = 5.0     # s to wait for a node or service (ros2cli: 1 s; discovery here can take 2 s)
PARAM_RESEND_S = 1.0      # s without an answer before a parameter request goes out again (tool.GraphTool.call)

# `ros2 param get`'s labels and `ros2 param describe`'s type names, by ParameterType
GET_LABELS = {ParameterType.PARAMETER_BOOL: "Boolean value is:", ParameterType.PARAMETER_INTEGER: "Integer value is:",
              ParameterType.PARAMETER_DOUBLE: "Double value is:", ParameterType.PARAMETER_STRING: "String value is:",
              ParameterType.PARAMETER_BYTE_ARRAY: "Byte values are:",
              ParameterType.PARAMETER_BOOL_ARRAY: "Boolean values are:",
              ParameterType.PARAMETER_INTEGER_ARRAY: "Integer values are:",
              ParameterType.PARAMETER_DOUBLE_ARRAY: "Double values are:",
              ParameterType.PARAMETER_STRING_ARRAY: "String values are:"}
TYPE_NAMES = {ParameterType.PARAMETER_BOOL: "boolean", ParameterType.PARAMETER_INTEGER: "integer",
              ParameterType.PARAMETER_DOUBLE: "double", ParameterType.PARAMETER_STRING: "string",
              ParameterType.PARAMETER_BYTE_ARRAY: "byte array", ParameterType.PARAMETER_BOOL_ARRAY: "boolean array",
              ParameterType.PARAMETER_INTEGER_ARRAY: "integer array",
              ParameterType.PARAMETER_DOUBLE_ARRAY: "double array",
              ParameterType.PARAMETER_STRING_ARRAY: "string array", ParameterType.PARAMETER_NOT_SET: "not set"}


ARRAY_FIELDS = ((bool, ParameterType.PARAMETER_BOOL_ARRAY, "bool_array_value"),
                (int, ParameterType.PARAMETER_INTEGER_ARRAY, "integer_array_value"),
                (float, ParameterType.PARAMETER_DOUBLE_ARRAY, "double_array_value"),
                (str, ParameterType.PARAMETER_STRING_ARRAY, "string_array_value"))


def parameter_value(text: str) -> ParameterValue:
    """VALUE of ``param set`` typed as ``ros2 param set`` types it (YAML: a bool, an int, a float, a
    homogeneous list; anything else the text as a string), read by the project's one YAML loader: an
    alias or an input that would expand is refused (UsageError), text that is not YAML is a string."""
    try:
        value = yaml_input.load(text, where="VALUE")
    except yaml_input.YamlRefused as exc:
        raise UsageError(str(exc)) from None
    except yaml_input.YamlInputError:
        value = text
    if isinstance(value, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    if isinstance(value, int):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    if isinstance(value, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    if isinstance(value, list):
        for kind, code, field in ARRAY_FIELDS:
            if all(type(v) is kind for v in value):
                return ParameterValue(type=code, **{field: value})
    shown = value if isinstance(value, str) else text
    return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=shown)


def absolute(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def is_hidden_node(full_name: str) -> bool:
    return any(part.startswith("_") for part in full_name.split("/") if part)


def split_node_name(full_name: str) -> tuple[str, str]:
    """(namespace, name) of ``/ns/name``."""
    ns, _, name = full_name.rpartition("/")
    return ns or "/", name


def insert_nested(tree: dict, dotted: str, value) -> None:
    """``a.b.c = value`` as ``{a: {b: {c: value}}}`` (the layout of `ros2 param dump`).  Under a name
    that is a value itself (plant_node's ``backend`` and ``backend.port``) the names stay dotted
    keys at that level, in either order (rcl reads both layouts)."""
    head, dot, rest = dotted.partition(".")
    if dot and not (head in tree and not isinstance(tree[head], dict)):
        insert_nested(tree.setdefault(head, {}), rest, value)
        return
    if isinstance(tree.get(dotted), dict):          # names under this one came first: flat now
        for name, inner in flat_items(tree.pop(dotted), dotted + "."):
            tree[name] = inner
    tree[dotted] = value


def flat_items(tree: dict, prefix: str):
    """(dotted name, value) of every leaf of a nested ``tree``."""
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from flat_items(value, f"{prefix}{key}.")
        else:
            yield prefix + key, value


class GraphVerbs(GraphTool):
    """Node lookup and the parameter services of other nodes."""

    def __init__(self, prog: str):
        super().__init__(prog)
        self.param_clients = {}

    def node_names(self, include_hidden: bool) -> list[str]:
        return sorted(n for n in self.get_fully_qualified_node_names()
                      if include_hidden or not is_hidden_node(n))

    def wait_for_node(self, node: str, timeout: float) -> str:
        name = absolute(node)
        self.wait(lambda: name in self.get_fully_qualified_node_names(), timeout,
                  f"node {name!r} not found within {timeout:g} s")
        return name

    def param_call(self, node: str, srv_type, suffix: str, request, timeout: float):
        key = (node, suffix)
        if key not in self.param_clients:
            self.param_clients[key] = self.create_client(srv_type, f"{node}/{suffix}")
        # every parameter request is idempotent (set_parameters sets the same values again)
        return self.call(self.param_clients[key], request, timeout, f"{node}/{suffix}", resend_s=PARAM_RESEND_S)


class NodeVerbs(GraphVerbs):
    def cmd_list(self, args) -> int:
        self.spin_for(args.spin_time)
        names = self.node_names(args.all)
        if args.count_nodes:
            self.emit(f"{len(names)}\n")
        elif names:
            if len(set(names)) != len(names):
                print("WARNING: Be aware that there are nodes in the graph that share an exact name, "
                      "which can have unintended side effects.", file=sys.stderr)
            self.emit("".join(f"{n}\n" for n in names))
        return 0

    def cmd_info(self, args) -> int:
        name = self.wait_for_node(args.node_name, args.timeout)
        self.spin_for(args.spin_time)                  # its endpoints arrive after the node itself
        ns, base = split_node_name(name)

        def section(title, names_and_types, hidden_filter=True):
            shown = sorted((n, t) for n, t in names_and_types
                           if args.include_hidden or not (hidden_filter and topic_or_service_is_hidden(n)))
            return f"  {title}:\n" + "\n".join(f"    {n}: {', '.join(t)}" for n, t in shown) + "\n"

        text = name + "\n"
        text += section("Subscribers", self.get_subscriber_names_and_types_by_node(base, ns))
        text += section("Publishers", self.get_publisher_names_and_types_by_node(base, ns))
        text += section("Service Servers", self.get_service_names_and_types_by_node(base, ns))
        text += section("Service Clients", self.get_client_names_and_types_by_node(base, ns))
        text += section("Action Servers", get_action_server_names_and_types_by_node(self, base, ns))
        text += section("Action Clients", get_action_client_names_and_types_by_node(self, base, ns))
        self.emit(text)
        return 0


class ServiceVerbs(GraphVerbs):
    def service_types(self, include_hidden: bool = True) -> dict:
        return {n: t for n, t in self.get_service_names_and_types()
                if include_hidden or not topic_or_service_is_hidden(n)}

    def server_types(self, name: str) -> list[str]:
        """The types ``name`` is served with by the other nodes (the graph's service names also
        include clients' names, with the clients' types)."""
        types = set()
        for node in self.get_fully_qualified_node_names():
            if node != self.get_fully_qualified_name():
                ns, base = split_node_name(node)
                types.update(t for n, ts in self.get_service_names_and_types_by_node(base, ns) if n == name for t in ts)
        return sorted(types)

    def cmd_list(self, args) -> int:
        self.spin_for(args.spin_time)
        return self.emit_list(self.service_types(args.include_hidden_services), args.show_types, args.count_services)

    def cmd_type(self, args) -> int:
        return self.emit_types(self.full_name(args.service_name, "service"), self.service_types, "service",
                               args.timeout)

    def cmd_call(self, args) -> int:
        name = self.full_name(args.service_name, "service")
        try:
            srv = import_service_type(args.service_type)
            request = fill_message(srv.Request, yaml_input.load(args.values, where="values") if args.values else None)
        except ValueError as exc:
            raise UsageError(" ".join(str(exc).split())) from exc
        client = self.create_client(srv, name)
        if not client.service_is_ready():
            self.emit("waiting for service to become available...\n")
        try:
            self.wait(client.service_is_ready, args.timeout, "")
        except ToolError:
            served = self.server_types(name)
            if served and args.service_type.replace("/srv/", "/") not in [t.replace("/srv/", "/") for t in served]:
                raise UsageError(f"service {name!r} has type {', '.join(served)}, not {args.service_type}") from None
            raise ToolError(f"service {name!r} not available within {args.timeout:g} s") from None
        period = 1.0 / args.rate if args.rate else None
        while True:
            self.emit(f"requester: making request: {request!r}\n\n")
            started = time.monotonic()
            response = self.call(client, request, args.timeout, name)
            self.emit(f"response:\n{response!r}\n\n")
            if period is None:
                return 0
            self.spin_for(max(0.0, started + period - time.monotonic()))


class ParamVerbs(GraphVerbs):
    def get_values(self, node: str, names: list[str], timeout: float) -> list:
        return list(self.param_call(node, GetParameters, "get_parameters", GetParameters.Request(names=names),
                                    timeout).values)

    def list_names(self, node: str, prefixes, timeout: float) -> list[str]:
        result = self.param_call(node, ListParameters, "list_parameters",
                                 ListParameters.Request(prefixes=list(prefixes or [])), timeout).result
        return sorted(result.names)

    def describe(self, node: str, names: list[str], timeout: float) -> list:
        return list(self.param_call(node, DescribeParameters, "describe_parameters",
                                    DescribeParameters.Request(names=names), timeout).descriptors)

    def cmd_list(self, args) -> int:
        if args.node_name:
            nodes = [self.wait_for_node(args.node_name, args.timeout)]
        else:
            self.spin_for(args.spin_time)
            # a node's services are discovered after the node itself: each node found is given up to
            # --timeout for its list_parameters service (a loaded machine dropped a node from the list
            # otherwise); one that has none by then (a node without parameter services) is left out
            me = self.get_fully_qualified_name()          # (this tool has no parameter services)
            nodes = [n for n in self.node_names(args.include_hidden_nodes) if n != me]

            def services_known():
                known = dict(self.get_service_names_and_types())
                return all(f"{n}/list_parameters" in known for n in nodes)
            self.spin_for(args.timeout, until=services_known)
            services = dict(self.get_service_names_and_types())
            nodes = [n for n in nodes if f"{n}/list_parameters" in services]
        regex = re.compile(args.filter) if args.filter else None
        for node in nodes:
            try:
                names = [n for n in self.list_names(node, args.param_prefixes, args.timeout)
                         if regex is None or regex.match(n)]
            except ToolError as exc:
                if args.node_name:
                    raise
                # as ros2cli: a node that does not answer (e.g. gone, still in the graph) is skipped
                print(f"{PROG} param list: {node} skipped: {exc}", file=sys.stderr)
                continue
            if not args.node_name and names:
                self.emit(f"{node}:\n")
            types = {}
            if args.param_type and names:
                types = {d.name: TYPE_NAMES.get(d.type, str(d.type)) for d in self.describe(node, names, args.timeout)}
            self.emit("".join(f"  {n} (type: {types[n]})\n" if args.param_type else f"  {n}\n" for n in names))
        return 0

    def cmd_get(self, args) -> int:
        node = self.wait_for_node(args.node_name, args.timeout)
        values = self.get_values(node, [args.parameter_name], args.timeout)
        if not values or values[0].type == ParameterType.PARAMETER_NOT_SET:
            raise ToolError(f"parameter {args.parameter_name!r} not set on {node}")
        value = parameter_value_to_python(values[0])
        if values[0].type in (ParameterType.PARAMETER_INTEGER_ARRAY, ParameterType.PARAMETER_DOUBLE_ARRAY):
            value = list(value)
        self.emit(f"{value}\n" if args.hide_type else f"{GET_LABELS[values[0].type]} {value}\n")
        return 0

    def cmd_set(self, args) -> int:
        node = self.wait_for_node(args.node_name, args.timeout)
        request = SetParameters.Request(parameters=[Parameter(name=args.parameter_name,
                                                              value=parameter_value(args.value))])
        result = self.param_call(node, SetParameters, "set_parameters", request, args.timeout).results[0]
        if not result.successful:
            raise ToolError("Setting parameter failed" + (f": {result.reason}" if result.reason else ""))
        self.emit("Set parameter successful" + (f": {result.reason}" if result.reason else "") + "\n")
        return 0

    def cmd_dump(self, args) -> int:
        node = self.wait_for_node(args.node_name, args.timeout)
        names = self.list_names(node, None, args.timeout)
        values = self.get_values(node, names, args.timeout)
        params: dict = {}
        for name, value in zip(names, values):
            v = parameter_value_to_python(value)
            insert_nested(params, name, v.tolist() if hasattr(v, "tolist") else list(v) if isinstance(v, tuple) else v)
        self.emit(yaml.dump({node: {"ros__parameters": params}}, default_flow_style=False) + "\n")
        return 0

    def cmd_describe(self, args) -> int:
        node = self.wait_for_node(args.node_name, args.timeout)
        text = ""
        for d in self.describe(node, args.parameter_names, args.timeout):
            text += f"Parameter name: {d.name}\n  Type: {TYPE_NAMES.get(d.type, d.type)}\n"
            if d.description:
                text += f"  Description: {d.description}\n"
            text += "  Constraints:\n"
            if d.read_only:
                text += "    Read only: true\n"
            ranges = list(d.floating_point_range) + list(d.integer_range)
            if ranges:
                text += f"    Min value: {ranges[0].from_value}\n    Max value: {ranges[0].to_value}\n"
                if ranges[0].step:
                    text += f"    Step: {ranges[0].step}\n"
            if d.additional_constraints:
                text += f"    Additional constraints: {d.additional_constraints}\n"
        self.emit(text)
        return 0


class InterfaceVerbs:
    """`ros2 interface`: the installed definitions (pam_tools.interfaces); no node, no graph."""

    KIND_TITLES = (("msg", "Messages"), ("srv", "Services"), ("action", "Actions"))

    def __init__(self, prog: str):
        self.out = sys.stdout

    @classmethod
    def kinds(cls, args) -> list:
        """The kinds -m / -s / -a select (all three without them)."""
        chosen = [k for k, on in (("msg", args.only_msgs), ("srv", args.only_srvs), ("action", args.only_actions))
                  if on]
        return chosen or [k for k, _ in cls.KIND_TITLES]

    def cmd_list(self, args) -> int:
        wanted = self.kinds(args)
        text = ""
        for kind, title in self.KIND_TITLES:
            if kind in wanted:
                text += f"{title}:\n" + "".join(f"    {pkg}/{name}\n" for pkg, names in interfaces.interfaces((kind,)).items()
                                                for name in names)
        self.out.write(text)
        return 0

    def cmd_packages(self, args) -> int:
        self.out.write("".join(f"{pkg}\n" for pkg in interfaces.interfaces(tuple(self.kinds(args)))))
        return 0

    def cmd_package(self, args) -> int:
        found = self.lookup(lambda: interfaces.interfaces(packages=[args.package_name]))
        self.out.write("".join(f"{pkg}/{name}\n" for pkg, names in found.items() for name in names))
        return 0

    def cmd_show(self, args) -> int:
        name = sys.stdin.readline().strip() if args.type == "-" else args.type
        if not name:
            raise UsageError("the passed value is empty")
        lines = self.lookup(lambda: interfaces.show_lines(name, comments=not args.no_comments,
                                                          nested_comments=args.all_comments))
        self.out.write("".join(f"{line}\n" for line in lines))
        return 0

    @staticmethod
    def lookup(find):
        try:
            return find()
        except interfaces.InterfaceLookupError as exc:
            raise ToolError(str(exc)) from None

    def close(self) -> None:
        pass


def run_without_graph(verbs_cls, args, verb: str) -> int:
    """``verbs_cls(PROG).cmd_<args.command>(args)`` without rclpy (the interface verbs): a
    ToolError is one line on stderr and its status, a closed stdout ends it with 0."""
    try:
        return getattr(verbs_cls(PROG), f"cmd_{args.command}")(args) or 0
    except ToolError as exc:
        print(f"{verb}: {exc}", file=sys.stderr)
        return exc.status
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _add_kind_filters(p) -> None:
    p.add_argument("-m", "--only-msgs", action="store_true", help="only message types")
    p.add_argument("-s", "--only-srvs", action="store_true", help="only service types")
    p.add_argument("-a", "--only-actions", action="store_true", help="only action types")


# -- command line ------------------------------------------------------------------------------

def _timeout(p, default: float = DEFAULT_TIMEOUT, what: str = "the node") -> None:
    p.add_argument("--timeout", type=positive(float), default=default,
                   help=f"wait S s for {what} and for each answer (default {default:g})")


def _spin_time(p) -> None:
    p.add_argument("--spin-time", type=positive(float), default=SPIN_TIME, help=f"discovery window in s (default {SPIN_TIME:g})")


def _group(groups, name: str, text: str, tool):
    """The sub-parsers of the verbs of group ``name`` (`pam_ros2 <name> <verb>`), run by ``tool``."""
    g = groups.add_parser(name, help=text)
    g.set_defaults(tool=tool)
    return g.add_subparsers(dest="command", required=True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="The ros2 node/topic/service/param/action/interface verbs "
                                     "on a running ROS 2 graph (ros2cli's names and output formats).")
    groups = parser.add_subparsers(dest="group", required=True,
                                   metavar="{node,topic,service,param,action,interface}")

    sub = _group(groups, "node", "nodes of the graph", NodeVerbs)
    p = sub.add_parser("list", help="node names")
    p.add_argument("-a", "--all", action="store_true", help="also hidden nodes")
    p.add_argument("-c", "--count-nodes", action="store_true", help="only the number of nodes")
    _spin_time(p)
    p = sub.add_parser("info", help="a node's subscribers, publishers, services, actions")
    p.add_argument("node_name", help="node name (/ns/name; a relative name is taken from /)")
    p.add_argument("--include-hidden", action="store_true", help="also hidden topics, services, actions")
    _timeout(p)
    p.add_argument("--spin-time", type=positive(float), default=0.5,
                   help="discovery window after the node appears (default 0.5 s)")

    topic.add_verbs(_group(groups, "topic", "topics (the pam_topic verbs)", topic.TopicTool))

    sub = _group(groups, "service", "services", ServiceVerbs)
    add_list_arguments(sub.add_parser("list", help="service names (and types)"), "service")
    p = sub.add_parser("type", help="a service's type")
    p.add_argument("service_name")
    _timeout(p, what="the service")
    p = sub.add_parser("call", help="call a service with a request given as YAML")
    p.add_argument("service_name")
    p.add_argument("service_type", help="pkg/srv/Type, e.g. std_srvs/srv/Trigger")
    p.add_argument("values", nargs="?", help="request fields as YAML, e.g. \"{data: true}\" (default: all default)")
    p.add_argument("-r", "--rate", type=positive(float), help="repeat the call at HZ")
    _timeout(p, default=10.0, what="the service")

    sub = _group(groups, "param", "parameters of a node", ParamVerbs)
    p = sub.add_parser("list", help="parameter names (of one node or of all)")
    p.add_argument("node_name", nargs="?")
    p.add_argument("--param-type", action="store_true", help="also each parameter's type")
    p.add_argument("--param-prefixes", nargs="+", default=[], help="only parameters with these prefixes")
    p.add_argument("--filter", help="only names matching this regular expression")
    p.add_argument("--include-hidden-nodes", action="store_true", help="also hidden nodes")
    _timeout(p)
    _spin_time(p)
    for verb, text in (("get", "a parameter's value"), ("set", "set a parameter (VALUE as YAML)"),
                       ("describe", "parameters' type, description, constraints")):
        p = sub.add_parser(verb, help=text)
        p.add_argument("node_name")
        if verb == "describe":
            p.add_argument("parameter_names", nargs="+")
        else:
            p.add_argument("parameter_name")
        if verb == "get":
            p.add_argument("--hide-type", action="store_true", help="the value only")
        if verb == "set":
            p.add_argument("value", help="YAML: true, 3, 3.0, abc, [1.0, 2.0]")
        _timeout(p)
    p = sub.add_parser("dump", help="all parameters of a node as a params YAML file (to stdout)")
    p.add_argument("node_name")
    _timeout(p)

    action.add_verbs(_group(groups, "action", "actions", action.ActionVerbs))

    sub = _group(groups, "interface", "the installed message, service and action types", InterfaceVerbs)
    _add_kind_filters(sub.add_parser("list", help="every installed interface type"))
    p = sub.add_parser("show", help="a type's definition (nested types expanded)")
    p.add_argument("type", help="pkg/msg/Type, pkg/srv/Type or pkg/action/Type; - reads it from stdin")
    comments = p.add_mutually_exclusive_group()
    comments.add_argument("--all-comments", action="store_true", help="also the nested definitions' comments")
    comments.add_argument("--no-comments", action="store_true", help="no comments and no blank lines")
    _add_kind_filters(sub.add_parser("packages", help="packages with interface types"))
    p = sub.add_parser("package", help="the interface types of one package")
    p.add_argument("package_name")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    verb = f"{PROG} {args.group} {args.command}"
    if args.tool is InterfaceVerbs:
        return run_without_graph(InterfaceVerbs, args, verb)
    return run(PROG, args.tool, args, verb)


if __name__ == "__main__":
    sys.exit(main())
