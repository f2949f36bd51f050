"""index.html of a report: learning at a glance, the per-trial tables (the summary.json values,
exactly, in ``data-value`` attributes; shown in mrad), and every figure, referenced relatively.
Every string from the results is shown cut to pam_report.results.MAX_SHOWN_CHARS (``shown``: the
cells' ``data-value`` too), and a trial status the stack does not write is flagged (its cell of
class ``unknown``, a line below the glance)."""
from __future__ import annotations

import datetime as _dt
import html
import math

from pam_report import loop_health
from pam_report.figures import label
from pam_report.results import STATUS_WORDS, Run, finite, shown

# (summary.json field, column heading, display scale, unit)
COLUMNS = (
    ("k", "k", None, ""),
    ("reference", "reference", None, ""),
    ("x1_0", "x1(0)", 1.0, "rad"),
    ("J", "J = max|ε1| [0,T]", 1e3, "mrad"),
    ("max_e1", "max|e1| [t_δ,T]", 1e3, "mrad"),
    ("rms_e1", "RMS e1 [t_δ,T]", 1e3, "mrad"),
    ("max_e2", "max|e2| [t_δ,T]", 1e3, "mrad/s"),
    ("max_u", "max|u|", 1.0, "V"),
    ("saturated", "saturated samples", None, ""),
    ("constraint_ok", "J < b_ε", None, ""),
    ("status", "status", None, ""),
    ("reason", "reason", None, ""),
)

CSS = """
body { font-family: sans-serif; margin: 1.5em; color: #222; max-width: 1500px; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0 1em 0; }
th, td { border: 1px solid #bbb; padding: 2px 6px; text-align: right; }
th { background: #eee; }
td.text { text-align: left; }
tr.notok td { background: #fde0e0; }
td.no { color: #b00; font-weight: bold; }
td.unknown { color: #b00; font-weight: bold; outline: 2px solid #b00; }
.figs { display: flex; flex-wrap: wrap; gap: 10px; }
figure { margin: 0; width: 640px; }
figure img { width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.8em; }
.glance { font-size: 1.05em; }
"""


def _text(v) -> str:
    """A value from the results as HTML text: ``shown`` (cut to its length), escaped."""
    return html.escape(shown(v))


def _attr_value(v) -> str:
    """The exact value for the data-value attribute: repr of floats (round-trips), JSON booleans;
    a string as ``shown``."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return "" if v is None else shown(v)


def _display(v, scale) -> str:
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan"
        return f"{v * (scale or 1.0):.3f}"
    return "" if v is None else shown(v)


def _mrad(v) -> str:
    return f"{v * 1e3:.3f} mrad" if finite(v) else "nan"


# the two judges of a trial (pam_experiment's entries: docs/safety.md, "One truth per trial")
SIDE_COLUMNS = (
    ("controller_status", "controller's status", None, ""),
    ("controller_reason", "controller's reason", None, ""),
    ("lifecycle_status", "lifecycle's end", None, ""),
    ("lifecycle_reason", "lifecycle's reason", None, ""),
)


def _side_columns(run: Run) -> tuple:
    """The columns of both sides' verdicts when the run's entries carry them."""
    return SIDE_COLUMNS if any("lifecycle_status" in t for t in run.trials) else ()


def _loop_columns(run: Run) -> tuple:
    """The loop-health columns (``loop.<field>``) when the run has loop figures (realtime)."""
    if not any(t.get("loop") for t in run.trials):
        return ()
    return tuple((f"loop.{key}", h, scale, u) for key, h, scale, u in loop_health.LOOP_COLUMNS)


def _cell_value(t: dict, key: str):
    if key.startswith("loop."):
        lp = loop_health.trial_loop(t)
        return None if lp is None else lp[key[5:]]
    return t.get(key)


def trials_table(run: Run, table_id: str, columns: tuple = COLUMNS) -> str:
    columns = columns + _side_columns(run) + _loop_columns(run)
    head = "".join(f"<th>{html.escape(h)}{' (' + u + ')' if u else ''}</th>" for _, h, _, u in columns)
    rows = []
    for t in run.trials:
        cells = []
        for key, _, scale, _ in columns:
            v = _cell_value(t, key)
            cls = []
            if isinstance(v, str):
                cls.append("text")
            if key == "constraint_ok" and v is False:
                cls.append("no")
            if key in STATUS_WORDS and key in t and v not in STATUS_WORDS[key]:
                cls.append("unknown")
            if ((key == "loop.on_time" and v is not None and v < loop_health.TARGET_ON_TIME)
                    or (key == "loop.latency_p99_ms" and v is not None and not v < loop_health.TARGET_P99_MS)):
                cls.append("no")
            cells.append(f'<td data-field="{key}" data-value="{html.escape(_attr_value(v), quote=True)}"'
                         f'{" class=" + chr(34) + " ".join(cls) + chr(34) if cls else ""}>'
                         f"{html.escape(_display(v, scale))}</td>")
        cls = "" if t.get("status") == "ok" else ' class="notok"'
        rows.append(f'<tr data-k="{t["k"]}"{cls}>' + "".join(cells) + "</tr>")
    return (f'<table id="{table_id}" data-controller="{_text(run.controller)}">'
            f"<thead><tr>{head}</tr></thead><tbody>" + "\n".join(rows) + "</tbody></table>")


def learning_cells(g: dict) -> str:
    """A glance's cells (final_summary): the constraint held in every trial, max J, best and last max|e1|."""
    held = g["constraint_held_every_trial"]
    return (f'<td data-field="constraint_held_every_trial" data-value="{_attr_value(held)}"'
            f'{"" if held else " class=no"}>{"yes" if held else "NO"}</td>'
            f'<td data-field="J_max" data-value="{_attr_value(g["J_max"])}">{_mrad(g["J_max"])}</td>'
            f'<td data-field="best_max_e1" data-value="{_attr_value(g["best_max_e1"])}">'
            f'{_mrad(g["best_max_e1"])} (k={g["best_k"]})</td>'
            f'<td data-field="last_max_e1" data-value="{_attr_value(g["last_max_e1"])}">{_mrad(g["last_max_e1"])}</td>')


