"""The LeRobot-style face drives so101 through a short episode: a chunk every n_action_steps ticks, every action
within the joint limits, the motion it remembers the one the policy was trained on."""

import numpy as np
import pytest
import torch

from models.deploy.lerobot_policy import XembodyPolicy
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import PolicyInputError

CFG = RAVLAConfig(chunk_size=4, d_model=16, d_item=16, top_k=3, epochs=1, dropout=0.0)
Q0 = np.array([0.1, 0.4, -0.5, 0.3, 0.2])  # so101, inside its joint limits
TASK = "put the red cube on the blue plate"
TICKS = 12


@pytest.fixture(scope="module")
def logged(logged_policy):
    """The logged tiny policy's model URI and local folder."""
    return logged_policy["uri"], logged_policy["dir"]


@pytest.fixture(scope="module")
def policy(logged):
    return XembodyPolicy.from_pretrained(logged[1], robot="so101", n_action_steps=3)


def _frame(q, gripper):
    from pydrake.math import RigidTransform

    from assets.generator.scene import scene_for

    poses = {"cube_red": RigidTransform([0.22, 0.06, 0.02]), "target_blue": RigidTransform([0.24, -0.08, 0.002])}
    return scene_for("so101").render(np.asarray(q, float), float(gripper), poses)


def _observation(q, gripper, numpy_frame: bool = False):
    """What LeRobot hands a policy: (1, 3, H, W) float images in [0, 1], a (1, D) state, the task per env."""
    f = _frame(q, gripper)
    image = f if numpy_frame else torch.from_numpy(f).permute(2, 0, 1)[None].float() / 255.0
    return {
        "observation.images.front": image,
        "observation.state": torch.tensor(np.asarray(q, np.float32))[None],
        "task": [TASK],
    }


def test_an_episode_predicts_once_per_n_action_steps_within_the_limits(policy):
    from models.deploy.observation import encode_image, tool_pose
    from sim_eval.robots.descriptor import descriptor_for

    d = descriptor_for("so101")
    lo, hi = np.asarray(d.joint_lower), np.asarray(d.joint_upper)
    policy.reset()
    start = policy.predictions
    q, g = Q0.copy(), 1.0
    seen = []
    for t in range(TICKS):
        obs = _observation(q, g)
        a = policy.select_action(obs)
        assert a.shape == (1, 6) and a.dtype == torch.float32 and torch.isfinite(a).all()
        assert policy.queue_length == (2 - t % 3)  # a chunk's first 3 rows, one played per tick
        a = a[0].numpy().astype(float)
        assert (a[:5] >= lo).all() and (a[:5] <= hi).all()
        seen.append((q.copy(), g, a))
        q, g = a[:5], float(np.clip(a[5], 0.0, 1.0))
    assert policy.predictions - start == TICKS // 3
    assert set(policy.last_timing) >= {"encoders", "policy", "total"}
    # the chunk predicted at tick 3 read the tool pose of tick 2, the gripper command emitted then and the
    # joint states of ticks 0 to 3
    (q2, _, a2), (q3, g3, a3) = seen[2], seen[3]
    row = {
        "robot": "so101",
        "image": encode_image(_frame(q3, g3)),
        "instruction": TASK,
        "state": np.asarray(q3, np.float32).astype(float).tolist(),
        "previous_ee_pose": tool_pose("so101", np.asarray(q2, np.float32).astype(float)).tolist(),
        "gripper_command": float(np.float32(a2[5])),
        "joint_log": [np.asarray(x[0], np.float32).astype(float).tolist() for x in seen[:4]],  # ticks 0..3
    }
    chunk = policy.model.predict_chunks([row])["actions_clipped"][0]
    assert np.allclose(chunk[0], a3, atol=1e-6)
    policy.reset()
    assert policy.queue_length == 0
    policy.select_action(_observation(Q0, 1.0))
    assert policy.queue_length == 2


def test_lerobot_tensors_and_numpy_frames_give_the_same_action(policy, logged):
    policy.reset()
    a = policy.select_action(_observation(Q0, 0.5))
    policy.reset()
    b = policy.select_action(_observation(Q0, 0.5, numpy_frame=True))
    assert torch.equal(a, b)
    # (3, H, W), a (D,) state and a plain task string are taken too; and a models:/ URI loads the same model
    obs = _observation(Q0, 0.5)
    obs = {**obs, "observation.images.front": obs["observation.images.front"][0], "task": TASK}
    obs["observation.state"] = obs["observation.state"][0]
    other = XembodyPolicy.from_pretrained(logged[0], robot="so101")
    assert other.config.n_action_steps == CFG.chunk_size
    assert torch.allclose(other.select_action(obs), a, atol=1e-6)


def test_unclipped_face_hands_out_the_chunk_as_decoded(policy):
    raw = XembodyPolicy(policy.model, "so101", n_action_steps=2, clip=False)
    obs = _observation(Q0, 1.0)
    a = raw.select_action(obs)[0].numpy()
    row = {"robot": "so101", "image": _frame(Q0, 1.0), "instruction": TASK, "state": Q0.astype(float).tolist()}
    out = policy.model.predict_chunks([row])
    np.testing.assert_allclose(a, out["actions"][0][0], atol=1e-6)
    assert np.allclose(np.clip(out["actions"][0][0][:5], *_limits()), out["actions_clipped"][0][0][:5])


def _limits():
    from sim_eval.robots.descriptor import descriptor_for

    d = descriptor_for("so101")
    return np.asarray(d.joint_lower), np.asarray(d.joint_upper)


def test_bad_settings_and_observations_are_named(policy, logged):
    with pytest.raises(ValueError, match=r"n_action_steps must be in 1..4"):
        XembodyPolicy(policy.model, "so101", n_action_steps=5)
    with pytest.raises(PolicyInputError, match="robot 'r2d2': this model knows"):
        XembodyPolicy(policy.model, "r2d2")
    obs = _observation(Q0, 1.0)
    policy.reset()
    with pytest.raises(PolicyInputError, match="no 'observation.images.<camera>' key"):
        policy.select_action({k: v for k, v in obs.items() if not k.startswith("observation.images")})
    with pytest.raises(PolicyInputError, match="a batch of 2"):
        policy.select_action({**obs, "observation.images.front": obs["observation.images.front"].repeat(2, 1, 1, 1)})
    with pytest.raises(PolicyInputError, match="'observation.state': 4 values, fewer than so101's 5 arm joints"):
        policy.select_action({**obs, "observation.state": obs["observation.state"][:, :4]})
    with pytest.raises(PolicyInputError, match="column 'state': robot 'so101' records 5 joint positions, got 6"):
        policy.select_action({**obs, "observation.state": torch.cat([obs["observation.state"], torch.ones(1, 1)], 1)})
