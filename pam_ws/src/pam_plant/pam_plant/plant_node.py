"""plant_node: the one plant-side node of docs/hardware-contract.md, over a device backend.

The ROS shell around pam_hardware.plant_side.PlantSide (every plant-side duty: stamp grid,
stale-command watchdog, refusals, clamping, the reset answer, preload on device errors and at
shutdown, loop figures), which calls one backend (parameter ``backend``: an entry point of group
``pam_ws.backends``, pam_hardware.backends; docs/extending.md), the built-in ones:
* ``sim``: the simulated joint, PlantSimulator (pam_offline's), with pam_core.sections' parameters;
* ``serial_line``: pam_hardware.line_protocol on ``port`` (the rig template; pam_fake_device: a pty).

The node declares COMMON_PARAMS and the chosen backend's own table (its ``parameters``, as
``backend.<key>``; the built-in ones' under their plain names), builds the backend from their
values and passes a runtime change of them on only to a backend with the capability ``reconfigure``.
While a trial runs, a reset and a set of what the trial is made of (TRIAL_FIXED and the backend's
own table) are refused with the reason (PlantSide.running_trial).  The fault injector
(pam_hardware.faults) wraps every backend, switched by the runtime parameters ``fault.*`` (as
ros2_control's mock hardware offers faults), settable at any time.

An arm (parameter ``joints``: its names; pam_hardware.arm_side): each joint's plant, valve range
and start pose from ``joints.<name>.*`` (pam_offline.arm_config's YAML gives them), the backend's
array form (``for_arm``: ``sim`` runs pam_core.arm's ArmPlant, ``serial_line`` and ``modbus_tcp`` a
device's arm; a one-joint backend refuses an arm at start), the messages of
pam_contract.contract.ArmContract.  One joint (``joints`` empty) is exactly the node without an arm.

Time modes (parameter ``mode``):
* ``realtime``: a wall-clock timer at ``rate_hz``; states stamped on a fixed grid, late ticks
  read over every period that passed and counted; loop figures per trial on pam/plant/loop.
* ``lockstep`` (a backend with that capability: ``sim``): the plant owns the clock.  It publishes
  /clock and the state, and steps once the command answering the current stamp has arrived.
"""
from __future__ import annotations

import time

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from pam_contract import contract, records
from pam_core.loop_stats import miss_burst
from pam_hardware import arm_side
from pam_hardware.backend import DeviceError
from pam_hardware.backends import backend_class, backend_values, node_names, with_backend
from pam_hardware.faults import FaultInjector, Faults, fault_values
from pam_hardware.plant_side import TRIAL_FIXED, PlantConfig, PlantSide, ResetRefused
from pam_plant.params import BACKEND, COMMON_PARAMS, JOINTS, PLANT_THRESHOLDS
from pam_ros import diagnostics
from pam_ros.params import ParameterTable, apply_realtime_priority, node_log, run_node