def glance_table(main: Run, baselines: dict) -> str:
    runs = [main] + list(baselines.values())
    g_main = main.glance()
    rows = []
    for run in runs:
        g = run.glance()
        ratio = (g["last_max_e1"] / g_main["last_max_e1"]
                 if run is not main and finite(g["last_max_e1"]) and finite(g_main["last_max_e1"])
                 and g_main["last_max_e1"] > 0 else None)
        rows.append(
            f'<tr data-controller="{_text(run.controller)}">'
            f'<td class="text">{html.escape(label(run.controller))}</td>'
            f'<td data-field="completed">{g["completed"]}/{g["trials"]}</td>'
            + learning_cells(g) +
            f'<td data-field="last_rms_e1" data-value="{_attr_value(g["last_rms_e1"])}">{_mrad(g["last_rms_e1"])}</td>'
            f'<td>{"—" if ratio is None else f"{ratio:.1f}×"}</td></tr>')
    head = ("<tr><th>controller</th><th>trials ok</th><th>|ε1| &lt; b_ε in every trial</th><th>max J</th>"
            "<th>best max|e1| [t_δ,T]</th><th>last max|e1| [t_δ,T]</th><th>last RMS e1 [t_δ,T]</th>"
            f"<th>last max|e1| / {html.escape(label(main.controller))}'s</th></tr>")
    return f'<table id="glance"><thead>{head}</thead><tbody>' + "\n".join(rows) + "</tbody></table>"


def glance_sentence(main: Run, baselines: dict) -> str:
    g = main.glance()
    b = main.summary["b_eps"]
    parts = [f"{html.escape(label(main.controller))}: the constraint |ε1| &lt; b_ε = {b:g} rad "
             f"<b>{'held in every trial' if g['constraint_held_every_trial'] else 'was NOT held in every trial'}</b> "
             f"(max J = {_mrad(g['J_max'])}); best max|e1| over [t_δ, T] = {_mrad(g['best_max_e1'])} "
             f"(trial {g['best_k']}), last = {_mrad(g['last_max_e1'])}."]
    for run in baselines.values():
        o = run.glance()
        if finite(o["last_max_e1"]) and finite(g["last_max_e1"]) and g["last_max_e1"] > 0:
            cmp = f"{o['last_max_e1'] / g['last_max_e1']:.1f}× that of {html.escape(label(main.controller))}"
        else:
            cmp = "no finite error to compare"
        parts.append(f"{html.escape(label(run.controller))} on the same seed: last max|e1| = {_mrad(o['last_max_e1'])} "
                     f"({cmp}); constraint held in every trial: "
                     f"{'yes' if o['constraint_held_every_trial'] else 'no'}; "
                     f"{o['completed']}/{o['trials']} trials ok.")
    parts.append(loop_sentence(main))
    return "<p class=glance>" + "<br>".join(parts) + "</p>" + unknown_sentence([main, *baselines.values()])


