"""Windows of the prepared dataset as the retrieval-augmented VLA sees them.

Every robot's state and action are normalized with its own train-split statistics and padded to
the unified widths with a validity mask (seed 003's masked unified action tensor); the tool pose
is expressed in units of the robot's reach so it means the same on every body; the canonical
end-effector delta (``observation.ee_delta``, normalized per robot) is the embodiment-agnostic
motion a retrieved item contributes. Visual features come from the frozen image encoder at the
window's first tick; language and embodiment-prompt features from the sentence encoder.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from assets.core.feature_keys import ACTION, EE_DELTA, EE_POSE, OBS_STATE
from assets.windows.prepare import EpisodeArrays, normalizer
from models.ravla.body_speed import clock_factor
from models.ravla.configuration_ravla import (
    EE_DELTA_DIM,
    EE_DIM,
    IMAGE_DIM,
    MOTION_DIM,
    PHASE_DIM,
    SCENE_DIM,
    TEXT_DIM,
    TOOL_DIM,
    RAVLAConfig,
)
from sim_eval.robots.descriptor import descriptor_for

JACOBIAN_DAMPING = 0.02  # [m] damped least squares: a singular arm maps a tool motion to a bounded joint change


class PolicyInputError(ValueError):
    """An episode cannot be fed to the policy (missing statistics, an action width that does not fit)."""


@dataclass(frozen=True)
class WindowSampling:
    """Which window starts each role uses; all are multiples of ``feature_stride`` so one set of
    encoded frames serves them all."""

    feature_stride: int = 2  # ticks whose frames are encoded
    train_stride: int = 2
    memory_stride: int = 4
    eval_stride: int = 8

    def __post_init__(self) -> None:
        for name in ("train_stride", "memory_stride", "eval_stride"):
            v = getattr(self, name)
            if v < 1 or v % self.feature_stride:
                raise ValueError(
                    f"WindowSampling.{name} must be a positive multiple of feature_stride "
                    f"({self.feature_stride}); got {v}"
                )


@dataclass
class EpisodeTensors:
    """One episode, normalized and padded to the unified widths."""

    uid: str
    robot: str
    convention: str
    instruction: str
    task: str | None  # ground truth, evaluation only (RCS)
    state: np.ndarray  # (T, Ws) normalized joint state, zero on padding
    state_mask: np.ndarray  # (Ws,) bool
    actions: np.ndarray  # (T, W) normalized actions in the unified layout, zero on padding
    action_mask: np.ndarray  # (W,) bool
    action_cols: np.ndarray  # (action_dim,) column of each of the robot's action dims in the unified tensor
    residual: np.ndarray  # (T, W) the normalized joint state in the action's joint columns (joint-position robots)
    ee: np.ndarray  # (T, 7) tool position / p95 reach, orientation wxyz
    reach: float  # the robot's p95 reach [m]
    joint_scale: np.ndarray  # (dof,) 2 / span of each joint's action: radians -> normalized units (joint-position)
    motion: np.ndarray  # (T, 7) normalized canonical end-effector delta
    raw: EpisodeArrays  # the unnormalized episode (Drake retargeting, denormalization)
    rate_hz: float = 0.0  # the robot's control rate
    calibration: dict | None = None  # the first camera's recorded calibration (K, X_BC, width, height)
    clock: float = 1.0  # reference seconds per second of this body (``models.ravla.body_speed``; 1: wall clock)

    @property
    def n_ticks(self) -> int:
        return int(self.state.shape[0])


def _pad(x: np.ndarray, width: int, what: str, uid: str) -> tuple[np.ndarray, np.ndarray]:
    if x.shape[1] > width:
        raise PolicyInputError(
            f"{uid}: {what} has {x.shape[1]} dims, more than the unified width {width} (raise RAVLAConfig."
            f"{'action_width' if what == 'action' else 'state_width'})"
        )
    out = np.zeros((x.shape[0], width), np.float32)
    out[:, : x.shape[1]] = x
    mask = np.zeros(width, bool)
    mask[: x.shape[1]] = True
    return out, mask


def action_columns(action_dim: int, width: int) -> np.ndarray:
    """Unified layout: the arm's dims first, the gripper (an action's last dim) always in the last column,
    so a gripper command means the same column on every body (seed 003's masked unified tensor)."""
    if action_dim > width:
        raise PolicyInputError(f"an action of {action_dim} dims does not fit the unified width {width}")
    return np.concatenate([np.arange(action_dim - 1), [width - 1]]).astype(np.int64)


def unified_actions(x: np.ndarray, cols: np.ndarray, width: int) -> np.ndarray:
    out = np.zeros((x.shape[0], width), np.float32)
    out[:, cols] = x
    return out


def episode_tensors(ep: EpisodeArrays, info: Mapping[str, dict], stats: dict, cfg: RAVLAConfig) -> EpisodeTensors:
    """Normalize and pad one episode; an episode without end-effector poses or statistics is an error."""
    for key in (OBS_STATE, ACTION, EE_POSE, EE_DELTA):
        if key not in ep.features:
            raise PolicyInputError(f"{ep.uid}: no '{key}' column; the policy needs it")
    try:
        n_state = normalizer(stats, ep.robot, ep.convention, OBS_STATE)
        n_act = normalizer(stats, ep.robot, ep.convention, ACTION)
        n_delta = normalizer(stats, ep.robot, ep.convention, EE_DELTA)
    except KeyError as exc:
        raise PolicyInputError(
            f"{ep.uid}: {exc.args[0]} (the robot has no train-split or few-shot episodes to compute them from)"
        ) from None
    state, s_mask = _pad(n_state.normalize(ep.features[OBS_STATE], clip=False), cfg.state_width, "state", ep.uid)
    act = n_act.normalize(ep.features[ACTION], clip=False)
    if act.shape[1] > cfg.action_width:
        raise PolicyInputError(
            f"{ep.uid}: action has {act.shape[1]} dims, more than the unified width {cfg.action_width} "
            "(raise RAVLAConfig.action_width)"
        )
    cols = action_columns(act.shape[1], cfg.action_width)
    actions = unified_actions(act, cols, cfg.action_width)
    a_mask = np.zeros(cfg.action_width, bool)
    a_mask[cols] = True
    residual = np.zeros_like(actions)
    if ep.convention == "joint_position":  # a joint-position action is the next joint state: predict the change
        n_j = min(state.shape[1], act.shape[1] - 1)
        residual[:, :n_j] = n_state.normalize(ep.features[OBS_STATE], clip=False)[:, :n_j]
    pose = ep.features[EE_POSE]
    reach = float(descriptor_for(ep.robot).workspace["p95_reach"])
    ee = np.column_stack([pose[:, :3] / reach, pose[:, 3:7]]).astype(np.float32)
    m = info.get(ep.uid, {})
    # the arm's joints: the action's dims but the gripper (a state may carry the gripper too)
    n_j = min(ep.features[OBS_STATE].shape[1], act.shape[1] - 1) if ep.convention == "joint_position" else 0
    span = n_act.span[:n_j]
    joint_scale = np.where(span > 1e-12, 2.0 / np.where(span > 1e-12, span, 1.0), 0.0)
    return EpisodeTensors(
        uid=ep.uid,
        robot=ep.robot,
        convention=ep.convention,
        instruction=m.get("instruction", ""),
        task=m.get("task"),
        state=state,
        state_mask=s_mask,
        actions=actions,
        action_mask=a_mask,
        action_cols=cols,
        residual=residual,
        ee=ee,
        reach=reach,
        joint_scale=joint_scale,
        motion=n_delta.normalize(ep.features[EE_DELTA], clip=False).astype(np.float32),
        raw=ep,
        rate_hz=float(descriptor_for(ep.robot).control_rate_hz),
        calibration=m.get("calibration"),
        clock=clock_factor(stats, ep.robot) if cfg.clock == "body" else 1.0,
    )


@dataclass
class WindowSet:
    """Windows (episode, start tick) with every input the policy reads, as stacked arrays."""

    episode: np.ndarray  # (N,) index into ``episodes``
    start: np.ndarray  # (N,)
    # image instruction e_vec e_prompt state state_mask ee actions action_mask motion residual disp jmap
    # tool scene motion_in (see window_set)
    arrays: dict[str, np.ndarray]
    episodes: list[EpisodeTensors] = field(repr=False)

    def __len__(self) -> int:
        return int(self.episode.shape[0])

    @property
    def robots(self) -> list[str]:
        return [self.episodes[i].robot for i in self.episode]

    def subset(self, idx: np.ndarray) -> WindowSet:
        return WindowSet(self.episode[idx], self.start[idx], {k: v[idx] for k, v in self.arrays.items()}, self.episodes)


@dataclass
class Features:
    """Frozen-encoder features: image features per (episode uid, tick), text features per string."""

    visual: dict[str, dict[int, np.ndarray]]  # uid -> tick -> (1280,)
    text: dict[str, np.ndarray]  # instruction or embodiment prompt -> (384,)
    scene: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)  # uid -> tick -> colour keypoints

    def v(self, uid: str, tick: int) -> np.ndarray:
        per = self.visual.get(uid)
        if per is None:
            return np.zeros(IMAGE_DIM, np.float32)  # no camera: a zero image feature
        if tick not in per:
            raise KeyError(f"{uid}: no image feature for tick {tick} (encode it in frame_features first)")
        return per[tick]

    def keypoints(self, uid: str, tick: int) -> np.ndarray | None:
        """The frame's colour keypoints (``models.encoders.scene``); None without a camera."""
        per = self.scene.get(uid)
        if per is None:
            return None
        if tick not in per:
            raise KeyError(f"{uid}: no colour keypoints for tick {tick} (encode them in frame_features first)")
        return per[tick]

    def t(self, text: str) -> np.ndarray:
        if text not in self.text:
            raise KeyError(f"no text feature for {text!r} (encode it in frame_features first)")
        return self.text[text]


