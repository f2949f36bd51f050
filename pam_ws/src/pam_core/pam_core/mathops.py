"""Element-wise maths over one lane (Python floats) or many lanes (numpy arrays).

The plant, the error trajectories and the controllers are written once, against a tiny
namespace ``xp`` that is either :data:`SCALAR` (``math`` functions on Python floats: the
fastest path for the 1 kHz nodes and a single offline trial) or :data:`VECTOR` (numpy
ufuncs on arrays of shape ``(lanes,)``: many seeds advanced in lockstep by the batch
runner).  Arithmetic operators, ``abs`` and comparisons work on both unchanged, so the laws
themselves carry no branch on the mode.
"""
from __future__ import annotations

import math

import numpy as np


class _Scalar:
    name = "scalar"
    exp = staticmethod(math.exp)
    tanh = staticmethod(math.tanh)
    sin = staticmethod(math.sin)

    @staticmethod
    def sign(v):
        return (v > 0.0) - (v < 0.0)

    @staticmethod
    def clip(v, lo, hi):
        return lo if v < lo else (hi if v > hi else v)

    @staticmethod
    def any(mask) -> bool:
        return bool(mask)

    @staticmethod
    def where(mask, a, b):
        return a if mask else b


class _Vector:
    name = "vector"
    exp = staticmethod(np.exp)
    tanh = staticmethod(np.tanh)
    sin = staticmethod(np.sin)
    sign = staticmethod(np.sign)
    where = staticmethod(np.where)

    @staticmethod
    def clip(v, lo, hi):
        # np.clip's Python wrapper costs several times the two ufuncs on arrays of a few thousand
        return np.minimum(np.maximum(v, lo), hi)

    @staticmethod
    def any(mask) -> bool:
        return bool(mask.any()) if isinstance(mask, np.ndarray) else bool(np.any(mask))


SCALAR = _Scalar()
VECTOR = _Vector()
