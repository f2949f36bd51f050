"""plant_node: the one plant-side node of docs/hardware-contract.md, over a device backend.

The ROS shell around pam_hardware.plant_side.PlantSide (every plant-side duty: stamp grid,
stale-command watchdog, refusals, clamping, the reset answer, preload on device errors and at
shutdown, loop figures), which calls one backend (parameter ``backend``):

* ``sim``: the simulated PAM joint, pam_core.plant.simulator.PlantSimulator (the object
  pam_offline steps), with the model and disturbance parameters below;
* ``serial_line``: a device speaking pam_hardware.line_protocol on ``port`` (the rig template;
  ``pam_fake_device`` serves it on a pty without hardware).

Both are wrapped by the fault injector (pam_hardware.faults), switched by the runtime
parameters ``fault.*`` (as ros2_control's mock hardware offers faults).

Time modes (parameter ``mode``):
* ``realtime``: a wall-clock timer at ``rate_hz``; states stamped on a fixed grid, late ticks
  read over every period that passed and counted; loop figures per trial on pam/plant/loop.
* ``lockstep`` (a backend with that capability: ``sim``): the plant owns the clock.  It publishes
  /clock and the state, and steps once the command answering the current stamp has arrived (it
  re-publishes the state while waiting).
"""
from __future__ import annotations

import time
from dataclasses import fields

from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from pam_contract import contract as C
from pam_core.loop_stats import miss_burst
from pam_core.plant.model import UNIT_READINGS, Disturbance, PamParameters
from pam_hardware.backend import BACKEND_KINDS, DeviceError, make_backend
from pam_hardware.faults import FAULT_MEANINGS, FAULT_RANGES, FaultInjector, Faults
from pam_hardware.plant_side import PlantConfig, PlantSide
from pam_ros import diagnostics as D
from pam_ros.params import (REALTIME_PRIORITY, VALVE_RANGE, Param, ParameterTable, apply_realtime_priority, node_log,
                            run_node)

_MODEL_RANGES = {"delta_0": (1e-9, 1e3), "lambda_1": (-1e3, 1e3), "lambda_2": (-1e3, 1e3),
                 "lambda_3": (-1e3, 1e3), "lambda_4": (-1e3, 1e3), "delta_u": (1e-9, 1e3),
                 "eps_0": (1e-6, 1.0 - 1e-6), "b_v": (0.0, 1e6), "r": (1e-9, 1e6), "l0": (1e-9, 1e6),
                 "u_o": (-1e3, 1e3), "J": (1e-12, 1e9)}
MODEL_PARAMS = tuple(
    Param(f.name, f.default, "the preload voltage of (1) (V): the safe output on both valves; serial_line: must "
          "equal the device's" if f.name == "u_o" else
          f"sim: (1)-(4) plant parameter {f.name} (see pam_core.plant.model; applied at the next reset)",
          *_MODEL_RANGES.get(f.name, (None, None)), choices=UNIT_READINGS if f.name == "units" else ())
    for f in fields(PamParameters))
DISTURBANCE_PARAMS = tuple(
    Param(f.name, f.default, f"sim: Section VI disturbance d_s: {f.name} (applied at the next reset)",
          *((-1e3, 1e3) if isinstance(f.default, float) else (None, None)))
    for f in fields(Disturbance))
FAULT_PARAMS = tuple(
    Param(f"fault.{f.name}", f.default, f"fault injection: {FAULT_MEANINGS[f.name]}", *FAULT_RANGES.get(f.name, (None, None)))
    for f in fields(Faults))
