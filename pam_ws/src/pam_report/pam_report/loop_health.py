"""Loop health of a realtime run, from summary.json's per-trial ``loop`` figures (the plant's:
pam/plant/loop, copied by pam_experiment): on time (the command reached the plant before its next
tick), state -> command latency p50/p99, overruns, periods run on the previous command; and
whether the loop held its target (docs/interfaces.md): >= 99.9 % of the periods on time over the
run and latency p99 < 1 ms in every trial.  Lockstep and offline runs have no loop figures."""
from __future__ import annotations

import math

TARGET_ON_TIME = 0.999
TARGET_P99_MS = 1.0
# (field, column heading, display scale, unit) of the report's per-trial loop columns
LOOP_COLUMNS = (
    ("on_time", "on time", 100.0, "%"),
    ("latency_p50_ms", "latency p50", 1.0, "ms"),
    ("latency_p99_ms", "latency p99", 1.0, "ms"),
    ("overruns", "overruns", None, ""),
    ("missed", "periods on the previous command", None, ""),
    ("missed_run_max", "longest run of them", None, ""),
    ("e1_at_missed_run", "max|e1| there", 1e3, "mrad"),
)


def _num(v) -> float:
    return math.nan if v is None else float(v)


def trial_loop(trial: dict) -> dict | None:
    """The loop columns of one summary entry (None without loop figures).  ``missed`` (periods the
    plant ran on the previous command) is derived from on_time and samples where not recorded."""
    loop = trial.get("loop")
    if not loop:
        return None
    out = {key: loop.get(key) for key, *_ in LOOP_COLUMNS}
    if out["missed"] is None and loop.get("samples") is not None and loop.get("on_time") is not None:
        out["missed"] = int(round(loop["samples"] * (1.0 - loop["on_time"])))
    out["samples"] = loop.get("samples")
    return out


def verdict(trials: list) -> dict | None:
    """Over the trials with loop figures: on time over all their periods, the worst trial, the
    p99 latencies, and whether the loop held its target; None when no trial has loop figures."""
    loops = [(t["k"], lp) for t in trials if (lp := trial_loop(t)) is not None]
    if not loops:
        return None
    samples = sum(lp["samples"] or 0 for _, lp in loops)
    on_time = (sum(_num(lp["on_time"]) * (lp["samples"] or 0) for _, lp in loops) / samples
               if samples else math.nan)
    p99 = [_num(lp["latency_p99_ms"]) for _, lp in loops]
    late = [k for k, lp in loops if not _num(lp["on_time"]) >= TARGET_ON_TIME]
    slow = [k for (k, _), v in zip(loops, p99) if not v < TARGET_P99_MS]
    finite_p99 = [v for v in p99 if math.isfinite(v)]
    return {"trials": len(loops), "on_time": on_time,
            "on_time_worst": min(_num(lp["on_time"]) for _, lp in loops),
            "latency_p99_ms_worst": max(finite_p99) if finite_p99 else math.nan,
            "latency_p99_ms_median": sorted(finite_p99)[len(finite_p99) // 2] if finite_p99 else math.nan,
            "overruns": sum(int(lp["overruns"] or 0) for _, lp in loops),
            "missed": sum(int(lp["missed"] or 0) for _, lp in loops),
            "trials_below_on_time": late, "trials_p99_over": slow,
            "held": bool(on_time >= TARGET_ON_TIME and not slow)}
