"""The Gaussian RBF layer of (38) on X = [x1, x2, x1d, x2d, dx2d].

    psi_j(X) = exp(-||X - c_j||^2 / (2 b_j^2)),  j = 1..m                            (38)

The paper asks for m = 5 centres "evenly spaced on [-2, 2] x [-2, 2]" for a 5-D input; the
default layout (``diagonal``) reads that as c_j = (-2 + j) * [1, 1, 1, 1, 1], j = 0..4: five
points evenly spaced on [-2, 2] along the diagonal of the input box (docs/paper-notes.md).
Any (m, 5) array of centres can be given instead.

Because x1d, x2d, dx2d are known for the whole trial before it starts, the 1 kHz loop uses
    ||X - c_j||^2 = x1^2 + x2^2 - 2 (c_j1 x1 + c_j2 x2) + R(t) - 2 D_j(t) + ||c_j||^2
where R = x1d^2 + x2d^2 + dx2d^2 and D_j = c_j3 x1d + c_j4 x2d + c_j5 dx2d are precomputed,
and, folding the width in, evaluates
    psi_j = exp(a_j (x1^2 + x2^2) + b1_j x1 + b2_j x2 + K_j(t))
    a_j = -1 / (2 b_j^2),  b1_j = c_j1 / b_j^2,  b2_j = c_j2 / b_j^2,
    K_j(t) = -(R(t) - 2 D_j(t) + ||c_j||^2) / (2 b_j^2)        (K precomputed per trial).
"""
from __future__ import annotations

import numpy as np

INPUT_DIM = 5
LAYOUTS = ("diagonal", "axis_x1x2")


def centres_for(layout: str, m: int = 5, low: float = -2.0, high: float = 2.0) -> np.ndarray:
    """Centre layouts for the 5-D input.

    ``diagonal``: c_j = v_j [1, 1, 1, 1, 1] with v_j evenly spaced on [low, high].
    ``axis_x1x2``: a square grid on the (x1, x2) plane (the other coordinates 0); m must be
    a perfect square (e.g. 25 for 5 x 5).
    """
    if layout == "diagonal":
        if m < 1:
            raise ValueError("need m >= 1 centres")
        v = np.linspace(low, high, m) if m > 1 else np.array([0.5 * (low + high)])
        return np.repeat(v[:, None], INPUT_DIM, axis=1)
    if layout == "axis_x1x2":
        n = int(round(np.sqrt(m)))
        if n * n != m:
            raise ValueError(f"layout axis_x1x2 needs a square m, got {m}")
        g = np.linspace(low, high, n)
        c = np.zeros((m, INPUT_DIM))
        c[:, 0] = np.repeat(g, n)
        c[:, 1] = np.tile(g, n)
        return c
    raise ValueError(f"unknown centre layout {layout!r} (one of {LAYOUTS})")


def activations(X: np.ndarray, centres: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """(38) evaluated directly, for arrays X of shape (..., 5): the reference for tests."""
    d2 = np.sum((np.asarray(X)[..., None, :] - centres) ** 2, axis=-1)
    return np.exp(-d2 / (2.0 * widths ** 2))


class RbfLayer:
    """Centres and widths, plus the per-trial precomputation described in the module doc."""

    def __init__(self, centres: np.ndarray, widths):
        self.centres = np.asarray(centres, dtype=float)
        if self.centres.ndim != 2 or self.centres.shape[1] != INPUT_DIM:
            raise ValueError(f"centres must have shape (m, {INPUT_DIM}), got {self.centres.shape}")
        m = self.centres.shape[0]
        self.widths = np.broadcast_to(np.asarray(widths, dtype=float), (m,)).copy()
        if np.any(self.widths <= 0.0):
            raise ValueError("RBF widths must be > 0")
        self.m = m
        c = self.centres
        # per-centre constants of the expansion (module doc), as Python floats for the scalar loop
        inv2b2 = 1.0 / (2.0 * self.widths ** 2)
        self._inv2b2 = inv2b2
        self._cc = np.sum(c * c, axis=1)
        self.a = (-inv2b2).tolist()
        self.b1 = (2.0 * inv2b2 * c[:, 0]).tolist()
        self.b2 = (2.0 * inv2b2 * c[:, 1]).tolist()
        # the same as (m, 1) columns, for many lanes at once
        self.a_col, self.b1_col, self.b2_col = (np.asarray(v)[:, None] for v in (self.a, self.b1, self.b2))

    def reference_terms(self, x1d, x2d, dx2d):
        """R(t) (shape (N,)) and D_j(t) (shape (m, N)) for one trial's reference."""
        R = x1d * x1d + x2d * x2d + dx2d * dx2d
        c = self.centres
        D = c[:, 2:3] * x1d[None, :] + c[:, 3:4] * x2d[None, :] + c[:, 4:5] * dx2d[None, :]
        return R, D

    def exponent_offsets(self, x1d, x2d, dx2d) -> np.ndarray:
        """K_j(t) of the module doc (shape (m, N)): the part of -||X - c_j||^2 / (2 b_j^2) that
        depends on the reference only."""
        R, D = self.reference_terms(x1d, x2d, dx2d)
        return -self._inv2b2[:, None] * (R[None, :] - 2.0 * D + self._cc[:, None])
