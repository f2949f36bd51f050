"""An experiment's results as written by ``pam_offline`` (and the three-node experiment): a folder
with ``summary.json`` and ``traces/trial_KKK.npz`` (or ``.csv``), optionally with the baselines of
``pam_offline --compare`` in ``pid/`` and ``pd_ilc/`` next to it.  No rclpy, no matplotlib.
"""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field

from pam_offline.cli import final_summary
from pam_offline.runner import TRACE_FIELDS, load_trace

BASELINES = ("barrier", "pd_ilc", "pid")   # barrier: the paper's law beside an improved one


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
            if os.path.isfile(p):
                return p
        return None

    def trace(self, k: int) -> dict | None:
        """The trace of trial k (every field of TRACE_FIELDS), None when it was not written."""
        if k not in self._traces:
            p = self.trace_path(k)
            tr = load_trace(p) if p else None
            if tr is not None:
                missing = [f for f in TRACE_FIELDS if f not in tr]
                if missing:
                    raise ValueError(f"{p}: trace lacks {', '.join(missing)}")
            self._traces[k] = tr
        return self._traces[k]

    def glance(self) -> dict:
        """Learning at a glance (the offline runner's own final summary)."""
        return final_summary(self.summary)


def load_run(path: str) -> Run:
    p = os.path.join(path, "summary.json")
    with open(p) as fh:
        summary = json.load(fh)
    for key in ("controller", "b_eps", "t_delta", "trials"):
        if key not in summary:
            raise ValueError(f"{p}: no '{key}' (not a pam summary.json)")
    return Run(path, summary)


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
            raise ValueError(f"--trials: cannot read {part!r} (use e.g. 28,29 or 0-4 or last2 or all)")
    missing = [k for k in out if k not in avail]
    if missing:
        raise ValueError(f"--trials: no trial {missing} in the results (trials {avail[0]}..{avail[-1]})"
                         if avail else "--trials: the results hold no trials")
    return sorted(dict.fromkeys(out))


def finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)