def unknown_sentence(runs: list) -> str:
    """The trials whose status is not a word the stack writes, or nothing when there are none."""
    found = [(run, k, name, v) for run in runs for k, name, v in run.unknown_statuses()]
    if not found:
        return ""
    listed = "; ".join(f"{_text(label(run.controller))} k={k} {name}={_text(v)}" for run, k, name, v in found[:20])
    more = f"; and {len(found) - 20} more" if len(found) > 20 else ""
    return (f'<p id="unknown-statuses" class=glance><strong>Statuses the stack does not write</strong> (status: '
            f'{", ".join(STATUS_WORDS["status"])}; lifecycle: '
            f'{", ".join(w for w in STATUS_WORDS["lifecycle_status"] if w)})'
            f", flagged in the tables: {listed}{more}.</p>")


def loop_sentence(run: Run) -> str:
    """Whether the loop held its target (99.9 % of the periods on time, latency p99 < 1 ms)."""
    v = loop_health.verdict(run.trials)
    if v is None:
        return (f"Loop: no realtime loop figures in this run ({_text(run.summary.get('mode', 'offline'))}"
                "; they come with <code>pam_experiment --mode realtime</code>).")
    target = (f"{loop_health.TARGET_ON_TIME * 100:g} % of the periods on time, latency p99 &lt; "
              f"{loop_health.TARGET_P99_MS:g} ms")
    detail = []
    if v["trials_below_on_time"]:
        detail.append(f"trials below {loop_health.TARGET_ON_TIME * 100:g} % on time: {v['trials_below_on_time']}")
    if v["trials_p99_over"]:
        detail.append(f"trials with p99 &ge; {loop_health.TARGET_P99_MS:g} ms: {v['trials_p99_over']}")
    return (f'<span id="loop-verdict" data-held="{_attr_value(v["held"])}">Loop ({v["trials"]} realtime trials): '
            f"<b>{'held its target' if v['held'] else 'did NOT hold its target'}</b> ({target}): "
            f"{_display(v['on_time'], 100.0)} % on time over the run (worst trial {_display(v['on_time_worst'], 100.0)} %), "
            f"latency p99 {_display(v['latency_p99_ms_median'], 1.0)} ms median, "
            f"{_display(v['latency_p99_ms_worst'], 1.0)} ms worst trial; {v['overruns']} overruns, "
            f"{v['missed']} periods on the previous command"
            + (f" ({'; '.join(detail)})" if detail else "") + ".</span>")


def _figure(job) -> str:
    paper = f" — paper {html.escape(job.paper)}" if job.paper else ""
    return (f'<figure><a href="{html.escape(job.filename)}"><img src="{html.escape(job.filename)}" '
            f'alt="{_text(job.caption)}" loading="lazy"></a>'
            f"<figcaption>{_text(job.caption)}{paper}</figcaption></figure>")


def render_index(main: Run, baselines: dict, ks: list, jobs: list, results_dir: str) -> str:
    s = main.summary
    sections = {}
    for job in jobs:
        sections.setdefault(job.section, []).append(job)
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>pam_ws report — {html.escape(label(main.controller))}, seed {_text(s.get('seed'))}</title>",
        f"<style>{CSS}</style></head><body>",
        f"<h1>{html.escape(label(main.controller))} — {len(main.trials)} trials, seed {_text(s.get('seed'))}</h1>",
        f"<p>Results: <code>{_text(results_dir)}</code>; dt = {_text(s.get('dt'))} s, T = {_text(s.get('T'))} s, "
        f"t_δ = {_text(s['t_delta'])} s, b_ε = {_text(s['b_eps'])} rad; report made {now}. "
        f"Trial k counts from 0 (the paper's 29th and 30th iterations are k = 28 and 29).</p>",
        "<h2>Learning at a glance</h2>",
        glance_sentence(main, baselines),
        glance_table(main, baselines),
        '<div class="figs">' + "".join(_figure(j) for j in sections.pop("learning", [])) + "</div>",
        f"<h2>Trials of {html.escape(label(main.controller))}</h2>",
        trials_table(main, "trials"),
    ]
    for name, run in baselines.items():
        out += [f"<details><summary>Trials of {html.escape(label(run.controller))} (baseline, same seed)</summary>",
                trials_table(run, f"trials-{name}"), "</details>"]
    for k in ks:
        jobs_k = sections.pop(f"trial k={k}", [])
        if not jobs_k:
            out.append(f"<h2 id=\"trial-{k}\">Trial k={k}</h2><p>No trace was written for this trial.</p>")
            continue
        out.append(f'<h2 id="trial-{k}">Trial k={k} (iteration {k + 1})</h2>')
        out.append('<div class="figs">' + "".join(_figure(j) for j in jobs_k) + "</div>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"
