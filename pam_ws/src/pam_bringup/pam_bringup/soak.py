"""pam_soak: a long run of the three-process stack, figures printed (a script, not a CI test).

    pam_soak [--lockstep-trials 200] [--realtime-trials 30] [--T 2.0] [--seed 0] [--fault-rate 0.5]
             [--out DIR]

1. ``--lockstep-trials`` lockstep trials in a row (the ILC node advancing them): the resident
   memory (VmRSS) of every node process after the first trial and at the end, and the wall
   time per trial over the first and the last tenth (drift in loop timing).
2. ``--realtime-trials`` realtime trials with a fault injected at random into a fraction
   ``--fault-rate`` of them, mid-trial: a stale sensor (the plant drops every state for 1 s),
   dropped states (30 % for the rest of the trial), or a restart of the ILC node (SIGINT, then a
   new process on the same weights).  Every trial must end completed or aborted with a reason;
   printed: the count per outcome and per fault, and whether the newest weights file is that of
   the last trial that ended here (nothing lost, nothing learned from an interrupted trial).
The machine is shared (2 cores): figures are rough, read the ratios.
"""
from __future__ import annotations

import argparse
import os
import random
import sys
import tempfile
import time

from pam_bringup.experiment import Driver, interrupt_on_signals, node_parameters, write_params_file
from pam_bringup.processes import NodeProcess, ros_args, stop_all
from pam_common.isolation import claim_domain, isolated_env

FAULTS = ("stale_sensor", "dropped_states", "ilc_restart")


def rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


class Stack:
    """The three node processes of one soak phase, and a driver watching them."""

    def __init__(self, out: str, params: dict, sim_time: bool, env: dict):
        os.makedirs(out, exist_ok=True)
        self.path = write_params_file(os.path.join(out, "params.yaml"), params, sim_time)
        self.env, self.logs, self.runs = env, os.path.join(out, "logs"), 0
        os.makedirs(self.logs, exist_ok=True)
        self.procs = {}
        for pkg, exe in (("pam_plant", "plant_node"), ("pam_reference", "reference_node"), ("pam_ilc", "ilc_node")):
            self.start(pkg, exe)
        self.driver = Driver("pam_soak")
        self.driver.wait_for_graph(60.0, self.alive())

    def start(self, pkg: str, exe: str) -> NodeProcess:
        self.runs += 1
        p = NodeProcess(pkg, exe, ros_args(self.path), env=self.env,
                        log_path=os.path.join(self.logs, f"{exe}_{self.runs}.log"))
        self.procs[exe] = p
        return p

    def alive(self):
        return list(self.procs.values())

    def set_plant(self, **values) -> None:
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        if not hasattr(self, "_set"):
            self._set = self.driver.node.create_client(SetParameters, "/plant_node/set_parameters")
            self.driver.spin_until(self._set.service_is_ready, 20.0, self.alive())
        params = [Parameter(name=k, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(v)))
                  for k, v in values.items()]
        fut = self._set.call_async(SetParameters.Request(parameters=params))
        self.driver.spin_until(fut.done, 10.0, self.alive())

    def close(self) -> None:
        self.driver.close()
        stop_all(self.alive())


