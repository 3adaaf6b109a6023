"""Write synced episodes as LeRobot v3.0 datasets, one per robot, through LeRobot's own API.

Each dataset lives in ``<root>/<robot>/`` and is published atomically: it is built in a
hidden temporary folder beside the target and renamed into place only after ``finalize()``,
so a killed process leaves no partial dataset visible and the next run starts clean.

Besides LeRobot's own files, ``meta/xembody_episodes.jsonl`` holds per-episode provenance
(source file and its sha256, instruction, embodiment descriptor, sync counts, flags) and
``meta/xembody_labels.jsonl`` the ground-truth labels — kept apart from any model input.
"""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from assets.episodes.sync import SyncedEpisode
from assets.episodes.types import TimedImages

log = logging.getLogger(__name__)

EPISODES_FILE = "meta/xembody_episodes.jsonl"
LABELS_FILE = "meta/xembody_labels.jsonl"
IMAGE_PREFIX = "observation.images."


class FrameDecodeError(ValueError):
    """A camera frame could not be decoded; names the source and frame."""


def _decode_frames(images: TimedImages, source: str) -> list[np.ndarray]:
    from PIL import Image, UnidentifiedImageError

    if images.encoding in ("jpeg", "png"):
        out = []
        for i, data in enumerate(images.frames):
            try:
                out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
            except (UnidentifiedImageError, OSError) as exc:
                raise FrameDecodeError(f"{source}: camera frame {i} is not a decodable {images.encoding} ({exc})") from exc
        return out
    if images.encoding == "rgb8":
        return [np.asarray(f, dtype=np.uint8) for f in images.frames]
    if images.encoding.startswith("video:"):
        import av

        path = images.encoding[len("video:"):]
        try:
            with av.open(path) as container:
                frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        except (av.error.FFmpegError, OSError) as exc:
            raise FrameDecodeError(f"{path}: cannot decode video ({exc})") from exc
        if images.frame_indices is not None:
            idx = np.asarray(images.frame_indices, dtype=int)
            if idx.size and idx.max() >= len(frames):
                raise FrameDecodeError(f"{path}: needs frame {int(idx.max())}, video has {len(frames)}")
            return [frames[i] for i in idx]
        return frames
    raise FrameDecodeError(f"{source}: unknown image encoding '{images.encoding}'")


def _canonical_ee_delta(ee_pose: np.ndarray, gripper: np.ndarray | None) -> np.ndarray:
    """[dp (3), rotation vector of R_{k+1} R_k^T (3), gripper of k+1] from a (T, 7) xyz+wxyz track."""
    from scipy.spatial.transform import Rotation

    T = ee_pose.shape[0]
    nxt = np.vstack([ee_pose[1:], ee_pose[-1:]])
    dp = nxt[:, :3] - ee_pose[:, :3]
    q_now = Rotation.from_quat(ee_pose[:, [4, 5, 6, 3]])
    q_next = Rotation.from_quat(nxt[:, [4, 5, 6, 3]])
    drot = (q_next * q_now.inv()).as_rotvec()
    g = np.zeros(T) if gripper is None else np.concatenate([gripper[1:, 0], gripper[-1:, 0]])
    return np.column_stack([dp, drot, g])


def camera_key(cam: str) -> str:
    """LeRobot feature key of a camera (readers may name it either way)."""
    return cam if cam.startswith(IMAGE_PREFIX) else f"{IMAGE_PREFIX}{cam}"


def camera_short(cam: str) -> str:
    return cam[len(IMAGE_PREFIX):] if cam.startswith(IMAGE_PREFIX) else cam


def valid_key(cam: str) -> str:
    """Key of a camera's per-tick validity mask. LeRobot treats every feature whose name contains
    "image" as an image when it aggregates statistics, so the word is replaced."""
    return f"observation.frame_valid.{camera_short(cam).replace('image', 'cam')}"


