"""pam_loop_bench: the loop figures of the three-process stack beside the floor of this host.

    pam_loop_bench [--trials 30] [--T 7] [--controller barrier] [--rt-priority 50]
                   [--placements one-core,split,spread] [--no-record | --record-loop-topics] [--floor-s 30]
                   [--no-message-floor]
                   [--compare-trials 29,39] [--lockstep-trials 3] [--rates 2000] [--sweep-trials 3] [--sweep-T 7]
                   [--cpu-hogs N] [--cpu-latency-us US] [--out DIR] [--log docs/results-log.md | -]
                   [--engine-target ARM.yaml [--baseline-tree DIR] [--rounds N]]

Absolute loop figures are figures of the host (hosts of one machine kind differ up to about 2x), so
every phase measures the floor (pam_bringup.floor: two bare rclpy processes, a timer publishing
the plant's JointState and a node answering it with the ILC's command, same executor, QoS,
priority, placement and message path as the stack (serialized, pam_contract.cdr), no law, no
recording) just before and just after the stack, and prints the stack beside the two floors pooled
(a host whose speed drifted during the stack's run shows as two different floors).  Two more floor
runs at 1 kHz, one on each side of those, take rclpy's default path (JointState objects); they are
printed beside them for what the serialized path saves (``--no-message-floor`` skips them):

1. per placement, a realtime experiment at 1 kHz (``--trials``, recording on unless ``--no-record``, as
   pam_experiment records: the per-period topics only with ``--record-loop-topics``):
   missed deadlines (periods whose command did not reach the plant before its next tick), latency
   p50/p99, CPU of plant + ILC + reference per simulated second; and their ratios to the floor
   (targets: misses <= 1.5x the floor's, CPU <= 1.5x the floor's), and the late max|e1| of
   the trials ``--compare-trials`` against pam_offline for the same configuration (target within
   10 %: what the misses did to the result);
2. a lockstep experiment: speed against real time including start-up (target >= 2x);
3. a rate sweep (``--rates``): floor and stack at each rate, and the stack's results against
   pam_offline at the same dt (target at 2 kHz: misses <= 2x the floor's, late max|e1| within 5 %).
4. with ``--engine-target ARM.yaml`` (instead of 1): the compiled step's target (docs/arm.md, "The
   compiled step"), in one run on the first placement: the floor, then realtime at 1 kHz (``--trials`` of ``--T`` s
   each) one joint on ``engine=exact``, one joint on ``engine=compiled`` and the arm of ARM.yaml (e.g.
   the shipped arm4.yaml) on ``engine=compiled``, then the floor again; for each the loop CPU per
   node per simulated second and the misses beside the floor's, and the targets: the arm's loop CPU
   <= 1.3x one joint's on exact, its misses <= 1.5x the floor's, one joint on compiled below exact.
   With ``--baseline-tree DIR`` (another checkout, e.g. of the code before a change), DIR's own
   one-joint stack runs too, just after the first floor and just before the second
   (pam_bringup.baseline: its setup.sh and its pam_experiment), and the targets are also read
   against it: the arm's loop CPU <= 1.3x the baseline's one joint (the mean of its two runs), one
   joint on exact and on compiled below it.  ``--rounds N`` runs that whole sequence (floors
   included) N times and then prints, per target, its median over the rounds and in how many it
   was met: a round's figures move with the host (its steal, its neighbours) by more than a change
   of a few percent moves them.
Every figure goes to the results log (docs/results-log.md) with the host, date and load.

``--cpu-hogs N`` runs the whole bench (floors and stack alike) beside N busy-looping processes of
normal priority, hog i pinned to the i-th allowed CPU (N = the core count: a hog on every core; left
unpinned, the kernel sometimes put both on the second core, the loop's core then idled between
periods, and the floor's CPU per simulated second went from 0.22-0.24 to 0.38-0.42): the loop under load, which its
SCHED_FIFO priority is there to hold.  ``--cpu-latency-us US`` holds a CPU wake-up latency request
(pam_bringup.processes.CpuLatencyRequest; 0: idle CPUs poll) through the whole bench alike.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

from pam_bringup import results_log
from pam_bringup.baseline import BaselineFailed, check_tree, run_baseline
from pam_bringup.experiment import DEFAULT_PLACEMENT, interrupt_on_signals, run
from pam_bringup.floor import run_floor
from pam_bringup.processes import PLACEMENTS, CpuLatencyRequest, check_cpu_latency_us
from pam_core import results_folder
from pam_core.ilc.controllers import TrialSpec
from pam_core.strict_json import number
from pam_offline.config import load_config

TARGET_ON_TIME = 0.999
MISS_RATIO, CPU_RATIO, MISS_RATIO_2KHZ = 1.5, 1.5, 2.0
ARM_CPU_RATIO = 1.3          # --engine-target: the arm on compiled against one joint on exact
OFFLINE_1KHZ, OFFLINE_SWEEP = 0.10, 0.05     # late max|e1| realtime vs pam_offline, relative


def load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.2f} {b:.2f} {c:.2f} on {os.cpu_count()} cores"


def start_cpu_hogs(n: int) -> list:
    """``n`` processes that busy-loop at normal priority, hog i on the i-th allowed CPU (round robin)."""
    cpus = sorted(os.sched_getaffinity(0))
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL,
                             preexec_fn=lambda cpu=cpus[i % len(cpus)]: os.sched_setaffinity(0, {cpu}))
            for i in range(n)]


def stop_cpu_hogs(hogs: list) -> None:
    for h in hogs:
        h.kill()
    for h in hogs:
        h.wait()


def cpu_jiffies() -> tuple:
    """(steal, total) jiffies of all CPUs since boot (/proc/stat; (0, 0) where unreadable)."""
    try:
        with open("/proc/stat") as fh:
            fields = [int(x) for x in fh.readline().split()[1:9]]
    except (OSError, ValueError):
        return 0, 0
    return (fields[7] if len(fields) > 7 else 0), sum(fields)


def timed_steal(fn, *args, **kwargs):
    """(fn's result, the share of the CPUs' time the hypervisor gave to something else meanwhile):
    the host's stalls, which no code on this guest can avoid, measured beside each run."""
    s0, t0 = cpu_jiffies()
    result = fn(*args, **kwargs)
    s1, t1 = cpu_jiffies()
    return result, ((s1 - s0) / (t1 - t0) if t1 > t0 else float("nan"))


