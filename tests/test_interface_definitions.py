"""`pam_ros2 interface list/show/packages/package` (run in this process: no node, no graph) print
what ros2cli prints from the installed definition files: the top file as it is, each nested
message type's fields one tab deeper without their comments, the Messages/Services/Actions
groups.  And the ros2msg text pam_live and the bags carry (pam_tools.interfaces.message_definition)
is a schema an independent reader (mcap-ros2-support) decodes the CDR bytes of every typed message
of the protocol with, field by field."""
from __future__ import annotations

import math
import os

import pytest
from ament_index_python.packages import get_package_share_directory
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import serialize_message

from pam_interfaces.action import RunTrials
from pam_interfaces.msg import ControllerLoop, PlantLoop, TrialStatus, TrialSummary, Verdict
from pam_tools import ros2
from pam_tools.interfaces import SCHEMA_DELIMITER, message_definition, schema_name

SHARE = get_package_share_directory("pam_interfaces")


def pam_ros2(capsys, *args):
    status = ros2.main(list(args))
    out = capsys.readouterr()
    return status, out.out, out.err


def definition_file(kind: str, name: str) -> list[str]:
    with open(os.path.join(SHARE, kind, f"{name}.{kind}")) as fh:
        return [line.rstrip() for line in fh]


def test_show_prints_the_file_and_each_nested_message_type_one_tab_deeper_without_comments(capsys):
    status, out, err = pam_ros2(capsys, "interface", "show", "pam_interfaces/msg/TrialSummary")
    assert status == 0 and err == ""
    lines = out.splitlines()
    top = [line for line in lines if not line.startswith("\t")]
    assert top == definition_file("msg", "TrialSummary")            # the file itself, comments and all
    # under "ControllerLoop[<=1] controller_loop": ControllerLoop's fields, in order, comments cut
    at = next(i for i, line in enumerate(lines) if line.startswith("ControllerLoop[<=1] controller_loop"))
    nested = []
    for line in lines[at + 1:]:
        if not line.startswith("\t"):
            break
        nested.append(line[1:])
    assert [n.split()[1] for n in nested] == list(ControllerLoop.get_fields_and_field_types())
    assert all("#" not in n and n == n.strip() for n in nested)
    for name, cls in (("verdict", Verdict), ("plant_loop", PlantLoop)):
        at = next(i for i, line in enumerate(lines) if not line.startswith("\t") and f" {name} " in f"{line} ")
        block = [line[1:] for line in lines[at + 1:at + 1 + len(cls.get_fields_and_field_types())]]
        assert [b.split()[1] for b in block] == list(cls.get_fields_and_field_types())


def test_show_no_comments_leaves_only_constants_and_fields_and_all_comments_keeps_the_nested_ones(capsys):
    _, out, _ = pam_ros2(capsys, "interface", "show", "--no-comments", "pam_interfaces/msg/TrialStatus")
    lines = out.splitlines()
    assert lines[:4] == ["uint8 IDLE = 0", "uint8 RUNNING = 1", "uint8 ENDED = 2", "uint8 ABORTED = 3"]
    assert [line.split()[1] for line in lines[4:]] == list(TrialStatus.get_fields_and_field_types())
    _, out, _ = pam_ros2(capsys, "interface", "show", "--all-comments", "sensor_msgs/msg/JointState")
    assert "\t# Two-integer timestamp that is expressed as seconds and nanoseconds." in out.splitlines()
    assert "\t\tint32 sec" in out.splitlines()


def test_show_of_the_action_keeps_its_three_parts_and_expands_the_summaries_two_levels_deep(capsys):
    status, out, _ = pam_ros2(capsys, "interface", "show", "pam_interfaces/action/RunTrials")
    lines = out.splitlines()
    assert status == 0 and lines.count("---") == 2
    goal = lines[:lines.index("---")]
    assert [g.split()[1] for g in goal if g and not g.startswith("#")] == list(RunTrials.Goal.get_fields_and_field_types())
    at = lines.index(next(line for line in lines if line.startswith("TrialSummary[] summaries")))
    assert lines[at + 1] == "\tint64 k" and "\tControllerLoop[<=1] controller_loop" in lines
    assert "\t\tint64 states" in lines and "\t\tstring warning" in lines       # PlantLoop inside TrialSummary
    feedback = lines[len(lines) - lines[::-1].index("---"):]
    assert [f.split()[1] for f in feedback if f and not f.startswith("#")] == \
        list(RunTrials.Feedback.get_fields_and_field_types())


