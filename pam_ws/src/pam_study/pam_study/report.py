"""The study's report: DIR/index.html with PNG figures beside it, and DIR/aggregate.json.

Per (controller, point), over the seeds: the last trial's max|e1| and RMS over [t_delta, T]
(box plots: the error the learning ends at), the fraction of seeds whose every trial held the
constraint J < b_eps, learning curves (median and 5-95 % band of max|e1| per trial), a heat map
for a two-parameter grid, and the best points by the study's criterion.  An arm's study shows those
of the arm (its aggregate rows) and, per joint, the table of every point, box plots and learning
curves (a panel per joint).
"""
from __future__ import annotations

import csv
import html
import json
import math
import os

import numpy as np

from pam_core import durable
from pam_study import arm_study

STAT = {"median": np.median, "mean": np.mean, "max": np.max, "p95": lambda v: np.percentile(v, 95)}


def load_groups(path: str, params: list, trials: int, joint: str | None = None):
    """(controller, point) -> per-seed arrays: max_e1 and rms_e1 per trial (seeds x trials), and the
    constraint held in every trial (per seed); plus the point's parameter values.  ``joint``: an
    arm's rows of that joint only (its name, or pam_study.arm_study.ARM_ROW for the arm's)."""
    groups = {}
    with open(path) as fh:
        for row in csv.DictReader(fh):
            if joint is not None and row["joint"] != joint:
                continue
            key = (row["controller"], int(row["point"]))
            g = groups.setdefault(key, {"values": {p: row[p] for p in params}, "seeds": {}})
            s = g["seeds"].setdefault(int(row["seed"]), [np.full(trials, np.nan), np.full(trials, np.nan), True])
            k = int(row["k"])
            s[0][k] = float(row["max_e1"])
            s[1][k] = float(row["rms_e1"])
            s[2] = s[2] and row["constraint_ok"] == "1"
    out = {}
    for key, g in groups.items():
        seeds = sorted(g["seeds"])
        out[key] = {"values": g["values"], "seeds": seeds,
                    "max_e1": np.array([g["seeds"][s][0] for s in seeds]),
                    "rms_e1": np.array([g["seeds"][s][1] for s in seeds]),
                    "held": np.array([g["seeds"][s][2] for s in seeds])}
    return out


def _q(v, q):
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if len(v) else float("nan")


def aggregate(groups: dict) -> list:
    rows = []
    for (c, p), g in sorted(groups.items()):
        last = g["max_e1"][:, -1]
        rms = g["rms_e1"][:, -1]
        rows.append({"controller": c, "point": p, **g["values"], "seeds": len(g["seeds"]),
                     "constraint_fraction": float(np.mean(g["held"])),
                     "max_e1_median": _q(last, 50), "max_e1_p95": _q(last, 95),
                     "rms_e1_median": _q(rms, 50), "rms_e1_p95": _q(rms, 95),
                     "max_e1_mean": float(np.nanmean(last)) if np.isfinite(last).any() else float("nan"),
                     "max_e1_max": float(np.nanmax(last)) if np.isfinite(last).any() else float("nan"),
                     "unfinished_runs": int(np.sum(~np.isfinite(last)))})
    return rows


def best_points(rows: list, best: dict, n: int = 5) -> list:
    key = f"{best['metric']}_{best['statistic']}"
    ok = [r for r in rows if r["constraint_fraction"] >= best["constraint_fraction"] and key in r
          and math.isfinite(r[key])]
    return sorted(ok, key=lambda r: r[key])[:n]


