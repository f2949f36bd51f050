"""What pam_live forwards, ROS-free: the decimated per-sample record of the loop and the loop
health drawn from /diagnostics (the bridge node is a shell over these).

The loop record of sample i joins what three messages say about it: the ILC's state (``i``,
eps1, u and the valve voltages, pam/ilc/state), the measured angle x1 of the same stamp
(pam/joint_state) and the reference x1d(i) of the running trial (pam/reference).  One sample in
``decimate`` is forwarded (100 Hz of a 1 kHz loop by default): a plot needs no more, and the
bridge must never load the machine that runs the loop.
"""
from __future__ import annotations

import math

import numpy as np

LOOP_FIELDS = ("k", "i", "t", "x1", "x1d", "e1", "eps1", "b_eps", "neg_b_eps", "u", "u_l", "u_r")


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


class LoopRecords:
    """Joins and decimates the per-sample messages of the running trial."""

    def __init__(self, decimate: int, b_eps: float | None = None, keep: int = 512):
        if decimate < 1:
            raise ValueError(f"decimate={decimate}: must be >= 1")
        self.decimate, self.b_eps, self.keep = int(decimate), b_eps, keep
        self.k, self.dt_ns = None, None
        self._x1 = {}                    # stamp -> x1 of the most recent states
        self._held = []                  # (k, i, x1, fields) waiting for the reference of their trial
        self.seen = self.sent = 0

    def on_status(self, status: dict) -> None:
        if status.get("phase") == "running":
            self.k = int(status["k"])
            self.dt_ns = int(round(float(status["dt"]) * 1e9))

    def on_reference(self, k: int, x1d, t=None) -> list:
        """The reference of trial k; returns the records of k held back until it arrived (a reliable
        latched message can reach this process after the first best-effort states of its trial)."""
        self.reference = (int(k), np.asarray(x1d, dtype=float), None if t is None else np.asarray(t, dtype=float))
        held, self._held = [f for f in self._held if f[0] == int(k)], [f for f in self._held if f[0] > int(k)]
        return [rec for rec in (self._complete(*h) for h in held) if rec is not None]

    def on_joint_state(self, stamp_ns: int, x1: float) -> None:
        # every recent state, by stamp: the controller's sample index counts from the first state at or
        # after start_ns, which need not be start_ns itself, so the join is by stamp, not by index
        self._x1[stamp_ns] = x1
        if len(self._x1) > self.keep:
            self._x1.pop(next(iter(self._x1)))

    def on_controller_state(self, stamp_ns: int, fields: dict) -> dict | None:
        """The record of this sample when it is one of the forwarded ones, else None."""
        self.seen += 1
        i = int(fields.get("i", -1))
        # the ILC's record names its trial and the state it was given; a record without "k" leans on
        # the status and on the joint state of the same stamp (which may arrive after it)
        k = int(fields["k"]) if "k" in fields else self.k
        if i < 0 or i % self.decimate or k is None:
            return None
        x1 = self._x1.pop(stamp_ns, None)
        if "x1" in fields:
            x1 = fields["x1"]
        ref = getattr(self, "reference", None)
        if ref is None or ref[0] < k:
            if len(self._held) < self.keep:
                self._held.append((k, i, x1, fields))
            return None
        return self._complete(k, i, x1, fields)

    def _complete(self, k: int, i: int, x1, fields: dict) -> dict | None:
        ref = getattr(self, "reference", None)
        if ref is None or ref[0] != k:
            return None
        x1d = float(ref[1][i]) if i < len(ref[1]) else None
        if ref[2] is not None and i < len(ref[2]):
            t = float(ref[2][i])
        else:
            t = i * self.dt_ns * 1e-9 if self.dt_ns else None
        rec = {"k": k, "i": i, "t": t, "x1": x1, "x1d": x1d,
               "e1": x1 - x1d if x1 is not None and x1d is not None else None,
               "eps1": fields.get("eps1"), "b_eps": self.b_eps,
               "neg_b_eps": -self.b_eps if self.b_eps is not None else None,
               "u": fields.get("u"), "u_l": fields.get("valve_left"), "u_r": fields.get("valve_right")}
        self.sent += 1
        return {key: (_num(v) if isinstance(v, float) else v) for key, v in rec.items()}


def _value(text: str):
    try:
        v = float(text)
    except ValueError:
        return text
    return v if math.isfinite(v) else None


def health_record(statuses) -> dict:
    """{node: {"level", "message", <key>: value}} from /diagnostics statuses
    ``(name, level, message, {key: text})`` named ``"<node>: <task>"``: numbers as numbers."""
    out = {}
    for name, level, message, values in statuses:
        node = name.split(":", 1)[0].strip() or name
        out[node] = {"level": int(level), "message": message, **{k: _value(v) for k, v in values.items()}}
    return out
