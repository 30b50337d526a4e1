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
    """Every entry finite (``np.all(np.isfinite(a))``)."""
    return bool(np.isfinite(a).all())


def clip(a, low, high, out=None):
    """``np.clip(a, low, high[, out])``: what np.clip is defined as (NaN passes through both), at a
    fraction of its call's cost on the few numbers a tick has."""
    if out is None:
        return np.minimum(np.maximum(a, low), high)
    np.maximum(a, low, out=out)
    return np.minimum(out, high, out=out)