def test_show_reads_the_type_from_stdin_and_refuses_unknown_or_malformed_names_in_one_line(capsys, monkeypatch):
    import io
    monkeypatch.setattr("sys.stdin", io.StringIO("std_srvs/srv/Trigger\n"))
    status, out, _ = pam_ros2(capsys, "interface", "show", "-")
    assert status == 0 and out.splitlines()[0] == "---" and out.splitlines()[1].startswith("bool success")
    status, out, err = pam_ros2(capsys, "interface", "show", "pam_interfaces/msg/NoSuchType")
    assert status == 1 and out == "" and len(err.splitlines()) == 1
    assert err.startswith("pam_ros2 interface show: Could not find the interface") and "NoSuchType" in err
    status, _, err = pam_ros2(capsys, "interface", "show", "pam_interfaces/TrialStatus")
    assert status == 1 and "Expected three parts separated by '/'" in err
    status, _, err = pam_ros2(capsys, "interface", "show", "no_such_pkg/msg/X")
    assert status == 1 and err.strip() == "pam_ros2 interface show: Unknown package 'no_such_pkg'"


def test_list_groups_messages_services_actions_as_ros2cli_and_the_filters_select_groups(capsys):
    status, out, _ = pam_ros2(capsys, "interface", "list")
    lines = out.splitlines()
    assert status == 0 and [line for line in lines if not line.startswith("    ")] == ["Messages:", "Services:", "Actions:"]
    messages = lines[1:lines.index("Services:")]
    assert messages == sorted(messages) and "    std_msgs/msg/String" in messages
    for name in ("ControllerLoop", "PlantLoop", "TrialStatus", "TrialSummary", "Verdict"):
        assert f"    pam_interfaces/msg/{name}" in messages
    assert "    std_srvs/srv/Trigger" in lines[lines.index("Services:"):lines.index("Actions:")]
    assert "    pam_interfaces/action/RunTrials" in lines[lines.index("Actions:"):]
    assert not any("_Goal" in line or "_Request" in line for line in lines)        # hidden names left out
    _, out, _ = pam_ros2(capsys, "interface", "list", "-a")
    assert out.splitlines()[0] == "Actions:" and "    pam_interfaces/action/RunTrials" in out.splitlines()
    _, out, _ = pam_ros2(capsys, "interface", "list", "-m", "-s")
    assert [line for line in out.splitlines() if not line.startswith("    ")] == ["Messages:", "Services:"]


def test_packages_and_package_list_the_interface_packages_and_one_package_s_types(capsys):
    _, out, _ = pam_ros2(capsys, "interface", "packages", "-a")
    assert "pam_interfaces" in out.splitlines() and "std_msgs" not in out.splitlines()
    status, out, _ = pam_ros2(capsys, "interface", "package", "pam_interfaces")
    assert status == 0 and out.splitlines() == sorted(
        ["pam_interfaces/action/RunTrials"] + [f"pam_interfaces/msg/{n}" for n in
                                               ("ControllerLoop", "PlantLoop", "TrialStatus", "TrialSummary", "Verdict")])
    status, _, err = pam_ros2(capsys, "interface", "package", "nope")
    assert status == 1 and "Unknown package 'nope'" in err