class PlantNode(Node):
    def __init__(self):
        super().__init__("plant_node")
        kind, names = (self.declare_parameter(s.name, s.default).value for s in (BACKEND, JOINTS))   # the table's
        backend_cls = self.backend_cls = backend_class(kind)   # ValueError: not installed, broken: one line
        self.joints = arm_side.joint_names(names)               # () one joint; ValueError: one line
        self.undeclare_parameter(BACKEND.name)
        self.undeclare_parameter(JOINTS.name)
        table = with_backend(COMMON_PARAMS, backend_cls) + (arm_side.arm_params(self.joints) if self.joints else ())
        self.params = ParameterTable(self, table, on_change=self._on_change,
                                     cross_check=lambda values: PlantConfig.from_values(values).check())
        p = self.params
        self.lockstep = p["mode"] == "lockstep"
        self.dt = 1.0 / p["rate_hz"]
        self._backend_names = set(node_names(COMMON_PARAMS, backend_cls))
        own = backend_values(COMMON_PARAMS, backend_cls, p.values)
        config = PlantConfig.from_values(p.values)
        if self.joints:           # an arm: its joints from joints.<name>.*, every joint in one backend call
            arm, coupling, config.joints = arm_side.arm_of(self.joints, p.values)
            self.device = backend_cls.for_arm(arm, coupling, own, self.dt, p["seed"], p["first_reset"])
        else:
            self.device = backend_cls.from_parameters(own, self.dt, p["seed"], p["first_reset"])
        self.faults = FaultInjector(self.device, Faults(**fault_values(p.values)), seed=p["seed"])
        # the ROS clock in ns: in realtime without sim time the system clock, read directly (rclpy's
        # Clock.now() cost every tick a few microseconds), the same CLOCK_REALTIME
        self._now_ns = (time.time_ns if not self.lockstep and not self.get_parameter("use_sim_time").value
                        else lambda: self.get_clock().now().nanoseconds)
        self.side = PlantSide(self.faults, config, self._now_ns,
                              log=node_log(self), bad_kinds=contract.BAD_KINDS)     # ValueError: refused, exit 2
        try:
            self.faults.open()
        except DeviceError as exc:              # the node does not come up: exit 2 with the reason
            raise ValueError(f"device: {exc}") from exc
        self._closing, self._status, self._last_burst = False, None, None   # the last trial status, miss-burst warning
        self._wire()
        apply_realtime_priority(self, p["realtime_priority"])
        ident = getattr(self.device, "identity", None)
        where = (f" on {own['port']}" if "port" in own else "") + (f" ({ident})" if ident else "")
        where += f", joints {','.join(self.joints)}" if self.joints else ""
        self.get_logger().info(f"plant up: backend={kind}{where} mode={p['mode']} rate={p['rate_hz']} Hz "
                               f"seed={p['seed']}, command_timeout {p['command_timeout_s']} s")

    def _wire(self) -> None:
        """Publishers, subscriptions, the reset service, /diagnostics and the timer of the time mode."""
        self.state_pub = self.create_publisher(JointState, contract.JOINT_STATE, contract.LOOP_QOS)
        arm = contract.ArmContract(self.joints) if self.joints else None    # one joint: today's messages
        self._state_msg = arm.state_cdr() if arm else contract.PeriodCdr.joint_state()   # filled again every period
        self._decode = arm.command_from_cdr if arm else contract.valve_command_from_cdr
        self.loop_pub = self.create_publisher(contract.TYPES[contract.PLANT_LOOP], contract.PLANT_LOOP,
                                              contract.RECORD_QOS)
        self._command_sub = self.create_subscription(JointState, contract.VALVE_COMMAND, self._on_command,
                                                     contract.LOOP_QOS, raw=True)   # bytes: pam_contract.cdr
        self._status_sub = self.create_subscription(contract.TYPES[contract.TRIAL_STATUS], contract.TRIAL_STATUS,
                                                    self._on_status, contract.LATCHED_QOS)
        self.create_service(Trigger, contract.PLANT_RESET, self._on_reset)
        self.diagnostics = diagnostics.NodeDiagnostics(self, "joint", self._diagnostics, PLANT_THRESHOLDS)
        self._quiet_moment = self.diagnostics.loop_slot
        if self.lockstep:
            self.clock_pub = self.create_publisher(Clock, contract.CLOCK, contract.CLOCK_QOS)
            self._last_progress = time.monotonic()
            self.create_timer(self.params["lockstep_resend_s"], self._resend)
            self._publish(self.side.read_again())
        else:
            self.create_timer(self.dt, self._tick)

    # -- parameters -------------------------------------------------------------------------
    def _on_change(self, changed):
        """A runtime set; while a trial runs, what it is made of is refused (PlantSide.parameter_refusal)."""
        refusal = self.side.parameter_refusal(changed, TRIAL_FIXED | self._backend_names)
        if refusal is not None:
            raise ValueError(refusal)
        values = {**self.params.values, **changed}
        mine = sorted(set(changed) & self._backend_names)
        if mine:
            if not self.device.capabilities.reconfigure:
                raise ValueError(f"{', '.join(mine)}: fixed while the {type(self.device).__name__} device is open "
                                 "(it has not the reconfigure capability)")
            self.device.reconfigure(backend_values(COMMON_PARAMS, self.backend_cls, values))   # sim: at the next reset
        self.side.configure(values)
        self.faults.set(**fault_values(changed))

    # -- the loop ---------------------------------------------------------------------------
    def _publish(self, state, clock: bool = True) -> None:
        if self._closing:
            return
        if self.lockstep and clock:
            contract.publish(self, self.clock_pub, Clock(clock=contract.to_time(self.side.stamp)))
        if state is not None:
            contract.publish(self, self.state_pub, self._state_msg.fill(*state))

    def _emit_loop(self, record) -> None:
        if record is None or self._closing:
            return
        warning = miss_burst(record, self.params["miss_burst_warn"])
        if warning is not None:
            record["warning"] = warning
            self._last_burst = warning
            self.get_logger().warning(f"missed deadlines: {warning}")
        contract.publish(self, self.loop_pub, records.plant_loop_msg(record))

    def _tick(self) -> None:
        if self._closing:
            return
        state = self.side.tick(self._now_ns())
        if state is not None:              # realtime: no /clock, the state alone
            contract.publish(self, self.state_pub, self._state_msg.fill(*state))
        self._emit_loop(self.side.loop_figures())

    def _resend(self) -> None:
        if time.monotonic() - self._last_progress >= self.params["lockstep_resend_s"]:
            self._publish(self.side.read_again())

    def _on_command(self, data: bytes) -> None:
        try:
            stamp, u_l, u_r, trial = self._decode(data)
        except contract.BadMessage as exc:
            self.side.refuse(exc.kind, str(exc))
            return
        before = self.side.steps
        state = self.side.command(stamp, u_l, u_r, trial)
        if self.side.steps != before:          # lockstep: the plant stepped
            self._last_progress = time.monotonic()
            self._publish(state, clock=self.side.steps % self.params["clock_every"] == 0)
        self._quiet_moment()                   # a due /diagnostics status, right after the command

    def _on_reset(self, request, response):
        if self.side.running_trial() is None:      # a reset refused now leaves the running trial's figures due
            self._emit_loop(self.side.loop_figures(final=True))   # the trial that ran, if not out yet
        try:
            answer, state = self.side.reset()
        except (DeviceError, ResetRefused) as exc:
            refused = isinstance(exc, ResetRefused)
            response.success, response.message = False, str(exc) if refused else f"not at the start pose: {exc}"
            return response
        if self.lockstep:
            self._last_progress = time.monotonic()
            self._publish(state)
        response.success, response.message = True, contract.json_msg(answer).data
        return response

    def _on_status(self, msg) -> None:
        try:
            status = records.status_from(msg)
        except contract.BadMessage as exc:
            self.side.refuse(exc.kind, str(exc), what="trial status")
            return
        self._status = status
        sole = status.get("phase") != "idle" or self._status_sub.get_publisher_count() <= 1   # PlantSide: idle
        if self.side.trial_status(status, sole_source=sole):
            self._publish(self.side.read_again())      # the ILC arms on this status: sample 0 again now

    def _diagnostics(self):
        """/diagnostics (1 Hz, in the loop's quiet moments): loop rate and jitter, command age, faults,
        refusals by kind, stale-command episodes, device errors by operation; in two steps (the
        loop window, then the rest: pam_ros.diagnostics), the Report its return value."""
        v, side = self.params.values, self.side
        loop = diagnostics.loop_values(side.stats.window(), None if self.lockstep else v["rate_hz"])
        yield
        st = self._status or {}
        in_trial = st.get("phase") == "running" and not side.holding
        age = side.command_age_ms() if in_trial and not self.lockstep else None
        faults = [f"fault.{n}={x}" for n, x in self.faults.faults.active().items()]
        values = {"backend": v["backend"], "mode": v["mode"], "phase": st.get("phase", "idle"), "k": st.get("k"),
                  "resets": side.reset_index, "holding_start_pose": side.holding, "command_age_ms": age,
                  "faults": ",".join(faults) or "none",
                  # matched valve-command publishers (the ILC node): 0 = no controller is heard
                  "valve_command_publishers": self._command_sub.get_publisher_count(), **loop}
        refused, counters = diagnostics.refused_counts(side.refused)
        values.update(refused)
        counters.update(side.counters())
        counters.update({f"injected.{k}": n for k, n in self.faults.injected.items()})
        problems = [(diagnostics.WARN, "fault injection active: " + ", ".join(faults))] if faults else []
        if self._last_burst is not None:
            problems.append((diagnostics.WARN, f"missed deadlines: {self._last_burst}"))
        return diagnostics.Report(values, counters, problems)

    def shutdown(self) -> None:
        """On every exit (SIGINT, SIGTERM, error): both valves to the preload voltage, then the device
        closed, as docs/hardware-contract.md asks; logged so that the stop is visible."""
        self._closing = True
        self.side.shutdown()


def main(args=None):
    return run_node(PlantNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
