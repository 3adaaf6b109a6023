"""Split and window decisions on their boundaries: tiny robots, rounding, the last tick, config checks."""

from __future__ import annotations

import numpy as np
import pytest

from assets.windows.splits import SPLITS, SplitConfig, assign_splits
from assets.windows.windowing import WindowConfig, gather, window_indices, window_starts


def counts(n: int, cfg: SplitConfig | None = None) -> tuple[int, int, int]:
    a = assign_splits([("ur5", f"ur5/{i:03d}") for i in range(n)], cfg or SplitConfig())
    got = [v["split"] for v in a.values()]
    return got.count("train"), got.count("val"), got.count("test")


# --- splits ---------------------------------------------------------------------------------------
def test_split_sizes_for_small_and_rounded_counts():
    assert SPLITS == ("train", "val", "test")
    assert counts(1) == (1, 0, 0)  # nothing to split
    assert counts(2) == (1, 0, 1)
    assert counts(3) == (1, 1, 1)  # from three episodes on, val and test are never empty
    assert counts(4) == (2, 1, 1)
    assert counts(10) == (7, 2, 1)  # round(1.5) = 2 for val, train keeps 7, test gets the rest
    assert counts(20) == (14, 3, 3)
    assert counts(5, SplitConfig(fractions=(1.0, 0.0, 0.0))) == (3, 1, 1)
    assert counts(2, SplitConfig(fractions=(1.0, 0.0, 0.0))) == (2, 0, 0)


def test_split_assignment_is_pinned_for_a_seed():
    # Reproducibility across versions: the same uids and seed give the same splits.
    a = assign_splits([("ur5", f"u{i}") for i in range(6)], SplitConfig(seed=1))
    b = assign_splits([("ur5", f"u{i}") for i in range(6)], SplitConfig(seed=1))
    assert a == b
    assert {u: v["split"] for u, v in a.items()} == PINNED_SEED_1
    assert {v["platform"] for v in a.values()} == {"source"} and {v["robot"] for v in a.values()} == {"ur5"}


PINNED_SEED_1 = {"u0": "train", "u1": "train", "u2": "test", "u3": "val", "u4": "train", "u5": "train"}


def test_duplicate_uids_are_assigned_once_and_robots_apart():
    a = assign_splits([("ur5", "x"), ("ur5", "x"), ("so101", "y")], SplitConfig())
    assert a == {
        "x": {"split": "train", "platform": "source", "robot": "ur5"},
        "y": {"split": "test", "platform": "target", "robot": "so101"},  # one held-out episode: test, no few-shot
    }


def test_split_config_checks():
    SplitConfig(fractions=(0.7, 0.15, 0.15 + 5e-10))  # within 1e-9 of one
    for bad in [(0.7, 0.15, 0.15 + 2e-9), (0.5, 0.5), (1.2, -0.1, -0.1), (0.5, 0.25, 0.25, 0.0)]:
        with pytest.raises(ValueError, match="split fractions must be three non-negative numbers summing to 1"):
            SplitConfig(fractions=bad)
    SplitConfig(fractions=(1.0, 0.0, 0.0))  # zero is allowed
    assert SplitConfig().target_robots == ("pepper_arm", "so101") and SplitConfig().seed == 0


# --- windows ----------------------------------------------------------------------------------------
def test_window_config_checks():
    WindowConfig(n_obs_steps=1, chunk_size=1, stride=1)
    for kw in ({"n_obs_steps": 0}, {"chunk_size": 0}, {"stride": 0}):
        with pytest.raises(ValueError, match="window sizes must be >= 1"):
            WindowConfig(**kw)
    assert WindowConfig() == WindowConfig(n_obs_steps=2, chunk_size=16, stride=1)


def test_window_starts_cover_every_tick_at_the_stride():
    assert window_starts(7, WindowConfig(stride=3)).tolist() == [0, 3, 6]
    assert window_starts(6, WindowConfig(stride=3)).tolist() == [0, 3]
    assert window_starts(0, WindowConfig()).tolist() == []
    assert window_starts(3, WindowConfig()).dtype == np.int64


def test_window_indices_at_both_ends():
    cfg = WindowConfig(n_obs_steps=1, chunk_size=3)
    oi, om, ai, am = window_indices(0, 5, cfg)
    assert (oi.tolist(), om.tolist()) == ([0], [True])
    assert (ai.tolist(), am.tolist()) == ([0, 1, 2], [True, True, True])
    oi, om, ai, am = window_indices(2, 5, cfg)  # the chunk ends exactly on the last tick
    assert (ai.tolist(), am.tolist()) == ([2, 3, 4], [True, True, True])
    oi, om, ai, am = window_indices(4, 5, cfg)  # the last tick: one real action
    assert (ai.tolist(), am.tolist()) == ([4, 4, 4], [True, False, False])
    oi, om, _, _ = window_indices(1, 5, WindowConfig(n_obs_steps=3, chunk_size=1))
    assert (oi.tolist(), om.tolist()) == ([0, 0, 1], [False, True, True])


def test_gather_zeroes_padding_and_leaves_the_source_alone():
    values = np.arange(6.0).reshape(3, 2) + 1.0
    out = gather(values, np.array([2, 2, 0]), np.array([True, False, True]))
    assert out.tolist() == [[5.0, 6.0], [0.0, 0.0], [1.0, 2.0]]
    assert values.tolist() == [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]


def test_val_share_comes_from_the_second_fraction():
    assert counts(10, SplitConfig(fractions=(0.6, 0.3, 0.1))) == (6, 3, 1)


def test_history_of_the_last_tick_ends_on_it():
    oi, om, _, _ = window_indices(4, 5, WindowConfig(n_obs_steps=2, chunk_size=1))
    assert (oi.tolist(), om.tolist()) == ([3, 4], [True, True])