def config(trials: int, T: float, rate: float, seed: int = 0, controller: str = "barrier"):
    cfg = load_config(None, controller=controller, trials=trials, seed=seed)
    cfg.spec = TrialSpec(T=T, dt=1.0 / rate, t_delta=cfg.spec.t_delta, b_eps=cfg.spec.b_eps)
    cfg.validate()
    return cfg


def loop_figures(summary: dict) -> dict:
    # (strict JSON: a figure without samples, e.g. a percentile of no latencies, is null)
    loops = [{k: (number(v) if v is None else v) for k, v in t["loop"].items()}
             for t in summary["trials"] if t.get("loop")]
    samples = sum(lp["samples"] for lp in loops)
    nan = float("nan")
    on_time = sum(lp["on_time"] * lp["samples"] for lp in loops) / samples if samples else nan
    sim_s = len(summary["trials"]) * summary["T"]
    return {
        "trials": len(loops),
        "samples": samples,
        "on_time": on_time,
        "missed_fraction": 1.0 - on_time,
        "on_time_worst_trial": min((lp["on_time"] for lp in loops), default=nan),
        "latency_p50_ms": statistics.median(lp["latency_p50_ms"] for lp in loops) if loops else nan,
        "latency_p99_ms_median": statistics.median(lp["latency_p99_ms"] for lp in loops) if loops else nan,
        "latency_p99_ms_worst": max((lp["latency_p99_ms"] for lp in loops), default=nan),
        "period_jitter_p99_ms_worst": max((lp["period_jitter_p99_ms"] for lp in loops), default=nan),
        "overruns": sum(lp["overruns"] for lp in loops),
        "filled_samples": sum(t.get("filled_samples", 0) for t in summary["trials"]),
        "cpu": summary["cpu"],
        "cpu_s_per_sim_s": sum(summary["cpu"].values()) * summary["wall_s"] / sim_s if sim_s else nan,
    }


