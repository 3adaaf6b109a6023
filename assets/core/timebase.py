"""Time arithmetic on nanosecond timestamps, shared by the readers and the sync stage."""

from __future__ import annotations

import numpy as np


def median_period_ns(t_ns: np.ndarray) -> float:
    d = np.diff(t_ns)
    d = d[d > 0]
    return float(np.median(d)) if d.size else float("nan")


def nearest_within(ticks_ns: np.ndarray, sample_ns: np.ndarray, tol_ns: float) -> np.ndarray:
    """For each tick, the index of the nearest sample within ``tol_ns`` (or -1)."""
    if sample_ns.size == 0:
        return np.full(ticks_ns.size, -1, dtype=np.int64)
    pos = np.searchsorted(sample_ns, ticks_ns)
    lo = np.clip(pos - 1, 0, sample_ns.size - 1)
    hi = np.clip(pos, 0, sample_ns.size - 1)
    d_lo = np.abs(ticks_ns - sample_ns[lo])
    d_hi = np.abs(sample_ns[hi] - ticks_ns)
    best = np.where(d_hi < d_lo, hi, lo)
    dist = np.minimum(d_lo, d_hi)
    return np.where(dist <= tol_ns, best, -1).astype(np.int64)
