"""pam_bench_law: the paper's law (``barrier``) against a new law (``barrier_rim``), per trial.

    pam_bench_law [--trials 40] [--seeds 0 1 2 3 4] [--long-trials 100] [--config YAML]
                  [--law barrier_rim] [--set NAME=VALUE ...] [--out DIR]

Both laws run the same experiment (Section VI by default) on the same seeds, vectorised over
seeds (:func:`pam_offline.runner.run_batch`).  Prints, per trial, the mean and the worst over
seeds of max|e1| and RMS e1 over [t_delta, T], J = max|eps1|, the input's total variation and
max|u|, then the target checks (:func:`check_targets`: the constraint in every trial, max|e1| and RMS e1
at the checked trials, no more input variation or max|u| than the paper's law, no divergence).
The new law runs ``--long-trials`` trials (its first
``--trials`` are the comparison: runs are deterministic per seed) to check it does not diverge.
``--out DIR`` writes DIR/comparison.json and each run's summary as DIR/<law>/seed_<S>/summary.json.
Timings are wall-clock on a shared machine: rough.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

from pam_core import durable, results_folder, strict_json
from pam_offline.cli import parse_sets
from pam_offline.config import load_config
from pam_offline.runner import run_batch, write_summary

METRICS = ("max_e1", "rms_e1", "J", "tv_u", "max_u")
CHECK_TRIALS = (29, 39)
MAX_E1_TARGET = 0.5e-3      # rad, worst over seeds, at CHECK_TRIALS
RMS_E1_TARGET = 0.1e-3      # rad


def per_trial(summaries: list[dict], trials: int) -> list[dict]:
    """Per trial k: mean and worst (max) over seeds of every metric, statuses and reference."""
    rows = []
    for k in range(trials):
        entries = [s["trials"][k] for s in summaries]
        row = {"k": k, "reference": entries[0]["reference"],
               "status": sorted({e["status"] for e in entries}),
               "constraint_ok": all(e["constraint_ok"] for e in entries)}
        for m in METRICS:
            v = np.array([e[m] for e in entries], dtype=float)
            row[m] = {"mean": float(np.mean(v)), "worst": float(np.max(v))}
        rows.append(row)
    return rows


def run_law(name: str, params: dict, trials: int, seeds, config: str | None = None) -> tuple[list, float]:
    cfg = load_config(config, controller=name, trials=trials, controller_params=dict(params))
    t0 = time.perf_counter()
    summaries = run_batch(cfg, seeds)
    return summaries, time.perf_counter() - t0


def check_targets(paper: list[dict], new: list[dict], new_long: list[dict], b_eps: float,
                  check_trials=CHECK_TRIALS) -> list[tuple[str, bool, str]]:
    """(target, passed, figures) for each target the new law is held to: |eps1| < b_eps in every
    trial, max|e1| and RMS e1 at ``check_trials``, total variation and max|u| per trial no higher
    than the paper's law, and no divergence over the long run."""
    out = []
    bad = [r["k"] for r in new if r["status"] != ["ok"] or not r["constraint_ok"]]
    J = max(r["J"]["worst"] for r in new)
    out.append((f"|eps1| < b_eps = {b_eps} in every trial, no barrier clip (status ok)", not bad,
                f"worst J = {J * 1e3:.3f} mrad; trials not ok: {bad or 'none'}"))
    for k in check_trials:
        if k >= len(new):
            continue
        r = new[k]
        out.append((f"trial {k}: max|e1| over [t_delta, T] <= {MAX_E1_TARGET * 1e3:g} mrad (worst seed)",
                    r["max_e1"]["worst"] <= MAX_E1_TARGET,
                    f"mean {r['max_e1']['mean'] * 1e3:.3f}, worst {r['max_e1']['worst'] * 1e3:.3f} mrad "
                    f"(paper's law: {paper[k]['max_e1']['mean'] * 1e3:.3f} / {paper[k]['max_e1']['worst'] * 1e3:.3f})"))
        out.append((f"trial {k}: RMS e1 over [t_delta, T] < {RMS_E1_TARGET * 1e3:g} mrad (worst seed)",
                    r["rms_e1"]["worst"] < RMS_E1_TARGET,
                    f"mean {r['rms_e1']['mean'] * 1e3:.4f}, worst {r['rms_e1']['worst'] * 1e3:.4f} mrad "
                    f"(paper's law: {paper[k]['rms_e1']['mean'] * 1e3:.3f} / {paper[k]['rms_e1']['worst'] * 1e3:.3f})"))
    for m, label in (("tv_u", "total variation of u"), ("max_u", "max|u|")):
        worse = [r["k"] for r, p in zip(new, paper)
                 if r[m]["mean"] > p[m]["mean"] or r[m]["worst"] > p[m]["worst"]]
        ratio = max(r[m]["worst"] / p[m]["worst"] for r, p in zip(new, paper))
        out.append((f"{label} per trial no higher than the paper's law (mean and worst)", not worse,
                    f"trials higher: {worse or 'none'}; largest worst-case ratio new/paper = {ratio:.3f}"))
    if new_long:
        bad = [r["k"] for r in new_long if r["status"] != ["ok"] or not r["constraint_ok"]
               or not all(math.isfinite(r[m]["worst"]) for m in METRICS)]
        tail = new_long[-10:]
        out.append((f"no divergence in {len(new_long)} trials (every trial ok, constraint held)", not bad,
                    f"trials not ok: {bad or 'none'}; last 10 trials: worst max|e1| "
                    f"{max(r['max_e1']['worst'] for r in tail) * 1e3:.3f} mrad, worst TV "
                    f"{max(r['tv_u']['worst'] for r in tail):.1f}, worst max|u| "
                    f"{max(r['max_u']['worst'] for r in tail):.2f}"))
    return out


