"""The report of an arm's results (docs/arm.md): ``pam_offline`` on a ``joints:`` config writes
DIR/summary.json (the arm's entries: the aggregate over the joints, the trial's one verdict and
each joint's entry) and DIR/joints/<joint>/ in a lone joint's layout.  No rclpy.

The arm's report is REPORT/index.html with the figures of every joint's learning (J and
max|e1| per trial, all joints on one figure and a panel per joint), the arm's trials table
(the trial's verdict and the joints that ended it), each joint's table, and a link to each
joint's own report, REPORT/joints/<joint>/ (pam_report on DIR/joints/<joint>/, a lone joint's).

An arm's summary.json is checked as pam_offline writes it (:func:`check_arm`): the joints' names
are joint names (pam_core.arm.JOINT_NAME: they name folders), every trial has one entry per
joint in the order of the names, each entry a lone joint's; anything else is a ReportError (one
line).  A joint's folder that is not DIR/joints/<name> itself (a link out of it), or whose
summary.json names another joint or holds other trials than the arm's entries of that joint, is
refused too.
"""
from __future__ import annotations

import html
import math
import os
from dataclasses import dataclass

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from pam_core.arm import check_joints, joint_label
from pam_core.params import quote
from pam_offline.cli import final_summary
from pam_report.figures import FigureJob, _legend, label
from pam_report.html_report import COLUMNS, CSS, _figure, _mrad, _text, learning_cells, trials_table
from pam_report.results import ReportError, Run, check_summary, load_run

JOINTS_FOLDER = "joints"
# the arm's trials table: a lone joint's columns (pam_report.html_report.COLUMNS) but x1(0) and the
# reference (each joint has its own), headed as the aggregate they hold, and who ended the trial
ARM_HEADINGS = {"J": "J = max|ε1| [0,T], worst joint", "max_e1": "max|e1| [t_δ,T], worst joint",
                "rms_e1": "RMS e1 [t_δ,T] over the joints", "max_e2": "max|e2| [t_δ,T], worst joint",
                "max_u": "max|u|, worst joint", "saturated": "saturated samples, all joints",
                "constraint_ok": "J < b_ε on every joint"}
ARM_COLUMNS = tuple(c for field, heading, scale, unit in COLUMNS if field not in ("x1_0", "reference")
                    for c in ([("ended_by", "ended by", None, "")] if field == "reason" else [])
                    + [(field, ARM_HEADINGS.get(field, heading), scale, unit)])
PANEL_HEIGHT = 2.2          # inches per joint's panel


def is_arm(summary: dict) -> bool:
    """Whether a (checked) summary.json is an arm's: it names its joints."""
    return "joints" in summary


def check_arm(p: str, summary: dict) -> list:
    """The joints' names of an arm's summary.json (already a pam summary: check_summary), or
    ReportError naming what is not as pam_offline writes it."""
    names = summary["joints"]
    if not isinstance(names, list):
        raise ReportError(f"{p}: joints must be a list of joint names")
    try:
        check_joints(names)
    except ValueError as exc:
        raise ReportError(f"{p}: {' '.join(str(exc).split())}") from None
    for i, t in enumerate(summary["trials"]):
        entries = t.get("joints")
        if not isinstance(entries, list) or len(entries) != len(names):
            raise ReportError(f"{p}: trials[{i}].joints must list one entry per joint ({len(names)})")
        for j, e in enumerate(entries):
            if not isinstance(e, dict) or e.get("joint") != names[j]:
                raise ReportError(f"{p}: trials[{i}].joints[{j}] must be the entry of {joint_label(j, names[j])}")
            if e.get("k") != t["k"]:
                raise ReportError(f"{p}: trials[{i}].joints[{j}].k={quote(e.get('k'))} is not the trial's "
                                  f"k={t['k']}")
    for j, name in enumerate(names):            # each joint's entries: a lone joint's
        check_summary(f"{p}: {joint_label(j, name)}", {**summary, "trials": joint_entries(summary, j)})
    return names


def joint_entries(summary: dict, j: int) -> list:
    """Joint j's entries of the arm's trials, as a lone joint's (without their ``joint``)."""
    return [{k: v for k, v in t["joints"][j].items() if k != "joint"} for t in summary["trials"]]


def ended_by(entry: dict, names: list) -> str:
    """The joints that ended an arm's trial, named as its reason names them (``joint 2 (elbow)``)."""
    reason = entry.get("reason") if isinstance(entry.get("reason"), str) else ""
    parts = [part.strip() for part in reason.split("; ")]
    labels = [joint_label(j, n) for j, n in enumerate(names)]
    return ", ".join(lab for lab in labels if any(part.startswith(f"{lab}: ") for part in parts))


def _confined(root: str, name: str) -> str:
    """``root``/``name``, refused (ReportError) unless it resolves to that very entry of ``root``."""
    real_root = os.path.realpath(root)
    path = os.path.realpath(os.path.join(real_root, name))
    if os.path.dirname(path) != real_root or os.path.basename(path) != name:
        raise ReportError(f"{os.path.join(root, name)}: resolves outside {real_root}; refused")
    return path