def pooled_floor(runs: list[dict]) -> dict:
    """The floor runs of one phase (one before the stack and one after it, so that a host that
    changed during the stack's run shows as two different floors) pooled: misses over all their
    periods, CPU and latency the mean of the runs."""
    samples = sum(r["samples"] for r in runs)
    missed = sum(r["missed"] for r in runs)
    mean = lambda key: statistics.fmean(r[key] for r in runs)  # noqa: E731
    return {"runs": runs, "samples": samples, "missed": missed, "on_time": 1.0 - missed / samples,
            "latency_p50_ms": mean("latency_p50_ms"), "latency_p99_ms": mean("latency_p99_ms"),
            "cpu_s_per_sim_s": mean("cpu_s_per_sim_s")}


def ratio(stack: float, floor: float) -> float:
    if floor > 0:
        return stack / floor
    return 0.0 if stack == 0 else float("inf")


def compare_lines(label: str, floor: dict, f: dict, miss_target: float) -> list[str]:
    cpu = ", ".join(f"{n} {c * 100:.0f}%" for n, c in f["cpu"].items())
    miss_r = ratio(f["missed_fraction"], 1.0 - floor["on_time"])
    cpu_r = ratio(f["cpu_s_per_sim_s"], floor["cpu_s_per_sim_s"])
    runs = floor.get("runs", [floor])
    runs_on_time = " / ".join(f"{r['on_time'] * 100:.3f}%" for r in runs)
    runs_cpu = " / ".join(f"{r['cpu_s_per_sim_s']:.3f}" for r in runs)
    which = "before / after the stack" if len(runs) == 2 else f"{len(runs)} run(s)"
    return [
        f"[{label}] floor ({which}): on time {runs_on_time}, pooled {floor['on_time'] * 100:.3f}% "
        f"({floor['missed']} of {floor['samples']} missed), latency p50 {floor['latency_p50_ms']:.3f} ms "
        f"p99 {floor['latency_p99_ms']:.3f} ms, CPU {runs_cpu} core-s per simulated s (mean {floor['cpu_s_per_sim_s']:.3f})",
        f"[{label}] stack: on time {f['on_time'] * 100:.3f}% (worst trial {f['on_time_worst_trial'] * 100:.2f}%, "
        f"{f['trials']} trials), latency p50 {f['latency_p50_ms']:.3f} ms p99 {f['latency_p99_ms_median']:.3f} ms "
        f"(worst trial {f['latency_p99_ms_worst']:.3f}), overruns {f['overruns']}, CPU {f['cpu_s_per_sim_s']:.3f} "
        f"core-s per simulated s ({cpu})",
        f"[{label}] stack / floor: misses {miss_r:.2f}x (target <= {miss_target}x: "
        f"{'met' if miss_r <= miss_target else 'NOT met'}), CPU {cpu_r:.2f}x (target <= {CPU_RATIO}x: "
        f"{'met' if cpu_r <= CPU_RATIO else 'NOT met'})",
    ] + ([f"[{label}] host steal (CPU time the hypervisor gave to others): floor "
          f"{' / '.join('%.2f%%' % (r['steal'] * 100) for r in runs)}, stack {f['steal'] * 100:.2f}%"]
         if "steal" in f else [])


def compare_trials(spec: str, trials: int) -> list[int]:
    """The trials whose late max|e1| is held against pam_offline: ``spec`` is a comma list of
    indices (those past the run are dropped) or "" for every tenth (9, 19, ...) and the last."""
    if spec.strip():
        picked = [int(k) for k in spec.split(",") if k.strip()]
    else:
        picked = list(range(9, trials, 10)) + [trials - 1]
    return sorted({k for k in picked if 0 <= k < trials})


