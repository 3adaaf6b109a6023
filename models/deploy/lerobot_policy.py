"""The logged policy model behind a LeRobot-style policy face, for LeRobot evaluation and record loops.

:class:`XembodyPolicy` reads LeRobot's observation keys (``observation.images.<camera>`` as LeRobot's
(1, 3, H, W) float tensors in [0, 1] or an HxWx3 uint8 frame, ``observation.state``, ``task``, and
optionally ``observation.ee_pose``) and answers ``select_action`` with one action (1, action_dim) in the
robot's units, clipped to its joint limits (``clip=False``: as decoded, for a simulator that clips itself
and counts what it had to). Like LeRobot's chunking policies it predicts a chunk when
its queue is empty and plays its first ``n_action_steps`` rows one per call; ``reset`` empties the queue
at an episode's start. Between calls it remembers the tool pose of the previous control tick and the
gripper command it last emitted: the motion features the policy was trained with
(``models.deploy.observation.motion_features``). It is a ``torch.nn.Module`` (without parameters)
because LeRobot's rollout asserts one.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from models.deploy.observation import tool_pose
from models.deploy.robot_model import RobotPolicy
from models.ravla.keypose import JOINT_LOG_TICKS
from models.ravla.windows import PolicyInputError

IMAGE_PREFIX = "observation.images."
STATE = "observation.state"
EE_POSE = "observation.ee_pose"
TASK = "task"


@dataclass(frozen=True)
class XembodyPolicyConfig:
    """What a LeRobot loop may read of the policy's configuration."""

    robot: str
    chunk_size: int
    n_action_steps: int
    camera: str | None = None  # the ``observation.images.<camera>`` key read; None: the first, sorted
    type: str = "xembody"
    device: str = "cpu"


def local_model_dir(path: str | Path) -> Path:
    """A local MLflow model folder for a folder path or a ``models:/...`` / ``runs:/...`` (any MLflow
    artifact) URI, downloaded with ``mlflow.artifacts.download_artifacts``."""
    s = str(path)
    if "://" in s or s.startswith(("models:/", "runs:/")):
        import mlflow.artifacts

        return Path(mlflow.artifacts.download_artifacts(artifact_uri=s))
    return Path(path)


