"""The paper's Figs. 2-26 (and a learning curve) for any trials of an experiment, as PNGs.

Every figure is planned first (:func:`plan`: a list of :class:`FigureJob`, file name, caption and
the paper figure it stands for), then drawn (:meth:`FigureJob.render`), so the CLI can show
progress per figure and the HTML report can list exactly what was drawn.  matplotlib's
object API with the Agg canvas: no pyplot state, no display.

Paper figures (Section VI; the paper's "29th iteration" is trial k = 28 here, k counts from 0):
  barrier ILC, per trial: x1 & x1d (2, 9), x2 & x2d (3, 10), e1 & e1* (4, 11), e2 & e2* (5, 12),
                          eps1 (6, 13), eps2 (7, 14), u (8, 15)
  barrier ILC, per run:   J_k = max_[0,T] |eps1| against b_eps (16)
  PD-type ILC:            x1 & x1d (17, 19), x2 & x2d (18, 20), J_ek = max_[t_delta,T] |e1| (21)
  PID:                    x1 & x1d (22), x2 & x2d (23), e1 (24), e2 (25), |e1| (26)
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from typing import Callable

import numpy as np
from matplotlib.figure import Figure

from pam_core import durable
from pam_report import loop_health
from pam_report.results import FIGURE_TEXT_CHARS, Run, shown

DPI = 110
SIZE = (7.0, 3.6)
LABEL = {"barrier": "barrier ILC", "pd_ilc": "PD-type ILC (76)", "pd_ilc_fb": "PD-type ILC + feedback",
         "pid": "PID (77)"}
COLOR = {"barrier": "tab:blue", "pd_ilc": "tab:orange", "pd_ilc_fb": "tab:brown", "pid": "tab:green"}


def label(controller: str) -> str:
    """The controller's name as figures and the report show it (its label, or the name cut to
    pam_report.results.FIGURE_TEXT_CHARS)."""
    return LABEL.get(controller) or shown(controller, FIGURE_TEXT_CHARS)


@dataclass
class FigureJob:
    filename: str                  # relative to the report folder
    section: str                   # "trial k" heading or a run-level heading
    caption: str
    paper: str                     # the paper figure(s) it stands for, "" when none
    draw: Callable[[Figure], None]
    size: tuple = SIZE             # inches

    def render(self, out_dir: str) -> str:
        path = inside(out_dir, self.filename)
        fig = Figure(figsize=self.size, dpi=DPI, layout="constrained")
        self.draw(fig)
        return durable.write_atomic(path, lambda fh: fig.savefig(fh, format="png"))    # whole or none


def safe_name(name: str) -> str:
    """``name`` reduced to a file name: [A-Za-z0-9_.-] only, no leading dot, at most 80 chars."""
    out = re.sub(r"[^A-Za-z0-9_.-]", "_", str(name)).lstrip(".")[:80]
    return out or "_"


def inside(folder: str, filename: str) -> str:
    """The path of ``filename`` in ``folder``, refused (ValueError) unless it resolves inside it."""
    root = os.path.realpath(folder)
    path = os.path.realpath(os.path.join(root, filename))
    if os.path.dirname(path) != root:
        raise ValueError(f"{filename!r}: resolves outside the report folder {root}; refused")
    return path


# -- helpers ----------------------------------------------------------------------------------

def _trial_title(run: Run, k: int) -> str:
    e = run.entry(k) or {}
    status = shown(e.get("status", "?"), FIGURE_TEXT_CHARS)
    tail = "" if status == "ok" else f"  [{status}]"
    return f"{label(run.controller)}, trial k={k} (iteration {k + 1}){tail}"


def _t_delta_line(ax, t_delta: float) -> None:
    ax.axvline(t_delta, color="0.5", lw=0.8, ls=":", label=r"$t_\delta$")


def _legend(ax, **kw) -> None:
    """Outside the axes on the right, so it never hides a curve or the b_eps line."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8, **kw)


def _finish(ax, ylabel: str, title: str, run: Run | None = None, k: int | None = None) -> None:
    """Labels, grid, legend; for a trace of trial k the axis spans [0, T] and, when the trial
    stopped early, a red line marks where."""
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.4, alpha=0.6)
    if run is not None:
        _mark_stop(ax, run, k)
    _legend(ax)