def dataset_features(ep: SyncedEpisode, frame_shapes: dict[str, tuple[int, int, int]], use_videos: bool) -> dict:
    f: dict[str, dict] = {
        "observation.state": {"dtype": "float32", "shape": (ep.state.shape[1],),
                              "names": ep.raw.state.names if ep.raw.state and ep.raw.state.names else None},
        "action": {"dtype": "float32", "shape": (ep.action.shape[1],),
                   "names": ep.raw.action.names if ep.raw.action and ep.raw.action.names else None},
    }
    if "gripper" in ep.extras:
        f["observation.gripper"] = {"dtype": "float32", "shape": (1,), "names": None}
    if "ee_pose" in ep.extras:
        f["observation.ee_pose"] = {"dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "qw", "qx", "qy", "qz"]}
        f["action.ee_delta"] = {"dtype": "float32", "shape": (7,),
                                "names": ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]}
    for cam, shape in frame_shapes.items():
        f[camera_key(cam)] = {"dtype": "video" if use_videos else "image", "shape": shape,
                              "names": ["height", "width", "channel"]}
        f[valid_key(cam)] = {"dtype": "float32", "shape": (1,), "names": None}
    return f


def _publish(tmp: Path, final: Path) -> None:
    """Swap a finished dataset folder into place (rename is atomic on one filesystem)."""
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old, ignore_errors=True)


