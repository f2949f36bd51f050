"""The PID baseline of Section VI, eq. (77):

    u = lambda_p (x1d - x1) + lambda_i int_0^t (x1d - x1) dtau + lambda_d (x2d - x2)     (77)

with lambda_p = 18.2, lambda_i = 0.5, lambda_d = 10.  The integral is a left Riemann sum on
the control grid.  PID learns nothing: every trial starts from zero integral.
"""
from __future__ import annotations

from pam_core.ilc.controllers.base import Controller, ParamSpec


class PidController(Controller):
    name = "pid"
    PARAMS = (
        ParamSpec("lambda_p", 18.2, "(77) proportional gain", 0.0, 1e4),
        ParamSpec("lambda_i", 0.5, "(77) integral gain", 0.0, 1e4),
        ParamSpec("lambda_d", 10.0, "(77) derivative gain", 0.0, 1e4),
    )
    SIGNALS = ("u",)

    def begin_trial(self, k, reference, x1_0) -> None:
        self.k = k
        self._x1d = self._as_loop(reference.x1d)
        self._x2d = self._as_loop(reference.x2d)
        self._integral = 0.0
        self._start_recording()

    def step(self, i, x1, x2):
        p = self.params
        e_p = self._x1d[i] - x1
        u = p["lambda_p"] * e_p + p["lambda_i"] * self._integral + p["lambda_d"] * (self._x2d[i] - x2)  # (77)
        self._integral = self._integral + e_p * self.spec.dt
        self._rec["u"].append(u)
        return u