def against_offline(label: str, cfg, s: dict, trials, target: float) -> list[str]:
    """The realtime run's late max|e1| beside pam_offline's for the same configuration (same
    seed, dt and controller), at the given trials: what the loop's misses did to the result."""
    from pam_offline.runner import run_experiment
    offline, _, _ = run_experiment(cfg)
    pairs = [(k, s["trials"][k]["max_e1"], offline["trials"][k]["max_e1"]) for k in trials
             if k < len(s["trials"]) and s["trials"][k].get("max_e1") is not None]
    if not pairs:
        return [f"[{label}] late max|e1| realtime vs pam_offline: no trial to compare"]
    worst = max(abs(rt - off) / off for _, rt, off in pairs)
    return [f"[{label}] late max|e1| realtime / pam_offline at dt = {cfg.spec.dt * 1e3:g} ms, " + ", ".join(
        f"trial {k} {rt * 1e3:.3f}/{off * 1e3:.3f}" for k, rt, off in pairs)
        + f" mrad; worst difference {worst * 100:.2f}% (target <= {target * 100:g}%: "
        f"{'met' if worst <= target else 'NOT met'})"]


def say(lines, sink: list) -> None:
    for line in lines if isinstance(lines, list) else [lines]:
        print(line, flush=True)
        sink.append(line)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_loop_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--T", type=float, default=7.0)
    ap.add_argument("--controller", default="barrier")
    ap.add_argument("--rt-priority", type=int, default=50, help="SCHED_FIFO priority of the ILC and the floor's controller, the plant and the floor's "
                    "plant one above (pam_bringup.processes.loop_priorities; 0: none)")
    ap.add_argument("--placements", default=DEFAULT_PLACEMENT, help=f"comma-separated, of {PLACEMENTS}")
    rec = ap.add_mutually_exclusive_group()
    rec.add_argument("--no-record", action="store_true", help="run the stack without recording the topics")
    rec.add_argument("--record-loop-topics", action="store_true",
                     help="record the per-period topics too (pam_experiment --record-loop-topics): their cost")
    ap.add_argument("--floor-s", type=float, default=30.0,
                    help="length of each floor run (s); one runs before and one after each stack run")
    ap.add_argument("--no-message-floor", dest="message_floor", action="store_false",
                    help="skip the two 1 kHz floor runs on message objects (rclpy's default path), printed for comparison: "
                         "the floors the stack is held against take the stack's own serialized path")
    ap.add_argument("--compare-trials", default="",
                    help="trials held against pam_offline at 1 kHz, e.g. 29,39 (default: 9, 19, ... and the last)")
    ap.add_argument("--lockstep-trials", type=int, default=3)
    ap.add_argument("--rates", default="", help="comma-separated rates of the sweep, e.g. 2000")
    ap.add_argument("--sweep-trials", type=int, default=3)
    ap.add_argument("--sweep-T", type=float, default=7.0)
    ap.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                    help="hold a CPU wake-up latency request of US microseconds (/dev/cpu_dma_latency; 0: idle "
                         "CPUs poll) through the whole bench, floors and stack alike")
    ap.add_argument("--cpu-hogs", type=int, default=0, metavar="N",
                    help="run everything beside N busy-looping processes of normal priority (the loop under load)")
    ap.add_argument("--out", default=None, help="keep the experiments' folders here (default: a temp dir)")
    ap.add_argument("--log", default=None, help="results log (default docs/results-log.md of the checkout; - = none)")
    ap.add_argument("--engine-target", default=None, metavar="ARM.yaml",
                    help="measure the compiled step's target: one joint on exact and on compiled and this arm on "
                         "compiled, realtime at 1 kHz beside the floor (--trials trials of --T s each)")
    ap.add_argument("--rounds", type=int, default=1, metavar="N",
                    help="with --engine-target: the whole sequence N times, the targets of each round and how often "
                         "each was met (one run's figures move with the host by more than a change moves them)")
    ap.add_argument("--baseline-tree", default=None, metavar="DIR",
                    help="with --engine-target: another checkout of pam_ws (e.g. `git worktree add /tmp/today "
                         "<commit>`) whose one joint runs before and after this tree's runs, in the same run")
    ap.add_argument("--live", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                    help="with pam_live serving the stack (ws://127.0.0.1:PORT; a client may watch): its cost")
    args = ap.parse_args(argv)
    placements = [p.strip() for p in args.placements.split(",") if p.strip()]
    bad = [p for p in placements if p not in PLACEMENTS]
    if bad:
        ap.error(f"--placements: {bad} not of {PLACEMENTS}")
    try:
        check_cpu_latency_us(args.cpu_latency_us)
    except ValueError as exc:
        ap.error(str(exc))
    if args.cpu_hogs < 0:
        ap.error(f"--cpu-hogs must be >= 0, not {args.cpu_hogs}")
    if args.rounds < 1 or (args.rounds > 1 and not args.engine_target):
        ap.error(f"--rounds {args.rounds}: at least 1, and more only with --engine-target")
    if args.baseline_tree is not None:
        if not args.engine_target:
            ap.error("--baseline-tree needs --engine-target")
        try:
            args.baseline_tree = check_tree(args.baseline_tree)
        except ValueError as exc:
            ap.error(str(exc))
    code = results_folder.start(args.out, "pam_loop_bench") if args.out else None
    if code is not None:            # before the runs: never into another tool's results folder
        return code
    interrupt_on_signals()
    out = args.out or tempfile.mkdtemp(prefix="pam_loop_bench_")
    lines: list[str] = []
    start_load = load()
    say(f"[bench] {start_load}; host {results_log.host()}; outputs in {out}", lines)
    latency = CpuLatencyRequest(args.cpu_latency_us)
    if args.cpu_latency_us is not None:
        say(f"[bench] CPU wake-up latency request: {latency.note}, floors and stack alike", lines)
    hogs = start_cpu_hogs(args.cpu_hogs)
    if hogs:
        say(f"[bench] under load: {len(hogs)} CPU hogs of normal priority (busy loops, one per CPU, pinned) beside every "
            f"floor and stack run", lines)
    try:
        bench(args, placements, out, lines)
    except BaselineFailed as exc:
        print(f"pam_loop_bench: {exc}", file=sys.stderr)
        return 1
    finally:
        stop_cpu_hogs(hogs)
        latency.close()
    written = results_log.append("pam_loop_bench", lines, args.log, start_load)
    if written:
        print(f"[bench] logged to {written}")
    return 0