def lockstep_phase(cfg, trials: int, out: str, env: dict) -> None:
    params = node_parameters(cfg, "lockstep", 1.0 / cfg.spec.dt, out, first_trial=0, fresh=True)
    params["ilc_node"]["last_trial"] = trials - 1
    stack = Stack(out, params, True, env)
    d = stack.driver
    try:
        d.request_trial()
        ends = []
        rss0 = None
        for k in range(trials):
            if not d.spin_until(lambda k=k: k in d.summaries, cfg.spec.T * 20 + 30, stack.alive()):
                raise RuntimeError(f"lockstep trial {k}: no summary")
            ends.append(time.monotonic())
            if k == 0:
                rss0 = {n: rss_mb(p.pid) for n, p in stack.procs.items()}
        rss1 = {n: rss_mb(p.pid) for n, p in stack.procs.items()}
    finally:
        stack.close()
    per = [b - a for a, b in zip(ends, ends[1:])]
    tenth = max(1, len(per) // 10)
    ok = sum(s["status"] == "ok" for s in d.summaries.values())
    print(f"[soak] lockstep: {trials} trials of T={cfg.spec.T} s, {ok} ok; wall per trial first {tenth}: "
          f"{sum(per[:tenth]) / tenth:.3f} s, last {tenth}: {sum(per[-tenth:]) / tenth:.3f} s")
    for n in rss0:
        print(f"[soak]   RSS {n:15s} after trial 0 {rss0[n]:7.1f} MB, at the end {rss1[n]:7.1f} MB "
              f"({rss1[n] - rss0[n]:+.1f} MB)")


def realtime_phase(cfg, trials: int, out: str, env: dict, fault_rate: float, rng: random.Random) -> None:
    params = node_parameters(cfg, "realtime", 1.0 / cfg.spec.dt, out, first_trial=0, fresh=False)
    params["ilc_node"].update(auto_advance=False, sensor_timeout_s=0.5)
    stack = Stack(out, params, False, env)
    d = stack.driver
    injected = {}
    outcomes = {}
    try:
        for n in range(trials):
            k = d.request_trial(timeout=30.0)["k"]
            fault = rng.choice(FAULTS) if rng.random() < fault_rate else None
            injected[k] = fault
            if fault is not None:
                d.spin_until(lambda: False, rng.uniform(0.2, 0.8) * cfg.spec.T, stack.alive())   # mid-trial
                if fault == "stale_sensor":
                    stack.set_plant(fault_drop_rate=1.0)
                    d.spin_until(lambda: False, 1.0, stack.alive())
                    stack.set_plant(fault_drop_rate=0.0)
                elif fault == "dropped_states":
                    stack.set_plant(fault_drop_rate=0.3)
                else:
                    stack.procs["ilc_node"].stop()
                    stack.start("pam_ilc", "ilc_node")
                    d.spin_until(lambda: "ilc up" in stack.procs["ilc_node"].log_text(), 30.0, stack.alive())
                    d.wait_for_graph(60.0, stack.alive())
            ended = d.spin_until(lambda k=k: k in d.summaries or any(
                s["k"] == k and s["phase"] == "aborted" for s in d.statuses), cfg.spec.T * 3 + 10, stack.alive())
            if fault == "dropped_states":
                stack.set_plant(fault_drop_rate=0.0)
            if not ended:
                # an ILC restarted mid-trial does not answer that trial; the next reset supersedes it
                outcome = "open (superseded by the next reset)"
            elif k in d.summaries:
                s = d.summaries[k]
                outcome = s["status"] + (f": {s['reason'].split(':')[0]}" if s["reason"] else "")
            else:
                outcome = "aborted: " + [s for s in d.statuses if s["k"] == k and s["phase"] == "aborted"][-1]["reason"]
            outcomes.setdefault(str(fault), {}).setdefault(outcome, 0)
            outcomes[str(fault)][outcome] += 1
        wdir = params["ilc_node"]["weights_dir"]
        files = sorted(f for f in os.listdir(wdir) if f.endswith(".weights.npz"))
        stored = sorted(int(f.split("_")[1].split(".")[0]) for f in files)
        ended_here = sorted(k for k, s in d.summaries.items() if s.get("weights"))
    finally:
        stack.close()
    print(f"[soak] realtime: {trials} trials of T={cfg.spec.T} s, faults injected into "
          f"{sum(f is not None for f in injected.values())}")
    for fault, counts in sorted(outcomes.items()):
        print(f"[soak]   fault {fault:15s} " + ", ".join(f"{o}: {c}" for o, c in sorted(counts.items())))
    print(f"[soak]   weights files for trials {stored}; summaries reporting a stored file {ended_here}: "
          f"{'the same' if stored == ended_here else 'DIFFERENT'}")


def main(argv=None) -> int:
    from pam_ilc.controllers import TrialSpec
    from pam_offline.config import load_config

    ap = argparse.ArgumentParser(prog="pam_soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--lockstep-trials", type=int, default=200)
    ap.add_argument("--realtime-trials", type=int, default=30)
    ap.add_argument("--T", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fault-rate", type=float, default=0.5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cfg = load_config(None, trials=max(args.lockstep_trials, args.realtime_trials), seed=args.seed)
    cfg.spec = TrialSpec(T=args.T, dt=cfg.spec.dt, t_delta=min(cfg.spec.t_delta, args.T / 2), b_eps=cfg.spec.b_eps)
    out = args.out or tempfile.mkdtemp(prefix="pam_soak_")
    claim = claim_domain()
    env = isolated_env(claim.domain_id, dict(os.environ))
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    interrupt_on_signals()
    print(f"[soak] out {out}, ROS domain {claim.domain_id}, load average {os.getloadavg()[0]:.1f}", flush=True)
    try:
        if args.lockstep_trials:
            lockstep_phase(cfg, args.lockstep_trials, os.path.join(out, "lockstep"), env)
        if args.realtime_trials:
            realtime_phase(cfg, args.realtime_trials, os.path.join(out, "realtime"), env, args.fault_rate,
                           random.Random(args.seed))
    except KeyboardInterrupt:
        print("pam_soak: interrupted; every node stopped", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"pam_soak: {exc}", file=sys.stderr)
        return 1
    finally:
        claim.release()
    print(f"[soak] load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
