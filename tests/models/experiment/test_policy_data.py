"""Which prepared episodes the policy stages can use: a robot with no train episode cannot be normalized."""

import numpy as np

from assets.core.feature_keys import ACTION, OBS_STATE
from assets.windows.prepare import EpisodeArrays, build_stats
from models.experiment.policy_experiment import normalizable

CONVENTION = {"panda": "joint_position", "ur5": "ee_delta"}


def make_episode(robot: str, n: int, seed: int) -> EpisodeArrays:
    rng = np.random.default_rng(seed)
    feats = {OBS_STATE: rng.normal(size=(20, 6)), ACTION: rng.normal(size=(20, 7))}
    return EpisodeArrays(f"{robot}/ep{n}", robot, n, CONVENTION[robot], feats)


def test_a_robot_without_train_episodes_is_left_out_with_the_reason():
    train = [make_episode("panda", i, seed=i) for i in range(3)]
    new = [make_episode("ur5", 10 + i, seed=10 + i) for i in range(2)]  # arrived, but only in val/test
    splits = {e.uid: {"split": "train", "platform": "source"} for e in train}
    splits |= {new[0].uid: {"split": "val", "platform": "source"}, new[1].uid: {"split": "test", "platform": "source"}}
    stats = build_stats(train + new, splits, "fp")
    kept, left_out = normalizable(train + new, stats)
    assert [e.uid for e in kept] == [e.uid for e in train]
    assert set(left_out) == {e.uid for e in new}
    assert left_out[new[0].uid].startswith("no normalization statistics for ur5 (ee_delta)")
    # One train episode of the robot is enough for its statistics: nothing is left out.
    splits[new[0].uid] = {"split": "train", "platform": "source"}
    kept, left_out = normalizable(train + new, build_stats(train + new, splits, "fp"))
    assert left_out == {} and len(kept) == 5
