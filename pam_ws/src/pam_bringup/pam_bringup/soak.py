"""pam_soak: a long run of the three-process stack, figures printed (a script, not a CI test).

    pam_soak [--lockstep-trials 200] [--realtime-trials 30] [--T 2.0] [--seed 0] [--fault-rate 0.5]
             [--tolerance 0] [--rt-priority P] [--out DIR]

1. ``--lockstep-trials`` lockstep trials in a row (the ILC node advancing them): the resident
   memory (VmRSS) of every node process after the first trial and at the end, and the wall
   time per trial over the first and the last tenth (drift in loop timing).
2. ``--realtime-trials`` realtime trials with a fault injected at random into a fraction
   ``--fault-rate`` of them, mid-trial: a stale sensor (the plant drops every state for 1 s),
   dropped states (30 % for the rest of the trial), dropped valve commands (30 % lost on the way
   into the plant for the rest of the trial), a restart of the ILC node (SIGINT, then a new
   process on the same weights) or of the plant node (SIGINT, a new process).  Printed: the count per outcome and per fault, and the
   plant's loop figure per trial (share of commands before its next tick), fault-free trials
   and all.

After each phase, the weights on disk are checked against an offline replay
(:mod:`pam_core.ilc.replay`): a fresh controller (the same core class, no ROS) is fed exactly the
samples the ILC node recorded (its trace: the measured x1, x2 of every sample it computed, the
reference of the trial; its summary: k, x1(0), the status) of the trials that taught, in order;
aborted and interrupted trials are not fed.  Printed: the largest absolute difference per learned
profile between the newest stored file and the replay, and over every stored file (each against
the replay up to its trial).

The run fails (exit status 1) when a difference exceeds ``--tolerance`` (default 0: bit for bit),
when a trial ended neither completed nor aborted with a reason, when a trial that taught has no
trace or no weights file, when a weights file is unreadable, or when the weights files are not
exactly those of the trials whose summaries reported one.  The machine is shared (2 cores): timing figures are
rough, read the ratios.
"""
from __future__ import annotations

import argparse
import os
import random
import re
import sys
import tempfile
import time

from pam_bringup.experiment import Driver, interrupt_on_signals, node_parameters, write_params_file
from pam_bringup.processes import NodeProcess, ros_args, stop_all
from pam_core import results_folder
from pam_ros.isolation import adopt, claim_domain, isolated_env

FAULTS = ("stale_sensor", "dropped_states", "dropped_commands", "ilc_restart", "plant_restart")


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
        results = self.driver.set_parameters("/plant_node", {k: float(v) for k, v in values.items()}, self.alive())
        failed = [r.reason for r in results if not r.successful]
        if failed:
            raise RuntimeError(f"plant_node refused {sorted(values)}: {failed}")

    def close(self) -> None:
        self.driver.close()
        stop_all(self.alive())


def fresh_weights_dir(params: dict) -> str:
    """The phase's weights directory, refused when it already holds weights (the replay starts
    from zero, and the realtime phase's restarted ILC node resumes from whatever is there)."""
    wdir = params["ilc_node"]["weights_dir"]
    if os.path.isdir(wdir) and any(".weights.npz" in e for e in os.listdir(wdir)):
        raise RuntimeError(f"{wdir} already holds weights files: give pam_soak a new --out")
    return wdir


def _fmt(x: float) -> str:
    return "0" if x == 0.0 else f"{x:.3g}"


