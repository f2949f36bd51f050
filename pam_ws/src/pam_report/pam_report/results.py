"""An experiment's results as written by ``pam_offline`` (and the three-node experiment): a folder
with ``summary.json`` and ``traces/trial_KKK.npz`` (or ``.csv``), optionally with the baselines of
``pam_offline --compare`` in ``pid/`` and ``pd_ilc/`` next to it.  No rclpy, no matplotlib.

A summary.json of another schema and a trace that is not a pam trace raise :class:`ReportError`
(a ValueError, one line) when read; ``pam_report`` reads everything before it writes a file.
A trial status that is not one the stack writes (:func:`unknown_statuses`) is flagged, and every
string of the results a report shows is cut to MAX_SHOWN_CHARS (:func:`shown`).
"""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field

from pam_core.trial_lifecycle import END_PHASES, SUMMARY_STATUSES
from pam_offline.cli import final_summary
from pam_offline.runner import TRACE_FIELDS, load_trace
from pam_core.params import quote

BASELINES = ("barrier", "pd_ilc", "pid")   # barrier: the paper's law beside an improved one
MAX_SUMMARY_BYTES = 256 << 20
MAX_TRIALS = 1_000_000
MAX_SHOWN_CHARS = 200       # of any one string from the results, in the report and on the console
FIGURE_TEXT_CHARS = 40      # of one in a figure's title or legend (matplotlib lays a long one out for minutes)
# the words each status field of a trial may hold (the stack's vocabulary; null: that side said nothing)
STATUS_WORDS = {"status": SUMMARY_STATUSES, "controller_status": SUMMARY_STATUSES + (None,),
                "lifecycle_status": END_PHASES + (None,)}


def shown(v, limit: int = MAX_SHOWN_CHARS) -> str:
    """``str(v)`` as a report shows it: at most ``limit`` characters, a longer one cut there with
    an ellipsis and its length (``abc… (10485760 characters)``)."""
    text = v if isinstance(v, str) else str(v)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}… ({len(text)} characters)"


def unknown_statuses(trials: list) -> list:
    """(k, field, value) of every status field of ``trials`` holding a word the stack does not write
    (STATUS_WORDS; a field a trial lacks is not counted)."""
    return [(t["k"], name, t[name]) for t in trials for name, words in STATUS_WORDS.items()
            if name in t and t[name] not in words]


class ReportError(ValueError):
    """Results that cannot be reported: not a pam summary.json, or a corrupt trace."""


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_summary(p: str, summary) -> dict:
    """``summary`` as a pam summary.json, or ReportError saying what differs."""
    if not isinstance(summary, dict):
        raise ReportError(f"{p}: not a JSON object (not a pam summary.json)")
    for key in ("controller", "b_eps", "t_delta", "trials"):
        if key not in summary:
            raise ReportError(f"{p}: no '{key}' (not a pam summary.json)")
    if not isinstance(summary["controller"], str) or not summary["controller"]:
        raise ReportError(f"{p}: controller must be a non-empty string")
    for key in ("b_eps", "t_delta"):
        if not _is_number(summary[key]) or not math.isfinite(summary[key]) or summary[key] <= 0:
            raise ReportError(f"{p}: {key}={quote(summary[key])} must be a positive number")
    trials = summary["trials"]
    if not isinstance(trials, list) or len(trials) > MAX_TRIALS:
        raise ReportError(f"{p}: trials must be a list (at most {MAX_TRIALS})")
    seen = set()
    for i, t in enumerate(trials):
        if not isinstance(t, dict):
            raise ReportError(f"{p}: trials[{i}] is not an object")
        k = t.get("k")
        if isinstance(k, bool) or not isinstance(k, int) or k < 0 or k in seen:
            raise ReportError(f"{p}: trials[{i}].k={quote(k)} must be a new integer >= 0")
        seen.add(k)
        if not isinstance(t.get("status"), str):
            raise ReportError(f"{p}: trials[{i}].status must be a string")
        for key in ("J", "max_e1", "rms_e1"):
            if not _is_number(t.get(key)):
                raise ReportError(f"{p}: trials[{i}].{key}={quote(t.get(key))} must be a number")
        if not isinstance(t.get("constraint_ok"), bool):
            raise ReportError(f"{p}: trials[{i}].constraint_ok must be true or false")
    return summary


