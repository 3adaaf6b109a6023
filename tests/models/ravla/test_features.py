"""Frozen-encoder features of a prepared dataset (``models.ravla.features``): only the ticks the
windows read are encoded, through the content-hash cache (a second run encodes nothing), a robot
without camera frames gets none, texts are the instructions and embodiment prompts; and the
features file round-trips. The encoders are cheap counting stand-ins; the frames are decoded for
real from the tiny profile's ur5 dataset."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from assets.core.feature_keys import ACTION, OBS_STATE
from assets.windows.prepare import EpisodeArrays, load_episode_info, load_episodes
from assets.windows.prepared import NotMaterializedError, PreparedData
from models.encoders import frozen
from models.encoders.cache import array_key
from models.ravla.features import FEATURES_FILE, compute_features, load_features, save_features
from models.ravla.windows import Features, WindowSampling, texts_needed

SAMPLING = WindowSampling(feature_stride=3, train_stride=3, memory_stride=6, eval_stride=6)


class Counting:
    """Per-channel mean and spread of a frame, or byte statistics of a text: 6 numbers, each call counted."""

    def __init__(self, name: str):
        self.name, self.dim, self.batch_size = name, 6, 8
        self.items = 0

    def encode(self, items) -> np.ndarray:
        self.items += len(items)
        out = []
        for x in items:
            a = np.frombuffer(x.encode(), np.uint8).reshape(-1, 1) if isinstance(x, str) else np.asarray(x)
            a = a.reshape(-1, a.shape[-1]).astype(np.float32)
            out.append(np.resize(np.concatenate([a.mean(0), a.std(0)]), 6))
        return np.stack(out).astype(np.float32)


@pytest.fixture(scope="module")
def prepared(tiny_dataset, tmp_path_factory) -> PreparedData:
    from assets.episodes.ingest import ingest

    root = tmp_path_factory.mktemp("prepared")
    ingest([tiny_dataset / "ur5"], root / "synced")  # writes synced/ingest_report.json
    return PreparedData(root)


@pytest.fixture
def encoders(monkeypatch):
    made = {}

    def image_encoder(px: int = 224):
        return made.setdefault(f"img{px}", Counting(f"counting-image@{px}px"))

    def text_encoder():
        return made.setdefault("text", Counting("counting-text"))

    monkeypatch.setattr(frozen, "image_encoder", image_encoder)
    monkeypatch.setattr(frozen, "text_encoder", text_encoder)
    return made


def _cameraless() -> EpisodeArrays:
    """An episode of a robot with no dataset in the report: no frames to encode."""
    return EpisodeArrays(
        "so101/x", "so101", 0, "joint_position", {OBS_STATE: np.zeros((7, 5)), ACTION: np.zeros((7, 6))}
    )


def test_only_the_sampled_ticks_are_encoded_and_a_second_run_encodes_nothing(prepared, encoders, tmp_path):
    from assets.episodes.frame_reader import read_tick_frames

    (ds,) = prepared.dataset_dirs()
    eps = [*load_episodes(ds), _cameraless()]
    info = {**load_episode_info(ds), "so101/x": {"instruction": "wave"}}
    done: list[int] = []
    feats, rep = compute_features(prepared, eps, info, SAMPLING, tmp_path, 64, progress=done.append)
    ur5 = eps[:-1]
    assert sorted(feats.visual) == sorted(e.uid for e in ur5)  # the camera-less robot has none ...
    np.testing.assert_array_equal(feats.v("so101/x", 0), np.zeros(1280, np.float32))  # ... and reads zeros
    frames = {}
    for e in ur5:
        ticks = list(range(0, e.n_ticks, 3))
        assert sorted(feats.visual[e.uid]) == ticks
        frames[e.uid] = read_tick_frames(ds, e.episode_index, np.array(ticks))
        np.testing.assert_array_equal(
            np.stack([feats.visual[e.uid][t] for t in ticks]), Counting("x").encode(frames[e.uid])
        )
    n_frames = sum(len(f) for f in frames.values())
    distinct = {array_key(f) for fs in frames.values() for f in fs}  # a slower camera repeats frames
    texts = texts_needed(eps, info)
    assert "wave" in texts and len(texts) == len(set(texts))
    assert sorted(feats.text) == sorted(texts)
    np.testing.assert_array_equal(feats.t("wave"), Counting("x").encode(["wave"])[0])
    assert (rep.frames, rep.image_misses, rep.texts, rep.text_misses) == (
        n_frames,
        len(distinct),
        len(texts),
        len(texts),
    )
    assert (rep.image_encoder, rep.text_encoder) == ("counting-image@64px", "counting-text")
    assert sum(done) == n_frames
    assert encoders["img64"].items == len(distinct) and encoders["text"].items == len(texts)

    again, rep2 = compute_features(prepared, eps, info, SAMPLING, tmp_path, 64)
    assert (rep2.frames, rep2.image_misses, rep2.text_misses) == (n_frames, 0, 0)
    assert encoders["img64"].items == len(distinct) and encoders["text"].items == len(texts)  # nothing new encoded
    for uid, per in feats.visual.items():
        assert all(np.array_equal(per[t], again.visual[uid][t]) for t in per)


def test_features_file_round_trip(prepared, encoders, tmp_path):
    (ds,) = prepared.dataset_dirs()
    eps = load_episodes(ds)
    feats, _ = compute_features(prepared, eps, load_episode_info(ds), SAMPLING, tmp_path / "cache", 64)
    path = tmp_path / FEATURES_FILE
    sha = save_features(path, feats)
    assert sha == hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    assert save_features(tmp_path / "again.npz", feats) == sha  # the same features, the same bytes
    back = load_features(path)
    assert back.visual.keys() == feats.visual.keys() and back.text.keys() == feats.text.keys()
    for uid, per in feats.visual.items():
        assert sorted(back.visual[uid]) == sorted(per)
        assert all(np.array_equal(back.visual[uid][t], per[t]) for t in per)
    assert all(np.array_equal(back.text[t], feats.text[t]) for t in feats.text)


def test_saved_rows_are_sorted_float32_and_an_empty_camera_set_loads_empty(tmp_path):
    f = Features(
        {"b/1": {4: np.full(3, 4.0), 0: np.full(3, 0.5)}, "a/0": {2: np.arange(3.0)}},
        {"push": np.ones(2), "a prompt": np.zeros(2)},
    )
    sha = save_features(tmp_path / "f.npz", f)
    with np.load(tmp_path / "f.npz") as z:
        assert z["uids"].tolist() == ["a/0", "b/1", "b/1"] and z["ticks"].tolist() == [2, 0, 4]
        assert z["visual"].dtype == np.float32 and z["texts"].tolist() == ["a prompt", "push"]
    back = load_features(tmp_path / "f.npz")
    assert back.visual["b/1"][4].tolist() == [4.0, 4.0, 4.0] and back.visual["a/0"][2].dtype == np.float32
    reordered = Features({"a/0": {2: np.arange(3.0)}, "b/1": {0: np.full(3, 0.5), 4: np.full(3, 4.0)}}, dict(f.text))
    assert save_features(tmp_path / "g.npz", reordered) == sha  # dict order does not change the file
    no_camera = Features({}, {"push": np.ones(384)})
    save_features(tmp_path / "n.npz", no_camera)
    with np.load(tmp_path / "n.npz") as z:
        assert z["visual"].shape == (0, 1280)
    back = load_features(tmp_path / "n.npz")
    assert back.visual == {} and back.text.keys() == {"push"}


def test_a_missing_features_file_names_the_asset(tmp_path):
    with pytest.raises(NotMaterializedError, match=r"frame_features\.npz: missing; materialize 'frame_features' first"):
        load_features(Path(tmp_path) / FEATURES_FILE)


def test_keypoints_leave_the_robot_out_as_a_served_frame_does(prepared, encoders, tmp_path):
    """The training features' colour keypoints are those of the frames without the robot's own pixels
    (Drake renders the ur5, which is blue, at the recorded state), tick by tick equal to what the deployed
    model computes from one served frame and its state."""
    from assets.episodes.frame_reader import read_tick_frames
    from models.encoders.scene import ColourKeypoints, without_robot

    (ds,) = prepared.dataset_dirs()
    eps = load_episodes(ds)[:2]
    info = load_episode_info(ds)
    feats, _ = compute_features(prepared, eps, info, SAMPLING, tmp_path, 64)
    kp, blanked = ColourKeypoints(), 0
    for e in eps:
        cal = info[e.uid]["calibration"]
        assert cal is not None
        ticks = np.array(sorted(feats.scene[e.uid]))
        frames = read_tick_frames(ds, e.episode_index, ticks)
        for j, t in enumerate(ticks):
            served = without_robot([frames[j]], "ur5", e.features[OBS_STATE][t][None], None, cal)[0]
            np.testing.assert_array_equal(feats.scene[e.uid][int(t)], kp.encode([served])[0])
            blanked += int((served != frames[j]).any())
    assert blanked == sum(len(feats.scene[e.uid]) for e in eps)  # the robot is in every frame, and left out