def check_weights(cfg, wdir: str, summaries: dict, traces: dict, tolerance: float) -> list[str]:
    """Every weights file in ``wdir`` against the replay of the trials that taught (printed);
    returns the problems found (none: the weights are those of the completed trials alone)."""
    from pam_core.ilc.controllers import make_controller
    from pam_core.ilc.replay import ReplayError, memory_difference, recorded_trial, replay
    from pam_core.ilc.trial import learns_from
    from pam_core.ilc.weights_store import FILE_RE, WeightsError, WeightStore, expected_shapes

    spec, name = cfg.spec, cfg.controller
    fresh = make_controller(name, cfg.controller_params, spec)
    problems = []
    taught = [k for k in sorted(summaries) if learns_from(fresh, summaries[k]["status"])]
    untraced = [k for k in taught if k not in traces]
    if untraced:
        problems.append(f"no trace received for trials {untraced} that taught: they cannot be replayed")
    trials = [recorded_trial(summaries[k], traces[k], spec) for k in sorted(summaries) if k in traces]
    store = WeightStore(wdir)                         # the nodes are stopped: stale temporaries go
    paths = store.list()
    newest = None
    try:
        newest = store.load_latest(controller=name, params=fresh.learning_params(), shapes=expected_shapes(fresh))
    except WeightsError as exc:
        problems.append(f"newest weights file refused: {exc}")
    stored = [int(FILE_RE.match(os.path.basename(p)).group(1)) for p in paths]
    worst, worst_newest, files = {}, {}, 0
    memory, pending = fresh.memory(), list(zip(stored, paths))

    def compare_up_to(k_max: float) -> None:
        """The files of the trials before ``k_max`` against ``memory`` (the replay so far)."""
        nonlocal files
        while pending and pending[0][0] < k_max:
            _, path = pending.pop(0)
            try:
                rec = store.load(path)                # zip, header and sha256 verified
            except WeightsError as exc:
                problems.append(str(exc))
                continue
            files += 1
            diff = memory_difference(rec.memory, memory)
            for n, d in diff.items():
                worst[n] = max(worst.get(n, 0.0), d)
                if newest is not None and rec.path == newest.path:
                    worst_newest[n] = d
    try:
        for k, _, after in replay(name, cfg.controller_params, spec, trials):
            compare_up_to(k)                          # files of trials before k: the memory before it
            memory = after
        compare_up_to(float("inf"))
    except ReplayError as exc:
        problems.append(f"replay: {exc}")
    over = {n: d for n, d in worst.items() if not d <= tolerance}
    if over:
        problems.append("stored weights differ from the replay: " + ", ".join(f"{n} {_fmt(d)}" for n, d in over.items()))
    print(f"[soak]   weights: {len(paths)} files, {files} read with checksums ok; replay of the "
          f"{len(taught) - len(untraced)} trials that taught ({len(summaries) - len(taught)} trials that did not "
          f"were not fed)")
    if newest is not None:
        print(f"[soak]   max |stored - replay| per profile, newest file {os.path.basename(newest.path)}: "
              + ", ".join(f"{n} {_fmt(d)}" for n, d in worst_newest.items()))
    print(f"[soak]   max |stored - replay| per profile, over all {files} files: "
          + ", ".join(f"{n} {_fmt(d)}" for n, d in worst.items())
          + f"  (tolerance {_fmt(tolerance)}: {'DIFFERENT' if over else 'equal'})")
    reported = sorted(k for k, s in summaries.items() if s.get("weights"))
    print(f"[soak]   weights files for trials {_ranges(stored)}; summaries reporting a stored file "
          f"{_ranges(reported)}: {'the same' if stored == reported else 'DIFFERENT'}")
    if stored != reported:
        problems.append(f"weights files for trials {stored}, summaries reporting one {reported}")
    lost = [k for k in taught if k not in stored]
    if lost:
        problems.append(f"trials {lost} taught, but their weights are not on disk")
    return problems


def _ranges(ks) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2, 5, 7-8'."""
    out, ks = [], list(ks)
    i = 0
    while i < len(ks):
        j = i
        while j + 1 < len(ks) and ks[j + 1] == ks[j] + 1:
            j += 1
        out.append(str(ks[i]) if i == j else f"{ks[i]}-{ks[j]}")
        i = j + 1
    return "[" + ", ".join(out) + "]"


def _label(reason: str) -> str:
    """A reason without its particulars (numbers, details after ':' or '('), to count outcomes by."""
    return re.sub(r"-?\d+(\.\d+)?", "N", reason.split(":")[0].split("(")[0].strip())


