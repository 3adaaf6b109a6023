"""Write synced episodes as LeRobot v3.0 datasets, one per robot.

Two writers produce the same dataset (``tests/assets/episodes/test_lerobot_writer.py``
compares them column by column):

* ``RobotDatasetWriter`` (the default, videos only) keeps LeRobot's metadata API
  (``LeRobotDatasetMetadata``: info, tasks, episodes, stats), writes the frame table with
  LeRobot's own schema (``get_hf_features_from_features``) through one pyarrow
  ``ParquetWriter``, and encodes each camera as one continuous stream per file
  (``video_stream.VideoStreamWriter``) with exact per-episode statistics
  (``episode_stats``). It avoids the fixed per-episode costs of ``LeRobotDataset.save_episode``
  (an HF ``datasets`` map per episode, PNG staging of every frame, an encoder start and a
  remux of the growing file per episode), which made ingestion of short episodes 7-9x slower
  than encoding their video.
* ``LeRobotApiWriter`` goes through ``LeRobotDataset.add_frame``/``save_episode``; it is the
  reference, and the writer for image (not video) datasets.

Each dataset lives in ``<root>/<robot>/`` and is published atomically: it is built in a
hidden temporary folder beside the target and renamed into place only after it is complete,
so a killed process leaves no partial dataset visible and the next run starts clean.

Besides LeRobot's own files, ``meta/xembody_episodes.jsonl`` holds per-episode provenance
(source file and its sha256, instruction, embodiment descriptor, sync counts, flags) and
``meta/xembody_labels.jsonl`` the ground-truth labels — kept apart from any model input.
"""

from __future__ import annotations

import abc
import contextlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from assets.episodes.episode_stats import camera_stats, vector_stats
from assets.episodes.sync import SyncedEpisode
from assets.core.types import TimedImages
from assets.episodes.video_stream import VideoStreamWriter
from assets.core.image_codec import decode_rgb

log = logging.getLogger(__name__)

EPISODES_FILE = "meta/xembody_episodes.jsonl"
LABELS_FILE = "meta/xembody_labels.jsonl"
IMAGE_PREFIX = "observation.images."


class FrameDecodeError(ValueError):
    """A camera frame could not be decoded; names the source and frame."""


class DatasetWriteError(RuntimeError):
    """Writing a dataset failed part-way; it is abandoned (never published half-written)."""


