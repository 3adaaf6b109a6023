"""Windows as the policy sees them: the unified action layout, masks, normalization, and bad input."""

from dataclasses import replace

import numpy as np
import pytest

from assets.core.feature_keys import ACTION
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import (
    PolicyInputError,
    WindowSampling,
    action_columns,
    denormalize_actions,
    episode_tensors,
    needed_ticks,
    window_set,
)

CFG = RAVLAConfig(chunk_size=4)


def test_gripper_always_lands_in_the_last_column():
    assert action_columns(8, 8).tolist() == list(range(8))
    assert action_columns(6, 8).tolist() == [0, 1, 2, 3, 4, 7]
    assert action_columns(1, 8).tolist() == [7]
    with pytest.raises(PolicyInputError, match="does not fit"):
        action_columns(9, 8)


def test_episode_tensors_masks_and_residual(synthetic):
    by = {e.uid: e for e in synthetic["episodes"]}
    so = episode_tensors(by["so101/ep0"], synthetic["info"], synthetic["stats"], CFG)
    assert so.action_mask.tolist() == [True] * 5 + [False, False, True]
    assert so.state_mask.tolist() == [True] * 5 + [False] * 3
    assert np.all(so.actions[:, ~so.action_mask] == 0)
    assert np.allclose(so.residual[:, :5], so.state[:, :5]) and np.all(so.residual[:, 5:] == 0)
    ur = episode_tensors(by["ur5/ep0"], synthetic["info"], synthetic["stats"], CFG)
    assert np.all(ur.residual == 0)  # an end-effector-delta action is not a joint state
    assert so.action_cols.tolist() == [0, 1, 2, 3, 4, 7]


def test_windows_pad_past_the_end_and_round_trip_to_robot_units(synthetic):
    by = {e.uid: e for e in synthetic["episodes"]}
    e = episode_tensors(by["panda/ep0"], synthetic["info"], synthetic["stats"], CFG)
    ws = window_set([e], stride=2, features=synthetic["features"], cfg=CFG)
    assert len(ws) == 10 and ws.start.tolist() == list(range(0, 20, 2))
    last = ws.arrays["action_mask"][-1]  # start 18 of 20 ticks: 2 valid steps of 4
    assert last.any(1).tolist() == [True, True, False, False]
    assert np.all(ws.arrays["actions"][-1][~last] == 0)
    raw = denormalize_actions(e, ws.arrays["actions"][0], synthetic["stats"])
    assert np.allclose(raw, by["panda/ep0"].features[ACTION][0:4], atol=1e-6)
    assert np.allclose(ws.arrays["image"][1], synthetic["features"].v("panda/ep0", 2))


def test_bad_input_is_named(synthetic):
    by = {e.uid: e for e in synthetic["episodes"]}
    stats = {"groups": {k: v for k, v in synthetic["stats"]["groups"].items() if not k.startswith("so101")}}
    with pytest.raises(PolicyInputError, match="so101/ep0: no normalization stats for robot 'so101'"):
        episode_tensors(by["so101/ep0"], synthetic["info"], stats, CFG)
    narrow = replace(CFG, action_width=6)
    with pytest.raises(PolicyInputError, match="panda/ep0: action has 8 dims, more than the unified width 6"):
        episode_tensors(by["panda/ep0"], synthetic["info"], synthetic["stats"], narrow)
    with pytest.raises(KeyError, match="no image feature for tick 3"):
        synthetic["features"].v("panda/ep0", 3)


def test_sampling_strides_share_the_encoded_frames(synthetic):
    s = WindowSampling(feature_stride=2, train_stride=2, memory_stride=4, eval_stride=8)
    ticks = needed_ticks(synthetic["episodes"][:1], s)
    assert ticks["panda/ep0"].tolist() == list(range(0, 20, 2))
    with pytest.raises(ValueError, match="eval_stride must be a positive multiple of feature_stride"):
        WindowSampling(feature_stride=2, eval_stride=3)


def test_kinematic_map_moves_the_tool_by_the_displacement_to_first_order():
    from models.ravla.windows import kinematic_map
    from sim_eval.kinematics import kinematics_for

    kin = kinematics_for("panda")
    q = kin.home.copy()
    reach, scale = 0.86, np.full(7, 2.0 / 0.5)  # a 0.5 rad action span per joint
    M = kinematic_map("panda", q, reach, scale, 8)
    assert M.shape == (8, 3) and np.all(M[7] == 0)  # the gripper column gets no joint change
    d = np.array([0.01, -0.005, 0.008])  # tool displacement in units of reach (~1 cm)
    dq = (M[:7] @ d) / scale  # normalized units back to radians
    moved = kin.pose(q + dq)[0] - kin.pose(q)[0]
    assert np.allclose(moved, d * reach, atol=0.1 * np.linalg.norm(d * reach))
    assert np.all(kinematic_map("ur5", np.zeros(6), 1.0, np.zeros(0), 8) == 0)  # not a joint-position robot
