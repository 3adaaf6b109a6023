"""Exact per-episode statistics in LeRobot's layout."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from assets.episodes.episode_stats import QUANTILE_KEYS, QUANTILES, camera_stats, histogram_stats, vector_stats


def test_vector_stats_are_numpy_exact_with_lerobot_shapes():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 4)).astype(np.float32)
    s = vector_stats(x)
    assert set(s) == {"min", "max", "mean", "std", "count", *QUANTILE_KEYS}
    assert s["mean"].shape == (4,) and s["count"].tolist() == [50]
    np.testing.assert_allclose(s["std"], x.astype(np.float64).std(axis=0))
    np.testing.assert_allclose(s["q90"], np.quantile(x.astype(np.float64), 0.9, axis=0))
    scalar = vector_stats(np.arange(10.0))  # a (T,) feature gets (1,) stats, like LeRobot's
    assert scalar["max"].tolist() == [9.0] and scalar["q50"].tolist() == [4.5]
    one = vector_stats(np.array([[2.0, 3.0]]))
    assert one["q01"].tolist() == [2.0, 3.0] and one["std"].tolist() == [0.0, 0.0]


@settings(max_examples=40, deadline=None)
@given(arrays(np.uint8, st.tuples(st.integers(1, 40), st.integers(1, 3)), elements=st.integers(0, 255)))
def test_histogram_stats_equal_numpy_on_the_expanded_samples(x):
    hist = np.stack([np.bincount(x[:, c], minlength=256) for c in range(x.shape[1])])
    s = histogram_stats(hist, n_images=7)
    ref = x.astype(np.float64) / 255.0
    np.testing.assert_allclose(s["mean"].ravel(), ref.mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(s["std"].ravel(), ref.std(axis=0), atol=1e-7)
    np.testing.assert_allclose(s["min"].ravel(), ref.min(axis=0))
    np.testing.assert_allclose(s["max"].ravel(), ref.max(axis=0))
    for q, k in zip(QUANTILES, QUANTILE_KEYS):
        np.testing.assert_allclose(s[k].ravel(), np.quantile(ref, q, axis=0), atol=1e-12)
    assert s["mean"].shape == (x.shape[1], 1, 1) and s["count"].tolist() == [7]


def test_camera_stats_count_held_frames_once_per_tick_and_match_lerobot():
    from lerobot.datasets.compute_stats import get_feature_stats

    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, size=(24, 32, 3), dtype=np.uint8) for _ in range(5)]
    frames[0][:] = 0  # a dark frame shown for many ticks must weigh that much
    ticks = np.array([0, 0, 0, 0, 1, 1, 2, 3, 3, 4])
    s = camera_stats(frames, ticks)
    expanded = np.stack([frames[i] for i in ticks]).astype(np.float64) / 255.0
    np.testing.assert_allclose(s["mean"].ravel(), expanded.mean(axis=(0, 1, 2)), atol=1e-12)
    np.testing.assert_allclose(s["q50"].ravel(), np.quantile(expanded.reshape(-1, 3), 0.5, axis=0), atol=1e-12)
    assert s["count"].tolist() == [10]
    # LeRobot's own (histogram-approximated) figures for the same sample agree closely.
    chw = np.stack([np.moveaxis(frames[i], -1, 0) for i in ticks])
    ref = get_feature_stats(chw, axis=(0, 2, 3), keepdims=True)
    for k in ("min", "max", "mean", "std", *QUANTILE_KEYS):
        np.testing.assert_allclose(s[k], np.squeeze(ref[k] / 255.0, axis=0), atol=0.01, err_msg=k)


def test_histogram_stats_reject_an_empty_channel():
    with pytest.raises(ValueError, match="no samples"):
        histogram_stats(np.zeros((3, 256), dtype=np.int64), 0)