PLANT_PARAMS = MODEL_PARAMS + DISTURBANCE_PARAMS + FAULT_PARAMS + (
    Param("backend", "sim", "device backend (pam_hardware.backend): sim or serial_line", choices=BACKEND_KINDS,
          read_only=True),
    Param("port", "/dev/ttyACM0", "serial_line: the device's tty", read_only=True),
    Param("baud", 1000000, "serial_line: baud rate (8N1, raw)", 50, 4000000, read_only=True),
    Param("io_timeout_s", 0.005, "serial_line: longest wait for a device answer to a read (s); a late answer "
          "is a device error (valves at preload, that period's state skipped)", 1e-4, 1.0, read_only=True),
    Param("mode", "realtime", "time mode: realtime (wall-clock timer) or lockstep (/clock from here; sim only)",
          choices=("realtime", "lockstep"), read_only=True),
    Param("rate_hz", 1000.0, "control rate; the period dt = 1 / rate_hz", 1.0, 20000.0, read_only=True),
    Param("seed", 0, "sim: seed of x1(0) and the disturbance draws (reset n uses SeedSequence([seed, n])); "
          "also seeds the fault injector's draws", 0, 2**31 - 1, read_only=True),
    Param("first_reset", 0, "index n of the first reset (its reset_index; the sim draws SeedSequence([seed, n])): "
          "a resumed experiment starts at its first trial's draws", 0, 2**31 - 1, read_only=True),
    Param("substeps", 1, "sim: RK4 steps per control period", 1, 1000),
    Param("start_pose_rad", 0.7, "pam/plant/reset homes the joint to this angle (rad); the sim draws "
          "x1(0) = start_pose_rad + x1_0_spread rand", -10.0, 10.0),
    Param("x1_0_spread", 0.1, "sim: x1(0) = start_pose_rad + x1_0_spread rand (rad)", 0.0, 10.0),
    Param("reset_timeout_s", 5.0, "pam/plant/reset fails when the device is not at the start pose within "
          "this (s)", 0.01, 600.0),
    *VALVE_RANGE,
    Param("lockstep_resend_s", 0.02, "lockstep: re-publish the state after this long without a command (s)",
          1e-3, 10.0),
    Param("clock_every", 10, "lockstep: publish /clock every this many periods (and at every reset); "
          "1 = every period", 1, 100000, read_only=True),
    Param("command_timeout_s", 0.1, "realtime: no valid valve command for this long after the first one of a "
          "trial -> both valves at the preload voltage u_o until the next valid one (s)", 1e-4, 600.0),
    Param("miss_burst_warn", 10, "realtime: a trial whose valves ran this many periods in a row on the previous "
          "command (missed deadlines) is reported with a warning (loop record, log, /diagnostics); 0 = never",
          0, 10**6),
    REALTIME_PRIORITY,
)
PLANT_THRESHOLDS = D.LOOP_THRESHOLDS + (
    D.Threshold("command_age_ms", 100.0, 1000.0, "time since the last valid valve command during a trial, ms"),
    D.Threshold("stale_commands_window", 1, 10, "stale-command preload episodes in the window"),
    D.Threshold("device_errors_window", 1, 10, "device errors (read, write, preload, home) in the window"),
)
_SIM_KEYS = {f.name for f in fields(PamParameters)} | {f.name for f in fields(Disturbance)} | {
    "substeps", "x1_0_spread"}
_CONFIG_KEYS = ("valve_v_min", "valve_v_max", "command_timeout_s", "start_pose_rad", "reset_timeout_s", "u_o")


def _model(values):
    pam = PamParameters.from_dict({f.name: values[f.name] for f in fields(PamParameters)})
    dist = Disturbance(**{f.name: values[f.name] for f in fields(Disturbance)})
    return pam, dist


def _sim_settings(values) -> dict:
    pam, dist = _model(values)
    return {"params": pam, "disturbance": dist, "substeps": values["substeps"], "x1_0_spread": values["x1_0_spread"]}


