"""The windows check measures normalized actions before clipping, so it can fail."""

import numpy as np
import pytest

from assets.windows.prepare import EpisodeArrays, build_stats, build_window_index, normalized_range
from assets.windows.stats import Normalizer
from assets.windows.windowing import WindowConfig


def _episode(uid: str, actions: np.ndarray) -> EpisodeArrays:
    return EpisodeArrays(
        uid=uid,
        robot="ur5",
        episode_index=0,
        convention="ee_delta",
        features={"observation.state": np.zeros((len(actions), 6)), "action": actions},
    )


def _report(train: EpisodeArrays, other: EpisodeArrays):
    cfg = WindowConfig(n_obs_steps=1, chunk_size=4)
    splits = {train.uid: {"split": "train", "platform": "source"}, other.uid: {"split": "test", "platform": "source"}}
    stats = build_stats([train, other], splits, "v")  # statistics from the train episode only
    table = build_window_index([train, other], splits, cfg)
    return normalized_range([train, other], table, stats, cfg)


def test_share_outside_is_measured_unclipped_per_split():
    rng = np.random.default_rng(0)
    train = _episode("ur5/a", rng.uniform(-1, 1, (400, 2)))
    wide = _episode("ur5/b", rng.uniform(-1, 1, (400, 2)) * 3.0)  # three times the train range
    rep = _report(train, wide)
    assert rep.non_finite == 0 and rep.robots_without_stats == []
    assert rep.share_outside("train") < 0.05  # q01/q99 leave about 2 % outside by construction
    assert rep.share_outside("test") == pytest.approx(2 / 3, abs=0.05)  # |3u| > 1 for 2/3 of u in [-1, 1]


def test_a_nan_action_is_counted_not_clipped_away():
    a = np.linspace(-1, 1, 50)[:, None]
    bad = a.copy()
    bad[7, 0] = np.nan
    rep = _report(_episode("ur5/a", a), _episode("ur5/b", bad))
    assert rep.non_finite > 0


def test_q99_maps_to_one_and_beyond_maps_beyond():
    norm = Normalizer(np.array([0.0]), np.array([2.0]))
    assert norm.normalize(np.array([2.0]), clip=False)[0] == pytest.approx(1.0)
    assert norm.normalize(np.array([3.0]), clip=False)[0] == pytest.approx(2.0)
    assert norm.normalize(np.array([3.0]))[0] == 1.0  # clipped by default


def test_quantiles_at_a_point_mass_are_exact():
    from assets.windows.stats import FeatureSketch

    gripper = np.r_[np.zeros(40), np.linspace(0.01, 0.99, 20), np.ones(40)][:, None]  # open 40 % of the time
    s = FeatureSketch.of(gripper).summary()
    assert s["q99"] == [1.0] and s["q01"] == [0.0]
    joint = np.r_[np.full(30, -2.5), np.linspace(-2.4, 1.2, 70)][:, None]  # resting on its lower limit
    s = FeatureSketch.of(joint).summary()
    assert s["q01"] == [-2.5]
    assert abs(s["q99"][0] - np.quantile(joint, 0.99)) <= 0.011 * 1.2  # elsewhere: within the sketch's bound


def test_a_normalizer_is_built_once_per_statistics_object():
    from assets.windows.prepare import normalizer

    rng = np.random.default_rng(1)
    train = _episode("ur5/a", rng.uniform(-1, 1, (50, 2)))
    splits = {train.uid: {"split": "train", "platform": "source"}}
    stats = build_stats([train], splits, "v")
    first = normalizer(stats, "ur5", "ee_delta", "action")
    assert normalizer(stats, "ur5", "ee_delta", "action") is first
    # equal statistics in another object, or the same object's other feature: built anew
    import copy

    other = normalizer(copy.deepcopy(stats), "ur5", "ee_delta", "action")
    assert other is not first and np.array_equal(other.low, first.low)
    assert normalizer(stats, "ur5", "ee_delta", "observation.state") is not first
    with pytest.raises(KeyError, match="no normalization stats for robot 'panda'"):
        normalizer(stats, "panda", "joint_position", "action")
