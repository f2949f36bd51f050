"""The plant's safety duties over real DDS (plant_node in its own process, realtime mode): the
stale-command duty (no valid valve command for ``command_timeout_s`` -> both valves at the preload
voltage, logged once, counted, resumed by the next command) and the refusal of malformed valve
commands (wrong names, lengths, NaN/inf, stamps going back), which never reach the valves.

What the valves do is observed through the physics: after a reset the plant holds the start pose
(x2 = 0 exactly, no integration) until the first accepted command; a refused one leaves it held.
Refusals and stale episodes are read from the node's log (the count is in the line)."""
from __future__ import annotations

import os
import re

import pytest
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from pam_bringup.experiment import Driver
from pam_bringup.processes import NodeProcess, leftover_nodes, ros_args, stop_all
from pam_contract import contract

pytestmark = pytest.mark.ros

U_O = 2.5


class PlantHarness:
    """The test process as the controller of a real plant_node: reset it, read its states, command it."""

    runs = 0

    def __init__(self, tmp_path, **params):
        PlantHarness.runs += 1
        ns = self.ns = f"/safety_plant_{os.getpid()}_{PlantHarness.runs}"   # no other test's messages reach it
        self.proc = NodeProcess("pam_plant", "plant_node",
                                ros_args(params={"mode": "realtime", "realtime_priority": 0, **params},
                                         remaps=[f"__ns:={ns}"]),
                                env=dict(os.environ), log_path=str(tmp_path / "plant_node.log"))
        self.procs = [self.proc]
        self.driver = Driver("safety_plant_test")
        n = self.driver.node
        self.states = []
        # made in this order, as a participant announces its endpoints in order: a state heard proves that
        # the plant has discovered the reset client made before (its answer is not lost), and a reset
        # answered that it has discovered the command publisher made before that (no command is lost)
        self.cmd_pub = n.create_publisher(JointState, f"{ns}/{contract.VALVE_COMMAND}", contract.LOOP_QOS)
        self.reset_client = n.create_client(Trigger, f"{ns}/{contract.PLANT_RESET}")
        n.create_subscription(JointState, f"{ns}/{contract.JOINT_STATE}",
                              lambda m: self.states.append(contract.joint_state_from(m)), contract.LOOP_QOS)
        assert self.driver.spin_until(lambda: self.reset_client.service_is_ready()
                                      and self.cmd_pub.get_subscription_count() >= 1
                                      and n.count_publishers(f"{ns}/{contract.JOINT_STATE}") >= 1 and self.states, 60.0, self.procs)

    def spin_until(self, predicate, timeout=10.0):
        return self.driver.spin_until(predicate, timeout, self.procs)

    def reset(self) -> dict:
        fut = self.reset_client.call_async(Trigger.Request())
        assert self.spin_until(fut.done)
        answer = contract.json_from(fut.result().message)
        self.trial_id = answer["trial_id"]          # what this trial's commands carry
        assert self.spin_until(lambda: self.states and self.states[-1][0] >= answer["start_ns"])
        return answer

    def command(self, stamp, u_l, u_r):
        """A valve command of the current trial (the last reset's trial id)."""
        return contract.valve_command_msg(stamp, u_l, u_r, self.trial_id)

    def moves_after(self, stamp, x1_0, timeout=10.0) -> bool:
        """Whether a state after ``stamp`` leaves the held start pose within ``timeout``."""
        return self.spin_until(lambda: any(s[0] > stamp and not (s[1] == x1_0 and s[2] == 0.0) for s in self.states),
                               timeout)

    def after(self, stamp, count=20):
        """At least ``count`` states with stamps after ``stamp``; returns them."""
        assert self.spin_until(lambda: sum(s[0] > stamp for s in self.states) >= count)
        return [s for s in self.states if s[0] > stamp]

    def send(self, msg) -> None:
        self.cmd_pub.publish(msg)

    def log_count(self, pattern: str) -> int:
        """The highest count logged in lines matching ``pattern`` (a regex with one group)."""
        found = [int(m) for m in re.findall(pattern, self.proc.log_text())]
        return max(found) if found else 0

    def close(self):
        self.driver.close()
        stop_all(self.procs)


@pytest.fixture
def plant(tmp_path, ros_domain_id):
    h = PlantHarness(tmp_path, command_timeout_s=0.05)
    try:
        yield h
    finally:
        h.close()
    assert leftover_nodes(ros_domain_id) == []


def held(states, x1_0):
    return all(x1 == x1_0 and x2 == 0.0 for _, x1, x2 in states)


def test_stale_command_puts_the_valves_at_preload_once_and_a_command_resumes(plant):
    start = plant.reset()
    stamp = plant.states[-1][0]
    # a strong push on the left valve: the joint moves away from the held start pose
    for _ in range(3):
        plant.send(plant.command(stamp, 10.0, 0.0))
    assert plant.moves_after(stamp, start["x1_0"])
    # then silence: after command_timeout_s the plant logs the stale episode (once) and preloads
    assert plant.spin_until(lambda: "stale command" in plant.proc.log_text(), 10.0), plant.proc.log_text()
    assert plant.log_count(r"episode (\d+)\)") == 1
    mark = plant.states[-1][0]
    plant.after(mark, 200)     # 0.2 s more of silence: still one episode, logged once
    assert plant.proc.log_text().count("stale command") == 1
    # a valid command again: resumed (logged), and a new silence is a second episode
    plant.send(plant.command(plant.states[-1][0], 10.0, 0.0))
    assert plant.spin_until(lambda: "valve commands back" in plant.proc.log_text())
    assert plant.spin_until(lambda: plant.log_count(r"episode (\d+)\)") == 2)