class PlantNode(Node):
    def __init__(self):
        super().__init__("plant_node")
        self.params = ParameterTable(self, PLANT_PARAMS, on_change=self._on_change, cross_check=self._cross_check)
        p = self.params
        self.lockstep = p["mode"] == "lockstep"
        self.dt = 1.0 / p["rate_hz"]
        if p["backend"] == "sim":
            settings = {**_sim_settings(p.values), "dt": self.dt, "seed": p["seed"], "first_reset": p["first_reset"]}
        else:
            settings = {"port": p["port"], "baud": p["baud"], "io_timeout_s": p["io_timeout_s"], "preload_v": p["u_o"]}
        self.device = make_backend(p["backend"], **settings)
        self.faults = FaultInjector(self.device, Faults(**{f.name: p[f"fault.{f.name}"] for f in fields(Faults)}),
                                    seed=p["seed"])
        # the ROS clock in ns: in realtime without sim time the system clock, read directly (rclpy's
        # Clock.now() cost every tick a few microseconds), the same CLOCK_REALTIME
        self._now_ns = (time.time_ns if not self.lockstep and not self.get_parameter("use_sim_time").value
                        else lambda: self.get_clock().now().nanoseconds)
        self.side = PlantSide(self.faults, self._config(p.values), self._now_ns,
                              log=node_log(self), bad_kinds=C.BAD_KINDS)     # ValueError: refused, exit 2
        try:
            self.faults.open()
        except DeviceError as exc:              # the node does not come up: exit 2 with the reason
            raise ValueError(f"device: {exc}") from exc
        self._closing = False
        self._status = None             # the last trial status received
        self.state_pub = self.create_publisher(JointState, C.JOINT_STATE, C.LOOP_QOS)
        self._state_msg = C.PeriodCdr.joint_state()       # the serialized state, filled again every period
        self._last_burst = None         # the last trial's miss-burst warning (/diagnostics)
        self.loop_pub = self.create_publisher(String, C.PLANT_LOOP, C.RECORD_QOS)
        # the serialized command (pam_contract.cdr): no message object per period
        self._command_sub = self.create_subscription(JointState, C.VALVE_COMMAND, self._on_command, C.LOOP_QOS,
                                                     raw=True)
        self.create_subscription(String, C.TRIAL_STATUS, self._on_status, C.LATCHED_QOS)
        self.create_service(Trigger, C.PLANT_RESET, self._on_reset)
        self.diagnostics = D.NodeDiagnostics(self, "joint", self._diagnostics, PLANT_THRESHOLDS)
        if self.lockstep:
            self.clock_pub = self.create_publisher(Clock, C.CLOCK, C.CLOCK_QOS)
            self._last_progress = time.monotonic()
            self.create_timer(p["lockstep_resend_s"], self._resend)
            self._publish(self.side.read_again())
        else:
            self.create_timer(self.dt, self._tick)
        apply_realtime_priority(self, p["realtime_priority"])
        ident = getattr(self.device, "identity", None)
        where = f" on {p['port']} ({ident})" if ident else ""
        self.get_logger().info(f"plant up: backend={p['backend']}{where} mode={p['mode']} rate={p['rate_hz']} Hz "
                               f"seed={p['seed']} units={p['units']}, command_timeout {p['command_timeout_s']} s")

    # -- parameters -------------------------------------------------------------------------
    @staticmethod
    def _config(values) -> PlantConfig:
        return PlantConfig(dt=1.0 / values["rate_hz"], lockstep=values["mode"] == "lockstep",
                           first_reset=values["first_reset"], **{k: values[k] for k in _CONFIG_KEYS})

    def _cross_check(self, values):
        self._config(values).check()
        _model(values)   # PamParameters.validate refuses an inconsistent set

    def _on_change(self, changed):
        values = {**self.params.values, **changed}
        if set(changed) & _SIM_KEYS and hasattr(self.device, "configure"):
            self.device.configure(**_sim_settings(values))     # a new simulator at the next reset
        if "u_o" in changed and not hasattr(self.device, "configure"):
            raise ValueError("u_o is the device's preload voltage: fixed while a device is open")
        for k in _CONFIG_KEYS:
            setattr(self.side.config, k, values[k])
        self.faults.set(**{name[len("fault."):]: v for name, v in changed.items() if name.startswith("fault.")})

    # -- the loop ---------------------------------------------------------------------------
    def _publish(self, state, clock: bool = True) -> None:
        if self._closing:
            return
        if self.lockstep and clock:
            C.publish(self, self.clock_pub, Clock(clock=C.to_time(self.side.stamp)))
        if state is not None:
            C.publish(self, self.state_pub, self._state_msg.fill(*state))

    def _emit_loop(self, record) -> None:
        if record is None or self._closing:
            return
        warning = miss_burst(record, self.params["miss_burst_warn"])
        if warning is not None:
            record["warning"] = warning
            self._last_burst = warning
            self.get_logger().warning(f"missed deadlines: {warning}")
        C.publish(self, self.loop_pub, C.json_msg(record))

    def _tick(self) -> None:
        if self._closing:
            return
        self._publish(self.side.tick(self._now_ns()))
        self._emit_loop(self.side.loop_figures())

    def _resend(self) -> None:
        if time.monotonic() - self._last_progress >= self.params["lockstep_resend_s"]:
            self._publish(self.side.read_again())

    def _on_command(self, data: bytes) -> None:
        try:
            stamp, u_l, u_r = C.valve_command_from_cdr(data)
        except C.BadMessage as exc:
            self.side.refuse(exc.kind, str(exc))
            return
        before = self.side.steps
        state = self.side.command(stamp, u_l, u_r)
        if self.side.steps != before:          # lockstep: the plant stepped
            self._last_progress = time.monotonic()
            self._publish(state, clock=self.side.steps % self.params["clock_every"] == 0)

    def _on_reset(self, request, response):
        self._emit_loop(self.side.loop_figures(final=True))   # the trial that ran, if not out yet
        try:
            answer, state = self.side.reset()
        except DeviceError as exc:
            response.success = False
            response.message = f"not at the start pose: {exc}"
            return response
        if self.lockstep:
            self._last_progress = time.monotonic()
            self._publish(state)
        response.success = True
        response.message = C.json_msg(answer).data
        return response

    def _on_status(self, msg: String) -> None:
        try:
            status = C.json_from(msg)
        except C.BadMessage as exc:
            self.side.refuse(exc.kind, str(exc), what="trial status")
            return
        self._status = status
        if self.side.trial_status(status):
            self._publish(self.side.read_again())      # the ILC arms on this status: sample 0 again now

    def _diagnostics(self) -> D.Report:
        """/diagnostics (1 Hz, off the loop): loop rate and jitter, command age, faults, refusals by
        kind, stale-command episodes, device errors by operation."""
        v, st, side = self.params.values, self._status or {}, self.side
        in_trial = st.get("phase") == "running" and not side.holding
        age = side.command_age_ms() if in_trial and not self.lockstep else None
        faults = [f"fault.{n}={x}" for n, x in self.faults.faults.active().items()]
        values = {"backend": v["backend"], "mode": v["mode"], "phase": st.get("phase", "idle"), "k": st.get("k"),
                  "resets": side.reset_index, "holding_start_pose": side.holding, "command_age_ms": age,
                  "faults": ",".join(faults) or "none",
                  # matched valve-command publishers (the ILC node): 0 = no controller is heard
                  "valve_command_publishers": self._command_sub.get_publisher_count(),
                  **D.loop_values(side.stats.window(), None if self.lockstep else v["rate_hz"])}
        refused, counters = D.refused_counts(side.refused)
        values.update(refused)
        counters.update(side.counters())
        counters.update({f"injected.{k}": n for k, n in self.faults.injected.items()})
        problems = [(D.WARN, "fault injection active: " + ", ".join(faults))] if faults else []
        if self._last_burst is not None:
            problems.append((D.WARN, f"missed deadlines: {self._last_burst}"))
        return D.Report(values, counters, problems)

    def shutdown(self) -> None:
        """On every exit (SIGINT, SIGTERM, error): both valves to the preload voltage, then the device
        closed, as docs/hardware-contract.md asks; logged so that the stop is visible."""
        self._closing = True
        self.side.shutdown()


def main(args=None):
    return run_node(PlantNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
