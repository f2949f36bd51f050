"""pam_report: the paper's figures and an HTML report from an experiment's results.

    pam_report RESULTS_DIR [--trials 28,29 | --trials last2 | --trials 0-4 | --trials all] [--out DIR]

RESULTS_DIR holds summary.json and traces/ (pam_offline, the three-node experiment) and, when run
with ``pam_offline --compare``, the PID and PD-ILC baselines in pid/ and pd_ilc/.  An arm's
RESULTS_DIR (pam_offline on a ``joints:`` config: docs/arm.md) gives the arm's report, with each
joint's own report in DIR/joints/<joint>/ (pam_report.arm_report).  Writes
DIR/index.html and DIR/*.png (DIR defaults to RESULTS_DIR/report; a folder of another tool's
results is refused, pam_core.results_folder), each whole or not at all.  Exit status 0; 1 when a
chosen trial has no trace (unless summary.json's ``traces`` says the run wrote none: an arm's
pam_experiment) or a trial's status is not one the stack writes (flagged in the report and
on stderr); 2 for results that cannot be read or a bad option; 4 when a write fails (a full disk:
one line naming the file).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import sys
import time

from pam_core import durable, results_folder
from pam_offline.cli import verdict
from pam_report.arm_report import JOINTS_FOLDER, arm_plan, is_arm, joint_folder, load_arm, render_arm_index, report_folder
from pam_report.figures import inside, plan
from pam_report.html_report import render_index
from pam_report.results import load_results, select_trials, shown


def write_report(main_run, baselines, ks, jobs, out: str, args, t0: float, results_dir: str | None = None) -> str:
    """Every figure, then index.html (its path), each through pam_core.durable; the index names
    ``results_dir`` (default: the command's RESULTS_DIR)."""
    current = None
    for i, job in enumerate(jobs):
        if not args.quiet and job.section != current:
            current = job.section
            print(f"[report] {current}", flush=True)
        job.render(out)
        if not args.quiet:
            elapsed = time.perf_counter() - t0
            remaining = elapsed / (i + 1) * (len(jobs) - i - 1)
            print(f"[report]   figure {i + 1:3d}/{len(jobs)}  {job.filename:<40s} {job.paper:<16s}"
                  f" elapsed {elapsed:5.1f}s  remaining {remaining:5.1f}s", flush=True)
    return durable.write_atomic(os.path.join(out, "index.html"),
                                render_index(main_run, baselines, ks, jobs,
                                             os.path.abspath(results_dir or args.results_dir)))


def _stopped(exc) -> int:
    print(f"[pam_report] stopped: {exc}", file=sys.stderr, flush=True)
    return durable.EXIT_WRITE_FAILED


def _refused(exc) -> int:
    print(f"pam_report: {' '.join(str(exc).split())}", file=sys.stderr)
    return 2


def flag_statuses(runs) -> list:
    """(run, its unknown statuses) of the runs that have any, each said on stderr in one line."""
    flagged = [(run, found) for run in runs if (found := run.unknown_statuses())]
    for run, found in flagged:
        listed = ", ".join(f"k={k} {name}={shown(v)!r}" for k, name, v in found[:5])
        listed += ", ..." if len(found) > 5 else ""
        print(f"[report] {shown(run.path)}: {len(found)} trial statuses the stack does not write ({listed}); "
              "flagged in the report", file=sys.stderr)
    return flagged


def learning_line(g: dict) -> str:
    """The final line's learning (the runner's glance): constraint held, best and last max|e1|."""
    return (f"constraint held in every trial: {shown(verdict(g))}; best max|e1| = {g['best_max_e1'] * 1e3:.3f} mrad "
            f"(k={g['best_k']}), last = {g['last_max_e1'] * 1e3:.3f} mrad")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="pam_report", description=__doc__.split("\n\n")[0])
    ap.add_argument("results_dir", help="folder with summary.json and traces/")
    ap.add_argument("--trials", default="last2", help="28,29 | 0-4 | last2 | first3 | all (default last2)")
    ap.add_argument("--out", default=None, help="report folder (default RESULTS_DIR/report)")
    ap.add_argument("--quiet", action="store_true", help="no per-figure progress")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        main_run, baselines = load_results(args.results_dir)
        if is_arm(main_run.summary):
            return report_arm(args, main_run, t0)
        ks = select_trials(args.trials, main_run.ks)
        for run in [main_run, *baselines.values()]:     # every input read and checked before a file is written
            for k in ks:
                run.trace(k)
        out = args.out or os.path.join(args.results_dir, "report")
        if os.path.lexists(out) and not os.path.isdir(out):
            raise ValueError(f"--out {out}: exists and is not a folder")
        jobs = plan(main_run, baselines, ks)
        for job in jobs:
            inside(out, job.filename)                   # names from the results stay in the report folder
        results_folder.claim(out, "pam_report")     # never into another tool's results folder
    except durable.WriteFailed as exc:
        return _stopped(exc)
    except (OSError, ValueError, KeyError) as exc:
        return _refused(exc)
    flagged = flag_statuses([main_run, *baselines.values()])
    missing = [k for k in ks if main_run.trace(k) is None]
    for k in missing:
        print(f"[report] trial k={k}: no trace in {os.path.join(args.results_dir, 'traces')}, skipped",
              file=sys.stderr)
    base = ", ".join(baselines) if baselines else "none"
    print(f"[report] {shown(main_run.controller)}: {len(main_run.trials)} trials, chosen {ks}, baselines: {base}; "
          f"{len(jobs)} figures -> {out}", flush=True)
    try:
        index = write_report(main_run, baselines, ks, jobs, out, args, t0)
    except durable.WriteFailed as exc:
        return _stopped(exc)
    print(f"== report: {len(jobs)} figures, trials {ks}; {learning_line(main_run.glance())}; "
          f"{time.perf_counter() - t0:.1f}s\nindex: {index}", flush=True)
    return 0 if not (missing or flagged) else 1


