"""plant_node's parameter table (beside the chosen backend's own, pam_hardware.backends) and its
/diagnostics thresholds: what plant_node declares, importable without starting it."""
from __future__ import annotations

from pam_core import sections
from pam_core.params import ParamSpec
from pam_hardware.arm_side import JOINTS
from pam_hardware.backends import BACKEND_KINDS
from pam_hardware.faults import FAULT_PARAMS
from pam_ros import diagnostics
from pam_ros.params import REALTIME_PRIORITY

BACKEND = ParamSpec("backend", "sim", f"device backend (entry points pam_ws.backends): {', '.join(BACKEND_KINDS)}",
                    choices=BACKEND_KINDS, read_only=True)
# the plant-side parameters of every backend; the backend's own table is declared beside them
COMMON_PARAMS = FAULT_PARAMS + (
    BACKEND,
    ParamSpec("mode", "realtime", "time mode: realtime (wall-clock timer) or lockstep (/clock from here; a "
              "backend with the lockstep capability)", choices=("realtime", "lockstep"), read_only=True),
    *sections.read_only(sections.pick(sections.TRIAL, "rate_hz")),
    ParamSpec("seed", 0, "seed of the backend's draws (the sim: x1(0) and the disturbance, reset n uses "
              "SeedSequence([seed, n])) and of the fault injector's", 0, 2**31 - 1, read_only=True),
    ParamSpec("first_reset", 0, "index n of the first reset (its reset_index; the sim draws SeedSequence([seed, "
              "n])): a resumed experiment starts at its first trial's draws", 0, 2**31 - 1, read_only=True),
    *sections.pick(sections.PLANT, "u_o"),
    *sections.pick(sections.SIMULATION, "start_pose_rad"),
    ParamSpec("reset_timeout_s", 5.0, "pam/plant/reset fails when the device is not at the start pose within "
              "this (s)", 0.01, 600.0),
    ParamSpec("start_hold_s", 0.05, "realtime: a reset's start_ns (the trial's sample 0) is the first period at "
              "least this long after the device is home; until then the pose is held and its states go out "
              "stamped before start_ns, while the trial's status and reference reach the controller and it "
              "arms; 0 = the next period (s)", 0.0, 10.0),
    *sections.pick(sections.VALVES, "valve_v_min", "valve_v_max"),
    ParamSpec("lockstep_resend_s", 0.02, "lockstep: re-publish the state after this long without a command (s)",
              1e-3, 10.0),
    ParamSpec("clock_every", 10, "lockstep: publish /clock every this many periods (and at every reset); "
              "1 = every period", 1, 100000, read_only=True),
    ParamSpec("command_timeout_s", 0.1, "realtime: no valid valve command for this long after the first one of "
              "a trial -> both valves at the preload voltage u_o until the next valid one (s)", 1e-4, 600.0),
    ParamSpec("miss_burst_warn", 10, "realtime: a trial whose valves ran this many periods in a row on the "
              "previous command (missed deadlines) is reported with a warning (loop record, log, /diagnostics); "
              "0 = never", 0, 10**6),
    REALTIME_PRIORITY,
    JOINTS,
)
PLANT_THRESHOLDS = diagnostics.LOOP_THRESHOLDS + (
    diagnostics.Threshold("command_age_ms", 100.0, 1000.0, "time since the last valid valve command in a trial, ms"),
    diagnostics.Threshold("stale_commands_window", 1, 10, "stale-command preload episodes in the window"),
    diagnostics.Threshold("device_errors_window", 1, 10, "device errors (read, write, preload, home) in the window"),
)