def _mark_stop(ax, run: Run, k: int) -> None:
    T = run.summary.get("T")
    tr, e = run.trace(k), run.entry(k) or {}
    if T:
        ax.set_xlim(0.0, T)
    if e.get("status", "ok") != "ok" and len(tr["t"]):
        ax.axvline(tr["t"][-1], color="tab:red", lw=1.2,
                   label=f"{shown(e['status'], FIGURE_TEXT_CHARS)} at t={tr['t'][-1]:.2f} s")


def _pair(run: Run, k: int, a: str, b: str | None, ylabel: str, names: tuple, what: str,
          t_delta_line: bool = False):
    """Signal ``a`` (solid) and its target ``b`` (dashed) over the trial."""
    def draw(fig: Figure) -> None:
        tr = run.trace(k)
        ax = fig.add_subplot()
        ax.plot(tr["t"], tr[a], color=COLOR.get(run.controller, "tab:blue"), lw=1.2, label=names[0])
        if b is not None:
            ax.plot(tr["t"], tr[b], color="k", lw=1.0, ls="--", label=names[1])
        if t_delta_line:
            _t_delta_line(ax, run.summary["t_delta"])
        _finish(ax, ylabel, f"{what} — {_trial_title(run, k)}", run, k)
    return draw


def _bounded(run: Run, k: int, field: str, ylabel: str, name: str, what: str, absolute: bool = False):
    """A signal with the barrier bound +-b_eps (dashed red)."""
    def draw(fig: Figure) -> None:
        tr = run.trace(k)
        b = run.summary["b_eps"]
        y = np.abs(tr[field]) if absolute else tr[field]
        ax = fig.add_subplot()
        ax.plot(tr["t"], y, color=COLOR.get(run.controller, "tab:blue"), lw=1.2, label=name)
        ax.axhline(b, color="tab:red", lw=1.0, ls="--", label=rf"$b_\varepsilon = {b:g}$")
        if not absolute:
            ax.axhline(-b, color="tab:red", lw=1.0, ls="--")
        _t_delta_line(ax, run.summary["t_delta"])
        _finish(ax, ylabel, f"{what} — {_trial_title(run, k)}", run, k)
    return draw


def _signal(run: Run, k: int, field: str, ylabel: str, name: str, what: str):
    def draw(fig: Figure) -> None:
        tr = run.trace(k)
        ax = fig.add_subplot()
        ax.plot(tr["t"], tr[field], color=COLOR.get(run.controller, "tab:blue"), lw=1.2, label=name)
        ax.axhline(0.0, color="0.3", lw=0.6)
        _t_delta_line(ax, run.summary["t_delta"])
        _finish(ax, ylabel, f"{what} — {_trial_title(run, k)}", run, k)
    return draw


def _control(run: Run, k: int, what: str):
    """u (top) and the two valve voltages u_l, u_r of (1) (bottom)."""
    def draw(fig: Figure) -> None:
        tr = run.trace(k)
        top, bottom = fig.subplots(2, 1, sharex=True)
        top.plot(tr["t"], tr["u"], color=COLOR.get(run.controller, "tab:blue"), lw=1.0, label="$u$")
        top.set_ylabel("u (V)")
        top.set_title(f"{what} — {_trial_title(run, k)}", fontsize=10)
        top.grid(True, lw=0.4, alpha=0.6)
        _mark_stop(top, run, k)
        _legend(top)
        bottom.plot(tr["t"], tr["u_l"], lw=0.9, label="$u_l$")
        bottom.plot(tr["t"], tr["u_r"], lw=0.9, label="$u_r$")
        bottom.set_xlabel("t (s)")
        bottom.set_ylabel("valves (V)")
        bottom.grid(True, lw=0.4, alpha=0.6)
        _legend(bottom)
    return draw