@dataclass
class Run:
    """One controller's run: its summary.json and where its traces are."""

    path: str
    summary: dict
    _traces: dict = field(default_factory=dict, repr=False)

    @property
    def controller(self) -> str:
        return self.summary["controller"]

    @property
    def trials(self) -> list:
        return self.summary["trials"]

    @property
    def ks(self) -> list:
        return [t["k"] for t in self.trials]

    def entry(self, k: int) -> dict | None:
        for t in self.trials:
            if t["k"] == k:
                return t
        return None

    def trace_path(self, k: int) -> str | None:
        for ext in ("npz", "csv"):
            p = os.path.join(self.path, "traces", f"trial_{k:03d}.{ext}")
            if os.path.isfile(p):            # regular files only (a FIFO is never opened)
                return p
        return None

    def trace(self, k: int) -> dict | None:
        """The trace of trial k (every field of TRACE_FIELDS, 1-D numbers of one length), None
        when it was not written; ReportError when it is not a pam trace."""
        if k not in self._traces:
            p = self.trace_path(k)
            tr = None
            if p:
                if os.path.getsize(p) > MAX_SUMMARY_BYTES:
                    raise ReportError(f"{p}: {os.path.getsize(p)} bytes, over {MAX_SUMMARY_BYTES}; refused")
                try:
                    tr = load_trace(p)
                except Exception as exc:       # noqa: BLE001 - whatever a corrupt file raises in numpy
                    raise ReportError(f"{p}: not a readable trace ({type(exc).__name__}: "
                                      f"{' '.join(str(exc).split())[:200]})") from None
                missing = [f for f in TRACE_FIELDS if f not in tr]
                if missing:
                    raise ReportError(f"{p}: trace lacks {', '.join(missing)}")
                lengths = {getattr(tr[f], "shape", None) for f in TRACE_FIELDS}
                if len(lengths) != 1 or any(getattr(tr[f], "ndim", 0) != 1 or tr[f].dtype.kind not in "fiu"
                                            for f in TRACE_FIELDS):
                    raise ReportError(f"{p}: trace fields are not 1-D numbers of one length")
            self._traces[k] = tr
        return self._traces[k]

    def unknown_statuses(self) -> list:
        """(k, field, value) of the statuses not of the stack's vocabulary (:func:`unknown_statuses`)."""
        return unknown_statuses(self.trials)

    def glance(self) -> dict:
        """Learning at a glance (the offline runner's own final summary)."""
        return final_summary(self.summary)


def load_run(path: str) -> Run:
    p = os.path.join(path, "summary.json")
    if not os.path.isfile(p):
        raise ReportError(f"{p}: no such file (not a results folder)")
    if os.path.getsize(p) > MAX_SUMMARY_BYTES:
        raise ReportError(f"{p}: over {MAX_SUMMARY_BYTES} bytes; refused")
    try:
        with open(p, encoding="utf-8") as fh:
            summary = json.load(fh)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ReportError(f"{p}: not valid JSON ({type(exc).__name__})") from None
    return Run(path, check_summary(p, summary))


def load_results(results_dir: str) -> tuple[Run, dict]:
    """The main run and the baselines present beside it ({name: Run})."""
    main = load_run(results_dir)
    baselines = {}
    for name in BASELINES:
        sub = os.path.join(results_dir, name)
        if name != main.controller and os.path.isfile(os.path.join(sub, "summary.json")):
            baselines[name] = load_run(sub)
    return main, baselines


def select_trials(spec: str, available: list) -> list:
    """The trials named by ``spec``: ``28,29``, ``0-4,10``, ``last2``, ``first3`` or ``all``.

    Raises ValueError for a trial that is not in ``available``.
    """
    avail = sorted(available)
    spec = spec.strip().lower()
    if spec == "all":
        return avail
    m = re.fullmatch(r"(last|first)(\d+)", spec)
    if m:
        n = int(m.group(2))
        if n < 1:
            raise ValueError(f"--trials {spec}: need at least one trial")
        return avail[-n:] if m.group(1) == "last" else avail[:n]
    out = []
    for part in spec.split(","):
        part = part.strip()
        rng = re.fullmatch(r"(\d+)-(\d+)", part)
        if rng:
            lo, hi = int(rng.group(1)), int(rng.group(2))
            out.extend(range(lo, hi + 1))
        elif re.fullmatch(r"\d+", part):
            out.append(int(part))
        else:
            raise ValueError(f"--trials: cannot read {quote(part)} (use e.g. 28,29 or 0-4 or last2 or all)")
    missing = [k for k in out if k not in avail]
    if missing:
        raise ValueError(f"--trials: no trial {missing} in the results (trials {avail[0]}..{avail[-1]})"
                         if avail else "--trials: the results hold no trials")
    return sorted(dict.fromkeys(out))


def finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)
