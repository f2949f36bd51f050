"""What every verb of `pam_topic` and `pam_ros2` shares: one hidden rclpy node on an EventsExecutor
(always spun with a timeout, so signals and deadlines are seen), bounded waits on the graph,
service calls with a deadline, output that survives a closed pipe, and the run of one verb with
its error handling (one line on stderr, a non-zero status, no traceback).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.expand_topic_name import expand_topic_name
from rclpy.node import Node

SPIN_SLICE = 0.05   # s: longest single wait of the executor, so signals and deadlines are seen
SPIN_TIME = 1.0     # s: default discovery window of the list verbs


class ToolError(Exception):
    """What the graph lacks or refused (node not found, timeout, refusal); exit status 1."""
    status = 1


class UsageError(ToolError):
    """Bad input on the command line (bad YAML, unknown type or field); exit status 2."""
    status = 2


class GraphTool(Node):
    """The one node of a run (hidden name ``_<prog>_<pid>``, no parameter services); each verb
    is a ``cmd_<verb>(args)`` method of a subclass."""

    def __init__(self, prog: str):
        super().__init__(f"_{prog}_{os.getpid()}", start_parameter_services=False)
        self.executor_ = EventsExecutor()
        self.executor_.add_node(self)
        self.out = sys.stdout
        self.broken_pipe = False                     # the reader of stdout went away (| head)

    def spin_for(self, seconds: float | None, until=None) -> bool:
        """Run callbacks for ``seconds`` (None: forever) or until ``until()``; True if it held."""
        deadline = None if seconds is None else time.monotonic() + seconds
        while rclpy.ok(context=self.context):
            if self.broken_pipe:
                raise BrokenPipeError
            if until is not None and until():
                return True
            left = SPIN_SLICE if deadline is None else min(SPIN_SLICE, deadline - time.monotonic())
            if left <= 0:
                break
            self.executor_.spin_once(timeout_sec=left)
        return until is not None and until()

    def wait(self, until, timeout: float | None, failure: str) -> None:
        """``spin_for`` that raises ToolError(failure) if ``until()`` does not hold in time (and
        KeyboardInterrupt if a signal ended the context)."""
        if not self.spin_for(timeout, until=until):
            if not rclpy.ok(context=self.context):
                raise KeyboardInterrupt
            raise ToolError(failure)

    def call(self, client, request, timeout: float, what: str, resend_s: float | None = None):
        """``request`` on ``client``'s service: waits for the service and then for the answer,
        each within ``timeout``; the response.  With ``resend_s`` (idempotent requests only: the
        parameter services) the request goes out again after that long without an answer: a
        request the server received before it had discovered this client is never answered
        (Fast DDS), and waiting longer does not help (pam_bringup.experiment.Driver.call does the same)."""
        self.wait(client.service_is_ready, timeout,
                  f"service {client.srv_name!r} not available within {timeout:g} s")
        deadline = time.monotonic() + timeout
        while True:
            future = client.call_async(request)
            left = deadline - time.monotonic()
            attempt = left if resend_s is None else max(0.1, min(resend_s, left))
            if self.spin_for(attempt, until=future.done) or not rclpy.ok(context=self.context):
                break
            client.remove_pending_request(future)
            if time.monotonic() >= deadline:
                raise ToolError(f"{what}: no answer from {client.srv_name!r} within {timeout:g} s")
        if not future.done():
            raise KeyboardInterrupt
        if future.exception() is not None:
            raise ToolError(f"{what}: {future.exception()}")
        return future.result()

    def emit(self, text: str) -> None:
        if self.broken_pipe:
            return
        try:
            self.out.write(text)
            self.out.flush()
        except BrokenPipeError:
            # also called from callbacks: note it, stop at the next spin; nothing more to flush
            self.broken_pipe = True
            os.dup2(os.open(os.devnull, os.O_WRONLY), self.out.fileno())

    def emit_list(self, names_and_types: dict, show_types: bool, count: bool) -> int:
        """The output of `ros2 topic list` / `ros2 service list`: sorted names (with ``[types]``),
        or only their number."""
        items = sorted(names_and_types.items())
        if count:
            self.emit(f"{len(items)}\n")
        else:
            self.emit("".join(f"{n} [{', '.join(t)}]\n" if show_types else f"{n}\n" for n, t in items))
        return 0

    def emit_types(self, name: str, types_of, what: str, timeout: float) -> int:
        """`ros2 <what> type NAME`: the types of ``name`` in ``types_of()`` ({name: [types]}), one a
        line, once the graph shows it (ToolError after ``timeout``)."""
        self.wait(lambda: name in types_of(), timeout, f"{what} {name!r} not found within {timeout:g} s")
        self.emit("".join(f"{t}\n" for t in types_of()[name]))
        return 0

    def full_name(self, name: str, what: str = "topic") -> str:
        """A topic or service name made absolute (relative names are in this node's namespace)."""
        try:
            return expand_topic_name(name, self.get_name(), self.get_namespace())
        except Exception as exc:   # rclpy raises several kinds for a malformed name
            raise UsageError(f"invalid {what} name {name!r}: {exc}") from exc

    def close(self) -> None:
        self.executor_.shutdown(timeout_sec=1.0)
        self.destroy_node()


def run(prog: str, tool_cls, args, verb: str) -> int:
    """``tool_cls(prog).cmd_<args.command>(args)`` with rclpy up: its status; a ToolError is one
    line ``<prog> <verb>: <reason>`` on stderr; Ctrl-C, SIGTERM or a closed stdout end it with 0."""
    rclpy.init()
    tool = None
    status = 0
    try:
        tool = tool_cls(prog)
        status = getattr(tool, f"cmd_{args.command}")(args) or 0
    except (KeyboardInterrupt, ExternalShutdownException):
        status = 0
    except ToolError as exc:
        print(f"{verb}: {exc}", file=sys.stderr)
        status = exc.status
    except BrokenPipeError:                             # `pam_topic echo ... | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        status = 0
    finally:
        if tool is not None:
            tool.close()
        rclpy.try_shutdown()
    return status


def positive(kind):
    """An argparse type: ``kind(text)``, which must be > 0."""
    def parse(text):
        value = kind(text)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value
    return parse


def add_discovery_arguments(p, what: str) -> None:
    """``--timeout`` to wait for ``what`` to appear and ``--spin-time`` to discover its endpoints
    after it did (the info verbs)."""
    p.add_argument("--timeout", type=positive(float), default=5.0, help=f"wait S s for the {what} (default 5)")
    p.add_argument("--spin-time", type=positive(float), default=0.5,
                   help=f"discovery window after the {what} appears (default 0.5 s)")


def add_list_arguments(p, kind: str) -> None:
    """ros2cli's options of `ros2 <kind> list` (kind: topic or service)."""
    p.add_argument("-t", "--show-types", action="store_true", help=f"also show each {kind}'s type")
    p.add_argument("-c", f"--count-{kind}s", action="store_true", help=f"only the number of {kind}s")
    p.add_argument(f"--include-hidden-{kind}s", action="store_true", help=f"also {kind}s with a hidden name part")
    p.add_argument("--spin-time", type=positive(float), default=SPIN_TIME,
                   help=f"discovery window in s (default {SPIN_TIME:g})")
