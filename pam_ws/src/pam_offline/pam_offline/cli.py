"""pam_offline: run N trials of plant + reference + controller with no ROS.

    pam_offline --controller {barrier,pd_ilc,pd_ilc_fb,pid} --trials N --seed S --out DIR
                [--config YAML] [--trajectories paper|FILE.yaml] [--set NAME=VALUE ...]
                [--compare] [--trace-format npz|csv]

Writes DIR/summary.json (format in docs/offline.md) and DIR/traces/trial_KKK.npz; with
``--compare`` also the PID and PD-ILC baselines on the same seed, in DIR/<controller>/.
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import yaml

from pam_core import strict_json
from pam_core.ilc.controllers import controller_names
from pam_core.strict_json import number
from pam_offline.config import load_config
from pam_offline.runner import run_experiment


def _fmt(v: float | None, scale: float = 1e3) -> str:
    v = number(v)
    return "nan" if not math.isfinite(v) else f"{v * scale:8.3f}"


def progress_printer(label: str, stream=sys.stdout):
    def show(k, n, res, elapsed):
        m = res.metrics
        remaining = elapsed / (k + 1) * (n - k - 1)
        flag = "" if res.status == "ok" else f"  [{res.status}: {res.reason}]"
        print(f"[{label}] trial {k + 1:3d}/{n}  J={_fmt(m['J'])} mrad  max|e1|[t_d,T]={_fmt(m['max_e1'])} mrad"
              f"  rms={_fmt(m['rms_e1'])} mrad  max|u|={m['max_u']:7.3f}  "
              f"elapsed {elapsed:6.1f}s  remaining {remaining:6.1f}s{flag}", file=stream, flush=True)
    return show


def final_summary(summary: dict) -> dict:
    """Learning at a glance: constraint in every trial, best and last error over [t_delta, T]."""
    trials = summary["trials"]        # (read back from summary.json, a missing metric is null)
    ok = [t for t in trials if t["status"] == "ok"]
    finite = [t for t in trials if math.isfinite(number(t["max_e1"]))]
    best = min(finite, key=lambda t: t["max_e1"]) if finite else None
    return {
        "controller": summary["controller"], "trials": len(trials), "completed": len(ok),
        "constraint_held_every_trial": all(t["constraint_ok"] for t in trials),
        "J_max": max((number(t["J"]) for t in trials), default=float("nan")),
        "best_max_e1": best["max_e1"] if best else float("nan"), "best_k": best["k"] if best else None,
        "last_max_e1": number(trials[-1]["max_e1"]) if trials else float("nan"),
        "last_rms_e1": number(trials[-1]["rms_e1"]) if trials else float("nan"),
    }


def print_final(glance: dict, b_eps: float) -> None:
    print(f"== {glance['controller']}: {glance['completed']}/{glance['trials']} trials completed; "
          f"constraint |eps1| < b_eps = {b_eps} held in every trial: "
          f"{'yes' if glance['constraint_held_every_trial'] else 'NO'} (max J = {glance['J_max']:.4f} rad); "
          f"best max|e1| over [t_delta, T] = {_fmt(glance['best_max_e1']).strip()} mrad (trial {glance['best_k']}), "
          f"last = {_fmt(glance['last_max_e1']).strip()} mrad", flush=True)


def parse_sets(items) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SystemExit(f"--set expects NAME=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        out[name] = yaml.safe_load(value)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_offline", description=__doc__.split("\n\n")[0])
    ap.add_argument("--controller", choices=controller_names(), default=None)
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--out", default=None, help="output folder (summary.json, traces/)")
    ap.add_argument("--config", default=None, help="experiment YAML (see docs/offline.md)")
    ap.add_argument("--trajectories", default=None, help="'paper' or a trajectory-set YAML")
    ap.add_argument("--set", action="append", metavar="NAME=VALUE", help="controller parameter")
    ap.add_argument("--compare", action="store_true",
                    help="also run pid and pd_ilc (and, for a variant of the barrier law, barrier) on the same seed")
    ap.add_argument("--trace-format", choices=("npz", "csv"), default="npz")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, controller=args.controller, trials=args.trials, seed=args.seed,
                          controller_params=parse_sets(args.set), trajectories=args.trajectories)
    except (ValueError, OSError) as exc:
        print(f"pam_offline: {exc}", file=sys.stderr)
        return 2
    # --compare: the paper's baselines on the same seed, and the paper's law itself beside a variant of it
    baselines = ("barrier", "pid", "pd_ilc") if cfg.controller != "barrier" and cfg.controller.startswith("barrier") \
        else ("pid", "pd_ilc")
    runs = [cfg.controller] + ([c for c in baselines if c != cfg.controller] if args.compare else [])
    glances = {}
    for name in runs:
        run_cfg = cfg if name == cfg.controller else load_config(
            args.config, controller=name, trials=cfg.trials, seed=cfg.seed, trajectories=args.trajectories)
        out = args.out if name == cfg.controller else (os.path.join(args.out, name) if args.out else None)
        summary, _, _ = run_experiment(run_cfg, out_dir=out, trace_format=args.trace_format,
                                       progress=None if args.quiet else progress_printer(name))
        glance = final_summary(summary)
        glances[name] = glance
        print_final(glance, run_cfg.spec.b_eps)
    if args.out and args.compare:
        path = os.path.join(args.out, "comparison.json")
        strict_json.write(path, glances)
    if args.out:
        print(f"summary: {os.path.join(args.out, 'summary.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