def print_table(paper: list[dict], new: list[dict], law: str, stream=sys.stdout) -> None:
    print(f"per trial, mean/worst over seeds; e1 in mrad over [t_delta, T]; paper = barrier, new = {law}",
          file=stream)
    print(f"{'k':>3} {'reference':<28} {'max|e1| paper':>16} {'max|e1| new':>15} {'rms paper':>13} "
          f"{'rms new':>13} {'TV(u) paper':>13} {'TV(u) new':>13} {'max|u| p':>11} {'max|u| new':>11} "
          f"{'J new':>6}", file=stream)
    for p, r in zip(paper, new):
        def mw(row, m, scale=1e3, fmt="{:.3f}"):
            return f"{fmt.format(row[m]['mean'] * scale)}/{fmt.format(row[m]['worst'] * scale)}"
        flag = "" if r["status"] == ["ok"] else f"  {r['status']}"
        print(f"{p['k']:3d} {p['reference'][:28]:<28} {mw(p, 'max_e1', fmt='{:.2f}'):>16} {mw(r, 'max_e1'):>15} "
              f"{mw(p, 'rms_e1', fmt='{:.2f}'):>13} {mw(r, 'rms_e1'):>13} {mw(p, 'tv_u', 1, '{:.1f}'):>13} "
              f"{mw(r, 'tv_u', 1, '{:.1f}'):>13} {mw(p, 'max_u', 1, '{:.2f}'):>11} "
              f"{mw(r, 'max_u', 1, '{:.2f}'):>11} {r['J']['worst'] * 1e3:6.2f}{flag}", file=stream)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_bench_law", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--long-trials", type=int, default=100, help="trials of the divergence check (0: none)")
    ap.add_argument("--config", default=None, help="experiment YAML (default: the paper's Section VI)")
    ap.add_argument("--law", default="barrier_rim", help="the law compared with the paper's (barrier)")
    ap.add_argument("--set", dest="sets", action="append", metavar="NAME=VALUE",
                    help="a parameter of the new law (repeatable)")
    ap.add_argument("--out", default=None, help="folder for comparison.json and the run summaries")
    args = ap.parse_args(argv)
    code = results_folder.start(args.out, "pam_bench_law") if args.out else None
    if code is not None:            # before the runs: never into another tool's results folder
        return code
    params = parse_sets(args.sets)
    seeds = args.seeds
    n_new = max(args.trials, args.long_trials)
    print(f"[pam_bench_law] paper's law: {args.trials} trials x {len(seeds)} seeds ...", flush=True)
    paper_runs, t_paper = run_law("barrier", {}, args.trials, seeds, args.config)
    print(f"[pam_bench_law] {args.law}: {n_new} trials x {len(seeds)} seeds ...", flush=True)
    new_runs, t_new = run_law(args.law, params, n_new, seeds, args.config)
    paper = per_trial(paper_runs, args.trials)
    new = per_trial(new_runs, args.trials)
    new_long = per_trial(new_runs, n_new) if args.long_trials else []
    b_eps = paper_runs[0]["b_eps"]
    print_table(paper, new, args.law)
    if args.long_trials > args.trials:
        print(f"\n{args.law}, trials {args.trials}..{n_new - 1} (every 10th): max|e1| mean/worst mrad, TV, max|u|")
        for r in new_long[args.trials - 1::10]:
            print(f"  k={r['k']:3d}  {r['max_e1']['mean'] * 1e3:.3f}/{r['max_e1']['worst'] * 1e3:.3f}  "
                  f"TV {r['tv_u']['mean']:.1f}/{r['tv_u']['worst']:.1f}  max|u| "
                  f"{r['max_u']['mean']:.2f}/{r['max_u']['worst']:.2f}  {r['status']}")
    checks = check_targets(paper, new, new_long, b_eps)
    print("\ntargets (docs/learning-law.md):")
    skipped = [k for k in CHECK_TRIALS if k >= args.trials]
    if skipped:
        print(f"  (accuracy at trials {skipped} not checked: only {args.trials} trials ran)")
    for label, ok, figures in checks:
        print(f"  [{'PASS' if ok else 'FAIL'}] {label}: {figures}")
    print(f"\nwall time: paper's law {t_paper:.1f} s ({args.trials} trials), {args.law} {t_new:.1f} s "
          f"({n_new} trials), {len(seeds)} seeds vectorised; shared machine, rough figures", flush=True)
    if args.out:
        doc = {"seeds": seeds, "law": args.law, "params": params, "paper": paper, "new": new_long or new,
               "checks": [{"target": t, "passed": ok, "figures": f} for t, ok, f in checks]}
        try:
            for name, runs in (("barrier", paper_runs), (args.law, new_runs)):
                for s in runs:
                    write_summary(os.path.join(args.out, name, f"seed_{s['seed']}"), s)
            strict_json.write(os.path.join(durable.make_folder(args.out), "comparison.json"), doc)
        except durable.WriteFailed as exc:
            print(f"[pam_bench_law] stopped: {exc}", file=sys.stderr, flush=True)
            return durable.EXIT_WRITE_FAILED
        print(f"[pam_bench_law] wrote {os.path.join(args.out, 'comparison.json')}")
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