def _prepare_arm(args, main_run):
    """Everything of an arm's report read, checked and planned before a file is written:
    (arm, ks, out, the arm's jobs, {joint: (its report folder, its jobs)})."""
    arm = load_arm(args.results_dir, main_run)
    ks = select_trials(args.trials, main_run.ks)
    present = {name: run for name, run in zip(arm.names, arm.folders) if run is not None}
    for run in present.values():
        for k in ks:
            run.trace(k)
    out = args.out or os.path.join(args.results_dir, "report")
    if os.path.lexists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out}: exists and is not a folder")
    jobs = arm_plan(arm)
    for job in jobs:
        inside(out, job.filename)
    plans = {name: (report_folder(out, name), plan(run, {}, ks)) for name, run in present.items()}
    for folder, joint_jobs in plans.values():
        for job in joint_jobs:
            inside(folder, job.filename)
    results_folder.claim(out, "pam_report")
    for folder, _ in plans.values():
        results_folder.claim(folder, "pam_report")
    return arm, ks, out, jobs, plans


def report_arm(args, main_run, t0: float) -> int:
    """The report of an arm's results (pam_report.arm_report): each joint's own report in
    REPORT/joints/<joint>/, then the arm's figures and index.html.  Exit statuses as a lone joint's."""
    try:
        arm, ks, out, jobs, plans = _prepare_arm(args, main_run)
    except durable.WriteFailed as exc:
        return _stopped(exc)
    except (OSError, ValueError, KeyError) as exc:
        return _refused(exc)
    runs = {name: run for name, run in zip(arm.names, arm.folders) if run is not None}
    flagged = flag_statuses([main_run, *runs.values()])
    absent = [name for name in arm.names if name not in runs]
    for name in absent:
        print(f"[report] {os.path.join(args.results_dir, 'joints', name)}: no such folder; that joint has no "
              "report of its own", file=sys.stderr)
    no_trace = [(name, k) for name, run in runs.items() for k in ks if run.trace(k) is None]
    traceless = main_run.summary.get("traces")      # a run that writes no traces says so (pam_experiment on an arm)
    if isinstance(traceless, str) and no_trace:
        print(f"[report] no traces ({traceless}): each joint's report has its learning figures only",
              file=sys.stderr)
        no_trace = []
    for name, k in no_trace:
        print(f"[report] {name} trial k={k}: no trace in {os.path.join(joint_folder(args.results_dir, name), 'traces')}"
              ", skipped", file=sys.stderr)
    figures = len(jobs) + sum(len(j) for _, j in plans.values())
    print(f"[report] an arm of {len(arm.names)} joints ({', '.join(arm.names)}): {len(main_run.trials)} trials, "
          f"chosen {ks}; {figures} figures -> {out}", flush=True)
    try:
        reports = {}
        for name, (folder, joint_jobs) in plans.items():
            write_report(runs[name], {}, ks, joint_jobs, folder, args, t0, joint_folder(args.results_dir, name))
            reports[name] = f"{JOINTS_FOLDER}/{name}/index.html"
        for job in jobs:
            job.render(out)
        index = durable.write_atomic(os.path.join(out, "index.html"), render_arm_index(
            arm, jobs, reports, os.path.abspath(args.results_dir),
            _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")))
    except durable.WriteFailed as exc:
        return _stopped(exc)
    print(f"== arm report: {len(arm.names)} joints, {figures} figures, trials {ks}; "
          f"{learning_line(main_run.glance())} (the worst joint's); {time.perf_counter() - t0:.1f}s\n"
          f"index: {index}", flush=True)
    return 0 if not (absent or no_trace or flagged) else 1


if __name__ == "__main__":
    sys.exit(main())