def outcome(k: int, d: Driver) -> tuple[bool, str]:
    """(ended as it must, how): completed (the ILC node's summary says ok), or aborted with a reason
    (its summary, or the reference node's status when the trial never reached the ILC node)."""
    s = d.summaries.get(k)
    if s is not None:
        if s["status"] == "ok":
            return True, "ok"
        if s.get("reason"):
            return True, f"{s['status']}: {_label(s['reason'])}"
        return False, f"{s['status']} without a reason"
    aborted = [st for st in d.statuses if st["k"] == k and st["phase"] == "aborted"]
    if aborted and aborted[-1].get("reason"):
        return True, "aborted (reference node): " + _label(aborted[-1]["reason"])
    return False, "OPEN: neither completed nor aborted"


def lockstep_phase(cfg, trials: int, out: str, env: dict, tolerance: float) -> list[str]:
    params = node_parameters(cfg, "lockstep", 1.0 / cfg.spec.dt, out, first_trial=0, fresh=True)
    params["ilc_node"]["last_trial"] = trials - 1
    wdir = fresh_weights_dir(params)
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
        d.spin_until(lambda: all(k in d.traces for k in d.summaries), 10.0, stack.alive())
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
    problems = [f"lockstep trial {k}: {how}" for k in range(trials) for good, how in [outcome(k, d)] if not good]
    return problems + [f"lockstep: {p}" for p in check_weights(cfg, wdir, d.summaries, d.traces, tolerance)]


def realtime_phase(cfg, trials: int, out: str, env: dict, fault_rate: float, rng: random.Random,
                   tolerance: float, priority: int = 0) -> list[str]:
    params = node_parameters(cfg, "realtime", 1.0 / cfg.spec.dt, out, first_trial=0, fresh=False,
                             priority=priority)
    params["ilc_node"].update(auto_advance=False, sensor_timeout_s=0.5)
    wdir = fresh_weights_dir(params)
    stack = Stack(out, params, False, env)
    d = stack.driver
    injected = {}
    outcomes = {}
    problems = []
    try:
        for n in range(trials):
            k = d.request_trial(timeout=30.0)["k"]
            fault = rng.choice(FAULTS) if rng.random() < fault_rate else None
            injected[k] = fault
            if fault is not None:
                d.spin_until(lambda: False, rng.uniform(0.2, 0.8) * cfg.spec.T, stack.alive())   # mid-trial
                if fault == "stale_sensor":
                    stack.set_plant(**{"fault.drop_states": 1.0})
                    d.spin_until(lambda: False, 1.0, stack.alive())
                    stack.set_plant(**{"fault.drop_states": 0.0})
                elif fault == "dropped_states":
                    stack.set_plant(**{"fault.drop_states": 0.3})
                elif fault == "dropped_commands":
                    stack.set_plant(**{"fault.drop_commands": 0.3})
                else:                      # ilc_restart, plant_restart: SIGINT, then a new process
                    exe, pkg, banner = {"ilc_restart": ("ilc_node", "pam_ilc", "ilc up"),
                                        "plant_restart": ("plant_node", "pam_plant", "plant up")}[fault]
                    stack.procs[exe].stop()
                    stack.start(pkg, exe)
                    d.spin_until(lambda: banner in stack.procs[exe].log_text(), 30.0, stack.alive())
                    d.wait_for_graph(60.0, stack.alive())
                    d.wait_for_peers(30.0, stack.alive())     # the next trial must not start deaf
            d.spin_until(lambda k=k: outcome(k, d)[0], cfg.spec.T * 3 + 10, stack.alive())
            d.spin_until(lambda k=k: k in d.summaries, 1.0, stack.alive())   # its own word, when it sent one
            if fault == "dropped_states":
                stack.set_plant(**{"fault.drop_states": 0.0})
            elif fault == "dropped_commands":
                stack.set_plant(**{"fault.drop_commands": 0.0})
            good, how = outcome(k, d)
            if how == "ok":       # its loop figures follow LOOP_SETTLE periods after its last sample
                d.spin_until(lambda k=k: k in d.loops, 1.0, stack.alive())
            if not good:
                problems.append(f"realtime trial {k} (fault {fault}): {how}")
            outcomes.setdefault(str(fault), {}).setdefault(how, 0)
            outcomes[str(fault)][how] += 1
        last = max(injected)
        d.spin_until(lambda: last in d.loops and all(k in d.traces for k in d.summaries), 5.0, stack.alive())
    finally:
        stack.close()
    print(f"[soak] realtime: {trials} trials of T={cfg.spec.T} s, faults injected into "
          f"{sum(f is not None for f in injected.values())}")
    for fault, counts in sorted(outcomes.items()):
        print(f"[soak]   fault {fault:15s} " + ", ".join(f"{o}: {c}" for o, c in sorted(counts.items())))
    on_time = {k: d.loops[k]["on_time"] for k in injected if k in d.loops}
    for label, ks in (("fault-free trials", [k for k in on_time if injected[k] is None]), ("all trials", list(on_time))):
        if ks:
            v = [on_time[k] * 100.0 for k in ks]
            print(f"[soak]   loop on time (command before the plant's next tick), {label}: mean {sum(v) / len(v):.3f} %, "
                  f"worst {min(v):.3f} % ({len(v)} trials)")
    if not on_time:
        print("[soak]   loop on time: not reported by the plant")
    return problems + [f"realtime: {p}" for p in check_weights(cfg, wdir, d.summaries, d.traces, tolerance)]


