"""pam_bench: offline speed of the core (prints figures; the targets are checked by reading them).

    pam_bench [--repeat 5] [--lanes 1000] [--trials 2] [--controller barrier] [--rounds 3]

Figures: wall time of one 7 s trial at 1 kHz on one lane (target: under 70 ms, i.e. >= 100x real
time), the aggregate trials per second of the batch runner vectorised over seeds (target:
>= 500 trials/s), and of the compiled kernel (pam_offline.kernel) over the same seeds on the same
processes, measured in the same run, with its ratio to the numpy batch (target: >= 4x).

The machine is shared: the single-lane figure is the best of --repeat runs (the median beside
it).  The batch and the kernel run in --rounds alternating pairs (numpy, kernel, numpy, kernel,
...), so that a neighbour who takes a core for a while slows both sides of a pair rather than one
of them; the figures are the best round of each, and the ratio is the median of the pairs'
ratios, with every pair printed.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

from pam_offline.config import load_config
from pam_offline.kernel import KERNEL_CONTROLLERS, run_kernel_parallel, warm_up
from pam_offline.runner import build, run_batch_parallel, run_trial


def single_trial_seconds(controller: str, repeat: int) -> list[float]:
    cfg = load_config(controller=controller, trials=repeat + 1)
    plant, ctrl, valves = build(cfg)
    run_trial(cfg, plant, ctrl, valves, 0)        # warm-up (imports, caches)
    out = []
    for k in range(1, repeat + 1):
        t0 = time.perf_counter()
        run_trial(cfg, plant, ctrl, valves, k)
        out.append(time.perf_counter() - t0)
    return out


def batch_rate(controller: str, lanes: int, trials: int, workers: int, runner=run_batch_parallel) -> tuple[float, float]:
    cfg = load_config(controller=controller, trials=trials)
    t0 = time.perf_counter()
    runner(cfg, seeds=range(lanes), trials=trials, workers=workers)
    wall = time.perf_counter() - t0
    return lanes * trials / wall, wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--controller", default="barrier")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--lanes", type=int, default=1000)
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--workers", type=int, default=0, help="processes for the batch (0: one per core)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating numpy / kernel batch pairs")
    args = ap.parse_args(argv)
    cfg = load_config(controller=args.controller, trials=1)
    T = cfg.spec.T
    walls = single_trial_seconds(args.controller, args.repeat)
    best, med = min(walls), statistics.median(walls)
    print(f"one {T:g} s trial at {1 / cfg.spec.dt:g} Hz, {args.controller}, one lane: best {best * 1e3:.1f} ms "
          f"(median {med * 1e3:.1f} ms) = {T / best:.0f}x real time (target >= 100x: "
          f"{'met' if T / best >= 100 else 'NOT met'})")
    import os
    workers = args.workers or os.cpu_count() or 1
    if args.controller not in KERNEL_CONTROLLERS:
        rate, wall = batch_rate(args.controller, args.lanes, args.trials, workers)
        print(f"batch vectorised over {args.lanes} seeds x {args.trials} trials on {workers} process(es): "
              f"{rate:.0f} trials/s ({wall:.1f} s wall; target >= 500: {'met' if rate >= 500 else 'NOT met'})")
        return 0
    compile_s = warm_up()
    pairs = []
    for _ in range(max(1, args.rounds)):
        rate, _ = batch_rate(args.controller, args.lanes, args.trials, workers)
        krate, _ = batch_rate(args.controller, args.lanes, args.trials, workers, run_kernel_parallel)
        pairs.append((rate, krate))
    rate, krate = max(p[0] for p in pairs), max(p[1] for p in pairs)
    ratios = [k / n for n, k in pairs]
    gain = statistics.median(ratios)
    print(f"batch vectorised over {args.lanes} seeds x {args.trials} trials on {workers} process(es): best "
          f"{rate:.0f} trials/s of {len(pairs)} round(s) (target >= 500: {'met' if rate >= 500 else 'NOT met'})")
    print(f"kernel over the same seeds and processes, alternating with the batch: best {krate:.0f} trials/s "
          f"(kernel load/compile before the rounds {compile_s:.2f} s)")
    print("rounds (numpy / kernel trials/s): " + ", ".join(f"{n:.0f}/{k:.0f} = {k / n:.1f}x" for n, k in pairs))
    print(f"kernel / numpy batch: median of the rounds {gain:.1f}x (range {min(ratios):.1f}-{max(ratios):.1f}x; "
          f"target >= 4x: {'met' if gain >= 4 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
