"""Arimoto's P-type iterative learning control with a forgetting factor, in parallel with a PD
feedback: a learning law written against the public interface only (docs/extending.md shows it whole).

    u_k(t)      = v_k(t) + kp e_k(t) + kd (x2d - x2)_k(t)          applied in trial k
    v_{k+1}(t)  = (1 - gamma) v_k(t) + phi e_k(t + dt)              learned after trial k

with e = x1d - x1 and v_0 = 0: the P-type update of S. Arimoto, S. Kawamura, F. Miyazaki,
"Bettering operation of robots by learning", J. Robotic Systems 1 (2), 1984, with the forgetting
factor gamma of S. Arimoto, T. Naniwa, H. Suzuki, "Robustness of P-type learning control with a
forgetting factor for robotic motions", IEEE CDC 1990 (gamma = 0: the law without forgetting).
The input at t acts on the error at t + dt, so the last sample a trial reached keeps its v.
"""
from __future__ import annotations

import numpy as np

from pam_core.ilc.controllers import Controller, ParamSpec


class ArimotoController(Controller):
    name = "arimoto"
    PARAMS = (
        ParamSpec("phi", 5.0, "learning gain on the angle error one sample ahead", 0.0, 1e4),
        ParamSpec("gamma", 0.2, "forgetting factor: the share of the learned input dropped each trial", 0.0, 1.0),
        ParamSpec("kp", 18.2, "feedback gain on the angle error", 0.0, 1e4),
        ParamSpec("kd", 10.0, "feedback gain on the velocity error", 0.0, 1e4),
    )
    SIGNALS = ("u", "v")

    def __init__(self, params, spec, lanes=None):
        super().__init__(params, spec, lanes)
        self._v = self._zeros_profile()                       # v_0 = 0

    def begin_trial(self, k, reference, x1_0) -> None:
        self.k = k
        self._x1d_arr = reference.x1d
        self._x1d, self._x2d = self._as_loop(reference.x1d), self._as_loop(reference.x2d)
        self._ff = self._as_loop(self._v)
        self._x1 = []
        self._start_recording()

    def step(self, i, x1, x2):
        v = self._ff[i]
        u = v + self.params["kp"] * (self._x1d[i] - x1) + self.params["kd"] * (self._x2d[i] - x2)
        self._x1.append(x1)
        self._rec["u"].append(u)
        self._rec["v"].append(v)
        return u

    def end_trial(self, learn=True, reached=None) -> None:
        super().end_trial(learn, reached)
        n = len(self._x1)
        if n < 2:
            return
        x1d = self._x1d_arr[:n, None] if self.vector else self._x1d_arr[:n]
        e = x1d - np.asarray(self._x1)
        new = self._v.copy()
        new[:n - 1] = (1.0 - self.params["gamma"]) * self._v[:n - 1] + self.params["phi"] * e[1:]
        if self.vector:         # each lane learns what it ran: its own `reached`, its own `learn`
            last = np.full(self.lanes, n) if reached is None else np.asarray(reached)
            ran = np.arange(len(new))[:, None] < last[None, :] - 1
            keep = np.broadcast_to(np.asarray(learn, dtype=bool), (self.lanes,))[None, :] & ran
            self._v = np.where(keep, new, self._v)
        elif learn:
            self._v = new

    def memory(self) -> dict:
        return {"v": self._v.copy()}

    def load_memory(self, arrays: dict, last_trial: int) -> None:
        v = np.asarray(arrays["v"], dtype=float)
        if v.shape != self._v.shape:
            raise ValueError(f"v has shape {v.shape}, this controller needs {self._v.shape}")
        self._v, self.k = v.copy(), last_trial
