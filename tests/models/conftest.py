"""Synthetic prepared episodes (real robot names, made-up motion) for the policy's data-layer tests."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from assets.core.feature_keys import ACTION, EE_DELTA, EE_POSE, OBS_STATE
from assets.windows.prepare import EpisodeArrays, build_stats
from models.ravla.keypose import LAW_KEY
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
            e = make_episode(robot, n, seed=zlib.crc32(f"{robot}/{n}".encode()) % 1000)  # hash() differs per process
            eps.append(e)
            target = robot == "so101"
            split = ("train" if n == 0 else "test") if target else ("train" if n < 2 else "val" if n == 2 else "test")
            splits[e.uid] = {"split": split, "platform": "target" if target else "source", "robot": robot}
            info[e.uid] = {
                "instruction": f"{'push' if n % 2 else 'pick'} the red cube",
                "task": "push" if n % 2 else "pick_place",
            }
    # the timing law a keypose policy decodes with (fitted on real demonstrations by policy_data; these random
    # paths have no rests to fit one on): the generator's experts' own
    stats = {**build_stats(eps, splits, "v0"), LAW_KEY: {"scale": 3.1, "floor_s": 0.4, "dwell_s": 0.3}}
    rng = np.random.default_rng(1)
    visual = {e.uid: {t: rng.normal(size=1280).astype(np.float32) for t in range(0, e.n_ticks, 2)} for e in eps}
    text = {t: rng.normal(size=384).astype(np.float32) for t in texts_needed(eps, info)}
    return {"episodes": eps, "splits": splits, "info": info, "stats": stats, "features": Features(visual, text)}


# --- episodes whose tool poses are the robot's own Drake forward kinematics ------------------------
KIN_CONVENTIONS = {"so101": "joint_position", "panda": "joint_position", "ur5": "ee_delta"}
KIN_CENTRES = {  # well inside the joint limits and away from singular (stretched) configurations
    "so101": (0.1, 0.4, -0.5, 0.3, 0.2),
    "panda": (0.0, -0.5, 0.0, -2.3, 0.0, 1.9, 0.785),
    "ur5": (0.0, -1.9, 1.9, -1.57, -1.57, 0.0),
}


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix (pydrake)."""
    from pydrake.math import RotationMatrix

    q = RotationMatrix(np.asarray(R, float)).ToQuaternion()
    return np.array([q.w(), q.x(), q.y(), q.z()])


def kinematic_episode_from_path(robot: str, n: int, q: np.ndarray, g: np.ndarray) -> EpisodeArrays:
    """An episode of joint path ``q`` (T, dof) and gripper ``g`` (T,): state [q, g], tool poses by FK,
    actions as the generator writes them (``assets.generator.generator._ee_actions``: row k commands
    tick k + 1, the last row repeats the last tick): [q_next, g_next] or per-tick [dp, rotvec, g_next]."""
    from assets.episodes.features import canonical_ee_delta
    from sim_eval.kinematics import kinematics_for

    P, Rs = kinematics_for(robot).tool_poses(q)
    pose = np.column_stack([P, [quat_wxyz(R) for R in Rs]])
    g_next = np.concatenate([g[1:], g[-1:]])
    delta = canonical_ee_delta(pose, g[:, None])
    if KIN_CONVENTIONS[robot] == "joint_position":
        action = np.column_stack([np.vstack([q[1:], q[-1:]]), g_next])
    else:
        action = delta
    return EpisodeArrays(
        uid=f"{robot}/kin{n}",
        robot=robot,
        episode_index=n,
        convention=KIN_CONVENTIONS[robot],
        features={OBS_STATE: np.column_stack([q, g]), ACTION: action, EE_POSE: pose, EE_DELTA: delta},
    )


