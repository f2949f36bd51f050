"""The plant simulator: (2)-(4) integrated by fixed-step RK4 with the valve voltages held (ZOH).

One class serves one lane (Python floats: the plant node, a single offline trial) and many
lanes (numpy arrays: seeds advanced together by the batch runner), through
:mod:`pam_core.mathops`.  Randomness depends only on ``(seed, reset index)``: reset ``n``
draws x1(0) = x1_0_base + x1_0_spread rand_2 and the rand_1 sequence of the disturbance from
``SeedSequence([seed, n])``, so the offline runner and the plant node, stepping the same
number of times per trial, see the same numbers.  Joint ``stream`` >= 1 of an arm
(pam_core.arm) draws from ``SeedSequence([seed, n, stream])`` instead: a stream of its own,
while stream 0 (a lone joint, joint 0 of an arm) draws exactly the numbers above.
"""
from __future__ import annotations

import math

import numpy as np

from pam_core.mathops import SCALAR, VECTOR
from pam_core.plant.model import Disturbance, PamParameters

_RAND_BLOCK = 1024


def rk4_step(f, t: float, x: np.ndarray, u, h: float) -> np.ndarray:
    """One classical RK4 step of x' = f(t, x, u) with u held: the reference implementation
    that the inlined step of :class:`PlantSimulator` is tested against."""
    k1 = f(t, x, u)
    k2 = f(t + h / 2, x + h / 2 * k1, u)
    k3 = f(t + h / 2, x + h / 2 * k2, u)
    k4 = f(t + h, x + h * k3, u)
    return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


