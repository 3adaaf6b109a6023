import numpy as np
import pytest

from assets.windows.splits import SplitConfig, assign_splits
from assets.windows.windowing import WindowConfig, gather, window_indices, window_starts


def _eps(n_per_robot=20):
    return [(r, f"{r}/ep{i:03d}") for r in ("ur5", "panda", "pepper_arm") for i in range(n_per_robot)]


def test_splits_are_70_15_15_per_robot_disjoint_and_seeded():
    eps = _eps(20)
    a = assign_splits(eps, SplitConfig(seed=3, target_robots=("pepper_arm",)))
    assert set(a) == {u for _, u in eps}  # every episode exactly once
    for robot in ("ur5", "panda"):
        splits = [v["split"] for v in a.values() if v["robot"] == robot]
        assert (splits.count("train"), splits.count("val"), splits.count("test")) == (14, 3, 3)
    held_out = [v["split"] for v in a.values() if v["robot"] == "pepper_arm"]  # 10 % few-shot, the rest test
    assert (held_out.count("train"), held_out.count("val"), held_out.count("test")) == (2, 0, 18)
    assert {v["platform"] for v in a.values() if v["robot"] == "pepper_arm"} == {"target"}
    assert {v["platform"] for v in a.values() if v["robot"] != "pepper_arm"} == {"source"}
    # Order of reading does not matter; the seed does.
    assert assign_splits(list(reversed(eps)), SplitConfig(seed=3, target_robots=("pepper_arm",))) == a
    assert assign_splits(eps, SplitConfig(seed=4, target_robots=("pepper_arm",))) != a


def test_tiny_robots_still_get_val_and_test():
    a = assign_splits([("ur5", f"ur5/{i}") for i in range(3)], SplitConfig())
    assert sorted(v["split"] for v in a.values()) == ["test", "train", "val"]


@pytest.mark.parametrize(
    ("n", "share", "few_shot"),
    [(1, 0.1, 0), (2, 0.1, 1), (10, 0.1, 1), (14, 0.1, 1), (15, 0.1, 2), (20, 0.0, 0), (3, 0.9, 2)],
)
def test_target_robots_are_test_data_but_for_a_few_shot_share(n, share, few_shot):
    a = assign_splits([("so101", f"so101/{i}") for i in range(n)], SplitConfig(target_few_shot=share))
    splits = [v["split"] for v in a.values()]
    assert splits.count("train") == few_shot and splits.count("val") == 0 and splits.count("test") == n - few_shot
    assert {v["platform"] for v in a.values()} == {"target"}


def test_few_shot_share_is_validated():
    with pytest.raises(ValueError, match="target_few_shot must lie in"):
        SplitConfig(target_few_shot=1.0)


def test_bad_fractions_are_rejected():
    with pytest.raises(ValueError, match="summing to 1"):
        SplitConfig(fractions=(0.5, 0.2, 0.2))


def test_window_masks_history_and_chunk_past_the_end():
    cfg = WindowConfig(n_obs_steps=3, chunk_size=4)
    oi, om, ai, am = window_indices(0, 5, cfg)
    assert oi.tolist() == [0, 0, 0] and om.tolist() == [False, False, True]
    oi, om, ai, am = window_indices(3, 5, cfg)
    assert ai.tolist() == [3, 4, 4, 4] and am.tolist() == [True, True, False, False]
    values = np.arange(10.0).reshape(5, 2)
    chunk = gather(values, ai, am)
    assert chunk.tolist() == [[6, 7], [8, 9], [0, 0], [0, 0]]
    assert window_starts(5, WindowConfig(stride=2)).tolist() == [0, 2, 4]