def kinematic_map(robot: str, q_arm: np.ndarray, reach: float, joint_scale: np.ndarray, width: int) -> np.ndarray:
    """(W, 3): a tool displacement in units of reach -> the normalized joint change that makes it, to first
    order (damped pseudo-inverse of the translational Jacobian at ``q_arm``, Drake). This is how a
    retrieved item's tool motion, recorded on another body, is expressed on this one. Zero for a robot
    whose actions are not joint positions."""
    from sim_eval.kinematics import kinematics_for

    out = np.zeros((width, 3), np.float32)
    n_j = len(joint_scale)
    if n_j == 0:
        return out
    J_p = kinematics_for(robot).jacobian(np.asarray(q_arm, float)[:n_j])[3:]  # (3, n_j) translational rows
    J_pinv = J_p.T @ np.linalg.inv(J_p @ J_p.T + JACOBIAN_DAMPING**2 * np.eye(3))  # (n_j, 3)
    out[:n_j] = (joint_scale[:, None] * J_pinv * reach).astype(np.float32)
    return out


def kinematic_map_of(e: EpisodeTensors, tick: int, width: int) -> np.ndarray:
    return kinematic_map(e.robot, e.raw.features[OBS_STATE][tick], e.reach, e.joint_scale, width)


def window_set(
    episodes: Sequence[EpisodeTensors],
    stride: int,
    features: Features,
    cfg: RAVLAConfig,
    offset: int = 0,
    kinematic_map: bool = True,
) -> WindowSet:
    """Every window starting at ``offset + stride * n`` of each episode (``kinematic_map``: compute each
    window's Drake Jacobian map, which query windows need and memory items do not)."""
    from models.ravla.keypose import episode_events, gripper_commands, keypose_targets, pack, rest_inputs
    from models.ravla.scene_inputs import motion_inputs, scene_inputs
    from models.ravla.tool_space import time_grid, tool_trajectory

    grid = time_grid(cfg.chunk_size)
    C = cfg.chunk_size
    ep_idx, starts = [], []
    for i, e in enumerate(episodes):
        s = np.arange(offset, e.n_ticks, stride)
        ep_idx.append(np.full(len(s), i))
        starts.append(s)
    episode = np.concatenate(ep_idx).astype(np.int64) if ep_idx else np.zeros(0, np.int64)
    start = np.concatenate(starts).astype(np.int64) if starts else np.zeros(0, np.int64)
    n = len(episode)
    W, Ws = cfg.action_width, cfg.state_width
    a = {
        "image": np.zeros((n, IMAGE_DIM), np.float32),
        "instruction": np.zeros((n, TEXT_DIM), np.float32),
        "e_vec": np.zeros((n, cfg.descriptor_dim), np.float32),
        "e_prompt": np.zeros((n, TEXT_DIM), np.float32),
        "state": np.zeros((n, Ws), np.float32),
        "state_mask": np.zeros((n, Ws), bool),
        "ee": np.zeros((n, EE_DIM), np.float32),
        "actions": np.zeros((n, C, W), np.float32),
        "action_mask": np.zeros((n, C, W), bool),
        "motion": np.zeros((n, C, EE_DELTA_DIM), np.float32),
        "residual": np.zeros((n, W), np.float32),
        "disp": np.zeros((n, C, 3), np.float32),  # tool displacement over the chunk / reach
        "jmap": np.zeros((n, W, 3), np.float32),  # tool displacement / reach -> normalized joint change
        "tool": np.zeros((n, C, TOOL_DIM), np.float32),  # tool motion on the time grid (models.ravla.tool_space)
        "scene": np.zeros((n, SCENE_DIM), np.float32),  # object and plate positions (models.ravla.scene_inputs)
        "motion_in": np.zeros((n, MOTION_DIM), np.float32),  # the tool's last motion, gripper, control period
        "tool_mask": np.ones((n, C, TOOL_DIM), bool),  # what of "tool" is a target (keyposes: their entries)
        "phase": np.zeros((n, PHASE_DIM), np.float32),  # keypose policies: the last rest (models.ravla.keypose)
        "rest_tick": np.zeros(n, np.int64),  # keypose policies: that rest's tick
    }
    keyposes = cfg.action_space == "keypose"
    events: dict[str, list] = {}
    desc: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for row, (i, s) in enumerate(zip(episode, start)):
        e = episodes[i]
        if e.robot not in desc:
            d = descriptor_for(e.robot)
            desc[e.robot] = (d.to_vector().astype(np.float32), features.t(d.to_prompt()))
        a["image"][row] = features.v(e.uid, int(s))
        a["instruction"][row] = features.t(e.instruction)
        a["e_vec"][row], a["e_prompt"][row] = desc[e.robot]
        a["state"][row] = e.state[s]
        a["state_mask"][row] = e.state_mask
        a["ee"][row] = e.ee[s]
        ticks = np.arange(s, s + C)
        valid = ticks < e.n_ticks
        ticks = np.minimum(ticks, e.n_ticks - 1)
        a["actions"][row] = e.actions[ticks] * valid[:, None]
        a["action_mask"][row] = valid[:, None] & e.action_mask[None, :]
        a["motion"][row] = e.motion[ticks] * valid[:, None]
        a["residual"][row] = e.residual[s]
        a["disp"][row] = (e.ee[np.minimum(np.arange(s + 1, s + C + 1), e.n_ticks - 1), :3] - e.ee[s, :3]) * valid[
            :, None
        ]
        if kinematic_map:
            a["jmap"][row] = kinematic_map_of(e, int(s), W)
        if keyposes:
            if e.uid not in events:
                events[e.uid] = episode_events(e)
            tool, grip = e.raw.features[EE_POSE][:, :3], gripper_commands(e.actions, int(e.action_cols[-1]))
            kp = keypose_targets(events[e.uid], int(s), tool, grip, e.reach)
            a["tool"][row], a["tool_mask"][row] = pack(kp, C)
            a["phase"][row], a["rest_tick"][row] = rest_inputs(events[e.uid], int(s), tool, grip, e.reach, e.rate_hz)
        else:
            a["tool"][row] = tool_trajectory(e, int(s), grid / e.clock)  # the grid on the body's clock
        a["scene"][row] = scene_inputs(e, int(s), features.keypoints(e.uid, int(s)), e.calibration)
        a["motion_in"][row] = motion_inputs(e, int(s), e.rate_hz)
    return WindowSet(episode, start, a, list(episodes))


def needed_ticks(episodes: Sequence[EpisodeArrays], sampling: WindowSampling) -> dict[str, np.ndarray]:
    """uid -> the ticks whose frames the policy stages read."""
    return {e.uid: np.arange(0, e.n_ticks, sampling.feature_stride) for e in episodes}


def texts_needed(episodes: Sequence[EpisodeArrays], info: Mapping[str, dict]) -> list[str]:
    """Instructions and embodiment prompts, deduplicated, in a stable order."""
    out = {info.get(e.uid, {}).get("instruction", ""): None for e in episodes}
    for robot in sorted({e.robot for e in episodes}):
        out[descriptor_for(robot).to_prompt()] = None
    return list(out)


def denormalize_actions(e: EpisodeTensors, chunk: np.ndarray, stats: dict) -> np.ndarray:
    """A normalized (C, W) chunk of the unified tensor back to the robot's own action units."""
    n_act = normalizer(stats, e.robot, e.convention, ACTION)
    return n_act.unnormalize(np.asarray(chunk, float)[:, e.action_cols], clip=False)


def as_torch(arrays: Mapping[str, np.ndarray]) -> dict:
    import torch

    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}


ProgressFn = Callable[[str], None]