class RobotDatasetWriter:
    """Streams one robot's episodes into a LeRobot v3.0 dataset; ``close()`` publishes it atomically.

    Episodes are added one at a time and their frames are released after ``save_episode``, so
    memory stays flat however many episodes a robot has.
    """

    def __init__(self, root: Path, robot: str, use_videos: bool = True,
                 progress: Callable[[str], None] | None = None):
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config at info level per video
        import av

        av.logging.set_level(av.logging.ERROR)
        self.root, self.robot, self.use_videos, self.progress = Path(root), robot, use_videos, progress
        self.root.mkdir(parents=True, exist_ok=True)
        self.final = self.root / robot
        self._tmp_parent = Path(tempfile.mkdtemp(prefix=f".{robot}.tmp-", dir=self.root))
        self._tmp = self._tmp_parent / robot
        self._ds = None
        self._features: dict = {}
        self._shapes: dict[str, tuple[int, int, int]] = {}
        self._fps = 0
        self._ep_lines: list[str] = []
        self._label_lines: list[str] = []
        self.frames = 0

    @property
    def episodes(self) -> int:
        return len(self._ep_lines)

    def _open(self, ep: SyncedEpisode, decoded: dict[str, list[np.ndarray]]) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self._fps = int(round(ep.raw.control_rate_hz or 1.0 / np.median(np.diff(ep.t))))
        self._shapes = {cam: tuple(int(s) for s in frames[0].shape) for cam, frames in decoded.items() if frames}
        self._features = dataset_features(ep, self._shapes, self.use_videos)
        self._ds = LeRobotDataset.create(repo_id=f"xembody/{self.robot}", fps=self._fps, features=self._features,
                                         root=self._tmp, robot_type=self.robot, use_videos=self.use_videos,
                                         video_backend="pyav")

    def add(self, ep: SyncedEpisode) -> int:
        """Append one episode (decoding its frames first: a bad frame raises before anything is
        written). Returns the episode's index in the dataset."""
        decoded = {cam: _decode_frames(ep.raw.images[cam], str(ep.raw.source)) for cam in ep.image_index}
        if self._ds is None:
            self._open(ep, decoded)
        features, shapes = self._features, self._shapes
        if set(decoded) != set(shapes) or ep.state.shape[1] != features["observation.state"]["shape"][0]:
            raise ValueError(f"{ep.raw.source}: episode layout (cameras {sorted(decoded)}, state width "
                             f"{ep.state.shape[1]}) differs from the {self.robot} dataset's")
        ee_delta = (_canonical_ee_delta(ep.extras["ee_pose"], ep.extras.get("gripper"))
                    if "ee_pose" in ep.extras and "action.ee_delta" in features else None)
        held = {}
        for cam in shapes:  # ticks before the first valid frame show the first frame, masked invalid
            valid = np.where(ep.image_index[cam] >= 0)[0]
            held[cam] = decoded[cam][ep.image_index[cam][valid[0]]] if valid.size else np.zeros(shapes[cam], np.uint8)
        task = ep.raw.instruction or "unspecified task"
        try:
            self._add_frames(ep, decoded, held, ee_delta, task)
            self._ds.save_episode()
        except BaseException:
            self._ds.clear_episode_buffer()  # leave the writer ready for the next episode
            raise
        return self._record(ep)

    def _add_frames(self, ep: SyncedEpisode, decoded, held, ee_delta, task: str) -> None:
        features, shapes = self._features, self._shapes
        for k in range(ep.n_ticks):
            frame = {"observation.state": ep.state[k].astype(np.float32), "action": ep.action[k].astype(np.float32),
                     "task": task}
            if "observation.gripper" in features:
                frame["observation.gripper"] = ep.extras["gripper"][k, :1].astype(np.float32)
            if ee_delta is not None:
                frame["observation.ee_pose"] = ep.extras["ee_pose"][k].astype(np.float32)
                frame["action.ee_delta"] = ee_delta[k].astype(np.float32)
            for cam in shapes:
                j = int(ep.image_index[cam][k])
                if j >= 0:
                    held[cam] = decoded[cam][j]
                frame[camera_key(cam)] = held[cam]
                frame[valid_key(cam)] = np.array([1.0 if j >= 0 else 0.0], np.float32)
            self._ds.add_frame(frame)

    def _record(self, ep: SyncedEpisode) -> int:
        n = self.episodes
        self.frames += ep.n_ticks
        self._ep_lines.append(json.dumps({
            "episode_index": n, "episode_key": ep.raw.episode_key, "source": str(ep.raw.source),
            "source_sha256": ep.raw.source_sha256, "robot": self.robot, "instruction": ep.raw.instruction,
            "control_rate_hz": ep.raw.control_rate_hz, "action_convention": ep.raw.action_convention,
            "embodiment": ep.raw.embodiment, "counts": ep.counts, "flags": ep.flags, "reader_notes": ep.raw.problems,
        }, sort_keys=True))
        self._label_lines.append(json.dumps({"episode_index": n, "episode_key": ep.raw.episode_key,
                                             "labels": ep.raw.labels}, sort_keys=True))
        if self.progress:
            self.progress(f"{self.robot}: wrote episode {n + 1} ({ep.n_ticks} frames)")
        return n

    def close(self) -> dict:
        """Finalize and publish; returns a summary. Without episodes nothing is published."""
        try:
            if self._ds is None:
                return {"robot": self.robot, "episodes": 0, "frames": 0, "path": None}
            self._ds.finalize()
            (self._tmp / EPISODES_FILE).write_text("\n".join(self._ep_lines) + "\n")
            (self._tmp / LABELS_FILE).write_text("\n".join(self._label_lines) + "\n")
            _publish(self._tmp, self.final)
            return {"robot": self.robot, "episodes": self.episodes, "frames": self.frames, "fps": self._fps,
                    "path": str(self.final), "features": sorted(self._features)}
        finally:
            self.abort()

    def abort(self) -> None:
        shutil.rmtree(self._tmp_parent, ignore_errors=True)


def write_robot_dataset(episodes: list[SyncedEpisode], root: Path, robot: str, use_videos: bool = True,
                        progress: Callable[[str], None] | None = None) -> dict:
    """Write one robot's episodes as a LeRobot v3.0 dataset at ``root/robot`` (all or nothing)."""
    if not episodes:
        raise ValueError(f"robot '{robot}': no episodes to write")
    w = RobotDatasetWriter(root, robot, use_videos, progress)
    try:
        for ep in episodes:
            w.add(ep)
    except BaseException:
        w.abort()
        raise
    return w.close()


def read_episode_meta(dataset_dir: Path) -> list[dict]:
    p = Path(dataset_dir) / EPISODES_FILE
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
