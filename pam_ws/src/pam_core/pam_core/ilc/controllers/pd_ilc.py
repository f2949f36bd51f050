"""The PD-type ILC with forgetting factor of Section VI, eq. (76), and a feedback variant.

    u_{k+1}(t) = lambda_f u_{k0} + (1 - lambda_f) u_k(t)
                 + l_p (x1d - x1_k)(t) + l_d (x2d - x2_k)(t)                             (76)

with lambda_f = 2^-(k+1), u_{k0} = 0.5, l_p = l_d = 5, and u_0(t) = u_{k0}.
``pd_ilc`` is (76) as printed: within a trial the input is the stored profile, with no
feedback; the plant (6) is open-loop unstable (u_o xi_1 > 0), so expect divergence.
``pd_ilc_fb`` adds the current-trial feedback kp_fb (x1d - x1) + kd_fb (x2d - x2) and learns
(76) from the input actually applied.  The reference in (76) is that of trial k: when the
reference changes from trial to trial (74), the profile learned on one is applied to the other,
as in the paper.
"""
from __future__ import annotations

import numpy as np

from pam_core.ilc.controllers.base import Controller, ParamSpec


class PdIlcController(Controller):
    name = "pd_ilc"
    feedback = False
    PARAMS = (
        ParamSpec("u_k0", 0.5, "(76) preset input u_{k0}", -100.0, 100.0),
        ParamSpec("l_p", 5.0, "(76) learning gain on the angle error", 0.0, 1e4),
        ParamSpec("l_d", 5.0, "(76) learning gain on the velocity error", 0.0, 1e4),
        ParamSpec("forgetting_base", 2.0, "(76) lambda_f = base^-(k+1); the paper uses 2", 1.0, 1e3),
    )
    SIGNALS = ("u", "u_ff")
    learns_from_diverged = True

    def __init__(self, params, spec, lanes=None):
        super().__init__(params, spec, lanes)
        self._u_ff = self._zeros_profile() + self.params["u_k0"]   # u_0(t) = u_{k0}

    def begin_trial(self, k, reference, x1_0) -> None:
        self.k = k
        self._x1d_arr, self._x2d_arr = reference.x1d, reference.x2d
        self._x1d = self._as_loop(reference.x1d)
        self._x2d = self._as_loop(reference.x2d)
        self._ff = self._as_loop(self._u_ff)
        self._x1_rec, self._x2_rec = [], []
        self._start_recording()

    def _feedback(self, e_p, e_d):
        return 0.0

    def step(self, i, x1, x2):
        e_p = self._x1d[i] - x1
        e_d = self._x2d[i] - x2
        u_ff = self._ff[i]
        u = u_ff + self._feedback(e_p, e_d)
        self._x1_rec.append(x1)
        self._x2_rec.append(x2)
        self._rec["u"].append(u)
        self._rec["u_ff"].append(u_ff)
        return u

    def end_trial(self, learn=True, reached=None) -> None:
        super().end_trial(learn, reached)
        n = len(self._x1_rec)
        if n == 0:
            return
        p = self.params
        lam_f = p["forgetting_base"] ** (-(self.k + 1))
        x1 = np.asarray(self._x1_rec)
        x2 = np.asarray(self._x2_rec)
        u_k = np.asarray(self._rec["u"])
        x1d = self._x1d_arr[:n]
        x2d = self._x2d_arr[:n]
        if self.vector:
            x1d, x2d = x1d[:, None], x2d[:, None]
        new = self._u_ff.copy()
        # (76) on the samples the trial reached; past an early stop the profile keeps its value
        new[:n] = lam_f * p["u_k0"] + (1.0 - lam_f) * u_k + p["l_p"] * (x1d - x1) + p["l_d"] * (x2d - x2)
        if self.vector:
            keep = np.broadcast_to(np.asarray(learn, dtype=bool), (self.lanes,))[None, :]
            if reached is not None:   # each lane: the samples it ran before it stopped
                keep = keep & (np.arange(len(new))[:, None] < np.asarray(reached)[None, :])
            self._u_ff = np.where(keep, new, self._u_ff)
        elif learn:
            self._u_ff = new

    def memory(self) -> dict:
        return {"u_ff": self._u_ff.copy()}

    def load_memory(self, arrays: dict, last_trial: int) -> None:
        u = np.asarray(arrays["u_ff"], dtype=float)
        if u.shape != self._u_ff.shape:
            raise ValueError(f"u_ff has shape {u.shape}, this controller needs {self._u_ff.shape}")
        self._u_ff = u.copy()
        self.k = last_trial


class PdIlcFeedbackController(PdIlcController):
    name = "pd_ilc_fb"
    feedback = True
    PARAMS = PdIlcController.PARAMS + (
        ParamSpec("kp_fb", 5.0, "current-trial feedback gain on the angle error", 0.0, 1e4),
        ParamSpec("kd_fb", 5.0, "current-trial feedback gain on the velocity error", 0.0, 1e4),
    )

    def _feedback(self, e_p, e_d):
        return self.params["kp_fb"] * e_p + self.params["kd_fb"] * e_d