class PlantSimulator:
    def __init__(self, params: PamParameters | None = None, disturbance: Disturbance | None = None,
                 dt: float = 1e-3, substeps: int = 1, seed: int = 0, seeds=None,
                 x1_0_base: float = 0.7, x1_0_spread: float = 0.1, stream: int = 0):
        """``seeds`` (a sequence) makes a many-lane simulator, one lane per seed; ``stream`` is the
        joint's index in an arm (its draws, see the module docstring)."""
        self.params = params or PamParameters()
        self.params.validate()
        self.disturbance = disturbance or Disturbance()
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.vector = seeds is not None
        self.seeds = [int(s) for s in (seeds if self.vector else [seed])]
        self.xp = VECTOR if self.vector else SCALAR
        self.x1_0_base = float(x1_0_base)
        self.x1_0_spread = float(x1_0_spread)
        if isinstance(stream, bool) or not isinstance(stream, int) or stream < 0:
            raise ValueError(f"stream must be an integer >= 0, got {stream!r}")
        self.stream = stream
        self.resets = 0
        p = self.params
        r, l0, J = p.in_model_units()
        a = r / l0
        # theta'' = kF [u_l f(theta) - u_r f(-theta)] - (b_v/J) omega + d_s, from (2)-(4), with
        # f(theta) = lambda_1 eps_1^2 + lambda_2 eps_1 + lambda_3 = q0 + q1 theta + q2 theta^2
        self._kF = p.delta_0 * r / J
        self._q0 = p.lambda_1 * p.eps_0 ** 2 + p.lambda_2 * p.eps_0 + p.lambda_3
        self._q1 = a * (2.0 * p.lambda_1 * p.eps_0 + p.lambda_2)
        self._q2 = p.lambda_1 * a * a
        self._damp = -p.b_v / J
        self._rand_streams = None
        self._dist_coeffs = self.disturbance.coefficients()
        self._rand_block = None
        self._rand_idx = 0
        zero = np.zeros(len(self.seeds)) if self.vector else 0.0
        self.x1, self.x2 = zero, zero
        self.t = 0.0

    # -- trial start ------------------------------------------------------------------------
    def reset(self):
        """Start trial number ``self.resets``: draw x1(0), set x2(0) = 0; returns x1(0)."""
        n = self.resets
        self.resets += 1
        x1_0, streams = [], []
        joint = [self.stream] if self.stream else []
        for s in self.seeds:
            init_ss, dist_ss = np.random.SeedSequence([s, n, *joint]).spawn(2)
            x1_0.append(self.x1_0_base + self.x1_0_spread * np.random.Generator(np.random.PCG64(init_ss)).random())
            streams.append(np.random.Generator(np.random.PCG64(dist_ss)))
        self._rand_streams = streams
        self._dist_coeffs = self.disturbance.coefficients()   # a changed disturbance applies from here
        self._rand_block = None
        self._rand_idx = 0
        self.t = 0.0
        if self.vector:
            self.x1, self.x2 = np.array(x1_0), np.zeros(len(self.seeds))
        else:
            self.x1, self.x2 = x1_0[0], 0.0
        return self.x1

    def set_state(self, x1, x2) -> None:
        """Place the joint at a given state (tests, a rig's start pose)."""
        self.x1, self.x2 = x1, x2

    def _next_rand(self):
        if self._rand_block is None or self._rand_idx >= _RAND_BLOCK:
            if self._rand_streams is None:
                raise RuntimeError("reset() the simulator before stepping it")
            block = np.stack([g.random(_RAND_BLOCK) for g in self._rand_streams], axis=1)
            self._rand_block = block if self.vector else block[:, 0].tolist()
            self._rand_idx = 0
        v = self._rand_block[self._rand_idx]
        self._rand_idx += 1
        return v

    # -- one control period -----------------------------------------------------------------
    def step(self, u_l, u_r, held_acceleration=None):
        """Advance one control period dt with the voltages held (ZOH); returns (x1, x2).
        ``held_acceleration`` (rad/s^2, None: none) is added to theta'' and held over the period
        like rand_1: an arm's coupling between neighbouring joints (pam_core.arm)."""
        xp = self.xp
        sin, sign = xp.sin, xp.sign
        a_sin, a_sgn, a_rand = self._dist_coeffs
        blk, j = self._rand_block, self._rand_idx
        if blk is not None and j < _RAND_BLOCK:
            rand_1 = blk[j]
            self._rand_idx = j + 1
        else:
            rand_1 = self._next_rand()
        kF, q0, q1, q2, damp = self._kF, self._q0, self._q1, self._q2, self._damp
        A = kF * (u_l - u_r)
        B = kF * (u_l + u_r) * q1
        C = A * q0 + a_rand * rand_1              # the parts of theta'' that are constant over dt
        if held_acceleration is not None:
            C = C + held_acceleration
        Aq2 = A * q2
        h = self.dt / self.substeps
        h2 = 0.5 * h
        h6 = h / 6.0
        th, om = self.x1, self.x2
        for _ in range(self.substeps):
            # RK4, stages inlined: theta'' = A (q0 + q2 th^2) + B th + (damp + a_sin sin th) om
            #                               + a_sgn sgn(th om) + a_rand rand_1
            a1 = C + th * (B + Aq2 * th) + om * (damp + a_sin * sin(th)) + a_sgn * sign(th * om)
            t2, o2 = th + h2 * om, om + h2 * a1
            a2 = C + t2 * (B + Aq2 * t2) + o2 * (damp + a_sin * sin(t2)) + a_sgn * sign(t2 * o2)
            t3, o3 = th + h2 * o2, om + h2 * a2
            a3 = C + t3 * (B + Aq2 * t3) + o3 * (damp + a_sin * sin(t3)) + a_sgn * sign(t3 * o3)
            t4, o4 = th + h * o3, om + h * a3
            a4 = C + t4 * (B + Aq2 * t4) + o4 * (damp + a_sin * sin(t4)) + a_sgn * sign(t4 * o4)
            th = th + h6 * (om + 2.0 * o2 + 2.0 * o3 + o4)
            om = om + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        self.x1, self.x2 = th, om
        self.t += self.dt
        return th, om


def end_stops(sims) -> tuple:
    """Each joint's end stop: |theta| at the edge of its model's range (3), PamParameters.angle_limit()."""
    return tuple(sim.params.angle_limit() for sim in sims)


def step_within_end_stops(plant, sims, stops, u_l, u_r, periods: int = 1) -> None:
    """``periods`` control periods of ``plant`` on the voltages (u_l, u_r) held: a simulated rig's
    mechanical stops.  Before each period, a joint ``sims[j]`` whose state is beyond its end stop
    ``stops[j]`` (:func:`end_stops`), or not finite, is put at that stop at rest (x1 = +-stop, or +stop
    for a non-finite angle; x2 = 0); then ``plant.step(u_l, u_r)``.  ``plant`` is one joint's
    PlantSimulator (``sims`` = (plant,), scalar voltages) or pam_core.arm.ArmPlant (``sims`` its
    simulators, a voltage per joint).  The simulator backends (pam_hardware.sim_backend), pam_fake_device
    and pam_modbus_sim step by it."""
    for _ in range(periods):
        for sim, stop in zip(sims, stops):
            x1, x2 = sim.x1, sim.x2
            if not (math.isfinite(x1) and math.isfinite(x2)) or abs(x1) > stop:
                sim.set_state(math.copysign(stop, x1) if math.isfinite(x1) else stop, 0.0)
        plant.step(u_l, u_r)
