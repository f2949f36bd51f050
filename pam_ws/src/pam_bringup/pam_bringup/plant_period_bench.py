"""pam_plant_period_bench: the plant node's Python per realtime period, without ROS (prints figures).

    pam_plant_period_bench [--arm ARM.yaml] [--engine compiled] [--periods 20000] [--repeat 5]
                           [--profile N]

The plant side exactly as plant_node builds it (pam_plant.params' table with its defaults, the
backend ``sim`` and its engine, the fault injector, pam_hardware.plant_side.PlantSide; with
``--arm`` the joints of an experiment YAML with a ``joints:`` list, as pam_offline.arm_config
gives the node's parameters), then, after a reset and a running trial status, ``--periods``
periods of what plant_node's timer and command callback do on them: PlantSide.tick on the stamp
grid, the state message filled (pam_contract's serialized bytes), the loop figures asked for, the
valve command's bytes decoded (ArmContract.command_from_cdr, or the one joint's
valve_command_from_cdr) and PlantSide.command.  The commands' bytes are built before the clock
starts (the controller's part).  Figures: thread CPU per period in microseconds, the best of
``--repeat`` runs (median beside it); ``--profile N`` prints cProfile's top N functions of one more run.
Without ``--arm``: one joint, the node's own parameters.  The host is shared: rough figures.
"""
from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import sys
import time

import numpy as np

from pam_contract import contract
from pam_core import sections
from pam_hardware import arm_side
from pam_hardware.backends import backend_class, backend_values, with_backend
from pam_hardware.faults import FaultInjector, Faults, fault_values
from pam_hardware.plant_side import PlantConfig, PlantSide
from pam_plant.params import COMMON_PARAMS

ORIGIN_NS = 1_700_000_000 * 10 ** 9     # the stamp grid's origin: the same bytes every run


class PeriodLoop:
    """The plant side of plant_node over ``backend`` ``sim`` (realtime), the stamp grid's wall clock
    driven by the loop, and the bytes of ``periods`` valve commands answering its states."""

    def __init__(self, arm_yaml: str | None, engine: str, periods: int, seed: int = 0):
        cls = backend_class("sim")
        values = {"joints": ""}
        if arm_yaml:
            from pam_offline.arm_config import load_arm_config

            values = load_arm_config(arm_yaml).plant_parameter_values()
        names = arm_side.joint_names(values.pop("joints"))
        table = with_backend(COMMON_PARAMS, cls) + (arm_side.arm_params(names) if names else ())
        values = {**sections.defaults(table), **values, "engine": engine, "mode": "realtime", "seed": seed}
        dt = 1.0 / values["rate_hz"]
        own = backend_values(COMMON_PARAMS, cls, values)
        config = PlantConfig.from_values(values)
        if names:
            joints, coupling, config.joints = arm_side.arm_of(names, values)
            device = cls.for_arm(joints, coupling, own, dt, seed, values["first_reset"])
            self.arm = contract.ArmContract(names)
            self.state_msg, self.decode, cmd = self.arm.state_cdr(), self.arm.command_from_cdr, self.arm.command_cdr()
        else:
            device = cls.from_parameters(own, dt, seed, values["first_reset"])
            self.state_msg, self.decode = contract.PeriodCdr.joint_state(), contract.valve_command_from_cdr
            cmd = contract.PeriodCdr.valve_command()
        self.faults = FaultInjector(device, Faults(**fault_values(values)), seed=seed)
        self.ticks, self._dt_ns = 0, contract.period_ns(dt)
        self.side = side = PlantSide(self.faults, config, self._wall, bad_kinds=contract.BAD_KINDS)
        self.faults.open()
        answer, _ = side.reset()
        side.trial_status({"phase": "running", "trial_id": side.trial_id, "start_ns": side.start_ns, "k": 0,
                           "T": (periods + 10) * dt, "dt": dt})
        cmd.trial(side.trial_id)
        u_o = np.asarray(answer["u_o"] if names else [answer["u_o"]])
        swing = 1.5 * np.sin(np.arange(periods) * 2e-3)[:, None]
        start, dt_ns = side.start_ns, side.dt_ns
        self.commands = [cmd.fill(start + i * dt_ns, *((u_o + s).tolist(), (u_o - s).tolist()) if names
                                  else (u_o[0] + s[0], u_o[0] - s[0])) for i, s in enumerate(swing)]
        self.ticks = (start - side.origin) // dt_ns       # the first tick: the trial's sample 0
        self.sent = []

    def _wall(self) -> int:
        return ORIGIN_NS + self.ticks * self._dt_ns

    def run(self, keep: bool = False) -> float:
        """Every period of the commands once (plant_node's _tick then _on_command); thread CPU in s."""
        side, fill, decode, loop_figures = self.side, self.state_msg.fill, self.decode, self.side.loop_figures
        origin, dt_ns, n0 = side.origin, side.dt_ns, self.ticks
        sent = self.sent if keep else None
        t0 = time.thread_time()
        for i, data in enumerate(self.commands):
            state = side.tick(origin + (n0 + i) * dt_ns)
            if state is not None:
                out = fill(*state)
                if sent is not None:
                    sent.append(out)
            loop_figures()
            stamp, u_l, u_r, trial = decode(data)
            side.command(stamp, u_l, u_r, trial)
        return time.thread_time() - t0


def period_us(arm_yaml, engine: str, periods: int, repeat: int) -> list[float]:
    """Thread CPU per period (us) of ``repeat`` fresh runs (each its own build, after a warm-up run)."""
    out = []
    for r in range(repeat + 1):
        cpu = PeriodLoop(arm_yaml, engine, periods).run()
        if r:
            out.append(cpu / periods * 1e6)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_plant_period_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--arm", default=None, help="experiment YAML with a joints: list (default: one joint)")
    ap.add_argument("--engine", default="compiled", choices=sections.ENGINES)
    ap.add_argument("--periods", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="cProfile's top N functions of one run")
    args = ap.parse_args(argv)
    what = f"arm {args.arm}" if args.arm else "one joint"
    us = period_us(args.arm, args.engine, args.periods, args.repeat)
    print(f"plant period ({what}, engine={args.engine}, {args.periods} periods): best {min(us):.2f} us, "
          f"median {statistics.median(us):.2f} us of thread CPU per period ({args.repeat} runs; shared host: rough)")
    if args.profile:
        loop = PeriodLoop(args.arm, args.engine, args.periods)
        prof = cProfile.Profile()
        prof.runcall(loop.run)
        pstats.Stats(prof, stream=sys.stdout).sort_stats("tottime").print_stats(args.profile)
    return 0


if __name__ == "__main__":
    sys.exit(main())