def _metric(run: Run, field: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ks = np.array([t["k"] for t in run.trials])
    v = np.array([t[field] if t[field] is not None else math.nan for t in run.trials], dtype=float)
    bad = np.array([t["status"] != "ok" for t in run.trials])
    return ks, v, bad


def _history(run: Run, field: str, name: str, what: str, ylabel: str):
    """A per-trial figure of merit against b_eps (Figs. 16 and 21); failed trials as red crosses."""
    def draw(fig: Figure) -> None:
        ks, v, bad = _metric(run, field)
        b = run.summary["b_eps"]
        ax = fig.add_subplot()
        ax.plot(ks, v, color=COLOR.get(run.controller, "tab:blue"), lw=1.2, marker="o", ms=3, label=name)
        ax.axhline(b, color="tab:red", lw=1.0, ls="--", label=rf"$b_\varepsilon = {b:g}$")
        if bad.any():
            ax.plot(ks[bad], v[bad], ls="none", marker="x", color="tab:red", ms=6, label="trial not ok")
        ax.set_xlabel("trial k")
        ax.set_ylabel(ylabel)
        ax.set_ylim(bottom=0.0)
        ax.set_title(f"{what} — {label(run.controller)}", fontsize=10)
        ax.grid(True, lw=0.4, alpha=0.6)
        _legend(ax)
    return draw


def _learning_curve(runs: list):
    """max|e1| and RMS of e1 over [t_delta, T] per trial, log scale, every controller."""
    def draw(fig: Figure) -> None:
        ax = fig.add_subplot()
        for run in runs:
            ks, mx, bad = _metric(run, "max_e1")
            _, rms, _ = _metric(run, "rms_e1")
            c = COLOR.get(run.controller, None)
            ax.semilogy(ks, np.where(mx > 0, mx, np.nan), color=c, lw=1.2, marker="o", ms=3,
                        label=rf"{label(run.controller)}: max $|e_1|$")
            ax.semilogy(ks, np.where(rms > 0, rms, np.nan), color=c, lw=1.0, ls="--",
                        label=rf"{label(run.controller)}: RMS $e_1$")
            if bad.any():
                ax.plot(ks[bad], mx[bad], ls="none", marker="x", color="tab:red", ms=6)
        t_delta = runs[0].summary["t_delta"]
        ax.set_xlabel("trial k")
        ax.set_ylabel(rf"$e_1$ over $[t_\delta={t_delta:g}\,$s$, T]$ (rad)")
        ax.set_title("Learning curve (red crosses: trial not ok)", fontsize=10)
        ax.grid(True, which="both", lw=0.4, alpha=0.5)
        _legend(ax)
    return draw


def _compare_e1(runs: list, k: int):
    """e1 of every controller on the same trial (same seed, same x1(0))."""
    def draw(fig: Figure) -> None:
        ax = fig.add_subplot()
        for run in runs:
            tr = run.trace(k)
            if tr is None:
                continue
            ax.plot(tr["t"], tr["e1"], color=COLOR.get(run.controller, None), lw=1.1, label=label(run.controller))
        main = runs[0].trace(k)
        ax.plot(main["t"], main["e1s"], color="k", lw=0.9, ls="--", label="$e_1^*$, eq. (29)")
        _t_delta_line(ax, runs[0].summary["t_delta"])
        lo, hi, clipped = _robust_limits([run.trace(k)["e1"] for run in runs if run.trace(k) is not None])
        ax.set_ylim(lo, hi)
        if runs[0].summary.get("T"):
            ax.set_xlim(0.0, runs[0].summary["T"])
        _finish(ax, "$e_1$ (rad)", f"$e_1$ of every controller, trial k={k} (same seed)"
                + ("; y axis clipped" if clipped else ""))
    return draw


def _robust_limits(series: list) -> tuple[float, float, bool]:
    """y limits that keep every finite sample of the first series and clip wild baselines at 5x it."""
    first = np.asarray(series[0], dtype=float)
    first = first[np.isfinite(first)]
    span = max(float(np.max(np.abs(first))) if first.size else 1.0, 1e-6)
    allv = np.concatenate([np.asarray(s, dtype=float)[np.isfinite(s)] for s in series])
    lo, hi = float(np.min(allv)), float(np.max(allv))
    clipped = lo < -5 * span or hi > 5 * span
    lo, hi = max(lo, -5 * span), min(hi, 5 * span)
    pad = 0.05 * (hi - lo or 1.0)
    return lo - pad, hi + pad, clipped


# -- the plan -------------------------------------------------------------------------------

# The paper's figure of each (controller, kind): the first number stands for the first chosen
# trial (the paper's 29th iteration), the second for the second (30th); run-level ones have one.
PAPER_FIGS = {
    "barrier": {"x1": (2, 9), "x2": (3, 10), "e1": (4, 11), "e2": (5, 12), "eps1": (6, 13), "eps2": (7, 14),
                "u": (8, 15), "J_history": (16,)},
    "pd_ilc": {"x1": (17, 19), "x2": (18, 20), "Je_history": (21,)},
    "pid": {"x1": (22,), "x2": (23,), "e1": (24,), "e2": (25,), "abs_e1": (26,)},
}


def _paper(controller: str, kind: str, ks: list | None = None, k: int | None = None) -> str:
    nums = PAPER_FIGS.get(controller, {}).get(kind)
    if not nums:
        return ""
    i = 0 if k is None else ks.index(k)
    return f"Fig. {nums[i]}" if i < len(nums) else f"cf. Fig{'s' if len(nums) > 1 else ''}. " \
                                                   f"{', '.join(map(str, nums))}"


def _kinds(run: Run, k: int) -> dict:
    """Every per-trial figure kind: caption and drawing."""
    x12 = {
        "x1": ("x1 and x1d", _pair(run, k, "x1", "x1d", "angle (rad)", ("$x_1$", "$x_{1,d}$"),
                                   "$x_1$ and $x_{1,d}$")),
        "x2": ("x2 and x2d", _pair(run, k, "x2", "x2d", "angular velocity (rad/s)", ("$x_2$", "$x_{2,d}$"),
                                   "$x_2$ and $x_{2,d}$")),
    }
    kinds = {
        **x12,
        "e1": ("the error e1 and e1*", _pair(run, k, "e1", "e1s", "$e_1$ (rad)", ("$e_1$", "$e_1^*$, eq. (29)"),
                                             "$e_1$ and $e_1^*$", True)),
        "e2": ("the error e2 and e2*", _pair(run, k, "e2", "e2s", "$e_2$ (rad/s)",
                                             ("$e_2$", "$e_2^*$, eq. (30)"), "$e_2$ and $e_2^*$", True)),
        "eps1": ("ε1 = e1 − e1* with the bound ±b_ε",
                 _bounded(run, k, "eps1", r"$\varepsilon_1$ (rad)", r"$\varepsilon_1$", r"$\varepsilon_1$")),
        "eps2": ("ε2 = e2 − e2*",
                 _signal(run, k, "eps2", r"$\varepsilon_2$ (rad/s)", r"$\varepsilon_2$", r"$\varepsilon_2$")),
        "u": ("the control input u and the valve voltages u_l, u_r of (1)", _control(run, k, "control input")),
        "abs_e1": ("|e1| against b_ε", _bounded(run, k, "e1", "$|e_1|$ (rad)", "$|e_1|$", "$|e_1|$",
                                                absolute=True)),
    }
    if run.controller == "pid":      # Figs. 24-25: PID has no desired error trajectory, the errors alone
        kinds["e1"] = ("the error e1", _signal(run, k, "e1", "$e_1$ (rad)", "$e_1$", "$e_1$"))
        kinds["e2"] = ("the error e2", _signal(run, k, "e2", "$e_2$ (rad/s)", "$e_2$", "$e_2$"))
    return kinds


MAIN_KINDS = ("x1", "x2", "e1", "e2", "eps1", "eps2", "u")           # Figs. 2-8 / 9-15
BASELINE_KINDS = {"pd_ilc": ("x1", "x2"),                           # Figs. 17-20
                  "pid": ("x1", "x2", "e1", "e2", "abs_e1")}         # Figs. 22-26


def _loop_health(run: Run):
    """On time per trial against 99.9 %, and latency p50/p99 per trial against 1 ms (realtime runs)."""
    def draw(fig: Figure) -> None:
        rows = [(t["k"], loop_health.trial_loop(t)) for t in run.trials if t.get("loop")]
        ks = np.array([k for k, _ in rows])

        def col(key):
            return np.array([math.nan if lp[key] is None else float(lp[key]) for _, lp in rows])
        top, bottom = fig.subplots(2, 1, sharex=True)
        top.plot(ks, col("on_time") * 100.0, marker="o", ms=3, lw=1.2, color="tab:blue", label="on time")
        top.axhline(loop_health.TARGET_ON_TIME * 100.0, color="tab:red", ls="--", lw=1.0,
                    label=f"target {loop_health.TARGET_ON_TIME * 100:g} %")
        top.set_ylabel("on time (%)")
        top.set_title(f"Loop health per trial — {label(run.controller)}", fontsize=10)
        bottom.plot(ks, col("latency_p50_ms"), marker="o", ms=3, lw=1.0, color="tab:green", label="latency p50")
        bottom.plot(ks, col("latency_p99_ms"), marker="s", ms=3, lw=1.2, color="tab:orange", label="latency p99")
        bottom.axhline(loop_health.TARGET_P99_MS, color="tab:red", ls="--", lw=1.0,
                       label=f"p99 target {loop_health.TARGET_P99_MS:g} ms")
        bottom.set_ylabel("state → command (ms)")
        bottom.set_ylim(bottom=0.0)
        bottom.set_xlabel("trial k")
        for ax in (top, bottom):
            ax.grid(True, lw=0.4, alpha=0.6)
            _legend(ax)
    return draw


def trial_jobs(run: Run, k: int, ks: list, kinds=MAIN_KINDS) -> list:
    """The figures of trial k of one controller."""
    table = _kinds(run, k)
    return [FigureJob(f"{safe_name(run.controller)}_trial_{k:03d}_{kind}.png", f"trial k={k}",
                      f"{table[kind][0]} during trial k={k} ({label(run.controller)})",
                      _paper(run.controller, kind, ks, k), table[kind][1]) for kind in kinds]


def plan(main: Run, baselines: dict, ks: list) -> list:
    """Every figure of the report, in report order."""
    runs = [main] + list(baselines.values())
    jobs = [
        FigureJob("learning_curve.png", "learning", "Learning curve: max |e1| and RMS of e1 over "
                  "[t_δ, T] per trial, every controller (log scale)", "", _learning_curve(runs)),
        FigureJob(f"{safe_name(main.controller)}_J_history.png", "learning",
                  f"History of J_k = max over [0, T] of |ε1| against b_ε ({label(main.controller)})",
                  _paper(main.controller, "J_history"),
                  _history(main, "J", r"$J_k = \max_{[0,T]}|\varepsilon_1|$", r"History of $J_k$", "$J_k$ (rad)")),
    ]
    if loop_health.verdict(main.trials) is not None:
        jobs.append(FigureJob(f"{main.controller}_loop_health.png", "learning",
                              "Loop health per trial: on time against 99.9 %, state → command latency p50/p99 "
                              f"against 1 ms ({label(main.controller)}, realtime)", "", _loop_health(main)))
    for run in runs:
        if run.controller.startswith("pd_ilc"):
            jobs.append(FigureJob(f"{safe_name(run.controller)}_Je_history.png", "learning",
                                  f"History of J_ek = max over [t_δ, T] of |e1| against b_ε "
                                  f"({label(run.controller)})", _paper(run.controller, "Je_history"),
                                  _history(run, "max_e1", r"$J_{ek} = \max_{[t_\delta,T]}|e_1|$",
                                           r"History of $J_{ek}$", "$J_{ek}$ (rad)")))
    for k in ks:
        if main.trace(k) is None:
            continue
        jobs += trial_jobs(main, k, ks)
        for name, run in baselines.items():
            if run.trace(k) is None:
                continue
            jobs += trial_jobs(run, k, ks, BASELINE_KINDS.get(name, BASELINE_KINDS["pd_ilc"]))
        if any(run.trace(k) is not None for run in baselines.values()):
            jobs.append(FigureJob(f"compare_trial_{k:03d}_e1.png", f"trial k={k}",
                                  f"e1 of every controller during trial k={k}, same seed and x1(0)",
                                  "", _compare_e1(runs, k)))
    return jobs
