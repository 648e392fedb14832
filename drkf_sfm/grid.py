"""Coarse-to-fine grids: smooth per-pixel maps (ray casts, projections) computed every
``step``-th pixel and bilinearly interpolated in between, exactly, as two small matrices."""

from __future__ import annotations

import numpy as np


def interp_matrix(n: int, step: int) -> np.ndarray:
    """(n, m) linear interpolation from samples at 0, step, 2 step, ... to 0 .. n - 1."""
    if n <= 1:
        return np.ones((n, 1), np.float32)
    m = -(-(n - 1) // step) + 1
    pos = np.arange(n) / step
    lo = np.minimum(np.floor(pos).astype(int), m - 2)
    w = (pos - lo).astype(np.float32)
    a = np.zeros((n, m), np.float32)
    a[np.arange(n), lo] = 1 - w
    a[np.arange(n), lo + 1] = w
    return a


def upsample(values: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(H, W) from coarse ``values`` (Hc, Wc) with ``rows`` = interp_matrix(H, step) and
    ``cols`` = interp_matrix(W, step)."""
    return rows @ values.astype(np.float32) @ cols.T
