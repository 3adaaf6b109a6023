"""Per-episode statistics in LeRobot's layout, computed exactly and cheaply.

LeRobot stores, for every episode and feature, ``min max mean std count q01 q10 q50 q90 q99``
(``meta/episodes/*.parquet``) and aggregates them into ``meta/stats.json``. Its own
``compute_episode_stats`` approximates the quantiles with 5000-bin histograms and, for
cameras, reads sampled frames back from PNG files: about 50 ms per camera per episode, more
than encoding the episode's video. Here:

* vector features use ``numpy`` directly (exact quantiles, linear interpolation);
* camera features use per-channel 256-bin histograms of the uint8 frames. A held frame that
  covers several ticks is counted once per tick, and the sampled ticks are LeRobot's own
  (``sample_indices``, ``auto_downsample_height_width``), so the figures are those of the
  same sample, only exact. Values are scaled to [0, 1] as LeRobot does.

Shapes follow LeRobot: ``(D,)`` for a ``(T, D)`` feature, ``(1,)`` for a scalar one,
``(3, 1, 1)`` for an RGB camera; ``count`` is ``(1,)``.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of a ``(T,)`` or ``(T, D)`` feature over its T samples."""
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(x.shape[0], -1)
    n = x.shape[0]
    if n == 0:
        raise ValueError("no samples to compute statistics from")
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([n]),
    }
    if n < 2:  # LeRobot's convention for a single sample: every quantile is the mean
        out.update({k: out["mean"].copy() for k in QUANTILE_KEYS})
    else:
        qs = np.quantile(x, QUANTILES, axis=0)
        out.update({k: qs[i] for i, k in enumerate(QUANTILE_KEYS)})
    return out


def _value_at_rank(cdf: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Value of the element at 0-based ``rank`` in the sorted sample whose histogram has this cdf."""
    return np.searchsorted(cdf, rank, side="right").astype(np.float64)


def histogram_stats(hist: np.ndarray, n_images: int) -> dict[str, np.ndarray]:
    """Exact stats of uint8 samples given per-channel counts ``hist`` (C, 256); scaled to [0, 1]."""
    hist = np.asarray(hist, dtype=np.int64)
    c = hist.shape[0]
    v = np.arange(256, dtype=np.float64)
    n = hist.sum(axis=1)
    if (n == 0).any():
        raise ValueError("an image channel has no samples")
    mean = hist @ v / n
    var = np.maximum(hist @ (v * v) / n - mean**2, 0.0)
    nz = hist > 0
    lo = np.argmax(nz, axis=1).astype(np.float64)
    hi = (255 - np.argmax(nz[:, ::-1], axis=1)).astype(np.float64)
    cdf = np.cumsum(hist, axis=1)
    out = {"min": lo, "max": hi, "mean": mean, "std": np.sqrt(var)}
    for q, k in zip(QUANTILES, QUANTILE_KEYS, strict=True):
        pos = q * (n - 1)  # numpy's "linear" method on the sorted samples
        below, above = np.floor(pos), np.ceil(pos)
        a = np.array([_value_at_rank(cdf[i], below[i]) for i in range(c)])
        b = np.array([_value_at_rank(cdf[i], above[i]) for i in range(c)])
        out[k] = a + (b - a) * (pos - below)
    scaled = {k: (val / 255.0).reshape(c, 1, 1) for k, val in out.items()}
    order = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)  # LeRobot's column order
    return {k: np.array([n_images]) if k == "count" else scaled[k] for k in order}


def _downsample(frame: np.ndarray) -> np.ndarray:
    from lerobot.datasets.compute_stats import auto_downsample_height_width

    chw = np.moveaxis(frame, -1, 0)
    return np.moveaxis(auto_downsample_height_width(chw), 0, -1)


def _channel_histograms(frames: list[np.ndarray]) -> np.ndarray:
    """Per-channel 256-bin counts over HWC uint8 frames (OpenCV's calcHist: ~70x numpy's bincount)."""
    import cv2

    channels = frames[0].shape[-1]
    out = np.zeros((channels, 256), dtype=np.int64)
    per_call = max(1, (1 << 24) // max(1, frames[0].shape[0] * frames[0].shape[1]))  # float32 counts stay exact
    for i in range(0, len(frames), per_call):
        tall = np.ascontiguousarray(np.concatenate(frames[i : i + per_call], axis=0))
        for c in range(channels):
            out[c] += cv2.calcHist([tall], [c], None, [256], [0, 256]).ravel().astype(np.int64)
    return out


def camera_stats(frames: list[np.ndarray], tick_frame: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of a camera whose tick ``k`` shows ``frames[tick_frame[k]]`` (HWC uint8), over the
    ticks LeRobot would sample for an episode of this length."""
    from lerobot.datasets.compute_stats import sample_indices

    ticks = sample_indices(len(tick_frame))
    uses = Counter(int(tick_frame[k]) for k in ticks)
    by_times: dict[int, list[np.ndarray]] = {}
    for idx, times in uses.items():
        by_times.setdefault(times, []).append(_downsample(np.asarray(frames[idx], dtype=np.uint8)))
    hist = sum(times * _channel_histograms(group) for times, group in by_times.items())
    return histogram_stats(hist, len(ticks))