def frame_of(value) -> np.ndarray:
    """An HxWx3 uint8 RGB frame of a LeRobot image: a (1, 3, H, W) or (3, H, W) float tensor / array in
    [0, 1], or an HxWx3 uint8 array (or tensor)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        if value.dtype == torch.uint8:
            value = value.numpy()
        else:
            x = value.float()
            if x.ndim == 4:
                if x.shape[0] != 1:
                    raise PolicyInputError(f"observation image: a batch of {x.shape[0]}; this policy takes one")
                x = x[0]
            if x.ndim != 3 or x.shape[0] != 3:
                raise PolicyInputError(f"observation image: expected (1, 3, H, W) or (3, H, W), got {tuple(x.shape)}")
            return (x * 255.0).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).contiguous().numpy()
    a = np.asarray(value)
    if a.ndim == 4 and a.shape[0] == 1:
        a = a[0]
    if a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3:
        return a
    if a.dtype != np.uint8 and a.ndim == 3 and a.shape[0] == 3:
        return frame_of(torch.from_numpy(np.ascontiguousarray(a, np.float32)))
    raise PolicyInputError(f"observation image: expected HxWx3 uint8 or 3xHxW float, got {a.shape} {a.dtype}")


def _vector(value, key: str) -> np.ndarray:
    x = value.detach().cpu().double().numpy() if isinstance(value, torch.Tensor) else np.asarray(value, float)
    if x.ndim == 2 and x.shape[0] == 1:
        x = x[0]
    if x.ndim != 1:
        raise PolicyInputError(f"'{key}': expected (1, D) or (D,), got {x.shape}")
    return x


class XembodyPolicy(torch.nn.Module):
    """LeRobot-style policy over a logged robot policy model (see the module docstring)."""

    name = "xembody"

    def __init__(
        self,
        model: RobotPolicy,
        robot: str,
        n_action_steps: int | None = None,
        camera: str | None = None,
        clip: bool = True,
    ):
        super().__init__()
        if robot not in model.robots:
            raise PolicyInputError(f"robot '{robot}': this model knows {model.robots}")
        C = model.chunk_size
        n = C if n_action_steps is None else int(n_action_steps)
        if not 1 <= n <= C:
            raise ValueError(f"n_action_steps must be in 1..{C} (the chunk size), got {n_action_steps}")
        self.model = model
        self.robot = robot
        self.clip = bool(clip)  # False: the chunk as decoded, for a simulator that clips and counts what it had to
        self.config = XembodyPolicyConfig(robot, C, n, camera)
        self.predictions = 0  # chunks predicted since construction
        self.last_timing: dict[str, float] = {}
        self._queue: deque[np.ndarray] = deque()
        self._previous_pose: np.ndarray | None = None
        self._gripper: float | None = None
        self._joint_log: deque[np.ndarray] = deque(maxlen=JOINT_LOG_TICKS)  # earlier ticks' arm joints

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        robot: str,
        n_action_steps: int | None = None,
        camera: str | None = None,
        clip: bool = True,
    ) -> XembodyPolicy:
        """The policy of a local MLflow model folder (the one holding ``MLmodel``) or a ``models:/...`` /
        ``runs:/...`` URI (downloaded)."""
        return cls(RobotPolicy.from_model_dir(local_model_dir(path)), robot, n_action_steps, camera, clip)

    @property
    def queue_length(self) -> int:
        return len(self._queue)

    def reset(self) -> None:
        """A new episode: no queued actions, no previous tool pose, no gripper command emitted."""
        self._queue.clear()
        self._previous_pose = None
        self._gripper = None
        self._joint_log.clear()

    def _image_key(self, observation: dict) -> str:
        if self.config.camera is not None:
            key = IMAGE_PREFIX + self.config.camera
            if key not in observation:
                raise PolicyInputError(f"observation: no '{key}' (keys: {sorted(observation)})")
            return key
        keys = sorted(k for k in observation if k.startswith(IMAGE_PREFIX))
        if not keys:
            raise PolicyInputError(f"observation: no '{IMAGE_PREFIX}<camera>' key (keys: {sorted(observation)})")
        return keys[0]

    def _row(self, observation: dict, state: np.ndarray, pose: np.ndarray) -> dict:
        task = observation.get(TASK, "")
        if isinstance(task, list | tuple):
            if len(task) != 1:
                raise PolicyInputError(f"'{TASK}': a batch of {len(task)}; this policy takes one")
            task = task[0]
        return {
            "robot": self.robot,
            "image": frame_of(observation[self._image_key(observation)]),
            "instruction": str(task),
            "state": state,
            "ee_pose": pose,
            "previous_ee_pose": self._previous_pose,
            "gripper_command": self._gripper,
            "calibration": None,
            "joint_log": self._log_with(state),
        }

    def _log_with(self, state: np.ndarray) -> np.ndarray:
        """(n, dof) the earlier ticks' arm joints and this one's (a keypose policy finds its last rest there)."""
        from sim_eval.robots.descriptor import descriptor_for

        now = np.asarray(state, float)[: descriptor_for(self.robot).dof]
        return np.vstack([*self._joint_log, now])

    def predict_action_chunk(self, observation: dict) -> torch.Tensor:
        """(1, C, action_dim) the clipped chunk for this observation (the queue is left alone)."""
        state, pose = self._state_and_pose(observation)
        out = self.model.predict_chunks([self._row(observation, state, pose)])
        self.last_timing = dict(self.model.last_timing)
        return torch.as_tensor(np.asarray(out["actions_clipped"][0], np.float32))[None]

    def _state_and_pose(self, observation: dict) -> tuple[np.ndarray, np.ndarray]:
        if STATE not in observation:
            raise PolicyInputError(f"observation: no '{STATE}' (keys: {sorted(observation)})")
        state = _vector(observation[STATE], STATE)
        if EE_POSE in observation and observation[EE_POSE] is not None:
            return state, _vector(observation[EE_POSE], EE_POSE)
        from sim_eval.robots.descriptor import descriptor_for

        dof = descriptor_for(self.robot).dof
        if state.shape[0] < dof:
            raise PolicyInputError(f"'{STATE}': {state.shape[0]} values, fewer than {self.robot}'s {dof} arm joints")
        return state, tool_pose(self.robot, state[:dof])

    @torch.no_grad()
    def select_action(self, observation: dict) -> torch.Tensor:
        """(1, action_dim) the next action in the robot's units: a new chunk's first ``n_action_steps``
        rows are queued when the queue is empty."""
        state, pose = self._state_and_pose(observation)
        if not self._queue:
            out = self.model.predict_chunks([self._row(observation, state, pose)])
            self.last_timing = dict(self.model.last_timing)
            self.predictions += 1
            chunk = np.asarray(out["actions_clipped" if self.clip else "actions"][0], np.float32)
            self._queue.extend(chunk[: self.config.n_action_steps])
        action = self._queue.popleft()
        self._previous_pose = pose
        self._joint_log.append(self._log_with(state)[-1])
        self._gripper = float(action[-1])
        device = observation[STATE].device if isinstance(observation[STATE], torch.Tensor) else "cpu"
        return torch.as_tensor(action, device=device)[None]