@dataclass
class ArmResults:
    """An arm's results: its own run (the aggregate entries), its joints, and each joint's folder
    read as a lone joint's run (None when the folder is absent)."""

    path: str
    run: Run
    names: list
    folders: list             # Run of DIR/joints/<name>, or None

    def joint_run(self, j: int) -> Run:
        """Joint j's entries from the arm's summary.json, as a lone joint's run."""
        own = self.folders[j]
        controller = own.controller if own is not None else self.run.controller
        return Run(joint_folder(self.path, self.names[j]),
                   {**self.run.summary, "controller": controller, "trials": joint_entries(self.run.summary, j)})


def joint_folder(results_dir: str, name: str) -> str:
    return os.path.join(results_dir, JOINTS_FOLDER, name)


def load_arm(results_dir: str, run: Run) -> ArmResults:
    """The arm's results of ``run`` (its summary.json, already read): the joints checked, each
    joint's folder read; ReportError for what is not as pam_offline writes it."""
    p = os.path.join(results_dir, "summary.json")
    names = check_arm(p, run.summary)
    folders = []
    for j, name in enumerate(names):
        folder = joint_folder(results_dir, name)
        if not os.path.isdir(folder):
            folders.append(None)
            continue
        _confined(results_dir, JOINTS_FOLDER)
        _confined(os.path.join(results_dir, JOINTS_FOLDER), name)
        own = load_run(folder)
        where = os.path.join(folder, "summary.json")
        if own.summary.get("joint") != name:
            raise ReportError(f"{where}: joint={quote(own.summary.get('joint'))}, not {name!r} "
                              f"({joint_label(j, name)}'s folder)")
        if own.trials != joint_entries(run.summary, j):
            raise ReportError(f"{where}: its trials are not the entries of {joint_label(j, name)} in {p} "
                              "(not one run's results)")
        folders.append(own)
    return ArmResults(results_dir, run, names, folders)


def report_folder(out: str, name: str) -> str:
    """REPORT/joints/<name>, confined to REPORT/joints (ReportError otherwise)."""
    root = os.path.join(out, JOINTS_FOLDER)
    if os.path.lexists(root):
        _confined(out, JOINTS_FOLDER)
        return _confined(root, name)
    return os.path.join(root, name)


# -- figures ------------------------------------------------------------------------------------

def _series(run: Run, field: str) -> tuple:
    ks = np.array([t["k"] for t in run.trials])
    v = np.array([math.nan if t[field] is None else float(t[field]) for t in run.trials], dtype=float)
    return ks, v


def _not_ok(arm: ArmResults) -> np.ndarray:
    return np.array([t["status"] != "ok" for t in arm.run.trials], dtype=bool)


def _all_joints(arm: ArmResults):
    """J (top, against b_eps) and max|e1| over [t_delta, T] (bottom, log) per trial, every joint."""
    def draw(fig: Figure) -> None:
        top, bottom = fig.subplots(2, 1, sharex=True)
        bad = _not_ok(arm)
        for j, name in enumerate(arm.names):
            run = arm.joint_run(j)
            ks, J = _series(run, "J")
            _, mx = _series(run, "max_e1")
            line, = top.plot(ks, J, lw=1.2, marker="o", ms=3, label=name)
            bottom.semilogy(ks, np.where(mx > 0, mx, np.nan), lw=1.2, marker="o", ms=3, color=line.get_color(),
                            label=name)
            if bad.any():
                top.plot(ks[bad], J[bad], ls="none", marker="x", color="tab:red", ms=6)
        b = arm.run.summary["b_eps"]
        top.axhline(b, color="tab:red", lw=1.0, ls="--", label=rf"$b_\varepsilon = {b:g}$")
        top.set_ylim(bottom=0.0)
        top.set_ylabel("$J_k$ (rad)")
        top.set_title(f"Learning of every joint — {label(arm.run.controller)} (red crosses: trial not ok)",
                      fontsize=10)
        bottom.set_ylabel(r"max $|e_1|$ over $[t_\delta, T]$ (rad)")
        bottom.set_xlabel("trial k")
        bottom.xaxis.set_major_locator(MaxNLocator(integer=True))
        for ax in (top, bottom):
            ax.grid(True, which="both", lw=0.4, alpha=0.5)
            _legend(ax)
    return draw


def _panels(arm: ArmResults):
    """A panel per joint: its J and max|e1| over [t_delta, T] per trial against b_eps."""
    def draw(fig: Figure) -> None:
        axes = fig.subplots(len(arm.names), 1, sharex=True, squeeze=False)[:, 0]
        bad = _not_ok(arm)
        b = arm.run.summary["b_eps"]
        for j, (ax, name) in enumerate(zip(axes, arm.names)):
            run = arm.joint_run(j)
            ks, J = _series(run, "J")
            _, mx = _series(run, "max_e1")
            ax.plot(ks, J, lw=1.2, marker="o", ms=3, color="tab:blue", label="$J_k$")
            ax.plot(ks, mx, lw=1.0, marker="s", ms=2.5, color="tab:green", label=r"max $|e_1|$ $[t_\delta,T]$")
            ax.axhline(b, color="tab:red", lw=1.0, ls="--", label=rf"$b_\varepsilon = {b:g}$")
            if bad.any():
                ax.plot(ks[bad], J[bad], ls="none", marker="x", color="tab:red", ms=6, label="trial not ok")
            ax.set_ylim(bottom=0.0)
            ax.set_ylabel("rad")
            ax.set_title(f"{joint_label(j, name)} — {label(run.controller)}", fontsize=9)
            ax.grid(True, lw=0.4, alpha=0.6)
            _legend(ax)
        axes[-1].set_xlabel("trial k")
        axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True))
    return draw


