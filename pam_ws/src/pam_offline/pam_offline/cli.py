"""pam_offline: run N trials of plant + reference + controller with no ROS.

    pam_offline --controller {barrier,pd_ilc,pd_ilc_fb,pid} --trials N --seed S --out DIR
                [--config YAML] [--trajectories paper|FILE.yaml] [--set NAME=VALUE ...]
                [--compare] [--trace-format npz|csv] [--force] [--engine auto|kernel|exact]

Writes DIR/summary.json (format in docs/offline.md) and DIR/traces/trial_KKK.npz (an arm, a config
with ``joints:``: docs/arm.md, each joint's summary and traces in DIR/joints/<joint>/); with
``--compare`` also the PID and PD-ILC baselines (each with its own default gains) on the same
seed, in DIR/<controller>/.  A DIR that already holds results is refused unless ``--force``,
which replaces it whole.  Every bad input is one line on stderr and exit status 2, before
trial 0; a write that fails (a full disk) stops the run with one line naming the file and exit
status 4 (pam_core.durable.EXIT_WRITE_FAILED), every file written before it whole.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import shutil
import sys

from pam_core import durable, results_folder, strict_json
from pam_core.ilc.controllers import controller_names
from pam_core.ilc.weights_store import probe_writable
from pam_core.params import quote
from pam_core.reference.trajectories import yaml_load
from pam_core.strict_json import number
from pam_offline.arm_config import ArmConfig, load_arm_config
from pam_offline.arm_runner import run_arm_experiment
from pam_offline.config import ConfigError
from pam_offline.kernel import KERNEL_CONTROLLERS, arm_refusal, run_kernel_experiment
from pam_offline.runner import run_experiment, write_summary

# what marks a folder as results a command wrote (only such a folder is replaced by --force)
RESULT_MARKS = ("summary.json", "traces", "weights", "node_params.yaml", "comparison.json", results_folder.MARKER)
REASON_CHARS = 300       # of a stopped trial's reason in the final line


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
    """Learning at a glance: constraint in every trial, best and last error over [t_delta, T].
    The constraint counts as held in every trial only when every trial also completed: a
    diverged or aborted trial never reads as a kept constraint."""
    trials = summary["trials"]        # (read back from summary.json, a missing metric is null)
    ok = [t for t in trials if t["status"] == "ok"]
    finite = [t for t in trials if math.isfinite(number(t["max_e1"]))]
    best = min(finite, key=lambda t: t["max_e1"]) if finite else None
    stopped = {}
    for t in trials:
        if t["status"] != "ok":
            stopped[t["status"]] = stopped.get(t["status"], 0) + 1
    first_stop = next(({"k": t["k"], "status": t["status"], "reason": t.get("reason", "")}
                       for t in trials if t["status"] != "ok"), None)
    return {
        "controller": summary["controller"], "trials": len(trials), "completed": len(ok),
        "constraint_held_every_trial": bool(trials) and len(ok) == len(trials)
        and all(t["constraint_ok"] for t in trials),
        "stopped": stopped, "first_stop": first_stop,
        "J_max": max((number(t["J"]) for t in trials), default=float("nan")),
        "best_max_e1": best["max_e1"] if best else float("nan"), "best_k": best["k"] if best else None,
        "last_max_e1": number(trials[-1]["max_e1"]) if trials else float("nan"),
        "last_rms_e1": number(trials[-1]["rms_e1"]) if trials else float("nan"),
    }


def verdict(glance: dict) -> str:
    """'yes', or 'NO' with the trials that did not complete (diverged, aborted)."""
    if glance["constraint_held_every_trial"]:
        return "yes"
    stopped = ", ".join(f"{n} {s}" for s, n in sorted(glance.get("stopped", {}).items()))
    return f"NO ({stopped} of {glance['trials']} trials)" if stopped else "NO"


def no_trial_completed(glance: dict) -> str | None:
    """The final line of a run in which no trial completed, with the reason (the first stop), or
    None when some trial did: such a run has no best or last error to print."""
    if glance["completed"]:
        return None
    if not glance["trials"]:
        return f"== {glance['controller']}: no trial completed: no trial ran"
    stop = glance.get("first_stop") or {}
    reason = str(stop.get("reason") or "no reason given")
    reason = reason if len(reason) <= REASON_CHARS else reason[:REASON_CHARS] + "..."
    return (f"== {glance['controller']}: no trial completed (0/{glance['trials']} trials); constraint held in "
            f"every trial: {verdict(glance)}; trial {stop.get('k')} {stop.get('status')}: {reason}")


def print_final(glance: dict, b_eps: float) -> None:
    line = no_trial_completed(glance)
    if line is not None:
        print(line, flush=True)
        return
    print(f"== {glance['controller']}: {glance['completed']}/{glance['trials']} trials completed; "
          f"constraint |eps1| < b_eps = {b_eps} held in every trial: "
          f"{verdict(glance)} (max J = {glance['J_max']:.4f} rad); "
          f"best max|e1| over [t_delta, T] = {_fmt(glance['best_max_e1']).strip()} mrad (trial {glance['best_k']}), "
          f"last = {_fmt(glance['last_max_e1']).strip()} mrad", flush=True)


def arm_progress_printer(label: str, stream=None):
    """The progress line of an arm's trial (its aggregate figures) and J of each joint (on ``stream``,
    default: sys.stdout when made)."""
    stream = stream or sys.stdout
    show_line = progress_printer(label, stream)

    def show(k, n, res, elapsed):
        show_line(k, n, res, elapsed)
        per_joint = "  ".join(f"{e['joint']} {_fmt(e['J']).strip()}" for e in res.metrics["joints"])
        print(f"[{label}]     J per joint (mrad): {per_joint}", file=stream, flush=True)
    return show


def parse_sets(items) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set expects NAME=VALUE, got {quote(item)}")
        name, value = item.split("=", 1)
        out[name.strip()] = yaml_load(value, where=f"--set {quote(item)}")
    return out


def _run(cfg, out, args, progress) -> dict:
    """One run on the engine asked for (auto: the kernel where it covers the controller, for an arm
    every joint's law); the summary says which one ran ("engine")."""
    if isinstance(cfg, ArmConfig):
        engine = "exact" if args.engine == "exact" or arm_refusal(cfg) is not None else "kernel"
        return run_arm_experiment(cfg, out_dir=out, trace_format=args.trace_format, progress=progress,
                                  engine=engine)[0]
    if args.engine != "exact" and cfg.controller in KERNEL_CONTROLLERS:
        return run_kernel_experiment(cfg, out_dir=out, trace_format=args.trace_format, progress=progress)
    summary, _, _ = run_experiment(cfg, out_dir=out, trace_format=args.trace_format, progress=progress)
    summary["engine"] = "exact"
    if out:
        write_summary(out, summary)
    return summary


def prepare_out(path: str, force: bool, keep=(), option: str = "--out", tool: str = "pam_offline") -> None:
    """Make ``path`` a writable, empty results folder of ``tool`` before any work (ConfigError
    otherwise).  A folder of another tool's results is refused, ``force`` or not
    (pam_core.results_folder: ForeignResults, a ValueError).  A folder that already holds entries
    is refused, unless ``force``: then a folder holding results (see RESULT_MARKS) is emptied
    whole, except the entries named in ``keep``; any other non-empty folder is never emptied.
    Writability is probed (write, fsync, remove); the folder is then marked as ``tool``'s.  A folder
    that cannot be made, probed or marked raises durable.WriteFailed naming it."""
    if os.path.lexists(path) and not os.path.isdir(path):
        raise ConfigError(f"{option} {path}: exists and is not a folder")
    results_folder.check(path, tool, option)
    if os.path.isdir(path):
        entries = sorted(os.listdir(path))
        if entries and not force:
            shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
            raise ConfigError(f"{option} {path}: already holds results ({shown}); choose another folder, "
                              f"or --force to replace it whole")
        if entries and not any(e in RESULT_MARKS for e in entries):
            raise ConfigError(f"{option} {path}: not a results folder (none of {', '.join(RESULT_MARKS)}); "
                              f"not replaced even with --force")
        for e in (e for e in entries if e not in keep):
            full = os.path.join(path, e)
            if os.path.isdir(full) and not os.path.islink(full):
                shutil.rmtree(full)
            else:
                os.unlink(full)
    try:
        os.makedirs(path, exist_ok=True)
        probe_writable(path)
        results_folder.mark(path, tool)
    except durable.WriteFailed:
        raise
    except OSError as exc:                      # a write like any other: the tool stops with exit 4
        raise durable.WriteFailed(path, exc) from None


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
    ap.add_argument("--engine", choices=("auto", "kernel", "exact"), default="auto",
                    help="kernel: the compiled kernel (pam_offline.kernel; barrier, barrier_rim, pid); exact: "
                         "the core objects the nodes run; auto (default): kernel where it covers the controller")
    ap.add_argument("--force", action="store_true", help="replace an --out folder that holds results, whole")
    args = ap.parse_args(argv)
    try:
        cfg = load_arm_config(args.config, controller=args.controller, trials=args.trials, seed=args.seed,
                              controller_params=parse_sets(args.set), trajectories=args.trajectories)
        arm = isinstance(cfg, ArmConfig)
        if arm and args.compare:
            raise ConfigError(f"--compare: not for an arm of {len(cfg.names)} joints (docs/arm.md)")
        if arm and args.engine == "kernel" and arm_refusal(cfg) is not None:
            raise ConfigError(f"--engine kernel: {arm_refusal(cfg)} (an arm of {len(cfg.names)} joints; use "
                              "--engine exact or auto)")
        cfg.check_reach()       # every trial's reference (the baselines run the same ones)
        # --compare: the paper's baselines on the same seed, and the paper's law itself beside a variant
        # of it; each with its own default gains (the config's controller.params are the main law's)
        baselines = (("barrier", "pid", "pd_ilc") if cfg.controller != "barrier" and cfg.controller.startswith("barrier")
                     else ("pid", "pd_ilc"))
        runs = [(cfg.controller, cfg, args.out)]
        for name in (baselines if args.compare else ()):
            if name != cfg.controller:
                other = dataclasses.replace(cfg, controller=name, controller_params={})
                other.validate()
                runs.append((name, other, os.path.join(args.out, name) if args.out else None))
        if not arm and args.engine == "kernel" and cfg.controller not in KERNEL_CONTROLLERS:
            raise ConfigError(f"--engine kernel runs {list(KERNEL_CONTROLLERS)}, not {cfg.controller!r} "
                              f"(use --engine exact or auto)")
        if args.out:
            prepare_out(args.out, args.force)
    except durable.WriteFailed as exc:
        print(f"[pam_offline] stopped: {exc}", file=sys.stderr, flush=True)
        return durable.EXIT_WRITE_FAILED
    except (ValueError, OSError) as exc:
        print(f"pam_offline: {exc}", file=sys.stderr)
        return 2
    try:
        glances = {}
        for name, run_cfg, out in runs:
            show = (arm_progress_printer(name) if arm else progress_printer(name))
            summary = _run(run_cfg, out, args, progress=None if args.quiet else show)
            glance = final_summary(summary)
            glances[name] = glance
            print_final(glance, run_cfg.spec.b_eps)
        if args.out and args.compare:
            strict_json.write(os.path.join(args.out, "comparison.json"), glances)
    except durable.WriteFailed as exc:      # the files written before it are whole (pam_core.durable)
        print(f"[pam_offline] stopped: {exc}", file=sys.stderr, flush=True)
        return durable.EXIT_WRITE_FAILED
    if args.out:
        print(f"summary: {os.path.join(args.out, 'summary.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
