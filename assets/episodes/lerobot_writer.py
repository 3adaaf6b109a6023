"""Write synced episodes as LeRobot v3.0 datasets, one per robot.

Two writers produce the same dataset (``tests/assets/episodes/test_lerobot_writer.py``
compares them column by column):

* ``RobotDatasetWriter`` (the default, videos only) keeps LeRobot's metadata API
  (``LeRobotDatasetMetadata``: info, tasks, episodes, stats), writes the frame table in
  LeRobot's own schema through one pyarrow ``ParquetWriter`` (``frame_table``), and encodes each camera as one continuous stream per file
  (``video_stream.VideoStreamWriter``) with exact per-episode statistics
  (``episode_stats``). It avoids the fixed per-episode costs of ``LeRobotDataset.save_episode``
  (an HF ``datasets`` map per episode, PNG staging of every frame, an encoder start and a
  remux of the growing file per episode), which made ingestion of short episodes 7-9x slower
  than encoding their video. The two private LeRobot members it needs are reached only
  through ``lerobot_compat`` (checked against the pinned LeRobot version).
* ``LeRobotApiWriter`` goes through ``LeRobotDataset.add_frame``/``save_episode``; it is the
  reference, and the writer for image (not video) datasets. It takes LeRobot's own speed
  options ``streaming_encoding`` and ``encoder_threads``.

What the writers share lives beside them: frame decoding (``frames``), the feature spec and
columns (``features``), the hidden build folder and atomic publish (``publish``) and the
provenance and label files (``sidecars``). Names other packages import from here are
re-exported: ``read_episode_meta``, ``LABELS_FILE``, ``FrameDecodeError``.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from assets.core.feature_keys import OBS_STATE
from assets.episodes.episode_stats import camera_stats, vector_stats
from assets.episodes.features import EE_DELTA, camera_key, canonical_ee_delta, dataset_features, numeric_columns
from assets.episodes.frame_table import FrameTableWriter
from assets.episodes.frames import FrameDecodeError, decode_episode_frames, tick_frames
from assets.episodes.lerobot_compat import EpisodeMetadataInternals, require_supported_lerobot
from assets.episodes.publish import BuildFolder
from assets.episodes.publish import publish_folder as _publish  # looked up here at each publish (tests interrupt it)
from assets.episodes.sidecars import EPISODES_FILE, LABELS_FILE, SidecarLines, read_episode_meta
from assets.episodes.sync import SyncedEpisode
from assets.episodes.video_stream import VideoStreamWriter

__all__ = [
    "EPISODES_FILE",
    "LABELS_FILE",
    "WRITERS",
    "DatasetWriteError",
    "EpisodeWriter",
    "FrameDecodeError",
    "LeRobotApiWriter",
    "RobotDatasetWriter",
    "make_writer",
    "read_episode_meta",
    "write_robot_dataset",
]

log = logging.getLogger(__name__)


class DatasetWriteError(RuntimeError):
    """Writing a dataset failed part-way; it is abandoned (never published half-written)."""


class EpisodeWriter(abc.ABC):
    """What both writers share: the hidden build folder, layout checks, provenance sidecars, atomic publish."""

    def __init__(self, root: Path, robot: str, progress: Callable[[str], None] | None = None):
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config at info level per video
        import av

        av.logging.set_level(av.logging.ERROR)
        self.root, self.robot, self.progress = Path(root), robot, progress
        self._build = BuildFolder(self.root, robot)
        self.final, self._tmp = self._build.final, self._build.path
        self._opened = False
        self._features: dict = {}
        self._shapes: dict[str, tuple[int, int, int]] = {}
        self._fps = 0
        self._sidecars = SidecarLines()
        self.frames = 0

    @property
    def episodes(self) -> int:
        return len(self._sidecars)

    @abc.abstractmethod
    def _open(self, ep: SyncedEpisode) -> None:
        """Create the dataset from its first episode (features, fps, shapes are set)."""

    @abc.abstractmethod
    def _write(
        self,
        ep: SyncedEpisode,
        frames: dict[str, list[np.ndarray]],
        ticks: dict[str, np.ndarray],
        ee_delta: np.ndarray | None,
        task: str,
    ) -> None:
        """Write one episode whose tick ``k`` of camera ``c`` shows ``frames[c][ticks[c][k]]``."""

    @abc.abstractmethod
    def _finish(self) -> None:
        """Flush and close everything; the folder is then complete."""

    @abc.abstractmethod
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
        self._check_layout(ep, decoded)
        shapes = self._shapes
        ee_delta = (
            canonical_ee_delta(ep.extras["ee_pose"], ep.extras.get("gripper"))
            if "ee_pose" in ep.extras and EE_DELTA in self._features
            else None
        )
        ticks = {cam: tick_frames(ep.image_index[cam]) for cam in shapes}
        for cam in shapes:
            if ticks[cam] is None:  # a camera with no valid frame shows black, masked invalid
                decoded[cam], ticks[cam] = [np.zeros(shapes[cam], np.uint8)], np.zeros(ep.n_ticks, dtype=int)
        self._write(ep, decoded, ticks, ee_delta, ep.raw.instruction or "unspecified task")
        return self._record(ep)

    def _check_layout(self, ep: SyncedEpisode, decoded: dict[str, list[np.ndarray]]) -> None:
        """ValueError if the episode's cameras, state width or frame shapes differ from the dataset's."""
        shapes = self._shapes
        if set(decoded) != set(shapes) or ep.state.shape[1] != self._features[OBS_STATE]["shape"][0]:
            raise ValueError(
                f"{ep.raw.source}: episode layout (cameras {sorted(decoded)}, state width "
                f"{ep.state.shape[1]}) differs from the {self.robot} dataset's"
            )
        for cam, frames in decoded.items():
            if frames and tuple(frames[0].shape) != shapes[cam]:
                raise ValueError(
                    f"{ep.raw.source}: camera {cam} frames are {tuple(frames[0].shape)}, "
                    f"the {self.robot} dataset's are {shapes[cam]}"
                )

    def _numeric_columns(self, ep: SyncedEpisode, ee_delta: np.ndarray | None) -> dict[str, np.ndarray]:
        return numeric_columns(ep, self._features, self._shapes, ee_delta)

    def _record(self, ep: SyncedEpisode) -> int:
        n = self.episodes
        self.frames += ep.n_ticks
        self._sidecars.add(ep, n, self.robot)
        if self.progress:
            self.progress(f"{self.robot}: wrote episode {n + 1} ({ep.n_ticks} frames)")
        return n

    def close(self) -> dict:
        """Finalize and publish; returns a summary. Without episodes nothing is published."""
        try:
            if not self._opened:
                return {"robot": self.robot, "episodes": 0, "frames": 0, "path": None}
            self._finish()
            self._sidecars.write(self._tmp)
            _publish(self._tmp, self.final)
            return {
                "robot": self.robot,
                "episodes": self.episodes,
                "frames": self.frames,
                "fps": self._fps,
                "path": str(self.final),
                "features": sorted(self._features),
            }
        finally:
            self.abort()

    def abort(self) -> None:
        self._release()
        self._build.remove()


class RobotDatasetWriter(EpisodeWriter):
    """Streams one robot's episodes into a LeRobot v3.0 video dataset; ``close()`` publishes it.

    Memory stays flat: an episode's frames are encoded and released before the next is read,
    and frame rows go to the parquet file episode by episode.
    """

    def __init__(
        self,
        root: Path,
        robot: str,
        progress: Callable[[str], None] | None = None,
        encoder_threads: int | None = None,
        data_files_size_in_mb: float | None = None,
        video_files_size_in_mb: float | None = None,
    ):
        require_supported_lerobot()  # before any folder is made
        super().__init__(root, robot, progress)
        self.encoder_threads = encoder_threads
        self._file_limits = {  # None: LeRobot's defaults
            "data_files_size_in_mb": data_files_size_in_mb,
            "video_files_size_in_mb": video_files_size_in_mb,
        }
        self._meta = None
        self._internals: EpisodeMetadataInternals | None = None
        self._videos: dict[str, VideoStreamWriter] = {}
        self._rows: FrameTableWriter | None = None
        self._episode_stats: list[dict] = []
        self._tasks: dict[str, int] = {}  # task -> index, written once at the end (LeRobot rewrites per task)

    def _open(self, ep: SyncedEpisode) -> None:
        from lerobot.configs.video import rgb_encoder_defaults
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        self._meta = LeRobotDatasetMetadata.create(
            repo_id=f"xembody/{self.robot}",
            fps=self._fps,
            features=dataset_features(ep, self._shapes, True),
            robot_type=self.robot,
            root=self._tmp,
            use_videos=True,
            **self._file_limits,
        )
        self._internals = EpisodeMetadataInternals(self._meta)
        self._features = self._meta.features
        self._rows = FrameTableWriter(
            self._tmp,
            self._features,
            self._meta.data_path,
            self._meta.chunks_size,
            self._meta.data_files_size_in_mb,
        )
        encoder = rgb_encoder_defaults()
        for cam, (h, w, _) in self._shapes.items():
            self._videos[cam] = VideoStreamWriter(
                self._tmp,
                self._meta.video_path,
                camera_key(cam),
                self._fps,
                w,
                h,
                encoder,
                self._meta.chunks_size,
                self._meta.video_files_size_in_mb,
                self.encoder_threads,
            )

    def _frame_columns(self, ep: SyncedEpisode, ee_delta: np.ndarray | None, index: int, start: int) -> dict:
        """All non-video columns of an episode, ``task_index`` still 0."""
        n = ep.n_ticks
        cols = self._numeric_columns(ep, ee_delta)
        cols.update(
            {
                "timestamp": (np.arange(n) / self._fps).astype(np.float32),
                "frame_index": np.arange(n, dtype=np.int64),
                "episode_index": np.full(n, index, dtype=np.int64),
                "index": np.arange(start, start + n, dtype=np.int64),
                "task_index": np.zeros(n, dtype=np.int64),
            }
        )
        return cols

    def _stats(self, cols: dict, frames: dict[str, list[np.ndarray]], ticks: dict[str, np.ndarray]) -> dict:
        """Exact per-episode statistics of every feature, in LeRobot's layout."""
        stats = {}
        for key, ft in self._features.items():
            if ft["dtype"] == "video":
                cam = next(c for c in self._shapes if camera_key(c) == key)
                stats[key] = camera_stats(frames[cam], ticks[cam])
            elif ft["dtype"] not in ("string", "language"):
                stats[key] = vector_stats(cols[key])
        return stats

    def _write(self, ep, frames, ticks, ee_delta, task) -> None:
        from lerobot.datasets.feature_utils import validate_episode_buffer

        meta, n = self._meta, ep.n_ticks
        index, start = meta.total_episodes, meta.total_frames
        cols = self._frame_columns(ep, ee_delta, index, start)
        videos = {camera_key(c): None for c in self._shapes}
        buffer = {**cols, **videos, "episode_index": index, "size": n, "task": [task]}
        validate_episode_buffer(buffer, index, self._features)
        try:  # from here on a failure leaves the files half-written: the dataset is abandoned
            cols["task_index"][:] = self._tasks.setdefault(task, len(self._tasks))
            stats = self._stats(cols, frames, ticks)
            ep_meta = self._rows.write(cols)
            ep_meta.update({"dataset_from_index": start, "dataset_to_index": start + n})
            for cam, vw in self._videos.items():
                ep_meta["episode_index"] = index
                ep_meta.update(vw.start_episode())
                for k in range(n):
                    vw.write(frames[cam][ticks[cam][k]])
                ep_meta.update(vw.end_episode())
            self._save_episode_meta(index, n, task, stats, ep_meta)
        except Exception as exc:
            raise DatasetWriteError(
                f"{self.robot}: writing episode {index} from {ep.raw.source} failed "
                f"({type(exc).__name__}: {exc}); the dataset is not published"
            ) from exc

    def _save_episode_meta(self, index: int, n: int, task: str, stats: dict, ep_meta: dict) -> None:
        """``LeRobotDatasetMetadata.save_episode`` without its per-episode rewrite of info.json and
        stats.json (each rewrite costs more than encoding a short episode); both are written
        once in ``_finish``, with the same aggregate (``aggregate_stats`` over all episodes)."""
        from lerobot.utils.utils import flatten_dict

        meta = self._meta
        row = {"episode_index": index, "tasks": [task], "length": n, **ep_meta, **flatten_dict({"stats": stats})}
        self._internals.append_episode_row(row)  # buffered parquet rows, chunk/file bookkeeping (LeRobot's)
        meta.info.total_episodes += 1
        meta.info.total_frames += n
        meta.info.total_tasks = len(self._tasks)
        meta.info.splits = {"train": f"0:{meta.info.total_episodes}"}
        self._episode_stats.append(stats)

    def _finish(self) -> None:
        import pandas as pd
        from lerobot.datasets.compute_stats import aggregate_stats
        from lerobot.datasets.io_utils import write_info, write_stats, write_tasks

        self._meta.tasks = pd.DataFrame(
            {"task_index": list(self._tasks.values())}, index=pd.Index(list(self._tasks), name="task")
        )
        write_tasks(self._meta.tasks, self._meta.root)
        for vw in self._videos.values():
            vw.close()
        for vw in self._videos.values():
            self._meta.update_video_info(vw.key, video_encoder=vw.encoder)
        self._meta.stats = aggregate_stats(self._episode_stats)
        write_stats(self._meta.stats, self._meta.root)
        write_info(self._meta.info, self._meta.root)
        self._rows.close()
        self._meta.finalize()

    def _release(self) -> None:
        for vw in self._videos.values():
            vw.abort()
        with contextlib.suppress(Exception):  # the folder is being thrown away
            if self._rows is not None:
                self._rows.close()
            if self._meta is not None:
                # Otherwise LeRobot's metadata flushes its buffer on garbage collection, into a
                # folder that is already gone (recreating it).
                if self._internals is not None:
                    self._internals.discard_buffered_rows()
                self._meta.finalize()
        self._rows = self._meta = self._internals = None