def floor(rate: float, args, placement: str, log_dir: str, codec: str = "cdr") -> dict:
    """One floor run with the host's steal during it; ``codec`` "cdr" is the stack's message path."""
    fig, steal = timed_steal(run_floor, rate, args.floor_s, args.rt_priority, placement, log_dir=log_dir, codec=codec)
    return dict(fig, steal=steal)


def message_floor_line(label: str, objects: dict, floor: dict) -> str:
    """The floor on rclpy's default path (JointState objects taken and published; one run before
    and one after, outside the two on the stack's path) beside the pooled floor on the stack's
    serialized path: what pam_contract.cdr saves on this host."""
    runs_cpu = " / ".join(f"{r['cpu_s_per_sim_s']:.3f}" for r in objects["runs"])
    return (f"[{label}] floor on message objects (rclpy's default path; before / after): pooled on time "
            f"{objects['on_time'] * 100:.3f}%, latency p50 {objects['latency_p50_ms']:.3f} ms p99 "
            f"{objects['latency_p99_ms']:.3f} ms, CPU {runs_cpu} (mean {objects['cpu_s_per_sim_s']:.3f}); the "
            f"serialized path takes {ratio(floor['cpu_s_per_sim_s'], objects['cpu_s_per_sim_s']) * 100:.0f}% of "
            f"that CPU at {ratio(floor['latency_p50_ms'], objects['latency_p50_ms']) * 100:.0f}% of its median latency")