def arm_plan(arm: ArmResults) -> list:
    """The arm's own figures (each joint's report plans its own: pam_report.figures.plan)."""
    return [
        FigureJob("arm_learning.png", "learning", "J and max|e1| over [t_δ, T] per trial, every joint on one "
                  "figure (max|e1| on a log scale)", "", _all_joints(arm), (7.0, 5.4)),
        FigureJob("arm_joints.png", "learning", "A panel per joint: its J and max|e1| over [t_δ, T] per trial "
                  "against b_ε", "", _panels(arm), (7.0, 0.8 + PANEL_HEIGHT * len(arm.names))),
    ]


# -- index.html ---------------------------------------------------------------------------------

def _verdict_run(arm: ArmResults) -> Run:
    """The arm's entries with who ended each trial, for its trials table."""
    trials = [{**{k: v for k, v in t.items() if k != "joints"}, "ended_by": ended_by(t, arm.names)}
              for t in arm.run.trials]
    return Run(arm.path, {**arm.run.summary, "trials": trials})


def joints_table(arm: ArmResults, reports: dict) -> str:
    """Per joint, its learning at a glance (from the arm's summary.json) and a link to its report."""
    rows = []
    for j, name in enumerate(arm.names):
        g = final_summary(arm.joint_run(j).summary)
        link = (f'<a href="{html.escape(reports[name])}">its report</a>' if name in reports
                else "no folder DIR/joints/&lt;joint&gt;/")
        rows.append(
            f'<tr data-joint="{html.escape(name)}"><td class="text">{html.escape(joint_label(j, name))}</td>'
            f'<td data-field="completed" data-value="{g["completed"]}">{g["completed"]}/{g["trials"]}</td>'
            + learning_cells(g) +
            f'<td class="text">{link}</td></tr>')
    head = ("<tr><th>joint</th><th>trials ok</th><th>|ε1| &lt; b_ε in every trial</th><th>max J</th>"
            "<th>best max|e1| [t_δ,T]</th><th>last max|e1| [t_δ,T]</th><th>report</th></tr>")
    return f'<table id="joints"><thead>{head}</thead><tbody>' + "\n".join(rows) + "</tbody></table>"


def render_arm_index(arm: ArmResults, jobs: list, reports: dict, results_dir: str, made: str) -> str:
    """index.html of the arm's report: the arm's verdict, its figures, tables, the joints' reports."""
    s = arm.run.summary
    g = arm.run.glance()
    held = g["constraint_held_every_trial"]
    title = f"{label(arm.run.controller)} — an arm of {len(arm.names)} joints, {len(arm.run.trials)} trials, " \
            f"seed {_text(s.get('seed'))}"
    out = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>pam_ws report — {html.escape(title)}</title>",
        f"<style>{CSS}</style></head><body>", f"<h1>{html.escape(title)}</h1>",
        f"<p>Results: <code>{_text(results_dir)}</code>; joints: {html.escape(', '.join(arm.names))}; "
        f"dt = {_text(s.get('dt'))} s, T = {_text(s.get('T'))} s, t_δ = {_text(s['t_delta'])} s, "
        f"b_ε = {_text(s['b_eps'])} rad; report made {made}. One trial for every joint: a trial that one "
        "joint ends ends for all (docs/arm.md).</p>",
        "<h2>Learning at a glance</h2>",
        f"<p class=glance>The arm: the constraint |ε1| &lt; b_ε <b>{'held in every trial on every joint' if held else 'was NOT held in every trial on every joint'}</b> "
        f"(max J = {_mrad(g['J_max'])}); {g['completed']}/{g['trials']} trials ok; best worst-joint max|e1| over "
        f"[t_δ, T] = {_mrad(g['best_max_e1'])} (trial {g['best_k']}), last = {_mrad(g['last_max_e1'])}.</p>",
        joints_table(arm, reports),
        '<div class="figs">' + "".join(_figure(j) for j in jobs) + "</div>",
        "<h2>Trials of the arm</h2>", trials_table(_verdict_run(arm), "trials", ARM_COLUMNS),
    ]
    for j, name in enumerate(arm.names):
        link = (f' — <a href="{html.escape(reports[name])}">its report</a>' if name in reports else "")
        out += [f'<h2 id="joint-{html.escape(name)}">{html.escape(joint_label(j, name))}{link}</h2>',
                f"<details><summary>Trials of {html.escape(name)}</summary>",
                trials_table(arm.joint_run(j), f"trials-{name}"), "</details>"]
    out.append("</body></html>")
    return "\n".join(out) + "\n"
