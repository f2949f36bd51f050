"""rig_driver_node: the plant side of docs/hardware-contract.md over a device backend.

One node stands where plant_node stands: an angle-sensor driver (publishes pam/joint_state every
period on a fixed stamp grid) and a valve driver (pam/valve_command -> the two voltages) in one
process, so that the stale-command duty and the reset see one consistent device.  The device is
reached through pam_hardware.backend (``backend: serial_line`` = the line protocol over a tty).

Duties (the contract): refuse a malformed command as a whole (pam_contract.contract.valve_command_from;
a stamp older than the last command's too; counted by kind, logged, never written),
saturate an accepted one to [valve_v_min, valve_v_max], go to the preload voltage when no valid
command arrived for ``command_timeout_s`` (once, logged) and at shutdown; answer pam/plant/reset by
homing the device to ``start_pose_rad`` within ``reset_timeout_s``.
"""
from __future__ import annotations

import time

from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from pam_contract import contract as C
from pam_ros.params import REALTIME_PRIORITY, VALVE_RANGE, Param, ParameterTable, apply_realtime_priority, run_node
from pam_core.plant.model import PamParameters
from pam_hardware.backend import BACKEND_KINDS, DeviceError, make_backend

DRIVER_PARAMS = (
    Param("backend", "serial_line", "device backend (pam_hardware.backend)", choices=BACKEND_KINDS,
          read_only=True),
    Param("port", "/dev/ttyACM0", "serial_line: the device's tty", read_only=True),
    Param("baud", 1000000, "serial_line: baud rate (8N1, raw)", 50, 4000000, read_only=True),
    Param("io_timeout_s", 0.005, "longest wait for a device answer to a read (s); a late answer skips "
          "that period's state", 1e-4, 1.0, read_only=True),
    Param("rate_hz", 1000.0, "state rate; the period dt = 1 / rate_hz", 1.0, 20000.0, read_only=True),
    Param("preload_v", PamParameters.u_o, "preload voltage u_o of (1) (V): the safe output on both valves; "
          "must equal the device's", -1e3, 1e3, read_only=True),
    *VALVE_RANGE,
    Param("command_timeout_s", 0.1, "no valid valve command for this long -> both valves to preload_v (s)",
          1e-3, 10.0),
    Param("start_pose_rad", 0.7, "pam/plant/reset homes the joint to this angle (rad)", -10.0, 10.0),
    Param("reset_timeout_s", 5.0, "pam/plant/reset fails when the device is not at the start pose "
          "within this (s)", 0.01, 600.0),
    REALTIME_PRIORITY,
)


