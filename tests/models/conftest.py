"""Synthetic prepared episodes (real robot names, made-up motion) for the policy's data-layer tests."""

from __future__ import annotations

import numpy as np
import pytest

from assets.core.feature_keys import ACTION, EE_DELTA, EE_POSE, OBS_STATE
from assets.windows.prepare import EpisodeArrays, build_stats
from models.ravla.windows import Features, texts_needed

ROBOTS = {"panda": ("joint_position", 7, 8), "ur5": ("ee_delta", 6, 7), "so101": ("joint_position", 5, 6)}


def make_episode(robot: str, n: int, T: int = 20, seed: int = 0) -> EpisodeArrays:
    conv, dof, adim = ROBOTS[robot]
    rng = np.random.default_rng(seed)
    state = np.cumsum(rng.normal(0, 0.05, (T, dof)), 0)
    action = (
        np.column_stack([np.vstack([state[1:], state[-1:]]), rng.random(T)])
        if conv == "joint_position"
        else rng.normal(0, 0.01, (T, adim))
    )
    pose = np.column_stack([0.4 + 0.01 * np.arange(T)[:, None] * np.ones((T, 3)), np.tile([1, 0, 0, 0], (T, 1))])
    delta = np.column_stack(
        [np.vstack([np.diff(pose[:, :3], axis=0), np.zeros((1, 3))]), np.zeros((T, 3)), rng.random(T)]
    )
    return EpisodeArrays(
        uid=f"{robot}/ep{n}",
        robot=robot,
        episode_index=n,
        convention=conv,
        features={OBS_STATE: state, ACTION: action, EE_POSE: pose, EE_DELTA: delta},
    )


@pytest.fixture(scope="module")
def synthetic():
    """Episodes of two source robots and one target, with splits, stats, info and random features."""
    eps, splits, info = [], {}, {}
    for robot in ROBOTS:
        for n in range(4):
            e = make_episode(robot, n, seed=hash((robot, n)) % 1000)
            eps.append(e)
            target = robot == "so101"
            split = ("train" if n == 0 else "test") if target else ("train" if n < 2 else "val" if n == 2 else "test")
            splits[e.uid] = {"split": split, "platform": "target" if target else "source", "robot": robot}
            info[e.uid] = {
                "instruction": f"{'push' if n % 2 else 'pick'} the red cube",
                "task": "push" if n % 2 else "pick_place",
            }
    stats = build_stats(eps, splits, "v0")
    rng = np.random.default_rng(1)
    visual = {e.uid: {t: rng.normal(size=1280).astype(np.float32) for t in range(0, e.n_ticks, 2)} for e in eps}
    text = {t: rng.normal(size=384).astype(np.float32) for t in texts_needed(eps, info)}
    return {"episodes": eps, "splits": splits, "info": info, "stats": stats, "features": Features(visual, text)}