def test_injected_command_loss_drops_every_valve_command_before_it_reaches_the_valves(tmp_path, ros_domain_id):
    # fault.drop_commands = 1: the soak's "dropped commands" at its extreme; the node hears the pushes
    # but the valves never get them, so the joint stays held at its start pose as it does before a
    # trial's first command
    h = PlantHarness(tmp_path, command_timeout_s=0.05, **{"fault.drop_commands": 1.0})
    try:
        start = h.reset()
        stamp = h.states[-1][0]
        for _ in range(20):
            h.send(h.command(stamp, 10.0, 0.0))
        assert held(h.after(stamp, 300), start["x1_0"])
        # the same pushes with the loss off do arrive and move the joint
        assert h.driver.set_parameters(f"{h.ns}/plant_node", {"fault.drop_commands": 0.0}, h.procs)[0].successful
        stamp = h.states[-1][0]
        for _ in range(3):
            h.send(h.command(stamp, 10.0, 0.0))
        assert h.moves_after(stamp, start["x1_0"])
    finally:
        h.close()
    assert leftover_nodes(ros_domain_id) == []


def test_a_device_error_puts_the_valves_at_preload_at_once_and_the_next_command_writes_again(tmp_path, ros_domain_id):
    # the fault injector's write errors behind the real node: a failed write preloads (logged with its
    # count; that the valves are at preload at once is checked at the device in tests/test_plant_side.py),
    # and once the device works again a valid command reaches the valves
    h = PlantHarness(tmp_path, command_timeout_s=0.05)
    try:
        start = h.reset()
        stamp = h.states[-1][0]
        h.send(h.command(stamp, 10.0, 0.0))
        assert h.moves_after(stamp, start["x1_0"])
        assert h.driver.set_parameters(f"{h.ns}/plant_node", {"fault.write_errors": 1.0}, h.procs)[0].successful
        h.send(h.command(h.states[-1][0], 10.0, 0.0))
        line = "device error on write (1 so far): injected write error (fault.write_errors); valves at the preload"
        assert h.spin_until(lambda: line in h.proc.log_text()), h.proc.log_text()
        start = h.reset()
        assert h.driver.set_parameters(f"{h.ns}/plant_node", {"fault.write_errors": 0.0}, h.procs)[0].successful
        stamp = h.states[-1][0]
        h.send(h.command(stamp, 10.0, 0.0))
        assert h.moves_after(stamp, start["x1_0"])
    finally:
        h.close()
    assert leftover_nodes(ros_domain_id) == []


BAD_COMMANDS = {
    "names": lambda s: _cmd(s, ["valve_left", "valve_up"], [10.0, 0.0]),
    "names_missing": lambda s: _cmd(s, ["valve_left"], [10.0]),
    "names_duplicated": lambda s: _cmd(s, ["valve_left", "valve_left", "valve_right"], [10.0, 10.0, 0.0]),
    "length": lambda s: _cmd(s, ["valve_left", "valve_right"], [10.0]),
    "length_long": lambda s: _cmd(s, ["valve_left", "valve_right"], [10.0, 0.0, 3.0]),
    "non_finite_nan": lambda s: _cmd(s, ["valve_left", "valve_right"], [float("nan"), 0.0]),
    "non_finite_inf": lambda s: _cmd(s, ["valve_left", "valve_right"], [10.0, float("inf")]),
}


def _cmd(stamp, names, efforts):
    msg = JointState()
    msg.header.stamp = contract.to_time(stamp)
    msg.name = names
    msg.effort = [float(e) for e in efforts]
    return msg


def kind_of(case: str) -> str:
    return {"names_missing": "names", "names_duplicated": "names", "length_long": "length",
            "non_finite_nan": "non_finite", "non_finite_inf": "non_finite"}.get(case, case)


def test_malformed_valve_commands_are_refused_counted_and_never_move_the_joint(plant):
    start = plant.reset()
    counts = {}
    for case, make in BAD_COMMANDS.items():
        kind = kind_of(case)
        stamp = plant.states[-1][0]
        plant.send(make(stamp))
        counts[kind] = counts.get(kind, 0) + 1
        pattern = rf"valve command refused \[{kind}\] \((\d+) so far\)"
        # each kind logs at most once a second: the count in the newest line is at least the first
        assert plant.spin_until(lambda: plant.log_count(pattern) >= 1), (case, plant.proc.log_text())
        assert held(plant.after(stamp, 20), start["x1_0"]), case     # the start pose is still held
    # a valid command releases the hold: the same plant obeys a well-formed command
    stamp = plant.states[-1][0]
    plant.send(plant.command(stamp, 10.0, 0.0))
    assert plant.moves_after(stamp, start["x1_0"])


def test_valve_command_with_a_stamp_going_back_is_refused(plant):
    start = plant.reset()
    stamp = plant.after(start["start_ns"], 3)[-1][0]
    plant.send(plant.command(stamp, U_O, U_O))                 # accepted: the trial's newest stamp is now `stamp`
    plant.after(stamp, 5)
    plant.send(plant.command(stamp - 1_000_000, 10.0, 0.0))     # older than the accepted one, same trial
    pattern = r"valve command refused \[stamp_backwards\] \((\d+) so far\)"
    assert plant.spin_until(lambda: plant.log_count(pattern) == 1), plant.proc.log_text()
    start = plant.reset()                                      # held again: the next trial's window
    plant.send(plant.command(stamp - 5_000_000, 10.0, 0.0))     # before its start
    pattern = r"valve command refused \[outside_window\] \((\d+) so far\)"
    assert plant.spin_until(lambda: plant.log_count(pattern) == 1), plant.proc.log_text()
    assert held(plant.after(plant.states[-1][0], 20), start["x1_0"])
