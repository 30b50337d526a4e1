"""Euclidean norms with ``np.linalg.norm``'s arithmetic and without its argument handling.

The ground station's tick takes some thirty norms of 3-vectors; ``np.linalg.norm`` spends most
of its microsecond on checking its arguments. These do the same floating-point operations in
the same order (the square root of the dot product; of each row's sum of squares), so every
result is the same to the bit (tests/test_station_core.py holds them to it).
"""

from __future__ import annotations

import math

import numpy as np


def norm(v: np.ndarray) -> float:
    """``float(np.linalg.norm(v))`` for a 1-D float array."""
    return math.sqrt(float(v.dot(v)))


def row_norms(a: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(a, axis=1)`` for a 2-D float array."""
    return np.sqrt(np.add.reduce(a * a, axis=1))


def finite(a: np.ndarray) -> bool:
    """Every entry finite (``np.all(np.isfinite(a))``, without ``ndarray.all``'s Python wrapper)."""
    return bool(np.logical_and.reduce(np.isfinite(a), axis=None))


def clip(a, low, high, out=None):
    """``np.clip(a, low, high[, out])``: what np.clip is defined as (NaN passes through both), at a
    fraction of its call's cost on the few numbers a tick has."""
    if out is None:
        return np.minimum(np.maximum(a, low), high)
    np.maximum(a, low, out=out)
    return np.minimum(out, high, out=out)


class FloatOps:
    """``np.where``, ``np.minimum``, ``np.maximum``, ``np.abs``, ``np.isfinite`` and ``np.sign``
    for Python floats, with numpy's rules (a NaN operand wins a minimum or maximum). A formula
    written with ``xp.where`` and arithmetic runs on arrays (``xp = np``) and on one entry's
    floats (``xp = FLOATS``) with the same IEEE operations, so a float gives the array entry's bits (tests/test_avoidance.py), at
    a tenth of the call cost on the one or two numbers a networked tick has. Both branches of a
    ``where`` are evaluated, as numpy's are: a formula keeps its denominators non-zero."""

    @staticmethod
    def where(cond, if_true, if_false):
        return if_true if cond else if_false

    @staticmethod
    def minimum(a, b):
        return a if (a < b or a != a) else b  # as numpy's loops do: of two equal (0.0 and -0.0), the second

    @staticmethod
    def maximum(a, b):
        return a if (a > b or a != a) else b

    abs = staticmethod(abs)
    isfinite = staticmethod(math.isfinite)

    @staticmethod
    def sign(x):
        return 1.0 if x > 0.0 else -1.0 if x < 0.0 else x  # a zero and a NaN are their own


FLOATS = FloatOps()