def sample_summary() -> TrialSummary:
    return TrialSummary(k=3, x1_0=0.25, j=0.0125, max_e1=0.01, rms_e1=0.004, max_e2=0.2, max_u=1.5, tv_u=3.25,
                        constraint_ok=True, status="aborted", reason="cancelled", saturated=2, reference="sine",
                        filled_samples=1, weights="w/k3.npz",
                        controller_loop=[ControllerLoop(states=2001, longest_gap=1, period_jitter_p99_ms=0.1,
                                                        period_max_ms=1.2, compute_p50_ms=0.05, compute_p99_ms=0.2,
                                                        compute_max_ms=0.4)],
                        verdict=[], plant_loop_due=True,
                        plant_loop=[PlantLoop(k=3, samples=2001, on_time=0.995, latency_p50_ms=0.1, latency_p99_ms=0.4,
                                              latency_max_ms=0.9, overruns=0, missed=10, missed_run_max=3,
                                              missed_run_start=812, period_jitter_p99_ms=0.05,
                                              tick_lateness_p99_ms=0.02, device_io_p50_ms=0.01,
                                              device_io_p99_ms=0.02, device_io_max_ms=0.03, warning="burst")],
                        e1_at_missed_run=float("nan"))


def same(decoded, msg) -> None:
    """Every field of the rclpy message ``msg`` equals the decoded one's (NaN equals NaN)."""
    for name in type(msg).get_fields_and_field_types():
        want, got = getattr(msg, name), getattr(decoded, name)
        if isinstance(want, list):
            assert len(got) == len(want), name
            for w, g in zip(want, got):
                same(g, w)
        elif isinstance(want, float) and math.isnan(want):
            assert math.isnan(got), name
        else:
            assert got == want, (name, got, want)


@pytest.mark.parametrize("msg", [sample_summary(), TrialStatus(phase=TrialStatus.ABORTED, k=4, reason="cancelled",
                                                                start_ns=123, duration=2.0, dt=0.001, reference="sine",
                                                                x1_0=float("nan"), trial_id="0123456789abcdef",
                                                                u_o=2.5, valve_v_min=0.0, valve_v_max=5.0),
                                 PlantLoop(k=1, samples=5, on_time=1.0, missed_run_start=-1, warning="")],
                         ids=lambda m: type(m).__name__)
def test_the_ros2msg_definition_lets_an_independent_reader_decode_every_field(msg):
    type_name = f"pam_interfaces/msg/{type(msg).__name__}"
    text = message_definition(type_name)
    assert text.startswith("\n".join(definition_file("msg", type(msg).__name__)))
    decode = DecoderFactory().decoder_for("cdr", Schema(id=1, name=type_name, encoding="ros2msg", data=text.encode()))
    same(decode(serialize_message(msg)), msg)


def test_the_action_s_feedback_message_and_result_decode_from_their_definition_named_without_underscores():
    feedback = RunTrials.Impl.FeedbackMessage()
    feedback.goal_id.uuid = list(range(16))
    feedback.feedback = RunTrials.Feedback(k=2, phase=TrialStatus.RUNNING, sample=700, samples=2000, j=0.03,
                                           margin=0.12, on_time=float("nan"), trials_done=1)
    result = RunTrials.Result(summaries=[sample_summary(), TrialSummary(k=4, j=0.5)], reason="cancelled")
    for type_name, msg in (("pam_interfaces/action/RunTrials_FeedbackMessage", feedback),
                           ("pam_interfaces/action/RunTrials_Result", result),
                           ("pam_interfaces/action/RunTrials_Goal", RunTrials.Goal(trials=3, first_k=-1))):
        name = schema_name(type_name)
        assert "_" not in name.rsplit("/", 1)[1]
        text = message_definition(type_name)
        decode = DecoderFactory().decoder_for("cdr", Schema(id=1, name=name, encoding="ros2msg", data=text.encode()))
        decoded = decode(serialize_message(msg))
        if type_name.endswith("FeedbackMessage"):
            assert bytes(decoded.goal_id.uuid) == bytes(range(16))
            same(decoded.feedback, msg.feedback)
        else:
            same(decoded, msg)


def test_the_definition_names_each_nested_type_once_after_the_delimiter():
    text = message_definition("pam_interfaces/msg/TrialSummary")
    assert [line for line in text.splitlines() if line.startswith("MSG: ")] == [
        "MSG: pam_interfaces/ControllerLoop", "MSG: pam_interfaces/Verdict", "MSG: pam_interfaces/PlantLoop"]
    assert text.count(SCHEMA_DELIMITER + "\n") == 3
    joint = message_definition("sensor_msgs/msg/JointState")
    assert [line for line in joint.splitlines() if line.startswith("MSG: ")] == [
        "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