def main(argv=None) -> int:
    from pam_core.ilc.controllers import TrialSpec
    from pam_offline.config import load_config

    ap = argparse.ArgumentParser(prog="pam_soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--lockstep-trials", type=int, default=200)
    ap.add_argument("--realtime-trials", type=int, default=30)
    ap.add_argument("--T", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fault-rate", type=float, default=0.5)
    ap.add_argument("--tolerance", type=float, default=0.0,
                    help="largest |stored - replayed| weight accepted (default 0: bit for bit)")
    ap.add_argument("--rt-priority", type=int, default=0, metavar="P",
                    help="realtime phase: SCHED_FIFO priority 1-98 for the plant and ILC nodes, as the main job "
                         "(0: normal scheduling)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    code = results_folder.start(args.out, "pam_soak") if args.out else None
    if code is not None:            # before the runs: never into another tool's results folder
        return code
    cfg = load_config(None, trials=max(args.lockstep_trials, args.realtime_trials), seed=args.seed)
    cfg.spec = TrialSpec(T=args.T, dt=cfg.spec.dt, t_delta=min(cfg.spec.t_delta, args.T / 2), b_eps=cfg.spec.b_eps)
    out = args.out or tempfile.mkdtemp(prefix="pam_soak_")
    claim = claim_domain()
    env = isolated_env(claim.domain_id, dict(os.environ))
    adopt(env)
    interrupt_on_signals()
    print(f"[soak] out {out}, ROS domain {claim.domain_id}, load average {os.getloadavg()[0]:.1f}", flush=True)
    problems = []
    t0 = time.monotonic()
    try:
        if args.lockstep_trials:
            problems += lockstep_phase(cfg, args.lockstep_trials, os.path.join(out, "lockstep"), env, args.tolerance)
            sys.stdout.flush()
        if args.realtime_trials:
            problems += realtime_phase(cfg, args.realtime_trials, os.path.join(out, "realtime"), env, args.fault_rate,
                                       random.Random(args.seed), args.tolerance, args.rt_priority)
    except KeyboardInterrupt:
        print("pam_soak: interrupted; every node stopped", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"pam_soak: {exc}", file=sys.stderr)
        return 1
    finally:
        claim.release()
    print(f"[soak] load average at the end {os.getloadavg()[0]:.1f}; {time.monotonic() - t0:.0f} s")
    if problems:
        print("[soak] FAILED:\n" + "\n".join(f"[soak]   {p}" for p in problems), flush=True)
        return 1
    print("[soak] passed: every trial completed or aborted with a reason; the weights are those of the "
          "completed trials alone", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