def _decode_video_frames(path: Path, frame_indices) -> list[np.ndarray]:
    """Frames ``frame_indices`` (numbered from the video's first frame; all if None) of an mp4,
    decoding only the span they cover: seek to the keyframe before the first, stop after the
    last. An episode inside a LeRobot v3 file that holds many costs its own frames, not the file."""
    import av

    got: dict[int, np.ndarray] = {}
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if frame_indices is None:
                return [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
            idx = np.asarray(frame_indices, dtype=int)
            if idx.size == 0:
                return []
            wanted, lo, hi = set(idx.tolist()), int(idx.min()), int(idx.max())
            fps = float(stream.average_rate or stream.guessed_rate or 0)
            t0 = float(stream.start_time * stream.time_base) if stream.start_time is not None else 0.0
            seek = fps > 0 and lo > 0
            if seek:
                container.seek(int((t0 + lo / fps) / stream.time_base), stream=stream, backward=True)
            for n, f in enumerate(container.decode(stream)):
                k = int(round((f.time - t0) * fps)) if seek and f.time is not None else n
                if k > hi:
                    break
                if k in wanted:
                    got[k] = f.to_ndarray(format="rgb24")
    except (av.error.FFmpegError, OSError, IndexError) as exc:
        raise FrameDecodeError(f"{path}: cannot decode video ({exc})") from exc
    missing = sorted(wanted - set(got))
    if missing:
        raise FrameDecodeError(f"{path}: needs frame {missing[0]}, the video has none such "
                               f"({len(missing)} of {len(wanted)} frames missing)")
    return [got[int(i)] for i in idx]


def _decode_frames(images: TimedImages, source: str) -> list[np.ndarray]:
    from PIL import UnidentifiedImageError

    if images.encoding in ("jpeg", "png"):
        out = []
        for i, data in enumerate(images.frames):
            try:
                out.append(decode_rgb(data))
            except (UnidentifiedImageError, OSError) as exc:
                raise FrameDecodeError(f"{source}: camera frame {i} is not a decodable {images.encoding} ({exc})") from exc
        return out
    if images.encoding == "rgb8":
        return [np.asarray(f, dtype=np.uint8) for f in images.frames]
    if images.encoding.startswith("video:"):
        return _decode_video_frames(Path(images.encoding[len("video:"):]), images.frame_indices)
    raise FrameDecodeError(f"{source}: unknown image encoding '{images.encoding}'")


def decode_episode_frames(ep: SyncedEpisode) -> dict[str, list[np.ndarray]]:
    """Every camera's frames of an episode as HWC uint8 RGB arrays; FrameDecodeError names a bad one."""
    return {cam: _decode_frames(ep.raw.images[cam], str(ep.raw.source)) for cam in ep.image_index}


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


def tick_frames(index: np.ndarray) -> np.ndarray | None:
    """Which decoded frame each control tick shows: the latest valid one, and before the first
    valid frame the first one (those ticks are masked invalid). None if the camera has none."""
    index = np.asarray(index, dtype=int)
    valid = index >= 0
    if not valid.any():
        return None
    pos = np.where(valid, np.arange(index.size), -1)
    pos = np.maximum.accumulate(pos)
    pos[pos < 0] = int(np.argmax(valid))
    return index[pos]


class _WriterBase(abc.ABC):
    """What both writers share: the hidden build folder, provenance sidecars, atomic publish."""

    def __init__(self, root: Path, robot: str, progress: Callable[[str], None] | None = None):
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config at info level per video
        import av

        av.logging.set_level(av.logging.ERROR)
        self.root, self.robot, self.progress = Path(root), robot, progress
        self.root.mkdir(parents=True, exist_ok=True)
        self.final = self.root / robot
        self._tmp_parent = Path(tempfile.mkdtemp(prefix=f".{robot}.tmp-", dir=self.root))
        self._tmp = self._tmp_parent / robot
        self._opened = False
        self._features: dict = {}
        self._shapes: dict[str, tuple[int, int, int]] = {}
        self._fps = 0
        self._ep_lines: list[str] = []
        self._label_lines: list[str] = []
        self.frames = 0

    @property
    def episodes(self) -> int:
        return len(self._ep_lines)

    @abc.abstractmethod
    def _open(self, ep: SyncedEpisode) -> None:
        """Create the dataset from its first episode (features, fps, shapes are set)."""

    @abc.abstractmethod
    def _write(self, ep: SyncedEpisode, frames: dict[str, list[np.ndarray]], ticks: dict[str, np.ndarray],
               ee_delta: np.ndarray | None, task: str) -> None:
        """Write one episode whose tick ``k`` of camera ``c`` shows ``frames[c][ticks[c][k]]``."""

    @abc.abstractmethod
    def _finish(self) -> None:
        """Flush and close everything; the folder is then complete."""

    def _release(self) -> None:
        """Drop open handles (after a failure); the folder is removed by abort()."""

    def add(self, ep: SyncedEpisode, decoded: dict[str, list[np.ndarray]] | None = None) -> int:
        """Append one episode, given its decoded frames or decoding them first (a bad frame raises
        before anything is written). Returns the episode's index in the dataset."""
        decoded = dict(decode_episode_frames(ep) if decoded is None else decoded)
        if not self._opened:
            self._fps = int(round(ep.raw.control_rate_hz or 1.0 / np.median(np.diff(ep.t))))
            self._shapes = {cam: tuple(int(s) for s in frames[0].shape) for cam, frames in decoded.items() if frames}
            self._open(ep)
            self._opened = True
        features, shapes = self._features, self._shapes
        if set(decoded) != set(shapes) or ep.state.shape[1] != features["observation.state"]["shape"][0]:
            raise ValueError(f"{ep.raw.source}: episode layout (cameras {sorted(decoded)}, state width "
                             f"{ep.state.shape[1]}) differs from the {self.robot} dataset's")
        for cam, frames in decoded.items():
            if frames and tuple(frames[0].shape) != shapes[cam]:
                raise ValueError(f"{ep.raw.source}: camera {cam} frames are {tuple(frames[0].shape)}, "
                                 f"the {self.robot} dataset's are {shapes[cam]}")
        ee_delta = (_canonical_ee_delta(ep.extras["ee_pose"], ep.extras.get("gripper"))
                    if "ee_pose" in ep.extras and "action.ee_delta" in features else None)
        ticks = {cam: tick_frames(ep.image_index[cam]) for cam in shapes}
        for cam in shapes:
            if ticks[cam] is None:  # a camera with no valid frame shows black, masked invalid
                decoded[cam], ticks[cam] = [np.zeros(shapes[cam], np.uint8)], np.zeros(ep.n_ticks, dtype=int)
        self._write(ep, decoded, ticks, ee_delta, ep.raw.instruction or "unspecified task")
        return self._record(ep)

    def _numeric_columns(self, ep: SyncedEpisode, ee_delta: np.ndarray | None) -> dict[str, np.ndarray]:
        cols = {"observation.state": ep.state.astype(np.float32), "action": ep.action.astype(np.float32)}
        if "observation.gripper" in self._features:
            cols["observation.gripper"] = ep.extras["gripper"][:, :1].astype(np.float32)
        if ee_delta is not None:
            cols["observation.ee_pose"] = ep.extras["ee_pose"].astype(np.float32)
            cols["action.ee_delta"] = ee_delta.astype(np.float32)
        for cam in self._shapes:
            cols[valid_key(cam)] = (np.asarray(ep.image_index[cam]) >= 0).astype(np.float32)[:, None]
        return cols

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
            if not self._opened:
                return {"robot": self.robot, "episodes": 0, "frames": 0, "path": None}
            self._finish()
            (self._tmp / EPISODES_FILE).write_text("\n".join(self._ep_lines) + "\n")
            (self._tmp / LABELS_FILE).write_text("\n".join(self._label_lines) + "\n")
            _publish(self._tmp, self.final)
            return {"robot": self.robot, "episodes": self.episodes, "frames": self.frames, "fps": self._fps,
                    "path": str(self.final), "features": sorted(self._features)}
        finally:
            self.abort()

    def abort(self) -> None:
        self._release()
        shutil.rmtree(self._tmp_parent, ignore_errors=True)


class RobotDatasetWriter(_WriterBase):
    """Streams one robot's episodes into a LeRobot v3.0 video dataset; ``close()`` publishes it.

    Memory stays flat: an episode's frames are encoded and released before the next is read,
    and frame rows go to the parquet file episode by episode.
    """

    def __init__(self, root: Path, robot: str, progress: Callable[[str], None] | None = None,
                 encoder_threads: int | None = None, data_files_size_in_mb: float | None = None,
                 video_files_size_in_mb: float | None = None):
        super().__init__(root, robot, progress)
        self.encoder_threads = encoder_threads
        self._file_limits = {"data_files_size_in_mb": data_files_size_in_mb,
                             "video_files_size_in_mb": video_files_size_in_mb}  # None: LeRobot's defaults
        self._meta = None
        self._videos: dict[str, VideoStreamWriter] = {}
        self._pq = None
        self._data_chunk, self._data_file, self._data_bytes = 0, 0, 0
        self._episode_stats: list[dict] = []
        self._tasks: dict[str, int] = {}  # task -> index, written once at the end (LeRobot rewrites per task)

    def _open(self, ep: SyncedEpisode) -> None:
        from lerobot.configs.video import rgb_encoder_defaults
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
        from lerobot.datasets.feature_utils import get_hf_features_from_features

        self._meta = LeRobotDatasetMetadata.create(
            repo_id=f"xembody/{self.robot}", fps=self._fps, features=dataset_features(ep, self._shapes, True),
            robot_type=self.robot, root=self._tmp, use_videos=True, **self._file_limits)
        self._features = self._meta.features
        self._schema = get_hf_features_from_features(self._features).arrow_schema
        encoder = rgb_encoder_defaults()
        for cam, (h, w, _) in self._shapes.items():
            self._videos[cam] = VideoStreamWriter(
                self._tmp, self._meta.video_path, camera_key(cam), self._fps, w, h, encoder,
                self._meta.chunks_size, self._meta.video_files_size_in_mb, self.encoder_threads)

    def _table(self, cols: dict[str, np.ndarray]):
        import pyarrow as pa

        arrays = []
        for fld in self._schema:
            x = np.asarray(cols[fld.name])
            if x.ndim == 2 and not (pa.types.is_list(fld.type) or pa.types.is_fixed_size_list(fld.type)):
                x = x.reshape(-1)  # (T, 1) feature stored as a scalar column
            if x.ndim == 2:
                arr = pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1]).cast(fld.type)
            else:
                arr = pa.array(x, type=fld.type)
            arrays.append(arr)
        return pa.Table.from_arrays(arrays, schema=self._schema)

    def _write_rows(self, table) -> dict:
        import pyarrow.parquet as pq
        from lerobot.datasets.utils import update_chunk_file_indices

        limit = self._meta.data_files_size_in_mb * 1024 * 1024
        if self._pq is not None and self._data_bytes + table.nbytes >= limit:
            self._pq.close()
            self._pq, self._data_bytes = None, 0
            self._data_chunk, self._data_file = update_chunk_file_indices(self._data_chunk, self._data_file,
                                                                          self._meta.chunks_size)
        if self._pq is None:
            path = self._tmp / self._meta.data_path.format(chunk_index=self._data_chunk, file_index=self._data_file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._pq = pq.ParquetWriter(path, schema=table.schema, compression="snappy", use_dictionary=True)
        self._pq.write_table(table)
        self._data_bytes += table.nbytes
        return {"data/chunk_index": self._data_chunk, "data/file_index": self._data_file}

    def _write(self, ep, frames, ticks, ee_delta, task) -> None:
        from lerobot.datasets.feature_utils import validate_episode_buffer

        meta, n = self._meta, ep.n_ticks
        index, start = meta.total_episodes, meta.total_frames
        cols = self._numeric_columns(ep, ee_delta)
        cols.update({"timestamp": (np.arange(n) / self._fps).astype(np.float32),
                     "frame_index": np.arange(n, dtype=np.int64),
                     "episode_index": np.full(n, index, dtype=np.int64),
                     "index": np.arange(start, start + n, dtype=np.int64),
                     "task_index": np.zeros(n, dtype=np.int64)})
        videos = {camera_key(c): None for c in self._shapes}
        validate_episode_buffer({**cols, **videos, "episode_index": index, "size": n, "task": [task]}, index,
                                self._features)
        try:  # from here on a failure leaves the files half-written: the dataset is abandoned
            cols["task_index"][:] = self._tasks.setdefault(task, len(self._tasks))
            stats = {}
            for key, ft in self._features.items():
                if ft["dtype"] == "video":
                    cam = next(c for c in self._shapes if camera_key(c) == key)
                    stats[key] = camera_stats(frames[cam], ticks[cam])
                elif ft["dtype"] not in ("string", "language"):
                    stats[key] = vector_stats(cols[key])
            ep_meta = self._write_rows(self._table(cols))
            ep_meta.update({"dataset_from_index": start, "dataset_to_index": start + n})
            for cam, vw in self._videos.items():
                ep_meta["episode_index"] = index
                ep_meta.update(vw.start_episode())
                for k in range(n):
                    vw.write(frames[cam][ticks[cam][k]])
                ep_meta.update(vw.end_episode())
            self._save_episode_meta(index, n, task, stats, ep_meta)
        except Exception as exc:
            raise DatasetWriteError(f"{self.robot}: writing episode {index} from {ep.raw.source} failed "
                                    f"({type(exc).__name__}: {exc}); the dataset is not published") from exc

    def _save_episode_meta(self, index: int, n: int, task: str, stats: dict, ep_meta: dict) -> None:
        """``LeRobotDatasetMetadata.save_episode`` without its per-episode rewrite of info.json and
        stats.json (each rewrite costs more than encoding a short episode); both are written
        once in ``_finish``, with the same aggregate (``aggregate_stats`` over all episodes)."""
        from lerobot.utils.utils import flatten_dict

        meta = self._meta
        row = {"episode_index": index, "tasks": [task], "length": n, **ep_meta, **flatten_dict({"stats": stats})}
        meta._save_episode_metadata(row)  # buffered parquet rows, chunk/file bookkeeping (LeRobot's)
        meta.info.total_episodes += 1
        meta.info.total_frames += n
        meta.info.total_tasks = len(self._tasks)
        meta.info.splits = {"train": f"0:{meta.info.total_episodes}"}
        self._episode_stats.append(stats)

    def _finish(self) -> None:
        import pandas as pd
        from lerobot.datasets.compute_stats import aggregate_stats
        from lerobot.datasets.io_utils import write_info, write_stats, write_tasks

        self._meta.tasks = pd.DataFrame({"task_index": list(self._tasks.values())},
                                        index=pd.Index(list(self._tasks), name="task"))
        write_tasks(self._meta.tasks, self._meta.root)
        for vw in self._videos.values():
            vw.close()
        for vw in self._videos.values():
            self._meta.update_video_info(vw.key, video_encoder=vw.encoder)
        self._meta.stats = aggregate_stats(self._episode_stats)
        write_stats(self._meta.stats, self._meta.root)
        write_info(self._meta.info, self._meta.root)
        if self._pq is not None:
            self._pq.close()
            self._pq = None
        self._meta.finalize()

    def _release(self) -> None:
        for vw in self._videos.values():
            vw.abort()
        with contextlib.suppress(Exception):  # the folder is being thrown away
            if self._pq is not None:
                self._pq.close()
            if self._meta is not None:
                # Otherwise LeRobot's metadata flushes its buffer on garbage collection, into a
                # folder that is already gone (recreating it).
                self._meta._metadata_buffer.clear()
                self._meta.finalize()
        self._pq = self._meta = None


class LeRobotApiWriter(_WriterBase):
    """The reference writer: every frame through ``LeRobotDataset.add_frame``, every episode
    through ``save_episode``. Also writes image (not video) datasets."""

    def __init__(self, root: Path, robot: str, use_videos: bool = True,
                 progress: Callable[[str], None] | None = None):
        super().__init__(root, robot, progress)
        self.use_videos = use_videos
        self._ds = None

    def _open(self, ep: SyncedEpisode) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self._features = dataset_features(ep, self._shapes, self.use_videos)
        self._ds = LeRobotDataset.create(repo_id=f"xembody/{self.robot}", fps=self._fps, features=self._features,
                                         root=self._tmp, robot_type=self.robot, use_videos=self.use_videos,
                                         video_backend="pyav")

    def _write(self, ep, frames, ticks, ee_delta, task) -> None:
        cols = self._numeric_columns(ep, ee_delta)
        try:
            for k in range(ep.n_ticks):
                frame = {key: v[k] for key, v in cols.items()}
                frame["task"] = task
                for cam in self._shapes:
                    frame[camera_key(cam)] = frames[cam][ticks[cam][k]]
                self._ds.add_frame(frame)
            self._ds.save_episode()
        except BaseException:
            self._ds.clear_episode_buffer()  # leave the writer ready for the next episode
            raise

    def _finish(self) -> None:
        self._ds.finalize()

    def _release(self) -> None:
        if self._ds is not None:  # finalize now, not on garbage collection after the folder is gone
            with contextlib.suppress(Exception):
                self._ds.clear_episode_buffer()
                self._ds.finalize()
            self._ds = None


WRITERS = ("stream", "lerobot")


def make_writer(root: Path, robot: str, use_videos: bool = True, writer: str = "stream",
                progress: Callable[[str], None] | None = None) -> _WriterBase:
    """The streaming writer for video datasets; LeRobot's own for images or when asked."""
    if writer not in WRITERS:
        raise ValueError(f"unknown dataset writer '{writer}' (choose from {', '.join(WRITERS)})")
    if writer == "stream" and use_videos:
        return RobotDatasetWriter(root, robot, progress)
    return LeRobotApiWriter(root, robot, use_videos, progress)

def write_robot_dataset(episodes: list[SyncedEpisode], root: Path, robot: str, use_videos: bool = True,
                        progress: Callable[[str], None] | None = None, writer: str = "stream") -> dict:
    """Write one robot's episodes as a LeRobot v3.0 dataset at ``root/robot`` (all or nothing)."""
    if not episodes:
        raise ValueError(f"robot '{robot}': no episodes to write")
    w = make_writer(root, robot, use_videos, writer, progress)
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
