"""plant_node: the simulated PAM joint behind the hardware boundary of docs/interfaces.md.

Publishes the joint state (x1, x2) every control period, holds the latest valve command (ZOH)
over the next period, and offers the plant-reset service.  It stands where a rig's angle
sensor and valve drivers stand; the physics is pam_core.plant.simulator.PlantSimulator, the very
object pam_offline steps.

Time modes (parameter ``mode``):
* ``realtime``: a wall-clock timer at ``rate_hz``; sample stamps are the nominal tick times
  (a fixed grid), late ticks are integrated over every period that passed and counted.  After a
  reset the joint holds its start pose until the first command answering a state arrives.
  Loop figures per trial (on-time fraction, latency, overruns, jitter) go to pam/plant/loop.
* ``lockstep``: the plant owns the clock.  It publishes /clock and the state, and steps once the
  command answering the current stamp has arrived (it re-publishes the state while waiting).

Fault injection (runtime parameters, as ros2_control's mock hardware offers): freeze the sensor,
add an offset to the measured angle, drop a fraction of state messages, delay them by whole
periods.
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import fields

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from pam_core.loop_stats import LoopStats
from pam_contract import contract as C
from pam_ros import diagnostics as D
from pam_ros.params import REALTIME_PRIORITY, VALVE_RANGE, Param, ParameterTable, apply_realtime_priority, run_node
from pam_core.plant.model import UNIT_READINGS, Disturbance, PamParameters
from pam_core.plant.simulator import PlantSimulator

_MODEL_RANGES = {"delta_0": (1e-9, 1e3), "lambda_1": (-1e3, 1e3), "lambda_2": (-1e3, 1e3),
                 "lambda_3": (-1e3, 1e3), "lambda_4": (-1e3, 1e3), "delta_u": (1e-9, 1e3),
                 "eps_0": (1e-6, 1.0 - 1e-6), "b_v": (0.0, 1e6), "r": (1e-9, 1e6), "l0": (1e-9, 1e6),
                 "u_o": (-1e3, 1e3), "J": (1e-12, 1e9)}
MODEL_PARAMS = tuple(
    Param(f.name, f.default, f"(1)-(4) plant parameter {f.name} (see pam_core.plant.model; applied at the next reset)",
          *_MODEL_RANGES.get(f.name, (None, None)), choices=UNIT_READINGS if f.name == "units" else ())
    for f in fields(PamParameters))
DISTURBANCE_PARAMS = tuple(
    Param(f.name, f.default, f"Section VI disturbance d_s: {f.name} (applied at the next reset)",
          *((-1e3, 1e3) if isinstance(f.default, float) else (None, None)))
    for f in fields(Disturbance))
PLANT_PARAMS = MODEL_PARAMS + DISTURBANCE_PARAMS + (
    Param("mode", "realtime", "time mode: realtime (wall-clock timer) or lockstep (/clock from here)",
          choices=("realtime", "lockstep"), read_only=True),
    Param("rate_hz", 1000.0, "control rate; the period dt = 1 / rate_hz", 1.0, 20000.0, read_only=True),
    Param("seed", 0, "seed of x1(0) and the disturbance draws (reset n uses SeedSequence([seed, n]))",
          0, 2**31 - 1, read_only=True),
    Param("first_reset", 0, "index n of the first reset's draws (SeedSequence([seed, n])): a resumed "
          "experiment starts at its first trial's draws", 0, 2**31 - 1, read_only=True),
    Param("substeps", 1, "RK4 steps per control period", 1, 1000),
    Param("x1_0_base", 0.7, "x1(0) = x1_0_base + x1_0_spread rand (rad)", -10.0, 10.0),
    Param("x1_0_spread", 0.1, "x1(0) = x1_0_base + x1_0_spread rand (rad)", 0.0, 10.0),
    *VALVE_RANGE,
    Param("lockstep_resend_s", 0.02, "lockstep: re-publish the state after this long without a command (s)",
          1e-3, 10.0),
    Param("clock_every", 10, "lockstep: publish /clock every this many periods (and at every reset); "
          "1 = every period", 1, 100000, read_only=True),
    Param("fault_freeze_sensor", False, "fault injection: publish the last measured state forever"),
    Param("fault_sensor_offset", 0.0, "fault injection: added to the measured angle (rad)", -10.0, 10.0),
    Param("fault_drop_rate", 0.0, "fault injection: fraction of state messages not sent", 0.0, 1.0),
    Param("fault_delay_periods", 0, "fault injection: state messages sent this many periods late", 0, 10000),
    Param("fault_command_drop_rate", 0.0, "fault injection: fraction of valve commands lost on the way in "
          "(ignored on arrival, as if never sent)", 0.0, 1.0),
    Param("command_timeout_s", 0.1, "realtime: no valid valve command for this long after the first one of a "
          "trial -> both valves at the preload voltage u_o until the next valid one (s)", 1e-4, 600.0),
    REALTIME_PRIORITY,
)
LOOP_SETTLE = 20
PLANT_THRESHOLDS = D.LOOP_THRESHOLDS + (
    D.Threshold("command_age_ms", 100.0, 1000.0, "time since the last valid valve command during a trial, ms"),
    D.Threshold("stale_commands_window", 1, 10, "stale-command preload episodes in the window"),
)
FAULT_PARAMS = ("fault_freeze_sensor", "fault_sensor_offset", "fault_drop_rate", "fault_delay_periods",
                "fault_command_drop_rate")
_SIM_KEYS = {f.name for f in fields(PamParameters)} | {f.name for f in fields(Disturbance)} | {
    "substeps", "x1_0_base", "x1_0_spread"}


def _percentile_ms(values_ns, q) -> float:
    return float(np.percentile(np.asarray(values_ns, dtype=float), q) * 1e-6) if len(values_ns) else float("nan")


class PlantNode(Node):
    def __init__(self):
        super().__init__("plant_node")
        self.params = ParameterTable(self, PLANT_PARAMS, on_change=self._on_change, cross_check=self._cross_check)
        p = self.params
        self.lockstep = p["mode"] == "lockstep"
        self.dt = 1.0 / p["rate_hz"]
        self.dt_ns = C.period_ns(self.dt)
        self.sim = self._make_simulator(p["first_reset"])
        self._rebuild = False
        self.u_hold = (self.sim.params.u_o, self.sim.params.u_o)
        self.holding = True             # start pose held (no integration) until the first answer
        self.reset_stamp = None
        self._first_answer = None
        self.state_pub = self.create_publisher(JointState, C.JOINT_STATE, C.LOOP_QOS)
        self.loop_pub = self.create_publisher(String, C.PLANT_LOOP, C.RECORD_QOS)
        self._command_sub = self.create_subscription(JointState, C.VALVE_COMMAND, self._on_command, C.LOOP_QOS)
        self.create_subscription(String, C.TRIAL_STATUS, self._on_status, C.LATCHED_QOS)
        self.create_service(Trigger, C.PLANT_RESET, self._on_reset)
        self._rng = np.random.default_rng([p["seed"], 0xFA17])
        self._delayed = collections.deque()
        self._frozen = None
        self._closing = False
        # safety (docs/safety.md): refused valve commands by kind, stale-command episodes
        self.bad_messages = dict.fromkeys(C.BAD_KINDS, 0)
        self.stale_commands = 0
        self.commands_lost = 0            # fault_command_drop_rate: commands dropped on purpose
        self._stale = False
        self._last_command_t = None      # monotonic time of the last valid command (None: none since the reset)
        self._last_command_stamp = None  # stamp of the last valid command (stamps never go back)
        self._refusal_logged = {}
        # loop figures of the current segment (from a reset): stamp -> [tick_t, answer_t]
        self._segment = {}
        self._trial = None              # status record of the running trial
        self._emitted = set()
        self._overruns = 0
        self.stamp = 0                  # stamp of the state last published
        self._steps = 0
        self._status = None             # the last trial status received
        self.loop_stats = LoopStats(None if self.lockstep else self.dt, clock=time.perf_counter_ns)
        self.diagnostics = D.NodeDiagnostics(self, "joint", self._diagnostics, PLANT_THRESHOLDS)
        if self.lockstep:
            self.clock_pub = self.create_publisher(Clock, C.CLOCK, C.CLOCK_QOS)
            self._last_progress = time.monotonic()
            self.create_timer(p["lockstep_resend_s"], self._resend)
            self._publish()
        else:
            self._origin = self.get_clock().now().nanoseconds
            self._n = -1
            self.create_timer(self.dt, self._tick)
        apply_realtime_priority(self, p["realtime_priority"])
        self.get_logger().info(f"plant up: mode={p['mode']} rate={p['rate_hz']} Hz seed={p['seed']} "
                               f"units={p['units']}")

    # -- parameters -------------------------------------------------------------------------
    def _model(self, values):
        pam = PamParameters.from_dict({f.name: values[f.name] for f in fields(PamParameters)})
        dist = Disturbance(**{f.name: values[f.name] for f in fields(Disturbance)})
        return pam, dist

    def _cross_check(self, values):
        if not values["valve_v_min"] < values["valve_v_max"]:
            raise ValueError(f"valve_v_min={values['valve_v_min']} must be below valve_v_max={values['valve_v_max']}")
        self._model(values)   # PamParameters.validate refuses an inconsistent set

    def _on_change(self, changed):
        if set(changed) & _SIM_KEYS:
            self._rebuild = True     # a new simulator at the next reset, same reset counter

    def _make_simulator(self, resets: int = 0) -> PlantSimulator:
        v = self.params.values
        pam, dist = self._model(v)
        sim = PlantSimulator(pam, dist, dt=self.dt, substeps=v["substeps"], seed=v["seed"],
                             x1_0_base=v["x1_0_base"], x1_0_spread=v["x1_0_spread"])
        sim.resets = resets
        return sim

    # -- the joint --------------------------------------------------------------------------
    def _advance(self, periods: int) -> None:
        """Integrate ``periods`` control periods with the held voltages (ZOH).  A state beyond the
        model's range (3) is first put at the end stop with zero velocity (a rig's hard stop)."""
        if self.holding:
            return
        sim = self.sim
        stop = sim.params.angle_limit()
        for _ in range(periods):
            x1, x2 = sim.x1, sim.x2
            if not (math.isfinite(x1) and math.isfinite(x2)) or abs(x1) > stop:
                sim.set_state(math.copysign(stop, x1) if math.isfinite(x1) else stop, 0.0)
            sim.step(*self.u_hold)

    def _measure(self):
        """What the sensor reports, faults applied: (x1, x2), or None when the message is dropped."""
        v = self.params.values
        meas = (self.sim.x1 + v["fault_sensor_offset"], self.sim.x2)
        if v["fault_freeze_sensor"]:
            if self._frozen is None:
                self._frozen = meas
            meas = self._frozen
        else:
            self._frozen = None
        if v["fault_drop_rate"] > 0.0 and self._rng.random() < v["fault_drop_rate"]:
            return None
        return meas

    def _publish(self, clock: bool = True) -> None:
        if self._closing:
            return
        if self.lockstep and clock:
            C.publish(self, self.clock_pub, Clock(clock=C.to_time(self.stamp)))
        meas = self._measure()
        delay = self.params["fault_delay_periods"]
        if delay:
            self._delayed.append((self.stamp, meas))
            if len(self._delayed) <= delay:
                return
            stamp, meas = self._delayed.popleft()
        else:
            self._delayed.clear()
            stamp = self.stamp
        if meas is not None:
            C.publish(self, self.state_pub, C.joint_state_msg(stamp, meas[0], meas[1]))

    # -- realtime ---------------------------------------------------------------------------
    def _tick(self) -> None:
        self._watch_command()
        now = self.get_clock().now().nanoseconds
        tick_t = time.perf_counter_ns()
        self.loop_stats.tick(tick_t)
        n = C.sample_index(now, self._origin, self.dt_ns)
        if n <= self._n:
            n = self._n + 1
        periods = n - self._n if self._n >= 0 else 1
        if periods > 1:
            self._overruns += periods - 1
        self._n = n
        self._advance(periods)
        self.stamp = self._origin + n * self.dt_ns
        if self.reset_stamp is not None:
            self._segment[self.stamp] = [tick_t, None, now - self.stamp]
        self._publish()
        self._maybe_emit_loop()

    def _next_stamp(self) -> int:
        return self._origin + (self._n + 1) * self.dt_ns

    # -- lockstep ---------------------------------------------------------------------------
    def _resend(self) -> None:
        if time.monotonic() - self._last_progress >= self.params["lockstep_resend_s"]:
            self._publish()

    def _lockstep_advance(self) -> None:
        self._advance(1)
        self.stamp += self.dt_ns
        self._last_progress = time.monotonic()
        self._steps += 1
        self.loop_stats.tick()
        self._publish(clock=self._steps % self.params["clock_every"] == 0)

    # -- commands, resets, status -------------------------------------------------------------
    def _watch_command(self) -> None:
        """The stale-command duty of a valve driver (realtime): once a command has arrived after the
        reset, ``command_timeout_s`` without a valid one puts both valves at the preload voltage u_o
        (u = 0 in (1)); logged once per episode, counted; the next valid command resumes.  In
        lockstep the plant does not integrate without a command (it waits by design)."""
        if self._stale or self._last_command_t is None or self.lockstep:
            return
        timeout = self.params["command_timeout_s"]
        if time.monotonic() - self._last_command_t > timeout:
            u_o = self.sim.params.u_o
            self._stale = True
            if self.u_hold == (u_o, u_o):
                return          # the last command was the preload already (a trial's end): nothing to do
            self.u_hold = (u_o, u_o)
            self.stale_commands += 1
            self.get_logger().warning(f"stale command: no valid valve command for {timeout} s, valves at the "
                                      f"preload voltage {u_o} V (episode {self.stale_commands})")

    def _refuse(self, kind: str, reason: str) -> None:
        """Count a refused valve command by kind; log it (at most once a second per kind)."""
        self.bad_messages[kind] += 1
        now = time.monotonic()
        if now - self._refusal_logged.get(kind, -1e9) >= 1.0:
            self._refusal_logged[kind] = now
            self.get_logger().warning(f"valve command refused [{kind}] ({self.bad_messages[kind]} so far): {reason}")

    def _on_command(self, msg: JointState) -> None:
        drop = self.params.values["fault_command_drop_rate"]
        if drop > 0.0 and self._rng.random() < drop:
            self.commands_lost += 1          # fault injection: this command never arrived
            return
        try:
            stamp, u_l, u_r = C.valve_command_from(msg)
        except C.BadMessage as exc:
            self._refuse(exc.kind, str(exc))
            return
        if self._last_command_stamp is not None and stamp < self._last_command_stamp:
            self._refuse("stamp_backwards", f"valve command stamp {stamp} ns is older than the last one "
                                            f"{self._last_command_stamp} ns")
            return
        self._last_command_stamp = stamp
        self._last_command_t = time.monotonic()
        if self._stale:
            self._stale = False
            self.get_logger().info("valve commands back: stale-command preload ended")
        v = self.params.values
        lo, hi = v["valve_v_min"], v["valve_v_max"]
        self.u_hold = (min(max(u_l, lo), hi), min(max(u_r, lo), hi))
        if self.reset_stamp is not None and stamp >= self.reset_stamp and self.holding:
            self.holding = False
            self._first_answer = stamp        # the trial's sample 0
        if self.lockstep:
            if stamp == self.stamp:
                self._lockstep_advance()
            return
        rec = self._segment.get(stamp)
        if rec is not None and rec[1] is None:
            rec[1] = time.perf_counter_ns()

    def _on_reset(self, request, response):
        if not self.lockstep:
            # the loop figures of the trial that ran, if not out yet (a reset within LOOP_SETTLE periods
            # of its end): before its first answer's stamp is forgotten below
            self._emit_loop(final=True)
        if self._rebuild:
            self.sim = self._make_simulator(self.sim.resets)
            self._rebuild = False
        index = self.sim.resets
        x1_0 = self.sim.reset()
        self.u_hold = (self.sim.params.u_o, self.sim.params.u_o)
        self.holding = True
        self._first_answer = None
        self._last_command_t, self._stale = None, False     # the duty re-arms at the trial's first command
        if self.lockstep:
            self.stamp += self.dt_ns
            self.reset_stamp = self.stamp
            self._last_progress = time.monotonic()
            self._publish()
        else:
            self._segment = {}
            self._overruns = 0
            self.reset_stamp = self._next_stamp()
        response.success = True
        response.message = C.json_msg({"x1_0": float(x1_0), "start_ns": int(self.reset_stamp),
                                       "reset_index": int(index)}).data
        return response

    def _on_status(self, msg: String) -> None:
        try:
            status = C.json_from(msg)
        except ValueError:
            return
        self._status = status
        if status.get("phase") == "running":
            self._trial = status
            if self.lockstep and status.get("start_ns") == self.stamp:
                self._publish()       # the ILC arms on this status: give it sample 0 again now

    def _trial_window(self):
        """(k, start_ns, N) of the running trial when it started at this segment's reset."""
        s = self._trial
        if (s is None or self.reset_stamp is None or s["start_ns"] != self.reset_stamp or s["dt"] <= 0.0
                or self._first_answer is None):
            return None
        return s["k"], self._first_answer, int(round(s["T"] / s["dt"]))

    def _maybe_emit_loop(self) -> None:
        w = self._trial_window()
        # emitted LOOP_SETTLE periods after sample N: a late answer to the last samples still counts (as late)
        if w is not None and w[0] not in self._emitted and self.stamp > w[1] + (w[2] + LOOP_SETTLE) * self.dt_ns:
            self._emit_loop()

    def _emit_loop(self, final: bool = False) -> None:
        """Loop figures of the trial: the samples 0 .. last answered one (<= N)."""
        w = self._trial_window()
        if w is None or w[0] in self._emitted:
            return
        k, start, n_last = w
        stamps = sorted(s for s in self._segment if s >= start)
        idx = [C.sample_index(s, start, self.dt_ns) for s in stamps]
        answered = [i for i, s in zip(idx, stamps) if self._segment[s][1] is not None]
        if not answered:
            return
        last = min(max(answered), n_last)   # a trial that reached its end spans samples 0..N
        on_time, latencies, jitter, periods = 0, [], [], []
        prev_tick = None
        for j, (i, s) in enumerate(zip(idx, stamps)):
            if i > last:
                break
            tick_t, ans_t, late_ns = self._segment[s]
            nxt = self._segment[stamps[j + 1]][0] if j + 1 < len(stamps) else None
            if ans_t is not None:
                latencies.append(ans_t - tick_t)
                if nxt is None or ans_t < nxt:
                    on_time += 1
            jitter.append(abs(late_ns))
            if prev_tick is not None:
                periods.append(abs(tick_t - prev_tick - self.dt_ns))
            prev_tick = tick_t
        samples = last + 1
        record = {"k": int(k), "samples": samples, "on_time": on_time / samples,
                  "latency_p50_ms": _percentile_ms(latencies, 50), "latency_p99_ms": _percentile_ms(latencies, 99),
                  "latency_max_ms": _percentile_ms(latencies, 100), "overruns": int(self._overruns),
                  "missed": samples - on_time, "period_jitter_p99_ms": _percentile_ms(periods, 99),
                  "tick_lateness_p99_ms": _percentile_ms(jitter, 99)}
        self._emitted.add(k)
        if not self._closing:
            C.publish(self, self.loop_pub, C.json_msg(record))

    def _diagnostics(self) -> D.Report:
        """/diagnostics (1 Hz, off the loop): loop rate and jitter, command age, faults, counts."""
        v, st = self.params.values, self._status or {}
        in_trial = st.get("phase") == "running" and not self.holding
        age = ((time.monotonic() - self._last_command_t) * 1e3
               if in_trial and not self.lockstep and self._last_command_t is not None else None)
        faults = [f"{n}={v[n]}" for n in FAULT_PARAMS if v[n] != self.params.specs[n].default]
        values = {"mode": v["mode"], "phase": st.get("phase", "idle"), "k": st.get("k"), "resets": self.sim.resets,
                  "holding_start_pose": self.holding, "command_age_ms": age, "faults": ",".join(faults) or "none",
                  # matched valve-command publishers (the ILC node): 0 = no controller is heard
                  "valve_command_publishers": self._command_sub.get_publisher_count(),
                  **D.loop_values(self.loop_stats.window(), None if self.lockstep else v["rate_hz"])}
        refused, counters = D.refused_counts(self.bad_messages)
        values.update(refused)
        counters["stale_commands"] = self.stale_commands
        counters["commands_lost_injected"] = self.commands_lost
        problems = [(D.WARN, "fault injection active: " + ", ".join(faults))] if faults else []
        return D.Report(values, counters, problems)

    def shutdown(self) -> None:
        """On every exit (SIGINT, SIGTERM, error): both valves to the preload voltage, as a valve
        driver must (docs/hardware-contract.md); logged so that the stop is visible."""
        self._closing = True
        u_o = self.sim.params.u_o
        self.u_hold = (u_o, u_o)
        self.get_logger().info(f"stopping: valves at the preload voltage {u_o} V")


def main(args=None):
    return run_node(PlantNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
