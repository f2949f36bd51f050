"""pam_loop_bench: the loop figures of the three-process stack, printed (no pass/fail).

    pam_loop_bench [--trials 30] [--T 7] [--rt-priority 50] [--lockstep-trials 3]
                   [--rates 1000,2000,3000,4000] [--sweep-trials 2] [--sweep-T 2] [--out DIR]

1. A realtime experiment at 1 kHz (the paper's setup, ``--trials`` trials): fraction of periods
   whose command reached the plant before its next tick (target >= 99.9 %), state-to-command
   latency p50/p99 (target p99 < 1 ms), period jitter p99, overruns, CPU per node.
2. A lockstep experiment: speed against real time (target >= 2x).
3. A rate sweep in realtime: the on-time fraction at each rate, and the first rate at which it
   falls below 99.9 %.
The machine's load average is printed with every phase: figures from a shared machine are
noisy, ratios are the signal.
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

from pam_bringup.experiment import interrupt_on_signals, run
from pam_core.ilc.controllers import TrialSpec
from pam_core.strict_json import number
from pam_offline.config import load_config

TARGET_ON_TIME = 0.999


def load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.2f} {b:.2f} {c:.2f} on {os.cpu_count()} cores"


def config(trials: int, T: float, rate: float, seed: int = 0):
    cfg = load_config(None, controller="barrier", trials=trials, seed=seed)
    cfg.spec = TrialSpec(T=T, dt=1.0 / rate, t_delta=cfg.spec.t_delta, b_eps=cfg.spec.b_eps)
    cfg.validate()
    return cfg


def loop_figures(summary: dict) -> dict:
    # (strict JSON: a figure without samples, e.g. a percentile of no latencies, is null)
    loops = [{k: (number(v) if v is None else v) for k, v in t["loop"].items()}
             for t in summary["trials"] if t.get("loop")]
    samples = sum(lp["samples"] for lp in loops)
    return {
        "trials": len(loops),
        "on_time": sum(lp["on_time"] * lp["samples"] for lp in loops) / samples if samples else float("nan"),
        "on_time_worst_trial": min((lp["on_time"] for lp in loops), default=float("nan")),
        "latency_p50_ms": statistics.median(lp["latency_p50_ms"] for lp in loops) if loops else float("nan"),
        "latency_p99_ms_median": statistics.median(lp["latency_p99_ms"] for lp in loops) if loops else float("nan"),
        "latency_p99_ms_worst": max((lp["latency_p99_ms"] for lp in loops), default=float("nan")),
        "period_jitter_p99_ms_worst": max((lp["period_jitter_p99_ms"] for lp in loops), default=float("nan")),
        "overruns": sum(lp["overruns"] for lp in loops),
        "filled_samples": sum(t.get("filled_samples", 0) for t in summary["trials"]),
        "cpu": summary["cpu"],
    }


def show_loop(label: str, f: dict) -> None:
    cpu = ", ".join(f"{n} {c * 100:.0f}%" for n, c in f["cpu"].items())
    print(f"[{label}] on-time {f['on_time'] * 100:.3f}% (worst trial {f['on_time_worst_trial'] * 100:.2f}%, "
          f"target >= 99.9%); latency p50 {f['latency_p50_ms']:.3f} ms, p99 {f['latency_p99_ms_median']:.3f} ms "
          f"(worst trial {f['latency_p99_ms_worst']:.3f} ms, target < 1 ms); period jitter p99 "
          f"{f['period_jitter_p99_ms_worst']:.3f} ms (worst trial); overruns {f['overruns']}; "
          f"samples computed without their own state {f['filled_samples']}; CPU per node: {cpu}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_loop_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--T", type=float, default=7.0)
    ap.add_argument("--rt-priority", type=int, default=50, help="SCHED_FIFO priority of plant and ILC (0: none)")
    ap.add_argument("--lockstep-trials", type=int, default=3)
    ap.add_argument("--rates", default="1000,2000,3000,4000")
    ap.add_argument("--sweep-trials", type=int, default=2)
    ap.add_argument("--sweep-T", type=float, default=2.0)
    ap.add_argument("--out", default=None, help="keep the experiments' folders here (default: a temp dir)")
    ap.add_argument("--live", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                    help="with pam_live serving the stack (ws://127.0.0.1:PORT; a client may watch): its cost")
    args = ap.parse_args(argv)
    interrupt_on_signals()
    out = args.out or tempfile.mkdtemp(prefix="pam_loop_bench_")
    print(f"[bench] {load()}; outputs in {out}", flush=True)
    results = {}
    if args.trials > 0:
        t0 = time.monotonic()
        s = run(config(args.trials, args.T, 1000.0), "realtime", os.path.join(out, "realtime_1kHz"),
                quiet=False, priority=args.rt_priority, live=args.live)
        f = loop_figures(s)
        results["realtime"] = f
        print(f"[bench] realtime, {args.trials} trials of {args.T} s at 1 kHz, rt-priority {args.rt_priority}: "
              f"{time.monotonic() - t0:.0f} s; {load()}")
        show_loop("realtime 1 kHz", f)
    if args.lockstep_trials > 0:
        s = run(config(args.lockstep_trials, args.T, 1000.0), "lockstep", os.path.join(out, "lockstep"), quiet=True,
                priority=args.rt_priority, live=args.live)
        cpu = ", ".join(f"{n} {c * 100:.0f}%" for n, c in s["cpu"].items())
        print(f"[lockstep] {args.lockstep_trials} trials of {args.T} s, rt-priority {args.rt_priority}: "
              f"{s['wall_s']:.2f} s wall = "
              f"{s['speed_vs_realtime']:.2f}x real time (target >= 2x); CPU per node: {cpu}; {load()}", flush=True)
        results["lockstep_speed"] = s["speed_vs_realtime"]
    first_below = None
    for rate in [float(r) for r in args.rates.split(",") if r.strip()]:
        s = run(config(args.sweep_trials, args.sweep_T, rate), "realtime", os.path.join(out, f"sweep_{rate:g}Hz"),
                quiet=True, rate_hz=rate, priority=args.rt_priority, live=args.live)
        f = loop_figures(s)
        show_loop(f"sweep {rate:g} Hz", f)
        if first_below is None and not f["on_time"] >= TARGET_ON_TIME:
            first_below = rate
    if args.rates:
        print(f"[sweep] first rate below 99.9% on time: "
              f"{'none up to ' + args.rates.split(',')[-1] + ' Hz' if first_below is None else f'{first_below:g} Hz'}"
              f"; {load()}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
