"""Replaying recorded trials through a fresh controller, to check what was learned (no ROS).

A learning controller's memory after a run depends only on the samples it was given in the
trials it learned from.  For each such trial k that is: its reference (x1d, x2d, dx2d), the
measured x1(0) passed to ``begin_trial``, and the measured (x1_i, x2_i) passed to ``step(i, .)``
for i = 0 .. n-1.  Replaying them in order,

    ctrl = make_controller(name, params, spec)
    for each recorded trial that teaches (learns_from(ctrl, status)):
        ctrl.begin_trial(k, reference, x1_0); ctrl.step(i, x1_i, x2_i) for each sample; ctrl.end_trial(True)

gives the memory the run should have stored, whatever the timing of the run was: the plant,
the clock, dropped messages and restarts only decide *which* samples a trial saw, and those are
recorded.  Trials that do not teach (aborted, interrupted, never begun) are **not fed at all**,
so a replay equal to the stored weights proves that they left the memory untouched.

The ILC node records exactly these: its trace (pam/ilc/trace) has the x1, x2 of every sample it
computed (a sample whose state never arrived is computed with the state interpolated between
the last measured one and the next, and recorded so) and the reference samples it was given, its summary k, x1_0 and the status.
The offline runner's traces hold the same x1, x2 (pam_offline.runner.run_trial).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator

import numpy as np

from pam_core.ilc.controllers import make_controller
from pam_core.ilc.trial import learns_from
from pam_core.reference.trajectories import ReferenceSamples
from pam_core.strict_json import number


@dataclass
class RecordedTrial:
    """What a controller was given in trial k (``u``: what it answered, optional, checked)."""

    k: int
    status: str
    x1_0: float
    x1: np.ndarray
    x2: np.ndarray
    reference: ReferenceSamples
    u: np.ndarray | None = None


class ReplayError(ValueError):
    """A recorded trial that cannot be replayed as recorded (the record is inconsistent)."""


def recorded_trial(summary: dict, columns: dict, spec) -> RecordedTrial:
    """A :class:`RecordedTrial` from the ILC node's per-trial output: its summary (``k``,
    ``status``, ``x1_0``, ``reference``) and its trace columns (``x1``, ``x2``, ``u`` and the
    reference ``x1d``, ``x2d``, ``dx2d`` of the computed samples; pam_contract.contract.trace_from)."""
    n = len(columns["x1"])
    missing = [f for f in ("x1", "x2", "x1d", "x2d", "dx2d") if f not in columns]
    if missing:
        raise ReplayError(f"trial {summary['k']}: the trace lacks {missing}")
    ref = ReferenceSamples(spec.t[:n], np.asarray(columns["x1d"], dtype=float), np.asarray(columns["x2d"], dtype=float),
                           np.asarray(columns["dx2d"], dtype=float), summary.get("reference", ""))
    return RecordedTrial(k=int(summary["k"]), status=str(summary["status"]), x1_0=number(summary["x1_0"]),
                         x1=np.asarray(columns["x1"], dtype=float), x2=np.asarray(columns["x2"], dtype=float),
                         reference=ref, u=np.asarray(columns["u"], dtype=float) if "u" in columns else None)


def replay(controller: str, params: dict | None, spec, trials: Iterable[RecordedTrial]) -> Iterator[tuple]:
    """Feed ``trials`` (in the order given) to a fresh controller; yields ``(k, taught, memory)``
    after each one (``taught``: whether it was fed; ``memory``: a copy of the memory then).

    A trial that teaches must replay as it ran: a controller fault, or (with ``u`` recorded) an
    input that differs from the recorded one, raises :class:`ReplayError` naming the sample."""
    ctrl = make_controller(controller, params, spec)
    for tr in trials:
        n = len(tr.x1)
        taught = bool(learns_from(ctrl, tr.status)) and n > 0
        if taught:
            if len(tr.x2) != n or (tr.u is not None and len(tr.u) != n):
                raise ReplayError(f"trial {tr.k}: x1, x2, u have {n}, {len(tr.x2)}, "
                                  f"{None if tr.u is None else len(tr.u)} samples")
            ctrl.begin_trial(tr.k, tr.reference, float(tr.x1_0))
            recorded_u = None if tr.u is None else tr.u.tolist()
            for i, (x1, x2) in enumerate(zip(tr.x1.tolist(), tr.x2.tolist())):
                u = ctrl.step(i, x1, x2)
                if ctrl.fault is not None:
                    raise ReplayError(f"trial {tr.k} (status {tr.status}): controller fault at sample {i} "
                                      f"in the replay: {ctrl.fault}")
                if recorded_u is not None and u != recorded_u[i]:
                    raise ReplayError(f"trial {tr.k}: sample {i} replays to u = {u!r}, "
                                      f"the record says {recorded_u[i]!r}")
            ctrl.end_trial(learn=True)
        yield tr.k, taught, ctrl.memory()


def replay_memory(controller: str, params: dict | None, spec, trials: Iterable[RecordedTrial]) -> dict:
    """The memory (name -> array) after replaying ``trials``, see :func:`replay`."""
    memory = make_controller(controller, params, spec).memory()
    for _, _, memory in replay(controller, params, spec, trials):
        pass
    return memory


def memory_difference(stored: dict, replayed: dict) -> dict:
    """Largest absolute difference per memory entry (name -> float; inf for a shape mismatch).

    An entry on one side only is compared with zeros: every learned profile starts at zero, and a
    controller may create a blank one when a trial that does not teach begins (``barrier_rim``
    makes the profiles of a reference when it first meets it)."""
    out = {}
    for name in sorted(set(stored) | set(replayed)):
        a = stored.get(name)
        b = replayed.get(name)
        a = np.zeros_like(b, dtype=float) if a is None else np.asarray(a, dtype=float)
        b = np.zeros_like(a, dtype=float) if b is None else np.asarray(b, dtype=float)
        out[name] = float(np.max(np.abs(a - b))) if a.shape == b.shape and a.size else (
            0.0 if a.shape == b.shape else float("inf"))
    return out