def recording(args) -> str:
    if args.no_record:
        return "off"
    return "on, every topic" if args.record_loop_topics else "on (the per-period topics not: pam/ilc/signals holds them)"


def arm_config(path: str, trials: int, T: float):
    """The arm of ``path`` with ``trials`` trials of ``T`` s (every joint's trial)."""
    from pam_offline.arm_config import load_arm_config

    cfg = load_arm_config(path, trials=trials, seed=0)
    for joint in getattr(cfg, "joints", [cfg]):
        joint.spec = TrialSpec(T=T, dt=joint.spec.dt, t_delta=joint.spec.t_delta, b_eps=joint.spec.b_eps)
        joint.validate()
    return cfg


def cpu_per_node(s: dict) -> str:
    """Each process's CPU seconds per simulated second of the run."""
    sim = len(s["trials"]) * s["T"]
    return ", ".join(f"{n} {c * s['wall_s'] / sim:.3f}" for n, c in s["cpu"].items()) if sim else "no trials"


def baseline_runs(args, placement: str, out: str, lines: list, when: str, tag: str = "") -> list:
    """``--baseline-tree``'s one joint (pam_bringup.baseline), once: [(label, its loop figures)]."""
    if not args.baseline_tree:
        return []
    label = f"1 joint baseline {when}"
    s, steal = timed_steal(run_baseline, args.baseline_tree, args.trials, args.rt_priority, placement,
                           os.path.join(out, "engine_" + label.replace(" ", "_")), args.controller, args.cpu_latency_us)
    say(f"[engines{tag}] {label} ({args.baseline_tree} at {tree_commit(args.baseline_tree)}): {len(s['trials'])} trials of "
        f"{s['T']} s at 1 kHz realtime, loop CPU per node (core-s per simulated s) {cpu_per_node(s)}; {load()}", lines)
    return [(label, dict(loop_figures(s), steal=steal))]


def tree_commit(tree: str) -> str:
    done = subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return done.stdout.strip() or "an unknown commit"


def engine_target(args, placement: str, out: str, lines: list) -> None:
    """Section 4 of the module docstring: ``--rounds`` rounds, each its floors, runs and targets,
    then (more than one) how often each target was met and its median."""
    arm = arm_config(args.engine_target, args.trials, args.T)
    joints = len(getattr(arm, "joints", [arm]))
    rounds = []
    for r in range(1, args.rounds + 1):
        tag = f" round {r}" if args.rounds > 1 else ""
        rounds.append(engine_round(args, placement, os.path.join(out, f"round_{r}") if tag else out, lines, arm,
                                   joints, tag))
    if len(rounds) > 1:
        for name in rounds[0]:
            values = [t[name][0] for t in rounds]
            met = sum(t[name][2] for t in rounds)
            say(f"[engines] over {len(rounds)} rounds: {name} median {statistics.median(values):.2f}x "
                f"({', '.join(f'{v:.2f}' for v in values)}), target {rounds[0][name][1]} met in {met} of "
                f"{len(rounds)}", lines)


