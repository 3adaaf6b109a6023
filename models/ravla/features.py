"""Frozen-encoder features of the prepared dataset: the frames the policy stages read, once, cached.

Only the ticks the windows use are decoded and encoded (``WindowSampling.feature_stride``), at
the image encoder's resolution; image features are cached by content hash (``models.encoders.cache``),
so a re-materialization of unchanged data encodes nothing and repeated frames (a camera slower
than the control rate) are encoded once. The colour keypoints are computed on the frames with the
robot's own pixels left out (``episode_keypoints``), as the deployed model computes them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from assets.windows.prepare import EpisodeArrays
from assets.windows.prepared import PreparedData
from models.ravla.windows import Features, WindowSampling, needed_ticks, texts_needed


@dataclass
class FeatureReport:
    frames: int  # frames whose features the policy stages read
    image_misses: int  # frames encoded in this call (not in the cache)
    texts: int
    text_misses: int
    image_encoder: str
    text_encoder: str


def compute_features(
    prepared: PreparedData,
    episodes: Sequence[EpisodeArrays],
    info: dict[str, dict],
    sampling: WindowSampling,
    cache_root: Path,
    image_px: int,
    progress: Callable[[int], None] | None = None,
) -> tuple[Features, FeatureReport]:
    from models.encoders.cache import FeatureCache, encode_cached, encode_episode_ticks
    from models.encoders.frozen import image_encoder, text_encoder
    from models.encoders.scene import ColourKeypoints

    img = image_encoder(image_px)
    img_cache = FeatureCache.for_encoder(cache_root, img)
    kp = ColourKeypoints()
    scene: dict[str, dict[int, np.ndarray]] = {}
    ticks = needed_ticks(episodes, sampling)
    visual: dict[str, dict[int, np.ndarray]] = {}
    misses = frames = 0
    from assets.episodes.frame_reader import camera_keys

    for d, eps in dataset_groups(prepared, episodes):
        if d is None or not camera_keys(d):
            continue  # no camera: the policy sees a zero image feature
        requests = {e.episode_index: ticks[e.uid] for e in eps}
        out = encode_episode_ticks(d, requests, img, img_cache, progress=progress)
        misses += img_cache.last_misses
        for e in eps:
            feats = out[e.episode_index]
            kpe = episode_keypoints(d, e, ticks[e.uid], info.get(e.uid, {}).get("calibration"), kp)
            visual[e.uid] = {int(t): feats[j] for j, t in enumerate(ticks[e.uid])}
            scene[e.uid] = {int(t): kpe[j] for j, t in enumerate(ticks[e.uid])}
            frames += len(ticks[e.uid])
    txt = text_encoder()
    txt_cache = FeatureCache.for_encoder(cache_root, txt)
    texts = texts_needed(episodes, info)
    tf = encode_cached(texts, txt, txt_cache)
    report = FeatureReport(frames, misses, len(texts), txt_cache.last_misses, img.name, txt.name)
    return Features(visual, {t: tf[i] for i, t in enumerate(texts)}, scene), report


def episode_keypoints(
    dataset_dir: Path, e: EpisodeArrays, ticks: np.ndarray, calibration: dict | None, kp
) -> np.ndarray:
    """``(len(ticks), kp.dim)`` colour keypoints of an episode's frames at ``ticks`` with the robot's own
    pixels left out (``models.encoders.scene.without_robot`` at the recorded joint state), as the deployed
    model computes them from a served frame. Not cached: the frames are decoded again (the keypoints
    depend on the recorded state as well as on the frame)."""
    from assets.core.feature_keys import OBS_STATE
    from assets.episodes.frame_reader import read_tick_frames
    from models.encoders.scene import without_robot

    ticks = np.asarray(ticks, int)
    if ticks.size == 0:
        return np.zeros((0, kp.dim), np.float32)
    frames = read_tick_frames(dataset_dir, e.episode_index, ticks)
    return kp.encode(without_robot(frames, e.robot, e.features[OBS_STATE][ticks], None, calibration))


def dataset_groups(
    prepared: PreparedData, episodes: Sequence[EpisodeArrays]
) -> list[tuple[Path | None, list[EpisodeArrays]]]:
    """The episodes grouped by the LeRobot dataset they were read from (an episode's ``episode_index`` is its
    index there; a robot may have several datasets), in a stable order. An episode that does not know its
    dataset is looked up in its robot's only dataset (None: the robot has none, or several)."""
    by_robot: dict[str, list[Path]] = {}
    for robot, d in prepared.datasets():
        by_robot.setdefault(robot, []).append(d)
    groups: dict[Path | None, list[EpisodeArrays]] = {}
    for e in episodes:
        d = e.dataset_dir
        if d is None:
            known = by_robot.get(e.robot, [])
            d = known[0] if len(known) == 1 else None
        groups.setdefault(d, []).append(e)
    return sorted(groups.items(), key=lambda g: str(g[0]))


FEATURES_FILE = "frame_features.npz"


def save_features(path: Path, features: Features) -> str:
    """Write the features atomically (uids, ticks, visual rows, colour keypoints, texts, text rows); returns the
    sha256 prefix."""
    import io

    from assets.core.files import atomic_write_bytes, sha256_bytes
    from models.encoders.scene import ColourKeypoints

    uids, ticks, rows, kps = [], [], [], []
    kp_dim = ColourKeypoints().dim
    for uid in sorted(features.visual):
        for t in sorted(features.visual[uid]):
            uids.append(uid)
            ticks.append(t)
            rows.append(features.visual[uid][t])
            kp = features.scene.get(uid, {}).get(t)
            kps.append(np.full(kp_dim, np.nan, np.float32) if kp is None else kp)
    texts = sorted(features.text)
    buf = io.BytesIO()
    np.savez(
        buf,
        uids=np.array(uids, dtype=str),
        ticks=np.array(ticks, np.int64),
        visual=np.stack(rows).astype(np.float32) if rows else np.zeros((0, 1280), np.float32),
        keypoints=np.stack(kps).astype(np.float32) if kps else np.zeros((0, kp_dim), np.float32),
        texts=np.array(texts, dtype=str),
        text=np.stack([features.text[t] for t in texts]).astype(np.float32),
    )
    data = buf.getvalue()
    atomic_write_bytes(path, data)
    return sha256_bytes(data)[:16]


def load_features(path: Path) -> Features:
    if not path.is_file():
        from assets.windows.prepared import NotMaterializedError

        raise NotMaterializedError(f"{path}: missing; materialize 'frame_features' first")
    with np.load(path) as z:
        visual: dict[str, dict[int, np.ndarray]] = {}
        scene: dict[str, dict[int, np.ndarray]] = {}
        kps = z["keypoints"] if "keypoints" in z.files else None  # files written before the keypoints had none
        for i, (uid, t, row) in enumerate(zip(z["uids"].tolist(), z["ticks"].tolist(), z["visual"])):
            visual.setdefault(uid, {})[int(t)] = row
            if kps is not None and not np.isnan(kps[i]).any():
                scene.setdefault(uid, {})[int(t)] = kps[i]
        text = {t: row for t, row in zip(z["texts"].tolist(), z["text"])}
    return Features(visual, text, scene)