def write_report(study, out: str, table: str) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arm = arm_study.is_arm(study.base)
    groups = load_groups(table, study.params, study.trials, arm_study.ARM_ROW if arm else None)
    rows = aggregate(groups)
    # the criterion's statistic for metrics other than max_e1/rms_e1 is computed on demand
    stat_key = f"{study.best['metric']}_{study.best['statistic']}"
    if not all(stat_key in r for r in rows):
        for r in rows:
            if stat_key not in r:
                g = groups[(r["controller"], r["point"])]
                v = g.get(study.best["metric"], g["max_e1"])[:, -1]
                v = v[np.isfinite(v)]
                r[stat_key] = float(STAT[study.best["statistic"]](v)) if len(v) else float("nan")
    figs = []

    def label(c, p):
        vals = groups[(c, p)]["values"]
        return c if not vals else c + "\n" + ", ".join(f"{k.split('.')[-1]}={_short(v)}" for k, v in vals.items())

    keys = sorted(groups)
    shown = keys[:40]
    for metric, title in (("max_e1", "late max|e1| (last trial), mrad"), ("rms_e1", "late RMS e1 (last trial), mrad")):
        fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(shown) + 2), 4.2))
        data = [1e3 * groups[k][metric][:, -1][np.isfinite(groups[k][metric][:, -1])] for k in shown]
        ax.boxplot(data, showfliers=True, flierprops={"markersize": 2})
        ax.set_xticks(range(1, len(shown) + 1), [label(*k) for k in shown], rotation=60, fontsize=7, ha="right")
        ax.set_yscale("log")
        ax.set_title(title + (f" (first {len(shown)} of {len(keys)} groups)" if len(keys) > len(shown) else ""))
        ax.grid(alpha=0.3)
        fig.tight_layout()
        name = f"box_{metric}.png"
        save_png(fig, os.path.join(out, name))
        plt.close(fig)
        figs.append((name, title))
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(shown) + 2), 3.8))
    ax.bar(range(len(shown)), [float(np.mean(groups[k]["held"])) for k in shown])
    ax.set_xticks(range(len(shown)), [label(*k) for k in shown], rotation=60, fontsize=7, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_title("fraction of seeds with J < b_eps in every trial")
    fig.tight_layout()
    save_png(fig, os.path.join(out, "constraint.png"))
    plt.close(fig)
    figs.append(("constraint.png", "constraint held in every trial"))
    fig, ax = plt.subplots(figsize=(7, 4.2))
    _learning_curves(ax, groups, keys[:8], study.trials, label)
    ax.set_yscale("log")
    ax.set_xlabel("trial k")
    ax.set_ylabel("max|e1| over [t_delta, T], mrad")
    ax.set_title("learning curves: median, 5-95 % band over seeds" + (" (first 8 groups)" if len(keys) > 8 else ""))
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_png(fig, os.path.join(out, "learning.png"))
    plt.close(fig)
    figs.append(("learning.png", "learning curves"))
    grid = study.raw.get("grid") or {}
    if len(study.params) == 2 and grid:
        (pa, va), (pb, vb) = list(grid.items())
        for c in study.controllers:
            for what, fmt in (("max_e1_p95", "late max|e1| p95 (mrad)"), ("constraint_fraction", "constraint held")):
                M = np.full((len(va), len(vb)), np.nan)
                for r in rows:
                    if r["controller"] == c:
                        pt = study.points[r["point"]]
                        M[va.index(pt[pa]), vb.index(pt[pb])] = r[what] * (1e3 if what != "constraint_fraction" else 1)
                fig, ax = plt.subplots(figsize=(5.5, 4.2))
                im = ax.imshow(M, origin="lower", aspect="auto", cmap="viridis")
                ax.set_xticks(range(len(vb)), [_short(v) for v in vb])
                ax.set_yticks(range(len(va)), [_short(v) for v in va])
                ax.set_xlabel(pb)
                ax.set_ylabel(pa)
                for i in range(len(va)):
                    for j in range(len(vb)):
                        ax.text(j, i, f"{M[i, j]:.3g}", ha="center", va="center", color="w", fontsize=7)
                fig.colorbar(im, ax=ax)
                ax.set_title(f"{c}: {fmt}")
                fig.tight_layout()
                name = f"heat_{c}_{what}.png"
                save_png(fig, os.path.join(out, name))
                plt.close(fig)
                figs.append((name, f"{c}: {fmt}"))
    joint_rows = {}
    if arm:
        per_joint = {name: load_groups(table, study.params, study.trials, name) for name in study.base.names}
        joint_rows = {name: [{"joint": name, **r} for r in aggregate(g)] for name, g in per_joint.items()}
        figs += _joint_figures(plt, out, study, per_joint, label)
    best = best_points(rows, study.best)
    found = {"study": study.name, "criterion": study.best, "groups": rows, "best": best}
    if arm:
        found["joints"] = joint_rows
    durable.write_atomic(os.path.join(out, "aggregate.json"), json.dumps(found, indent=1))
    crit = (f"lowest {study.best['statistic']} over seeds of the last trial's {study.best['metric']}, among points "
            f"whose fraction of seeds holding the constraint in every trial is >= {study.best['constraint_fraction']}")
    cols = ["controller", "point", *study.params, "seeds", "constraint_fraction", "max_e1_median", "max_e1_p95",
            "rms_e1_median", "rms_e1_p95", "unfinished_runs"]
    parts = [f"<!doctype html><meta charset=utf-8><title>{html.escape(study.name)}</title>",
             "<style>body{font-family:sans-serif;max-width:1200px}td,th{padding:2px 8px;text-align:right}"
             "table{border-collapse:collapse}tr:nth-child(even){background:#f2f2f2}</style>",
             f"<h1>Study {html.escape(study.name)}</h1>",
             f"<p>{len(study.controllers)} controller(s) x {len(study.points)} point(s) x {len(study.seeds)} seeds "
             f"x {study.trials} trials (T = {study.base.spec.T:g} s, b_eps = {study.base.spec.b_eps:g}); "
             f"spread per seed: {html.escape(json.dumps(study.spread)) or 'none'}. Table: "
             f"<a href=results.csv>results.csv</a>; errors in mrad are of the last trial over [t_delta, T].</p>",
             f"<h2>Best points</h2><p>Criterion: {html.escape(crit)}.</p>", _table(best, cols),
             "<h2>Every point</h2>", _table(rows, cols)]
    if arm:
        parts[4:4] = [f"<p>An arm of {len(study.base.names)} joints ({html.escape(', '.join(study.base.names))}), "
                      "each run on the exact path: the tables and figures without a joint are the arm's (per trial the "
                      "worst joint's J and max|e1|, the RMS over the joints of their RMS e1, the constraint held on "
                      "every joint); the joints' own follow (docs/arm.md).</p>"]
        parts += ["<h2>Every point, per joint</h2>",
                  _table([r for name in study.base.names for r in joint_rows[name]], ["joint", *cols])]
    for name, title in figs:
        parts.append(f"<h3>{html.escape(title)}</h3><img src='{name}' alt='{html.escape(title)}'>")
    return durable.write_atomic(os.path.join(out, "index.html"), "\n".join(parts))


def _learning_curves(ax, groups: dict, keys: list, trials: int, label) -> None:
    """Per group, the median and 5-95 % band over seeds of max|e1| (mrad) per trial."""
    k_axis = np.arange(trials)
    for key in keys:
        v = 1e3 * groups[key]["max_e1"]
        med = np.nanmedian(v, axis=0)
        lo, hi = np.nanpercentile(v, 5, axis=0), np.nanpercentile(v, 95, axis=0)
        line, = ax.plot(k_axis, med, label=label(*key).replace("\n", " "))
        ax.fill_between(k_axis, lo, hi, color=line.get_color(), alpha=0.15)


def _joint_figures(plt, out: str, study, per_joint: dict, label) -> list:
    """An arm's per-joint figures: a panel per joint of the last trial's max|e1| per group (box
    plots) and of the learning curves; [(file name, title)]."""
    names = list(per_joint)
    keys = sorted(per_joint[names[0]])
    shown = keys[:40]
    figs = []
    fig, axes = plt.subplots(len(names), 1, figsize=(max(6, 0.6 * len(shown) + 2), 1.0 + 2.6 * len(names)),
                             squeeze=False, sharex=True)
    for ax, name in zip(axes[:, 0], names):
        groups = per_joint[name]
        ax.boxplot([1e3 * groups[k]["max_e1"][:, -1][np.isfinite(groups[k]["max_e1"][:, -1])] for k in shown],
                   showfliers=True, flierprops={"markersize": 2})
        ax.set_yscale("log")
        ax.set_title(f"{name}: late max|e1| (last trial), mrad", fontsize=9)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xticks(range(1, len(shown) + 1), [label(*k) for k in shown], rotation=60, fontsize=7, ha="right")
    fig.tight_layout()
    save_png(fig, os.path.join(out, "box_joints_max_e1.png"))
    plt.close(fig)
    figs.append(("box_joints_max_e1.png", "per joint: late max|e1| (last trial), mrad"
                 + (f" (first {len(shown)} of {len(keys)} groups)" if len(keys) > len(shown) else "")))
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 1.0 + 2.6 * len(names)), squeeze=False, sharex=True)
    for ax, name in zip(axes[:, 0], names):
        _learning_curves(ax, per_joint[name], keys[:8], study.trials, label)
        ax.set_yscale("log")
        ax.set_ylabel("max|e1|, mrad")
        ax.set_title(f"{name}: median, 5-95 % band over seeds", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    axes[-1, 0].set_xlabel("trial k")
    fig.tight_layout()
    save_png(fig, os.path.join(out, "learning_joints.png"))
    plt.close(fig)
    figs.append(("learning_joints.png", "per joint: learning curves (max|e1| over [t_delta, T])"
                 + (" (first 8 groups)" if len(keys) > 8 else "")))
    return figs


def save_png(fig, path: str) -> str:
    """``fig`` as a PNG at ``path``, whole or not at all (pam_core.durable.write_atomic)."""
    return durable.write_atomic(path, lambda fh: fig.savefig(fh, format="png", dpi=90))


def _short(v) -> str:
    try:
        return f"{float(v):.4g}"
    except (TypeError, ValueError):
        return str(v)


def _table(rows, cols) -> str:
    def cell(r, c):
        v = r.get(c, "")
        if isinstance(v, float) and c.startswith(("max_e1", "rms_e1")):
            return f"{v * 1e3:.3f}"
        if isinstance(v, float):
            return f"{v:.4g}"
        return html.escape(str(v))
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{cell(r, c)}</td>" for c in cols) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"