def engine_round(args, placement: str, out: str, lines: list, arm, joints: int, tag: str = "") -> dict:
    """One round: the floor, (the baseline,) one joint on exact and on compiled, the arm on
    compiled, (the baseline,) the floor; its lines and target_values."""
    floors = [floor(1000.0, args, placement, os.path.join(out, "floor_engines_before"))]
    runs = baseline_runs(args, placement, out, lines, "before", tag)
    for label, cfg, engine in (("1 joint exact", config(args.trials, args.T, 1000.0, controller=args.controller), "exact"),
                               ("1 joint compiled", config(args.trials, args.T, 1000.0, controller=args.controller),
                                "compiled"), (f"{joints} joints compiled", arm, "compiled")):
        s, steal = timed_steal(run, cfg, "realtime", os.path.join(out, "engine_" + label.replace(" ", "_")), quiet=True,
                               priority=args.rt_priority, record=not args.no_record, placement=placement,
                               engine=engine)
        runs.append((label, dict(loop_figures(s), steal=steal)))
        say(f"[engines{tag}] {label}: {args.trials} trials of {args.T} s at 1 kHz realtime, placement {placement}, "
            f"loop CPU per node (core-s per simulated s) {cpu_per_node(s)}; {load()}", lines)
    runs += baseline_runs(args, placement, out, lines, "after", tag)
    floors.append(floor(1000.0, args, placement, os.path.join(out, "floor_engines_after")))
    pooled = pooled_floor(floors)
    for label, f in runs:
        say(compare_lines(f"engines{tag} {label}", pooled, f, MISS_RATIO), lines)
    values = target_values(dict(runs), joints, pooled)
    say(target_line(values, joints, tag, baseline_cpu(dict(runs))), lines)
    return values


def baseline_cpu(runs: dict) -> float | None:
    """The baseline's one joint: the mean loop CPU of its two runs (None without ``--baseline-tree``)."""
    if "1 joint baseline before" not in runs:
        return None
    return (runs["1 joint baseline before"]["cpu_s_per_sim_s"] + runs["1 joint baseline after"]["cpu_s_per_sim_s"]) / 2.0


def target_values(runs: dict, joints: int, pooled: dict) -> dict:
    """The compiled step's targets of one round, {name: (ratio, "<= limit" | "< limit", met)}: against
    this tree's one joint on exact, and with ``--baseline-tree`` against the baseline's one joint (the
    mean loop CPU of its two runs) too."""
    cpu = {label: f["cpu_s_per_sim_s"] for label, f in runs.items()}
    exact, lone, many = cpu["1 joint exact"], cpu["1 joint compiled"], cpu[f"{joints} joints compiled"]
    miss_r = ratio(runs[f"{joints} joints compiled"]["missed_fraction"], 1.0 - pooled["on_time"])
    out = {"arm CPU / 1 joint exact": (ratio(many, exact), f"<= {ARM_CPU_RATIO}", ratio(many, exact) <= ARM_CPU_RATIO),
           "arm misses / floor": (miss_r, f"<= {MISS_RATIO}", miss_r <= MISS_RATIO),
           "1 joint compiled / exact": (ratio(lone, exact), "< 1", lone < exact)}
    base = baseline_cpu(runs)
    if base is not None:
        out.update({"arm CPU / baseline": (ratio(many, base), f"<= {ARM_CPU_RATIO}", ratio(many, base) <= ARM_CPU_RATIO),
                    "1 joint exact / baseline": (ratio(exact, base), "< 1", exact < base),
                    "1 joint compiled / baseline": (ratio(lone, base), "< 1", lone < base)})
    return out


def target_line(values: dict, joints: int, tag: str = "", base: float | None = None) -> str:
    """target_values as one line (``base``: baseline_cpu, when the values have the baseline's)."""
    def verdict(name: str) -> str:
        return "met" if values[name][2] else "NOT met"

    def x(name: str) -> str:
        return f"{values[name][0]:.2f}x"

    text = (f"[engines{tag}] target: {joints} joints compiled / 1 joint exact loop CPU {x('arm CPU / 1 joint exact')} "
            f"(target <= {ARM_CPU_RATIO}x: {verdict('arm CPU / 1 joint exact')}), its misses / the floor's "
            f"{x('arm misses / floor')} (target <= {MISS_RATIO}x: {verdict('arm misses / floor')}); 1 joint compiled "
            f"/ exact loop CPU {x('1 joint compiled / exact')} (target < 1: {verdict('1 joint compiled / exact')})")
    if base is None:
        return text
    return (text + f"; against the baseline tree's one joint ({base:.3f}, the mean of its two runs): "
            f"{joints} joints compiled {x('arm CPU / baseline')} (target <= {ARM_CPU_RATIO}x: "
            f"{verdict('arm CPU / baseline')}), 1 joint exact {x('1 joint exact / baseline')} and compiled "
            f"{x('1 joint compiled / baseline')} (target < 1: {verdict('1 joint exact / baseline')}, "
            f"{verdict('1 joint compiled / baseline')})")