class RigDriverNode(Node):
    def __init__(self):
        super().__init__("rig_driver")
        self.params = ParameterTable(self, DRIVER_PARAMS, cross_check=self._cross_check)
        p = self.params
        self.dt_ns = C.period_ns(1.0 / p["rate_hz"])
        settings = {"port": p["port"], "baud": p["baud"], "io_timeout_s": p["io_timeout_s"],
                    "preload_v": p["preload_v"]}
        self.device = make_backend(p["backend"], **settings)
        try:
            self.device.open()
        except DeviceError as exc:              # the node does not come up: exit 2 with the reason
            raise ValueError(f"device: {exc}") from exc
        self.state_pub = self.create_publisher(JointState, C.JOINT_STATE, C.LOOP_QOS)
        self.create_subscription(JointState, C.VALVE_COMMAND, self._on_command, C.LOOP_QOS)
        self.create_service(Trigger, C.PLANT_RESET, self._on_reset)
        self.counts = {"refused": 0, "read_errors": 0, "stale": 0, "resets": 0}
        self.refused = {}                      # BadMessage kind -> count
        self._last_command_stamp = None
        self.last_valid = None                 # monotonic time of the last accepted command
        self.at_preload = True
        self._closing = False
        self._origin = self.get_clock().now().nanoseconds
        self._n = -1
        self.create_timer(1.0 / p["rate_hz"], self._tick)
        apply_realtime_priority(self, p["realtime_priority"])
        self.get_logger().info(f"rig driver up: {p['backend']} on {p['port']} ({self.device.identity}), "
                               f"{p['rate_hz']} Hz, command_timeout {p['command_timeout_s']} s")

    def _cross_check(self, values):
        if not values["valve_v_min"] <= values["preload_v"] <= values["valve_v_max"]:
            raise ValueError(f"preload_v={values['preload_v']} outside [valve_v_min, valve_v_max] = "
                             f"[{values['valve_v_min']}, {values['valve_v_max']}]")

    # -- angle sensor: one state per period, stamped on the grid --------------------------------
    def _tick(self) -> None:
        if self._closing:
            return
        now = self.get_clock().now().nanoseconds
        n = max(C.sample_index(now, self._origin, self.dt_ns), self._n + 1)
        self._n = n
        self._watch_command()
        try:
            x1, x2 = self.device.read_state()
        except DeviceError as exc:
            self.counts["read_errors"] += 1
            self.get_logger().warning(f"state not read: {exc}", throttle_duration_sec=1.0)
            return
        C.publish(self, self.state_pub, C.joint_state_msg(self._origin + n * self.dt_ns, x1, x2))

    def _watch_command(self) -> None:
        """The stale-command duty: preload after command_timeout_s without a valid command."""
        if self.at_preload or self.last_valid is None:
            return
        if time.monotonic() - self.last_valid > self.params["command_timeout_s"]:
            self._preload()
            self.counts["stale"] += 1
            self.get_logger().warning(f"no valid valve command for {self.params['command_timeout_s']} s: "
                                      f"valves at the preload voltage {self.params['preload_v']} V")

    def _preload(self) -> None:
        try:
            self.device.preload()
            self.at_preload = True
        except DeviceError as exc:
            self.get_logger().error(f"preload not written: {exc}")

    # -- valve driver ---------------------------------------------------------------------------
    def _on_command(self, msg: JointState) -> None:
        try:
            stamp, u_l, u_r = C.valve_command_from(msg)
            if self._last_command_stamp is not None and stamp < self._last_command_stamp:
                raise C.BadMessage("stamp_backwards", f"valve command stamp {stamp} ns is older than the last "
                                                      f"one {self._last_command_stamp} ns")
        except C.BadMessage as exc:
            self.counts["refused"] += 1
            self.refused[exc.kind] = self.refused.get(exc.kind, 0) + 1
            self.get_logger().warning(f"valve command refused ({self.counts['refused']} so far): {exc}",
                                      throttle_duration_sec=1.0)
            return
        self._last_command_stamp = stamp
        lo, hi = self.params["valve_v_min"], self.params["valve_v_max"]
        try:
            self.device.write_valves(min(max(u_l, lo), hi), min(max(u_r, lo), hi))
        except DeviceError as exc:
            self.get_logger().error(f"valve command not written: {exc}", throttle_duration_sec=1.0)
            return
        self.last_valid = time.monotonic()
        self.at_preload = False

    # -- reset: home to the start pose ------------------------------------------------------------
    def _on_reset(self, request, response):
        p = self.params
        try:
            x1, x2 = self.device.home(p["start_pose_rad"], p["reset_timeout_s"])
        except DeviceError as exc:
            self._preload()
            response.success = False
            response.message = f"not at the start pose: {exc}"
            return response
        index = self.counts["resets"]
        self.counts["resets"] += 1
        self.last_valid = None                 # the device holds the pose until the first command
        self.at_preload = True
        start_ns = self._origin + (self._n + 1) * self.dt_ns
        response.success = True
        response.message = C.json_msg({"x1_0": float(x1), "x2_0": float(x2), "start_ns": int(start_ns),
                                       "reset_index": int(index)}).data
        return response

    def shutdown(self) -> None:
        """Valves to preload, then close the device (run_node calls this on every exit)."""
        self._closing = True
        self._preload()
        self.get_logger().info(f"rig driver stopped: {self.counts}, refused by kind {self.refused}")
        self.device.close()


def main(args=None):
    return run_node(RigDriverNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