class LeRobotApiWriter(EpisodeWriter):
    """The reference writer: every frame through ``LeRobotDataset.add_frame``, every episode
    through ``save_episode``. Also writes image (not video) datasets.

    ``streaming_encoding`` and ``encoder_threads`` go to ``LeRobotDataset.create`` unchanged
    (LeRobot's defaults: off, None = the codec decides); streaming feeds each camera's frames to an
    encoder thread as they are added instead of staging PNGs, LeRobot's fastest configuration.
    LeRobot's third speed option, ``batch_encoding_size`` > 1, is not offered: in lerobot 0.6.1 it
    fails on a new dataset at the first batch (``TypeError: 'NoneType' object is not
    subscriptable`` in ``_batch_save_episode_video``; huggingface/lerobot issues #2509, #2836).
    """

    def __init__(
        self,
        root: Path,
        robot: str,
        use_videos: bool = True,
        progress: Callable[[str], None] | None = None,
        *,
        streaming_encoding: bool = False,
        encoder_threads: int | None = None,
    ):
        super().__init__(root, robot, progress)
        self.use_videos = use_videos
        self._speed = {"streaming_encoding": streaming_encoding, "encoder_threads": encoder_threads}
        self._ds = None

    def _open(self, ep: SyncedEpisode) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self._features = dataset_features(ep, self._shapes, self.use_videos)
        self._ds = LeRobotDataset.create(
            repo_id=f"xembody/{self.robot}",
            fps=self._fps,
            features=self._features,
            root=self._tmp,
            robot_type=self.robot,
            use_videos=self.use_videos,
            video_backend="pyav",
            **self._speed,
        )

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


def make_writer(
    root: Path,
    robot: str,
    use_videos: bool = True,
    writer: str = "stream",
    progress: Callable[[str], None] | None = None,
) -> EpisodeWriter:
    """The streaming writer for video datasets; LeRobot's own for images or when asked."""
    if writer not in WRITERS:
        raise ValueError(f"unknown dataset writer '{writer}' (choose from {', '.join(WRITERS)})")
    if writer == "stream" and use_videos:
        return RobotDatasetWriter(root, robot, progress)
    return LeRobotApiWriter(root, robot, use_videos, progress)


def write_robot_dataset(
    episodes: list[SyncedEpisode],
    root: Path,
    robot: str,
    use_videos: bool = True,
    progress: Callable[[str], None] | None = None,
    writer: str = "stream",
) -> dict:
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