def bench(args, placements: list, out: str, lines: list) -> None:
    if args.engine_target:
        engine_target(args, placements[0], out, lines)
    record = not args.no_record
    if args.trials > 0 and not args.engine_target:
        for placement in placements:
            floor_dir = os.path.join(out, f"floor_{placement}")
            # in time order: message objects, serialized, the stack, serialized, message objects (a host
            # that drifts through the run shifts both pairs alike)
            objects = [floor(1000.0, args, placement, floor_dir + "_message_before", "message")] if args.message_floor else []
            before = floor(1000.0, args, placement, floor_dir + "_before")
            t0 = time.monotonic()
            cfg = config(args.trials, args.T, 1000.0, controller=args.controller)
            s, steal = timed_steal(run, cfg, "realtime", os.path.join(out, f"realtime_{placement}"), quiet=True,
                                   priority=args.rt_priority, record=record, placement=placement, live=args.live,
                                   record_loop_topics=args.record_loop_topics)
            f = dict(loop_figures(s), steal=steal)
            say(f"[bench] realtime {args.controller}, {args.trials} trials of {args.T} s at 1 kHz, placement "
                f"{placement}, rt-priority {args.rt_priority} (granted: {s.get('scheduling')}), recording "
                f"{recording(args)}: {time.monotonic() - t0:.0f} s; {load()}", lines)
            after = floor(1000.0, args, placement, floor_dir + "_after")
            if objects:
                objects.append(floor(1000.0, args, placement, floor_dir + "_message_after", "message"))
            pooled = pooled_floor([before, after])
            say(compare_lines(f"1 kHz {placement}", pooled, f, MISS_RATIO), lines)
            if objects:
                say(message_floor_line(f"1 kHz {placement}", pooled_floor(objects), pooled), lines)
            say(against_offline(f"1 kHz {placement}", cfg, s, compare_trials(args.compare_trials, args.trials),
                                OFFLINE_1KHZ), lines)
    if args.lockstep_trials > 0:
        s = run(config(args.lockstep_trials, args.T, 1000.0, controller=args.controller), "lockstep",
                os.path.join(out, "lockstep"), quiet=True, priority=args.rt_priority, record=False, live=args.live)
        sim = args.lockstep_trials * args.T
        with_setup = sim / (s["wall_s"] + s["setup_s"])
        say(f"[lockstep] {args.lockstep_trials} trials of {args.T} s: {s['wall_s']:.2f} s of trials + "
            f"{s['setup_s']:.2f} s start-up = {with_setup:.2f}x real time including start-up (target >= 2x), "
            f"{s['speed_vs_realtime']:.2f}x without; {load()}", lines)
    for rate in [float(r) for r in args.rates.split(",") if r.strip()]:
        placement = placements[0]
        floor_dir = os.path.join(out, f"floor_{rate:g}")
        before = floor(rate, args, placement, floor_dir + "_before")
        cfg = config(args.sweep_trials, args.sweep_T, rate, controller=args.controller)
        s, steal = timed_steal(run, cfg, "realtime", os.path.join(out, f"sweep_{rate:g}Hz"), quiet=True, rate_hz=rate,
                               priority=args.rt_priority, record=record, placement=placement, live=args.live,
                               record_loop_topics=args.record_loop_topics)
        after = floor(rate, args, placement, floor_dir + "_after")
        f = dict(loop_figures(s), steal=steal)
        say(compare_lines(f"{rate:g} Hz {placement}", pooled_floor([before, after]), f, MISS_RATIO_2KHZ), lines)
        say(against_offline(f"{rate:g} Hz {placement}", cfg, s, range(args.sweep_trials), OFFLINE_SWEEP), lines)


if __name__ == "__main__":
    raise SystemExit(main())
