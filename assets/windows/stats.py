"""Exact, mergeable normalization statistics.

Per (robot, action convention, feature) and per dimension we keep, for every episode:
moments (count, mean, sum of squared deviations ``m2``, min, max) and a DDSketch-style
log-bucket histogram (relative accuracy ``ALPHA``). Both merge exactly: the moments by the
parallel update of Chan, Golub and LeVeque (no ``E[x²] - E[x]²``, which loses every digit of
the variance when the mean is large against the spread), the histogram by addition. So the
statistics of any subset of episodes (after a filter, a merge of datasets, a new split) are
recomputed from the per-episode pieces without touching the data, and merging two halves gives
the statistics of the whole. Quantiles are accurate to ``ALPHA`` relative error — unlike an
envelope of per-dataset quantiles, which is not a quantile of anything.

Stored form (``DimSketch.to_dict``): ``count, mean, m2, min, max, zeros, pos, neg``; sketches
written before the switch (``sum`` and ``sum_sq`` instead of ``mean`` and ``m2``) still load.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

ALPHA = 0.005  # relative accuracy of quantiles
GAMMA = (1 + ALPHA) / (1 - ALPHA)
LOG_GAMMA = math.log(GAMMA)
MIN_ABS = 1e-9  # |x| below this counts as zero
Q_LOW, Q_HIGH = 0.01, 0.99


def merge_moments(a: tuple[int, float, float], b: tuple[int, float, float]) -> tuple[int, float, float]:
    """(count, mean, m2) of the union of two samples from theirs (Chan et al.'s parallel update).

    ``m2`` is the sum of squared deviations from the mean. Only differences of means enter, so
    the variance keeps its digits however large the common offset of the values is.
    """
    n_a, mean_a, m2_a = a
    n_b, mean_b, m2_b = b
    if n_b == 0:
        return a
    if n_a == 0:
        return b
    n = n_a + n_b
    delta = mean_b - mean_a
    return n, mean_a + delta * (n_b / n), m2_a + m2_b + delta * delta * (n_a * n_b / n)


def _bucket(magnitude):
    """Bucket key of positive magnitudes: bucket k holds (GAMMA**(k-1), GAMMA**k]."""
    keys = np.ceil(np.log(magnitude) / LOG_GAMMA).astype(np.int64)
    return int(keys) if np.ndim(keys) == 0 else keys


@dataclass
class DimSketch:
    count: int = 0
    mean_value: float = 0.0  # mean of the values seen (0.0 while count == 0; ``mean`` then says nan)
    m2: float = 0.0  # sum of squared deviations from the mean
    min: float = math.inf
    max: float = -math.inf
    zeros: int = 0
    pos: dict[int, int] = field(default_factory=dict)
    neg: dict[int, int] = field(default_factory=dict)

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=float)
        x = x[np.isfinite(x)]
        if x.size == 0:
            return
        chunk_mean = float(x.mean())
        chunk_m2 = float(np.square(x - chunk_mean).sum())
        self.count, self.mean_value, self.m2 = merge_moments(
            (self.count, self.mean_value, self.m2), (int(x.size), chunk_mean, chunk_m2)
        )
        self.min = min(self.min, float(x.min()))
        self.max = max(self.max, float(x.max()))
        small = np.abs(x) < MIN_ABS
        self.zeros += int(small.sum())
        for store, vals in ((self.pos, x[(x > 0) & ~small]), (self.neg, -x[(x < 0) & ~small])):
            if vals.size:
                keys, counts = np.unique(_bucket(vals), return_counts=True)
                for k, c in zip(keys.tolist(), counts.tolist()):
                    store[k] = store.get(k, 0) + c

    def merge(self, other: DimSketch) -> DimSketch:
        n, mean, m2 = merge_moments((self.count, self.mean_value, self.m2), (other.count, other.mean_value, other.m2))
        out = DimSketch(
            n,
            mean,
            m2,
            min(self.min, other.min),
            max(self.max, other.max),
            self.zeros + other.zeros,
            dict(self.pos),
            dict(self.neg),
        )
        for mine, theirs in ((out.pos, other.pos), (out.neg, other.neg)):
            for k, c in theirs.items():
                mine[k] = mine.get(k, 0) + c
        return out

    @property
    def mean(self) -> float:
        return self.mean_value if self.count else math.nan

    @property
    def variance(self) -> float:
        """Population variance (divided by ``count``), as ``numpy.var`` computes it."""
        return max(self.m2, 0.0) / self.count if self.count else math.nan

    @property
    def std(self) -> float:
        return math.sqrt(self.variance) if self.count else math.nan

    def quantile(self, q: float) -> float:
        if not self.count:
            return math.nan
        rank = q * (self.count - 1)
        # The buckets holding min and max return them exactly: within the sketch's error bound, and
        # exact where values pile up at an extreme (a gripper fully open half the time, a joint at
        # its limit), which the bucket's representative value would miss by up to ALPHA.
        exact = {(v > 0, _bucket(abs(v))): v for v in (self.min, self.max) if abs(v) >= MIN_ABS}
        # Ascending order: most negative (largest key in neg) ... zeros ... positive keys ascending.
        seen = 0
        for k in sorted(self.neg, reverse=True):
            seen += self.neg[k]
            if seen > rank:
                return exact.get((False, k), float(np.clip(-2 * GAMMA**k / (GAMMA + 1), self.min, self.max)))
        seen += self.zeros
        if seen > rank:
            return 0.0
        for k in sorted(self.pos):
            seen += self.pos[k]
            if seen > rank:
                return exact.get((True, k), float(np.clip(2 * GAMMA**k / (GAMMA + 1), self.min, self.max)))
        return self.max

    def to_dict(self) -> dict:
        return {
            "count": self.count,
            "mean": self.mean_value,
            "m2": self.m2,
            "min": self.min,
            "max": self.max,
            "zeros": self.zeros,
            "pos": {str(k): v for k, v in sorted(self.pos.items())},
            "neg": {str(k): v for k, v in sorted(self.neg.items())},
        }

    @classmethod
    def from_dict(cls, d: dict) -> DimSketch:
        n = int(d["count"])
        if "m2" in d:
            mean, m2 = float(d["mean"]), float(d["m2"])
        else:  # written before the parallel update: raw sums (the variance is only as good as they were)
            mean = d["sum"] / n if n else 0.0
            m2 = max(d["sum_sq"] - d["sum"] * mean, 0.0)
        return cls(
            n,
            mean,
            m2,
            d["min"],
            d["max"],
            d["zeros"],
            {int(k): v for k, v in d["pos"].items()},
            {int(k): v for k, v in d["neg"].items()},
        )

    def __eq__(self, other) -> bool:  # float moments may differ in the last bits after reordering
        return (
            isinstance(other, DimSketch)
            and self.count == other.count
            and self.zeros == other.zeros
            and self.pos == other.pos
            and self.neg == other.neg
            and self.min == other.min
            and self.max == other.max
            and math.isclose(self.mean_value, other.mean_value, rel_tol=1e-9, abs_tol=1e-9)
            and math.isclose(self.m2, other.m2, rel_tol=1e-9, abs_tol=1e-9)
        )


@dataclass
class FeatureSketch:
    dims: list[DimSketch]

    @classmethod
    def of(cls, values: np.ndarray) -> FeatureSketch:
        values = np.atleast_2d(np.asarray(values, dtype=float))
        sk = cls([DimSketch() for _ in range(values.shape[1])])
        for j, d in enumerate(sk.dims):
            d.add(values[:, j])
        return sk

    def merge(self, other: FeatureSketch) -> FeatureSketch:
        if len(self.dims) != len(other.dims):
            raise ValueError(f"cannot merge sketches of width {len(self.dims)} and {len(other.dims)}")
        return FeatureSketch([a.merge(b) for a, b in zip(self.dims, other.dims)])

    def to_dict(self) -> list:
        return [d.to_dict() for d in self.dims]

    @classmethod
    def from_dict(cls, d: list) -> FeatureSketch:
        return cls([DimSketch.from_dict(x) for x in d])

    def summary(self) -> dict[str, list[float]]:
        return {
            "count": [d.count for d in self.dims],
            "mean": [d.mean for d in self.dims],
            "std": [d.std for d in self.dims],
            "min": [d.min for d in self.dims],
            "max": [d.max for d in self.dims],
            "q01": [d.quantile(Q_LOW) for d in self.dims],
            "q99": [d.quantile(Q_HIGH) for d in self.dims],
        }


def merge_all(sketches: list[FeatureSketch]) -> FeatureSketch:
    """The merge of every sketch, equal to merging them one after the other, built in one accumulator: a
    chain of ``merge`` copies the growing bucket tables at every step (issue #22: the statistics stage grew
    faster than the episodes)."""
    if not sketches:
        raise ValueError("no sketches to merge")
    if len(sketches) == 1:
        return sketches[0]
    width = len(sketches[0].dims)
    out = [a.merge(DimSketch()) for a in sketches[0].dims]  # a copy: the inputs stay as they are
    for s in sketches[1:]:
        if len(s.dims) != width:
            raise ValueError(f"cannot merge sketches of width {width} and {len(s.dims)}")
        for acc, d in zip(out, s.dims):
            acc.count, acc.mean_value, acc.m2 = merge_moments((acc.count, acc.mean_value, acc.m2),
                                                              (d.count, d.mean_value, d.m2))  # fmt: skip
            acc.min, acc.max, acc.zeros = min(acc.min, d.min), max(acc.max, d.max), acc.zeros + d.zeros
            for mine, theirs in ((acc.pos, d.pos), (acc.neg, d.neg)):
                for k, c in theirs.items():
                    mine[k] = mine.get(k, 0) + c
    return FeatureSketch(out)


@dataclass(frozen=True)
class Normalizer:
    """Maps a feature to [-1, 1] by its q01 / q99 (clipped), and back."""

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def from_sketch(cls, sk: FeatureSketch) -> Normalizer:
        s = sk.summary()
        return cls(np.asarray(s["q01"], float), np.asarray(s["q99"], float))

    @property
    def span(self) -> np.ndarray:
        return self.high - self.low

    def normalize(self, x: np.ndarray, clip: bool = True) -> np.ndarray:
        """q01 -> -1, q99 -> +1, linear between; values beyond map beyond ±1 unless ``clip``."""
        x = np.asarray(x, dtype=float)
        span = self.span
        safe = np.where(span > 1e-12, span, 1.0)
        y = 2.0 * (x - self.low) / safe - 1.0
        y = np.where(span > 1e-12, y, 0.0)  # a constant dimension carries no information
        return np.clip(y, -1.0, 1.0) if clip else y

    def unnormalize(self, y: np.ndarray, clip: bool = True) -> np.ndarray:
        """The inverse map; ``clip=False`` keeps a value beyond ±1 beyond the q01 / q99 range (what a
        policy produced, before any repair)."""
        y = np.asarray(y, dtype=float)
        if clip:
            y = np.clip(y, -1.0, 1.0)
        return (y + 1.0) / 2.0 * self.span + self.low