def sine_joint_path(robot: str, T: int, seed: int, amp: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """A smooth joint path around ``KIN_CENTRES[robot]`` (inside the descriptor's joint limits) and gripper."""
    from sim_eval.robots.descriptor import descriptor_for

    d = descriptor_for(robot)
    rng = np.random.default_rng(seed)
    centre = np.asarray(KIN_CENTRES[robot])
    t = np.arange(T) / max(T - 1, 1)
    q = centre + amp * np.sin(
        2 * np.pi * rng.uniform(0.5, 1.5, len(centre)) * t[:, None] + rng.uniform(0, 6.3, len(centre))
    )
    assert (q > np.asarray(d.joint_lower)).all() and (q < np.asarray(d.joint_upper)).all()
    g = 0.5 + 0.5 * np.cos(np.pi * t + rng.uniform(0, np.pi))
    return q, g


def kinematic_episode(robot: str, n: int, T: int = 24, amp: float = 0.25) -> EpisodeArrays:
    q, g = sine_joint_path(robot, T, seed=n, amp=amp)
    return kinematic_episode_from_path(robot, n, q, g)


@pytest.fixture(scope="session")
def kinematic_data():
    """Three sine-path episodes per robot of ``KIN_CONVENTIONS`` (all train) and their statistics."""
    eps = [kinematic_episode(robot, n) for robot in KIN_CONVENTIONS for n in range(3)]
    splits = {e.uid: {"split": "train", "platform": "source", "robot": e.robot} for e in eps}
    return {"episodes": eps, "stats": build_stats(eps, splits, "v0")}


@pytest.fixture(scope="session")
def kin_tools():
    """The builders above, for test modules (conftest is not importable by name)."""
    from types import SimpleNamespace

    return SimpleNamespace(
        conventions=KIN_CONVENTIONS,
        centres=KIN_CENTRES,
        quat_wxyz=quat_wxyz,
        from_path=kinematic_episode_from_path,
        sine_path=sine_joint_path,
        episode=kinematic_episode,
    )


@pytest.fixture(scope="module")
def tiny_policy(synthetic, request):
    """A policy of the test module's ``CFG`` trained for its epochs on the synthetic episodes' source train
    windows (so101 the target), with its memory bank, the target test windows and the embodiment-prompt
    features of the three robots: ``{"model", "bank", "targets", "prompts", "history"}``."""
    from models.ravla.memory_bank import MemoryBank
    from models.ravla.training import retrieve, train
    from models.ravla.windows import episode_tensors, window_set
    from sim_eval.robots.descriptor import descriptor_for

    cfg = request.module.CFG
    tensors = {e.uid: episode_tensors(e, synthetic["info"], synthetic["stats"], cfg) for e in synthetic["episodes"]}

    def role(platform, split):
        return [
            t
            for uid, t in tensors.items()
            if synthetic["splits"][uid]["platform"] == platform and synthetic["splits"][uid]["split"] == split
        ]

    feats = synthetic["features"]
    bank = MemoryBank.build(window_set(role("source", "train"), 4, feats, cfg))
    train_ws = window_set(role("source", "train"), 2, feats, cfg)
    model, hist = train(cfg, train_ws, retrieve(train_ws, bank, cfg), bank, seed=0)
    targets = window_set(role("target", "test"), 8, feats, cfg)
    prompts = {r: feats.t(descriptor_for(r).to_prompt()) for r in ROBOTS}
    return {"model": model, "bank": bank, "targets": targets, "prompts": prompts, "history": hist}


@pytest.fixture(scope="module")
def logged_policy(synthetic, tiny_policy, tmp_path_factory, request):
    """``tiny_policy`` logged with ``log_policy_model`` to a sqlite MLflow and downloaded: ``tiny_policy``'s
    keys with ``cl`` (the client), ``uri`` (the model URI) and ``dir`` (the local model folder)."""
    import mlflow

    from models.experiment import tracking as T
    from models.experiment.policy_experiment import policy_input_example
    from models.ravla.pyfunc import log_policy_model

    p = tiny_policy
    root = tmp_path_factory.mktemp("mlflow")
    cfg = T.TrackingConfig(root / "mlflow")
    cl = T.client(cfg)
    example = policy_input_example(p["targets"])
    with T.tracked_run(cl, T.experiment_id(cl, "policies", cfg), "policy", {T.POLICY_TAG: "policy"}) as rid:
        uri = log_policy_model(
            cl, rid, p["model"], request.module.CFG, synthetic["stats"], p["bank"], p["prompts"], example
        )
    local = mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(root / "model"))
    return {**p, "cl": cl, "uri": uri, "dir": local}


@pytest.fixture(scope="session")
def featurized():
    """featurized(raw rows, stats) -> the engine's feature rows, computed with the installed encoders (not a
    logged model's copies)."""
    import pandas as pd

    from models.deploy.observation import feature_row, parse_observations
    from models.encoders.frozen import image_encoder, text_encoder
    from models.encoders.scene import ColourKeypoints
    from sim_eval.robots.descriptor import descriptor_for

    def run(example, stats):
        obs = parse_observations(example, stats, {r: descriptor_for(r).to_prompt() for r in ROBOTS})
        frames = [o.frame for o in obs]
        img, txt = image_encoder().encode(frames), text_encoder().encode([o.instruction for o in obs])
        kp = ColourKeypoints().encode(frames)
        return pd.DataFrame([feature_row(o, img[i], txt[i], kp[i], stats) for i, o in enumerate(obs)])

    return run
